"""results/<name>/: report.json (docs/outputs.md), report.md, timeseries.npz and the figures,
written into a temporary folder and swapped into place (:mod:`codegen.atomic`)."""

from __future__ import annotations

import json
from pathlib import Path

from codegen.atomic import RESULTS, check_output, replace_directory, write_file
from codegen.signals import deferred

from .figures import make_figures
from .simulate import Result
from .timeseries import SAVED_POINTS, TimeSeries, json_safe


def dumps(record) -> str:
    """JSON as ``json.dumps(indent=2)`` writes it (floats exact, no NaN), except that a list
    of numbers or strings stays on one line: a swarm's report names 10,000 agents, and a line
    per number made report.json 1 MB at N = 10,000."""
    def dump(v, pad: str) -> str:
        inner = pad + "  "
        if isinstance(v, dict) and v:
            return "{\n" + ",\n".join(f"{inner}{json.dumps(str(k))}: {dump(x, inner)}"
                                       for k, x in v.items()) + f"\n{pad}}}"
        if isinstance(v, list) and v and any(isinstance(x, dict | list) for x in v):
            return "[\n" + ",\n".join(inner + dump(x, inner) for x in v) + f"\n{pad}]"
        return json.dumps(v, allow_nan=False)
    return dump(json_safe(record), "") + "\n"


def _fmt(value, spec: str) -> str:
    return format(value, spec) if isinstance(value, int | float) else str(value)


def markdown(series: TimeSeries, figures: list[str]) -> str:
    """report.md: the verdict, every check, the key numbers and the figures."""
    s = series.summary
    scn = series.scenario
    dep = s.get("deployment")
    mode = ("continuous time" if dep is None else
            f"sampled at {dep['rate']:g} Hz, {dep['real']}, noise {dep['noise']}, delay "
            f"{dep['delay']}, "
            + ("no saturation" if dep["u_max"] is None else f"u_max {dep['u_max']:g}")
            + f", seed {dep['seed']}")
    if scn.adaptation_law != "gradient" or scn.anti_windup:
        mode += f"; adaptation {scn.adaptation_law}" + (" with anti-windup"
                                                        if scn.anti_windup else "")
    if scn.plant is not None:
        mode += f"; the plant adds {scn.plant.describe()}"
    lines = [
        f"# {scn.name}",
        "",
        scn.description,
        "",
        f"{scn.graph.kind}, N = {scn.agents}, n = {scn.order}, d = {scn.dim}, "
        f"{scn.graph.m} edges, duration {scn.duration:g} s; {mode}; controller "
        f"{s['controller']} (sha256 {s['controller_sha256'][:16]}...).",
        "",
        f"**{'PASSED' if s['passed'] else 'FAILED'}** ({s['outcome']})"
        + (" (forced run from an infeasible initial state)" if s["forced"] else ""),
        "",
        "| check | result | detail |",
        "| --- | --- | --- |",
        *[f"| {c['name']} | {'pass' if c['passed'] else 'FAIL'} | "
          f"{c['detail'].replace('|', chr(92) + '|')} |" for c in s["checks"]],
        "",
        "| quantity | value |",
        "| --- | --- |",
        f"| feasible initial state | {s['feasible']} |",
        f"| min margin (position units) | {_fmt(s['min_margin'], '.6g')} |",
        f"| min normalized margin | {_fmt(s['min_normalized_margin'], '.4g')} |",
        f"| final max abs error | {_fmt(s['final_max_abs_error'], '.3g')} |",
        f"| max abs u | {_fmt(s['max_abs_u'], '.4g')} |",
        f"| saturated fraction | {_fmt(s['saturated_fraction'], '.3g')} |",
        f"| integration wall time | {s['wall_time_s'] * 1e3:.1f} ms |",
        f"| rhs evaluations | {s['rhs_evals']} |",
        f"| accepted / rejected steps | {s['steps']} / {s['rejected_steps']} |",
        f"| tolerances | rtol {s['rtol']:g}, atol {s['atol']:g} |",
        "",
    ]
    lines += steady_lines(s.get("steady_state"))
    if s["violations"]:
        lines += ["Initial-constraint violations:", "",
                  "| edge | axis | error | lower | upper |", "| --- | --- | --- | --- | --- |",
                  *[f"| {v['edge']} | {v['axis']} | {v['error']:.6g} | {v['lower']:.6g} | "
                    f"{v['upper']:.6g} |" for v in s["violations"]], ""]
    lines += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def steady_lines(ss: dict | None) -> list[str]:
    """report.md's steady-state section (docs/rate-certificate.md): the verdict at the run's
    rate, the certified rate, the excluded modes and, with noise, the prediction."""
    if not ss:
        return []
    if ss.get("applies") is False:
        return ["## Steady state", "", f"- {ss['reason']}"]
    value = (f"spectral radius {_fmt(ss['spectral_radius'], '.6g')} at {ss['rate']:g} Hz"
             if "spectral_radius" in ss else
             f"max real eigenvalue {_fmt(ss['max_real_eigenvalue'], '.6g')}")
    verdict = ("stable" if ss["stable"] else "NOT certified (an estimate not computed)"
               if ss.get("skipped") else "NOT stable")
    lines = ["## Steady state (linearized at the converged formation, beta = beta_inf)", "",
             f"- {verdict}: {value}, estimate "
             f"`{ss['theta_hat_used']}` (of "
             f"{', '.join(c['label'] for c in ss['candidates'] if 'value' in c)})",
             f"- excluded: {ss['excluded_modes']['description']}"]
    if "rate_hz" in ss:
        rate = (f"{ss['rate_hz']:.6g} Hz" if ss["rate_hz"] is not None else
                "none up to 100 kHz")
        lines.append(f"- smallest rate that holds: {rate} (limited by "
                     f"{ss.get('rate_limited_by', 'stability')})")
    dom = ss["dominant_mode"]
    if dom.get("edges"):
        lines.append(f"- dominant mode: edges {dom['edges']}, agents {dom['agents']}"
                     + (f", growth {dom['growth_per_sample']:.6g} per sample"
                        if dom.get("growth_per_sample") is not None else ""))
    if "margin_in_std" in ss:
        lines.append(f"- noise: final margin {_fmt(ss['margin_in_std'], '.4g')} standard "
                     "deviations of the measured edge error; "
                     f"{_fmt(ss['exceedance_per_sample'], '.3g')} exceedance per sample; "
                     "expected first exit after "
                     f"{_fmt(ss['expected_first_exit_s'], '.3g')} s")
    tr = ss.get("transient")
    if tr:
        lines.append(f"- along the run: min margin {_fmt(tr['min_margin_in_std'], '.4g')} std at "
                     f"t = {tr['at_t']:.4g} s; leaving likely from "
                     f"{_fmt(tr['first_likely_t'], '.4g')} s; decided by "
                     f"{tr.get('decided_by', '-')}")
    return lines + [""]


def write_series(series: TimeSeries, folder: Path, gif: bool = False, figures: bool = True,
                 full_timeseries: bool = False) -> list[str]:
    """Figures (the GIF only with ``gif``), report.json, report.md and timeseries.npz (every
    point only with ``full_timeseries``) of one run into folder."""
    figures = [p.name for p in make_figures(series, folder, gif=gif)] if figures else []
    summary = dict(series.summary, figures=figures,
                   timeseries=series_resolution(series, full_timeseries))
    (folder / "report.json").write_text(dumps(summary), encoding="utf-8")
    (folder / "report.md").write_text(markdown(series, figures), encoding="utf-8")
    series.save(folder / "timeseries.npz", full=full_timeseries)
    return figures


def series_resolution(series: TimeSeries, full: bool = False) -> dict:
    """report.json's ``timeseries``: how many points of time timeseries.npz keeps, of how
    many recorded, in which precision, and why fewer than documented when the memory budget
    made it so (docs/outputs.md#timeseriesnpz)."""
    recorded = len(series.t)
    return {"points": recorded if full else len(series.kept()), "recorded": recorded,
            "precision": "double" if full else "single",
            "reduced": reduced_note(series.summary, recorded, full)}


def reduced_note(summary: dict, recorded: int, full: bool = False) -> str | None:
    """Why timeseries.npz keeps fewer than SAVED_POINTS points, or None (it keeps all
    recorded points up to SAVED_POINTS, and at least SAVED_POINTS beyond)."""
    limit = summary.get("record_limit")
    if full or limit is None or recorded >= SAVED_POINTS:
        return None
    return (f"{recorded} points, not {SAVED_POINTS}: the memory budget "
            f"(Settings.memory_budget) holds {limit} recorded points of this run's state")


def write(result: Result, out: Path, figures: bool = True, gif: bool = False,
          full_timeseries: bool = False) -> Path:
    """Write results/<name>/ (results/<name>_consensus/ for the baseline) into a temporary
    folder, then swap it into place."""
    name = result.harness.options.folder(result.scenario)
    with replace_directory(Path(out), name, RESULTS) as tmp:
        write_series(result.series(), tmp, gif=gif, figures=figures,
                     full_timeseries=full_timeseries)
    return Path(out) / name


def write_rate(out: Path, name: str, record: dict, controller_sha256: str,
               png: bytes | None = None) -> Path:
    """out/<name>/rate.json (``record`` plus the ``controller_sha256`` of the controller the
    search ran: a later report keeps the file only beside that controller) and rate.png
    (``png``, drawn before: an interrupt while drawing leaves neither new), written together
    (a signal waits for both); returns the folder."""
    folder = check_output(Path(out), name, RESULTS)
    data = (json.dumps(json_safe(record | {"controller_sha256": controller_sha256}), indent=2,
                       allow_nan=False) + "\n").encode()
    with deferred():
        folder.mkdir(parents=True, exist_ok=True)
        write_file(folder / "rate.json", data)
        if png is not None:
            write_file(folder / "rate.png", png)
    return folder

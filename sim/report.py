"""results/<name>/: report.json (SPEC section 4), report.md, timeseries.npz and the figures,
written into a temporary folder and swapped into place (:mod:`codegen.atomic`)."""

from __future__ import annotations

import json
from pathlib import Path

from codegen.atomic import RESULTS, check_output, replace_directory, write_file
from codegen.signals import deferred

from .figures import make_figures
from .simulate import Result
from .timeseries import TimeSeries, json_safe


def _fmt(value, spec: str) -> str:
    return format(value, spec) if isinstance(value, int | float) else str(value)


def markdown(series: TimeSeries, figures: list[str]) -> str:
    """report.md: the verdict, every check, the key numbers and the figures."""
    s = series.summary
    scn = series.scenario
    dep = s.get("deployment")
    mode = ("continuous time" if dep is None else
            f"sampled at {dep['rate']:g} Hz, {dep['real']}, noise {dep['noise']}, delay "
            f"{dep['delay']}, u_max {dep['u_max']}, seed {dep['seed']}")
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
    if s["violations"]:
        lines += ["Initial-constraint violations:", "",
                  "| edge | axis | error | lower | upper |", "| --- | --- | --- | --- | --- |",
                  *[f"| {v['edge']} | {v['axis']} | {v['error']:.6g} | {v['lower']:.6g} | "
                    f"{v['upper']:.6g} |" for v in s["violations"]], ""]
    lines += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def write_series(series: TimeSeries, folder: Path, gif: bool = True, figures: bool = True
                 ) -> list[str]:
    """Figures, report.json, report.md and timeseries.npz of one run into folder."""
    figures = [p.name for p in make_figures(series, folder, gif=gif)] if figures else []
    summary = dict(series.summary, figures=figures)
    (folder / "report.json").write_text(json.dumps(json_safe(summary), indent=2,
                                                   allow_nan=False) + "\n", encoding="utf-8")
    (folder / "report.md").write_text(markdown(series, figures), encoding="utf-8")
    series.save(folder / "timeseries.npz")
    return figures


def write(result: Result, out: Path, figures: bool = True) -> Path:
    """Write results/<name>/ (results/<name>_consensus/ for the baseline) into a temporary
    folder, then swap it into place."""
    name = result.harness.options.folder(result.scenario)
    with replace_directory(Path(out), name, RESULTS) as tmp:
        write_series(result.series(), tmp, figures=figures)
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

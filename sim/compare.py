"""``--compare``: the paper's edge controller and the consensus-error baseline on the same
scenario (SPEC section 6), side by side: who keeps the edge funnels.

Both run from the same initial state, with the same plant, settings and (if any) deployment.
``results/<name>/comparison.json`` and ``comparison.md`` give, per controller: whether every
edge funnel held (else each edge and axis that was left: when first, for how long, by how
much), whether the baseline kept its own consensus funnels, min margins, peak |u| and the final
error; ``comparison_edges.png`` draws both controllers' e~ against every edge funnel (the
paper's middle and bottom rows), ``comparison_consensus.png`` the baseline's eps_i against its
own funnel. A baseline whose start lies outside its consensus funnels is not simulated (its
design cannot start there); the comparison says so.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from codegen import consensus  # noqa: E402
from codegen.atomic import RESULTS, check_output, write_file  # noqa: E402
from codegen.scenario import Scenario  # noqa: E402

from .figures import _axis_name, _decimate, _edge_span  # noqa: E402
from .simulate import Result, Settings, edge_funnel_violations, infeasible_message, run  # noqa: E402
from .timeseries import json_safe  # noqa: E402

CONTROLLERS = ("edge", "consensus")


@dataclass(frozen=True)
class Comparison:
    """Both controllers' runs of one scenario (None: not simulated, see ``refused``)."""
    scenario: Scenario
    results: dict[str, Result | None]  # None: not simulated (see refused)
    refused: dict[str, str]  # controller -> why it was not simulated

    def row(self, controller: str) -> dict:
        """One controller's line of the comparison."""
        result = self.results.get(controller)
        if result is None:
            return {"controller": controller, "simulated": False,
                    "reason": self.refused[controller]}
        s = result.summary
        violations = s.get("edge_funnel_violations")
        if violations is None:  # the edge controller: its run stops at the first exit
            violations = edge_funnel_violations(*result.harness.edge_margins(
                result.times, result.states), result.times)
        return {
            "controller": controller, "simulated": True, "passed": s["passed"],
            "outcome": s["outcome"], "edge_funnels_held": not violations,
            "edge_funnel_violations": violations,
            "consensus_funnels_held": (s["consensus_min_margin"] > 0
                                       if controller == "consensus" else None),
            "consensus_min_margin": s.get("consensus_min_margin"),
            "min_margin": s["min_margin"], "min_normalized_margin": s["min_normalized_margin"],
            "max_abs_u": s["max_abs_u"], "final_max_abs_error": s["final_max_abs_error"],
            "t_end": s["t_end"], "controller_sha256": s["controller_sha256"],
        }

    def as_dict(self) -> dict:
        """comparison.json: the scenario, its deployment and one row per controller."""
        return {"scenario": self.scenario.name,
                "deployment": (self.scenario.deployment.as_dict()
                               if self.scenario.deployment else None),
                "controllers": [self.row(c) for c in CONTROLLERS]}


def compare(scn: Scenario, settings: Settings, harnesses: dict) -> Comparison:
    """Run both controllers (harnesses: controller -> Harness)."""
    results: dict[str, Result | None] = {}
    refused: dict[str, str] = {}
    for controller in CONTROLLERS:
        why = infeasible_message(scn, controller)
        if why and not settings.force:
            results[controller] = None
            refused[controller] = why
            continue
        results[controller] = run(scn, settings, harness=harnesses[controller])
    return Comparison(scn, results, refused)


def _cell(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def mode_text(scn: Scenario) -> str:
    """How the runs ran: "continuous time", or the sampled settings in full."""
    dep = scn.deployment
    if dep is None:
        return "continuous time"
    return (f"sampled at {dep.rate:g} Hz in {dep.real}, measurement noise std "
            f"{list(dep.noise)} (per order), neighbours {dep.delay} sample(s) late, "
            + ("no saturation" if dep.u_max is None else f"|u| <= {dep.u_max:g}")
            + f", noise seed {dep.seed}")


def markdown(c: Comparison) -> str:
    """comparison.md: the side-by-side table and every edge funnel left."""
    scn = c.scenario
    lines = [f"# {scn.name}: edge controller vs consensus-error baseline", "",
             f"{scn.graph.kind}, N = {scn.agents}, n = {scn.order}, d = {scn.dim}; "
             f"{mode_text(scn)}.", "",
             "| controller | edge funnels | consensus funnels | min margin | min normalized "
             "| max abs u | final error |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in (c.row(k) for k in CONTROLLERS):
        if not row["simulated"]:
            lines.append(f"| {row['controller']} | not simulated | - | - | - | - | - |")
            continue
        edges = ("held" if row["edge_funnels_held"] else
                 f"left on {len(row['edge_funnel_violations'])} edge/axis pair(s)")
        own = ("-" if row["consensus_funnels_held"] is None else
               "held" if row["consensus_funnels_held"] else "left")
        lines.append(f"| {row['controller']} | {edges} | {own} | "
                     f"{_cell(row['min_margin'], '.4g')} | "
                     f"{_cell(row['min_normalized_margin'], '.3g')} | "
                     f"{_cell(row['max_abs_u'], '.4g')} | "
                     f"{_cell(row['final_max_abs_error'], '.3g')} |")
    for row in (c.row(k) for k in CONTROLLERS):
        if not row["simulated"]:
            lines += ["", f"{row['controller']}: not simulated: {row['reason']}"]
        elif row["edge_funnel_violations"]:
            lines += ["", f"{row['controller']}: edge funnels left:", "",
                      "| edge | axis | first at [s] | time outside [s] | worst excess |",
                      "| --- | --- | --- | --- | --- |"]
            lines += [f"| {v['edge']} | {v['axis']} | {v['first_t']:.4g} | "
                      f"{v['time_outside_s']:.4g} | {v['worst_excess']:.4g} |"
                      for v in row["edge_funnel_violations"]]
    lines += ["", "![edges](comparison_edges.png)", "", "![consensus](comparison_consensus.png)"]
    return "\n".join(lines) + "\n"


COLOURS = {"edge": "k", "consensus": "tab:orange"}
LABELS = {"edge": "edge controller (paper)", "consensus": "consensus baseline"}


def edges_figure(c: Comparison):
    """Every edge and axis: both controllers' e~ inside the edge funnel."""
    scn = c.scenario
    runs = {k: r.series() for k, r in c.results.items() if r is not None}
    base = next(iter(runs.values()))
    m, d = scn.graph.m, scn.dim
    fig, axes = plt.subplots(m, d, figsize=(4.4 * d, 1.9 * m + 0.8), squeeze=False, sharex=True)
    for k in range(m):
        bottom, top = _edge_span(base, k)
        for series in runs.values():
            b, t = _edge_span(series, k)
            bottom, top = min(bottom, b), max(top, t)
        idx = _decimate(len(base.t))
        lo = np.clip(base.lower[idx, k], bottom, top)
        hi = np.clip(base.upper[idx, k], bottom, top)
        for a in range(d):
            ax = axes[k, a]
            ax.fill_between(base.t[idx], lo, hi, color="tab:blue", alpha=0.12, lw=0)
            ax.plot(base.t[idx], lo, "b--", lw=0.8)
            ax.plot(base.t[idx], hi, "r--", lw=0.8)
            for name, series in runs.items():
                j = _decimate(len(series.t))
                ax.plot(series.t[j], series.errors[j, k, a], color=COLOURS[name], lw=1.1,
                        label=LABELS[name])
            ax.set_ylim(bottom, top)
            ax.set_ylabel(f"e~{k + 1},{_axis_name(a, d)}", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    for a in range(d):
        axes[-1, a].set_xlabel("t [s]")
    axes[0, -1].legend(fontsize=6, loc="upper right")
    fig.suptitle(f"{scn.name}: edge errors of both controllers in the edge funnels",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


def consensus_figure(c: Comparison):
    """The baseline's consensus errors against its own funnel (per agent with edges, axis)."""
    scn = c.scenario
    result = c.results.get("consensus")
    agents = [i for i in range(1, scn.agents + 1) if scn.graph.used_edges(i)]
    fig, axes = plt.subplots(len(agents), scn.dim, figsize=(4.4 * scn.dim, 1.9 * len(agents)
                                                            + 0.8), squeeze=False, sharex=True)
    if result is None:
        axes[0, 0].text(0.5, 0.5, "baseline not simulated", ha="center", va="center",
                        transform=axes[0, 0].transAxes)
        return fig
    series = result.series()
    perf = consensus.consensus_performance(scn)
    lower, upper = perf.bounds(series.t)
    eps = consensus.consensus_errors(scn, series.positions)
    idx = _decimate(len(series.t))
    for row, i in enumerate(agents):
        for a in range(scn.dim):
            ax = axes[row, a]
            values = eps[:, i - 1, a]
            span = float(np.nanmax(np.abs(values))) * 3 or 1.0
            lo = np.clip(lower[idx], -span, span)
            hi = np.clip(upper[idx], -span, span)
            ax.fill_between(series.t[idx], lo, hi, color="tab:orange", alpha=0.12, lw=0)
            ax.plot(series.t[idx], lo, "b--", lw=0.8)
            ax.plot(series.t[idx], hi, "r--", lw=0.8)
            ax.plot(series.t[idx], values[idx], color=COLOURS["consensus"], lw=1.1)
            ax.set_ylabel(f"eps{i},{_axis_name(a, scn.dim)}", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    for a in range(scn.dim):
        axes[-1, a].set_xlabel("t [s]")
    fig.suptitle(f"{scn.name}: the baseline's consensus errors in its own funnels", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


def write(c: Comparison, out: Path, figures: bool = True) -> Path:
    """comparison.json, comparison.md and the two figures into out/<name>/ (beside the edge
    controller's report), each through a temporary file."""
    check_output(out, c.scenario.name, RESULTS)
    folder = Path(out) / c.scenario.name
    folder.mkdir(parents=True, exist_ok=True)
    for name, build in (("comparison_edges.png", edges_figure),
                        ("comparison_consensus.png", consensus_figure)) if figures else ():
        fig = build(c)
        buf = io.BytesIO()
        fig.savefig(buf, dpi=110, format="png")
        plt.close(fig)
        write_file(folder / name, buf.getvalue())
    write_file(folder / "comparison.json", (json.dumps(json_safe(c.as_dict()), indent=2,
                                                       allow_nan=False) + "\n").encode())
    write_file(folder / "comparison.md", markdown(c).encode())
    return folder

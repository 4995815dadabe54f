"""results/<name>/: report.json (SPEC section 4), report.md and the figures, written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path

from codegen.atomic import replace_directory

from .figures import make_figures
from .simulate import Result


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def markdown(result: Result, figures: list[str]) -> str:
    s = result.summary
    scn = result.scenario
    lines = [
        f"# {scn.name}",
        "",
        scn.description,
        "",
        f"{scn.graph.kind}, N = {scn.agents}, n = {scn.order}, d = {scn.dim}, "
        f"{scn.graph.m} edges, duration {scn.duration:g} s.",
        "",
        f"**{'PASSED' if s['passed'] else 'FAILED'}**" + (" (forced run from an infeasible "
                                                          "initial state)" if s["forced"] else ""),
        "",
        "| check | result | detail |",
        "| --- | --- | --- |",
        *[f"| {c['name']} | {'pass' if c['passed'] else 'FAIL'} | "
          f"{c['detail'].replace('|', chr(92) + '|')} |" for c in s["checks"]],
        "",
        "| quantity | value |",
        "| --- | --- |",
        f"| feasible initial state | {s['feasible']} |",
        f"| min margin (position units) | {s['min_margin']:.6g} |",
        f"| final max abs error | {s['final_max_abs_error']:.3g} |",
        f"| max abs u | {s['max_abs_u']:.4g} |",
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


def write(result: Result, out: Path) -> Path:
    """Write results/<name>/ into a temporary folder, then rename it into place."""
    with replace_directory(Path(out), result.scenario.name) as tmp:
        figures = make_figures(result, tmp)
        rel = [p.name for p in figures]
        summary = dict(result.summary, figures=rel)
        (tmp / "report.json").write_text(json.dumps(_json_safe(summary), indent=2) + "\n",
                                         encoding="utf-8")
        (tmp / "report.md").write_text(markdown(result, rel), encoding="utf-8")
    return Path(out) / result.scenario.name

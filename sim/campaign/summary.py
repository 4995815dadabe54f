"""summary.json, summary.md and worst/ from a campaign's rows (SPEC section 8).

Per grid point: the count of each outcome, the pass rate with its 95% Wilson score interval,
how many simulated runs kept every bound, which checks failed, and the distribution of the
minimum normalized margin. Every number here is a function of the rows without their wall
times, so an interrupted and resumed campaign writes the same files as an uninterrupted one.

Outcomes: ``passed``, ``failed`` (a funnel left, divergence, no convergence), ``undecided``
(the integrator gave up before anything failed) and ``infeasible`` (the drawn start violates
the initial constraint, the paper's precondition: not simulated). ``pass_rate`` counts every
run (an infeasible start is not a pass: the controller cannot be started there);
``feasible_pass_rate`` counts the simulated runs only.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np

from codegen.scenario import MAX_NAME, Deployment, Scenario

from ..simulate import Settings
from ..timeseries import json_safe
from .draw import draw, run_scenario
from .spec import Campaign
from .store import OUTCOMES

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile
MAX_WORST = 20  # scenario files in worst/


def wilson(passed: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); (0, 1) for
    n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = passed / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo = 0.0 if passed == 0 else max(0.0, centre - half)  # exact ends, not rounding noise
    hi = 1.0 if passed == n else min(1.0, centre + half)
    return lo, hi


def point_label(point: Deployment | None) -> str:
    """A grid point as a short human label ("continuous", or its rate, precision, noise, delay,
    u_max)."""
    if point is None:
        return "continuous"
    noise = ", ".join(f"{v:g}" for v in point.noise)
    u_max = f", u_max {point.u_max:g}" if point.u_max is not None else ""
    return f"{point.rate:g} Hz {point.real}, noise [{noise}], delay {point.delay}{u_max}"


def _stats(values: list[float]) -> dict[str, float | None]:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if not v.size:
        return {"min": None, "p05": None, "median": None, "max": None}
    return {"min": float(v.min()), "p05": float(np.percentile(v, 5)),
            "median": float(np.median(v)), "max": float(v.max())}


def _rank(row: dict[str, Any]) -> tuple:
    """Worst first: not passed before passed, then by min normalized margin."""
    margin = row.get("min_normalized_margin")
    return (row["passed"], -math.inf if margin is None else margin, row["grid"], row["run"])


def worst_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The runs for worst/, at most :data:`MAX_WORST`: per grid point, the simulated runs
    that did not pass, then the lowest margins; taken from the grid points in turn (every
    grid point's worst run first), so each setting that failed has a file to reproduce.
    Infeasible starts are not simulated, so none of them."""
    ranked: dict[int, list[dict[str, Any]]] = {}
    for r in sorted((r for r in rows if r["outcome"] != "infeasible"), key=_rank):
        ranked.setdefault(r["grid"], []).append(r)
    order = sorted(((k, r) for runs in ranked.values() for k, r in enumerate(runs)),
                   key=lambda kr: (kr[0], _rank(kr[1])))
    return [r for _, r in order][:MAX_WORST]


def worst_name(c: Campaign, row: dict[str, Any]) -> str:
    """The scenario name of a worst/ file: the campaign's, then grid point and run."""
    suffix = (f"_g{row['grid']}" if len(c.grid) > 1 else "") + f"_run{row['run']}"
    return c.name[: MAX_NAME - len(suffix)] + suffix


def worst_scenario(c: Campaign, row: dict[str, Any]) -> Scenario:
    """The standalone scenario of one row: its draws and deployment (with the noise seed)."""
    scn = run_scenario(draw(c, row["run"]), c.grid[row["grid"]])
    text = (f"campaign {c.name} ({c.path}), grid point {row['grid']} "
            f"({point_label(c.grid[row['grid']])}), run {row['run']} of seed {c.seed}: "
            f"{row['outcome']}, min normalized margin {row['min_normalized_margin']!r}; from "
            f"{c.scenario.path}: {c.scenario.description}")
    return dataclasses.replace(scn, name=worst_name(c, row), description=text)


def summarize(c: Campaign, rows: list[dict[str, Any]], settings: Settings) -> dict[str, Any]:
    """summary.json's content (rows sorted by grid point and run)."""
    points = []
    for g, point in enumerate(c.grid):
        mine = [r for r in rows if r["grid"] == g]
        counts = {o: sum(r["outcome"] == o for r in mine) for o in OUTCOMES}
        simulated = [r for r in mine if r["outcome"] != "infeasible"]
        passed = counts["passed"]
        checks = sorted({k for r in simulated for k in r if k.startswith("check_")})
        points.append({
            "grid": g, "label": point_label(point),
            "deployment": point.as_dict() | {"seed": "per run"} if point is not None else None,
            "runs": len(mine), "outcomes": counts,
            "pass_rate": passed / len(mine) if mine else None,
            "pass_rate_95": list(wilson(passed, len(mine))),
            "feasible_pass_rate": passed / len(simulated) if simulated else None,
            "feasible_pass_rate_95": list(wilson(passed, len(simulated))),
            "bounds_held": sum(bool(r.get("check_bounds")) for r in simulated),
            "checks_failed": {k[len("check_"):]: sum(r.get(k) is False for r in simulated)
                              for k in checks},
            "min_normalized_margin": _stats([r.get("min_normalized_margin")
                                             for r in simulated]),
            "min_margin": _stats([r.get("min_margin") for r in simulated]),
            "max_abs_u": _stats([r.get("max_abs_u") for r in simulated]),
            "initial_normalized_margin": _stats([r["initial_normalized_margin"]
                                                 for r in mine]),
        })
    first = [r for r in rows if r["grid"] == 0]
    acceptance = None
    if c.positions is not None and c.positions.feasible_only and first:
        accepted = sum(bool(r["drawn_feasible"]) for r in first)
        acceptance = {"accepted": accepted, "draws": sum(r["attempts"] for r in first),
                      "rate": accepted / sum(r["attempts"] for r in first)}
    counts = {o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES}
    worst = [{"grid": r["grid"], "run": r["run"], "outcome": r["outcome"],
              "min_normalized_margin": r.get("min_normalized_margin"),
              "min_margin": r.get("min_margin"),
              "failed_checks": [k[len("check_"):] for k in r
                                if k.startswith("check_") and r[k] is False],
              "file": f"worst/{worst_name(c, r)}.toml"} for r in worst_rows(rows)]
    return {
        "campaign": c.name, "description": c.description, "file": c.path,
        "scenario": c.scenario.name, "scenario_file": c.scenario.path,
        "scenario_sha256": c.scenario.sha256, "controller": c.controller, "seed": c.seed,
        "runs": c.runs,
        "grid_points": len(c.grid), "rows": len(rows),
        "draws": {"positions": dataclasses.asdict(c.positions) if c.positions else None,
                  "velocities": dataclasses.asdict(c.velocities) if c.velocities else None,
                  "theta": dataclasses.asdict(c.theta) if c.theta else None},
        "settings": {"rtol": settings.rtol, "atol": settings.atol,
                     "max_steps": settings.max_steps},
        "acceptance": acceptance, "outcomes": counts,
        "pass_rate": counts["passed"] / len(rows) if rows else None,
        "pass_rate_95": list(wilson(counts["passed"], len(rows))),
        "points": points, "worst": worst,
        "exit_code": 0 if rows and counts["passed"] == len(rows) else 3,
    }


def _f(value: Any, spec: str = ".4g") -> str:
    return "-" if value is None else format(value, spec)


def markdown(s: dict[str, Any]) -> str:
    """summary.md: the draws, one table row per grid point, the worst runs."""
    draws = []
    for name, d in s["draws"].items():
        if d:
            draws.append(f"{name}: " + ", ".join(f"{k} {json.dumps(v)}" for k, v in d.items()))
    lines = [f"# Campaign {s['campaign']}", "", *([s["description"], ""] if s["description"]
                                                   else []),
             f"{s['runs']} runs x {s['grid_points']} grid point(s) of scenario "
             f"`{s['scenario']}` (`{s['scenario_file']}`)"
             + (", the consensus-error baseline (bounds held: every edge funnel; infeasible: "
                "outside its own consensus funnels too)" if s["controller"] == "consensus"
                else "") + f", seed {s['seed']}; drawn per run: "
             + ("; ".join(draws) if draws else "nothing (every run is the scenario's own)")
             + ".", ""]
    if s["acceptance"]:
        a = s["acceptance"]
        lines += [f"feasible_only: {a['accepted']} feasible starts in {a['draws']} draws "
                  f"(acceptance rate {a['rate']:.4g}).", ""]
    lines += ["| grid | setting | runs | passed | failed | undecided | infeasible | pass rate "
              "[95% CI] | bounds held | min normalized margin min / p5 / median |",
              "| ---: | --- | ---: | ---: | ---: | ---: | ---: | --- | ---: | --- |"]
    for p in s["points"]:
        o = p["outcomes"]
        lo, hi = p["pass_rate_95"]
        m = p["min_normalized_margin"]
        simulated = p["runs"] - o["infeasible"]
        lines.append(f"| {p['grid']} | {p['label']} | {p['runs']} | {o['passed']} | "
                     f"{o['failed']} | {o['undecided']} | {o['infeasible']} | "
                     f"{_f(p['pass_rate'], '.3f')} [{lo:.3f}, {hi:.3f}] | "
                     f"{p['bounds_held']}/{simulated} | {_f(m['min'])} / {_f(m['p05'])} / "
                     f"{_f(m['median'])} |")
    failed = {k: v for p in s["points"] for k, v in p["checks_failed"].items() if v}
    if failed:
        lines += ["", "Failed checks (all grid points): "
                  + ", ".join(f"{k} {sum(p['checks_failed'].get(k, 0) for p in s['points'])}"
                              for k in failed) + "."]
    if s["worst"]:
        flags = ("" if s["settings"]["max_steps"] == Settings.max_steps
                 else f" --max-steps {s['settings']['max_steps']}")
        flags += " --controller consensus" if s["controller"] == "consensus" else ""
        lines += ["", "## Worst runs", "", f"`python -m sim <file>{flags}` reproduces each.", "",
                  "| grid | run | outcome | min normalized margin | min margin | failed checks "
                  "| file |", "| ---: | ---: | --- | ---: | ---: | --- | --- |"]
        for w in s["worst"]:
            lines.append(f"| {w['grid']} | {w['run']} | {w['outcome']} | "
                         f"{_f(w['min_normalized_margin'])} | {_f(w['min_margin'])} | "
                         f"{', '.join(w['failed_checks']) or '-'} | `{w['file']}` |")
    return "\n".join(lines) + "\n"


def final_files(c: Campaign, rows: list[dict[str, Any]], settings: Settings
                ) -> tuple[dict[str, Any], dict[str, bytes]]:
    """(summary, {relative name: bytes}) of summary.json, summary.md and worst/."""
    s = summarize(c, rows, settings)
    files = {"summary.json": (json.dumps(json_safe(s), indent=2, allow_nan=False)
                              + "\n").encode(),
             "summary.md": markdown(s).encode()}
    for r in worst_rows(rows):
        files[f"worst/{worst_name(c, r)}.toml"] = worst_scenario(c, r).to_toml().encode()
    return s, files

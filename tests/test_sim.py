"""The closed loop with the compiled C controllers: the paper's cases and harder ones pass,
a failing design is caught and named, the integration is converged, the CLI keeps SPEC §3-4."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from codegen.performance import NUMPY
from codegen.scenario import Scenario, load, parse
from sim.harness import build
from sim.simulate import Result, Settings, run

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
REPORT_KEYS = {"scenario", "feasible", "violations", "passed", "min_margin",
               "final_max_abs_error", "max_abs_u", "wall_time_s", "rhs_evals"}
# Halving rtol and atol must change these reported numbers by less than this (issue 4).
TOLERANCE_HALVING_CHANGE = 0.01
# Below this a final error is rounding noise of a converged state (the directed trees reach
# ~1e-13): a relative change is meaningless there, the absolute change must stay below it.
CONVERGED_FLOOR = 1e-10

FEASIBLE_PRESETS = sorted(p.stem for p in SCENARIOS.glob("*.toml")
                          if not load(p).initial_violations())


def empty_folder(tmp_path: Path) -> Path:
    """An existing folder with no generated C: every run exports fresh C into its build."""
    folder = tmp_path / "no-generated"
    folder.mkdir(exist_ok=True)
    return folder


def simulate(scn: Scenario, build_root: Path, settings: Settings | None = None) -> Result:
    # generated_root points nowhere: every test compiles a fresh export of its scenario
    return run(scn, settings or Settings(), generated_root=build_root / "none",
               build_root=build_root)


def final_bound(scn: Scenario) -> float:
    """The tightest prescribed bound at t -> infinity, P(min(delta) beta_inf)."""
    return min(float(p.P.P(NUMPY, min(p.delta_lower, p.delta_upper) * p.beta_inf))
               for p in scn.performance)


@pytest.mark.parametrize("name", FEASIBLE_PRESETS)
def test_preset_passes_every_check(name: str, build_root: Path) -> None:
    scn = load(SCENARIOS / f"{name}.toml")
    result = simulate(scn, build_root)
    s = result.summary
    assert result.passed, [c for c in result.checks if not c.passed]
    # strictly inside every bound on dense output, and the C's own margins agree
    assert s["min_margin"] > 0
    assert np.all(result.agent_margin > 0)
    assert np.all(result.errors > result.lower[..., None])
    assert np.all(result.errors < result.upper[..., None])
    # converged well inside the final funnel, from a much larger initial error
    assert s["final_max_abs_error"] < 0.1 * final_bound(scn)
    assert s["final_max_abs_error"] < 1e-2 * np.max(np.abs(result.errors[0]))
    assert s["t_end"] == scn.duration
    assert np.isfinite(s["max_abs_u"]) and s["max_abs_u"] > 0


def test_presets_cover_the_issue() -> None:
    """The paper's global and feasible asymmetric cases, n = 3 and 4, and 3D are all there."""
    scns = [load(SCENARIOS / f"{n}.toml") for n in FEASIBLE_PRESETS]
    kinds = {(s.graph.kind, s.performance[0].kind) for s in scns if s.name.startswith("paper")}
    assert len(kinds) == 6
    assert {3, 4} <= {s.order for s in scns}
    assert any(s.dim == 3 for s in scns)


def test_min_margin_is_measured_in_position_units(build_root: Path) -> None:
    """min_margin = min over time, edges, axes of min(e~ - lower, upper - e~), recomputed here."""
    scn = load(SCENARIOS / "paper_cycle_asymmetric.toml")
    result = simulate(scn, build_root)
    x = result.harness.positions(result.states)
    errors = scn.edge_errors(x)
    margins = []
    for k, perf in enumerate(scn.performance):
        lo, hi = perf.bounds(result.times)
        margins.append(np.minimum(errors[:, k] - lo[:, None], hi[:, None] - errors[:, k]))
    assert result.summary["min_margin"] == pytest.approx(float(np.min(margins)), rel=1e-12)


def test_too_small_gains_fail_with_exit_3_and_the_edge_named(tmp_path: Path) -> None:
    raw = tomllib.loads((SCENARIOS / "paper_tree_global.toml").read_text())
    raw["name"] = "weak_gains"
    raw["control"]["gains"] = [0.01, 0.02]
    scn = parse(raw, "weak")
    result = simulate(scn, tmp_path)
    failed = [c for c in result.checks if not c.passed]
    # too weak a c_2 for the friction's slope at rest (k2 - k1) theta: the converged
    # formation is not even locally stable (issue 17's steady_state check says so too)
    assert [c.name for c in failed] == ["convergence", "steady_state"]
    k, a = np.unravel_index(np.argmax(np.abs(result.errors[-1])), result.errors[-1].shape)
    assert f"edge {k + 1} axis {a + 1}" in failed[0].detail


def test_forced_run_integrates_past_the_bounds_and_exits_3(tmp_path: Path) -> None:
    """--force simulates (issue 12): from outside its initial bounds, the paper's printed tree
    case integrates over its whole duration, the report records where the bounds were left
    (at t = 0, on one of the violating edge/axis pairs) and the run exits 3."""
    out = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "sim", str(SCENARIOS / "paper_tree_asymmetric.toml"), "--force",
         "--out", str(out), "--build", str(tmp_path / "build"), "--generated",
         str(empty_folder(tmp_path))], capture_output=True, text=True, cwd=tmp_path, check=False)
    assert proc.returncode == 3, proc.stderr
    report = json.loads((out / "paper_tree_asymmetric" / "report.json").read_text())
    assert not report["passed"] and not report["feasible"] and report["forced"]
    assert report["outcome"] == "failed"
    assert report["t_end"] == report["duration"] == 10.0  # not stopped at t = 0
    assert report["rhs_evals"] > 1000
    assert report["min_margin"] < 0
    violations = {(v["edge"], v["axis"]) for v in report["violations"]}
    assert violations == {(2, 1), (3, 1), (3, 2)}
    first = report["first_violation"]
    assert first["t"] == 0.0 and (first["edge"], first["axis"]) in violations
    bounds = next(c for c in report["checks"] if c["name"] == "bounds")
    assert not bounds["passed"] and f"first left at t = 0 s on edge {first['edge']}" in \
        bounds["detail"]


def test_stiff_run_stops_with_a_named_edge_instead_of_hanging(tmp_path: Path) -> None:
    """A funnel that collapses 30x faster than the loop is designed for: the step budget runs
    out, the run ends as a failed integration check naming the edge nearest its bound."""
    raw = tomllib.loads((SCENARIOS / "paper_tree_global.toml").read_text())
    raw["name"] = "collapsing_funnel"
    raw["performance"].update(beta_inf=0.001, decay=30.0)
    result = simulate(parse(raw, "tight"), tmp_path, Settings(max_steps=20_000))
    integration = next(c for c in result.checks if c.name == "integration")
    assert not integration.passed and not result.passed
    assert "stiff" in integration.detail and "edge" in integration.detail
    assert result.summary["t_end"] < 1.0


@pytest.mark.parametrize("name", FEASIBLE_PRESETS)
def test_halving_tolerances_changes_the_results_by_under_one_percent(name: str,
                                                                     build_root: Path) -> None:
    scn = load(SCENARIOS / f"{name}.toml")
    h = build(scn, build_root / "none", build_root)
    base = Settings()
    finer = Settings(rtol=base.rtol / 2, atol=base.atol / 2)
    a = run(scn, base, harness=h).summary
    b = run(scn, finer, harness=h).summary
    for key in ("min_margin", "final_max_abs_error"):
        if b[key] < CONVERGED_FLOOR:
            assert abs(a[key] - b[key]) < CONVERGED_FLOOR, (key, a[key], b[key])
        else:
            change = abs(a[key] - b[key]) / abs(b[key])
            assert change < TOLERANCE_HALVING_CHANGE, (key, a[key], b[key])
    assert b["rhs_evals"] > a["rhs_evals"]  # the finer run did more work


def test_cli_writes_the_report_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "results"
    proc = subprocess.run(  # the GIF only when asked (issue 20)
        [sys.executable, "-m", "sim", str(SCENARIOS / "paper_cycle_global.toml"), "--out",
         str(out), "--build", str(tmp_path / "build"), "--gif"],
        capture_output=True, text=True, cwd=tmp_path, check=False)
    assert proc.returncode == 0, proc.stderr
    folder = out / "paper_cycle_global"
    report = json.loads((folder / "report.json").read_text())
    assert REPORT_KEYS <= set(report)
    assert report["passed"] and report["feasible"] and report["violations"] == []
    assert report["rhs_evals"] > 0 and report["wall_time_s"] > 0
    for f in ("trajectories.png", "edge_errors.png", "controls.png", "theta_hat.png",
              "formation.gif", "report.md"):
        assert (folder / f).stat().st_size > 1000, f
    assert (folder / "formation.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert "PASSED" in (folder / "report.md").read_text()
    assert [p.name for p in out.iterdir()] == ["paper_cycle_global"]  # no temporary folders


def test_cli_refuses_an_infeasible_start_listing_every_violation(tmp_path: Path) -> None:
    out = tmp_path / "results"
    path = SCENARIOS / "paper_tree_asymmetric.toml"
    proc = subprocess.run([sys.executable, "-m", "sim", str(path), "--out", str(out)],
                          capture_output=True, text=True, cwd=tmp_path, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: initial.positions: ")
    for edge, axis in ((2, 1), (3, 1), (3, 2)):
        assert f"edge {edge} axis {axis}" in lines[0]
    # the smallest change that makes it feasible, and the feasible preset uses such a change
    threshold = load(path).feasibility_fixes()["delta_lower"]
    assert f"delta_lower > {threshold:.6g}" in lines[0]
    fixed = load(SCENARIOS / "paper_tree_asymmetric_feasible.toml")
    assert fixed.performance[0].delta_lower > threshold
    assert not out.exists()


def test_cli_batch_prints_a_summary_table(tmp_path: Path) -> None:
    """A batch with an infeasible file behaves like that file alone: exit 2 and nothing
    written (issue 12); with --skip-infeasible it is listed as refused and the rest runs."""
    files = [SCENARIOS / "paper_tree_global.toml", SCENARIOS / "paper_tree_asymmetric.toml"]
    argv = [sys.executable, "-m", "sim", *map(str, files), "--out", str(tmp_path / "r"),
            "--build", str(tmp_path / "b")]
    refused = subprocess.run(argv, capture_output=True, text=True, cwd=tmp_path, check=False)
    assert refused.returncode == 2, refused.stderr
    assert refused.stderr.count("error: ") == 1 and "paper_tree_asymmetric" in refused.stderr
    assert not (tmp_path / "r").exists()
    proc = subprocess.run([*argv, "--skip-infeasible"], capture_output=True, text=True,
                          cwd=tmp_path, check=False)
    assert proc.returncode == 0, proc.stderr
    # refused on purpose and exit 0: said as "refused:", not as an error (issue 20)
    assert "error:" not in proc.stderr and proc.stderr.startswith("refused: ")
    assert "paper_tree_asymmetric" in proc.stderr
    table = proc.stdout[proc.stdout.index("scenario "):]
    for col in ("feasible", "passed", "min margin", "min normalized", "final error", "max |u|",
                "wall [ms]"):
        assert col in table
    assert "paper_tree_asymmetric" in table and "refused" in table
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["paper_tree_global"]

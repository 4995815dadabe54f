"""Issue 11 in the closed loop: the consensus-error baseline run by the C harness
(``--controller consensus``), its report's edge_funnel_violations, and ``--compare``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from codegen import consensus
from codegen.scenario import load
from sim.simulate import Settings, run
from sim.timeseries import TimeSeries

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def sim(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim", *args, "--out", str(tmp_path / "r"),
                           "--build", str(tmp_path / "b")], capture_output=True, text=True,
                          cwd=tmp_path, check=False)


@pytest.fixture(scope="module")
def cancellation(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """--compare on the constructed case: results folder (every point of the time series kept:
    a test recomputes the report's numbers from it)."""
    tmp = tmp_path_factory.mktemp("cancel")
    proc = sim(tmp, str(SCENARIOS / "path4_cancellation.toml"), "--compare",
               "--full-timeseries")
    assert proc.returncode == 0, proc.stderr
    return tmp / "r"


def test_compare_on_the_cancellation_case(cancellation: Path) -> None:
    """The baseline keeps its consensus funnels and leaves the middle edge's funnel, whose
    error cancels in both its agents' eps; the paper's controller keeps every edge funnel."""
    comparison = json.loads((cancellation / "path4_cancellation" / "comparison.json")
                            .read_text())
    rows = {r["controller"]: r for r in comparison["controllers"]}
    assert rows["edge"]["edge_funnels_held"] and rows["edge"]["passed"]
    base = rows["consensus"]
    assert base["consensus_funnels_held"] and not base["edge_funnels_held"]
    [left] = base["edge_funnel_violations"]
    assert (left["edge"], left["axis"]) == (2, 1)
    assert 0 < left["first_t"] < left["first_t"] + left["time_outside_s"] < 3.0
    assert left["worst_excess"] > 0
    for f in ("comparison.md", "comparison_edges.png", "comparison_consensus.png"):
        assert (cancellation / "path4_cancellation" / f).stat().st_size > 500, f


def test_the_violation_is_what_the_saved_time_series_shows(cancellation: Path) -> None:
    """first time, time outside and worst excess recomputed from the baseline's saved
    timeseries.npz with numpy (the report's numbers come from the C's margins)."""
    series = TimeSeries.load(cancellation / "path4_cancellation_consensus" / "timeseries.npz")
    report = json.loads((cancellation / "path4_cancellation_consensus" / "report.json")
                        .read_text())
    [left] = report["edge_funnel_violations"]
    e = series.errors[:, 1, 0]
    lower, upper = series.lower[:, 1], series.upper[:, 1]
    gap = np.minimum(e - lower, upper - e)
    outside = (gap <= 0).astype(float)
    assert series.t[np.argmax(outside)] == pytest.approx(left["first_t"], abs=1e-12)
    outside_time = np.sum(0.5 * (outside[1:] + outside[:-1]) * np.diff(series.t))
    assert outside_time == pytest.approx(left["time_outside_s"], rel=1e-9)
    assert float(np.max(-gap)) == pytest.approx(left["worst_excess"], rel=1e-9)
    # and the baseline's own eps stayed inside its funnel at every saved point
    perf = consensus.consensus_performance(series.scenario)
    eps = consensus.consensus_errors(series.scenario, series.positions)
    lo, hi = perf.bounds(series.t)
    assert np.all(eps > lo[:, None, None]) and np.all(eps < hi[:, None, None])
    checks = {c["name"]: c["passed"] for c in report["checks"]}
    assert checks["consensus_bounds"] and not checks["bounds"]
    assert not report["passed"]


def test_compare_writes_the_comparison_for_the_papers_cycle(tmp_path: Path) -> None:
    proc = sim(tmp_path, str(SCENARIOS / "paper_cycle_asymmetric.toml"), "--compare",
               "--no-figures")
    assert proc.returncode == 0, proc.stderr
    folder = tmp_path / "r" / "paper_cycle_asymmetric"
    data = json.loads((folder / "comparison.json").read_text())
    assert [r["controller"] for r in data["controllers"]] == ["edge", "consensus"]
    assert all(r["simulated"] for r in data["controllers"])
    assert (tmp_path / "r" / "paper_cycle_asymmetric_consensus" / "report.json").exists()
    assert "| consensus |" in (folder / "comparison.md").read_text()


def test_a_baseline_that_cannot_start_is_listed_not_simulated(tmp_path: Path) -> None:
    """paper_undirected_asymmetric starts inside every edge funnel but two consensus errors
    start outside the baseline's funnel: the comparison says so."""
    scn = load(SCENARIOS / "paper_undirected_asymmetric.toml")
    assert not scn.initial_violations() and consensus.initial_violations(scn)
    proc = sim(tmp_path, str(SCENARIOS / "paper_undirected_asymmetric.toml"), "--compare",
               "--no-figures")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads((tmp_path / "r" / "paper_undirected_asymmetric" / "comparison.json")
                      .read_text())["controllers"]
    base = next(r for r in rows if r["controller"] == "consensus")
    assert not base["simulated"] and "consensus-error baseline's initial constraint" in \
        base["reason"]
    refused = sim(tmp_path, str(SCENARIOS / "paper_undirected_asymmetric.toml"),
                  "--controller", "consensus")
    assert refused.returncode == 2 and "agent 3 axis 2" in refused.stderr


def test_a_baseline_report_lists_no_violation_where_the_edges_held(tmp_path: Path) -> None:
    scn = load(SCENARIOS / "paper_tree_global.toml")
    result = run(scn, Settings(), generated_root=ROOT / "generated", build_root=tmp_path,
                 controller="consensus")
    s = result.summary
    assert s["controller"] == "consensus" and s["edge_funnel_violations"] == []
    assert s["consensus_min_margin"] > 0 and result.passed
    assert s["controllers"].endswith("paper_tree_global_consensus")

"""Continuous runs checked in C while integrated (issue 21, part B): the streaming checks of
``edgeform_continuous`` find what the post-processing of the whole dense output finds, and a
run longer than any step buffer completes with memory bounded by its recorded series."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from codegen.scenario import load
from sim import simulate
from sim.integrate import Status
from sim.simulate import Settings
from tests.deployments import harness_of

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
# Both paths check the same points of the same steps; they differ only in how the quartic
# dense output is evaluated (Horner in C, numpy's einsum of powers), a few ulp (the brief)
SAME_RTOL = 1e-12
# Runs of more steps than this are post-processed at fewer points per step
# (MAX_DENSE_SAMPLES), so the two paths do not check the same points there
POST_ALL_POINTS = simulate.MAX_DENSE_SAMPLES // simulate.DENSE_POINTS_PER_STEP
PRESETS = sorted(p.stem for p in SCENARIOS.glob("*.toml"))


def close(a: float, b: float) -> bool:
    return a == b or math.isclose(a, b, rel_tol=SAME_RTOL, abs_tol=0.0)


@pytest.mark.parametrize("name", PRESETS)
def test_streaming_checks_equal_the_post_processing(name: str, build_root: Path) -> None:
    """On every preset (the infeasible ones forced, so that the bounds are left): the same
    min margin, min normalized margin (and where), first crossing, max |u|, final error and
    verdicts as integrating first and checking every point afterwards."""
    scn = load(SCENARIOS / f"{name}.toml")
    settings = Settings(force=bool(scn.initial_violations()))
    h = harness_of(scn, build_root)
    streamed = simulate._run_continuous(scn, settings, h, False)
    post = simulate._run_continuous_post(scn, settings, h, False)
    a, b = streamed.summary, post.summary
    assert a["steps"] == b["steps"] <= POST_ALL_POINTS
    assert a["checks"] and [c["passed"] for c in a["checks"]] == [c["passed"] for c in
                                                                  b["checks"]]
    for key in ("min_margin", "min_normalized_margin", "max_abs_u", "max_abs_x",
                "max_abs_theta_hat", "final_max_abs_error", "t_end"):
        assert close(a[key], b[key]), (key, a[key], b[key])
    for key in ("min_margin_at", "min_normalized_margin_at"):
        assert (a[key]["edge"], a[key]["axis"]) == (b[key]["edge"], b[key]["axis"])
        assert close(a[key]["t"], b[key]["t"])
    assert (a["first_violation"] is None) == (b["first_violation"] is None)
    if a["first_violation"] is not None:
        assert a["first_violation"] == b["first_violation"]
    assert a["outcome"] == b["outcome"]
    # the saved series holds the extremes the report names
    assert close(float(streamed.normalized.min()), a["min_normalized_margin"])
    assert len(streamed.times) <= simulate.record_points(h, settings) + 3 + simulate.EXTREMES


def test_a_run_longer_than_any_buffer_completes(build_root: Path) -> None:
    """paper_undirected_asymmetric takes ~15,000 steps; with a memory budget whose step buffer
    holds 4,096 of them the stored-trajectory integration stops (buffer full, undecided),
    the streaming run reaches the duration and passes, keeping only its recorded grid."""
    scn = load(SCENARIOS / "paper_undirected_asymmetric.toml")
    settings = Settings(memory_budget=1 << 20)
    h = harness_of(scn, build_root)
    traj, _ = simulate.integrate_scenario(h, settings, scn)
    assert traj.stats.status == Status.BUFFER_FULL and traj.stats.t_end < scn.duration
    result = simulate._run_continuous(scn, settings, h, False)
    assert result.summary["integration_status"] == "ok" and result.passed
    assert result.summary["steps"] > traj.stats.cap
    assert result.summary["t_end"] == scn.duration
    points = simulate.record_points(h, settings)
    assert points < simulate.RECORD_POINTS  # the budget bounds the series, not the steps
    assert len(result.times) <= points + 3 + simulate.EXTREMES


def test_a_run_without_records_keeps_every_number(build_root: Path) -> None:
    """record=False (campaigns): the series is the start, the end and the extremes' states,
    and every number of the report is the recorded run's."""
    scn = load(SCENARIOS / "paper_cycle_asymmetric.toml")
    h = harness_of(scn, build_root)
    full = simulate.run(scn, Settings(), harness=h, steady_rate=False)
    light = simulate.run(scn, Settings(), harness=h, record=False)
    for key in ("min_margin", "min_margin_at", "min_normalized_margin",
                "min_normalized_margin_at", "first_violation", "max_abs_u",
                "final_max_abs_error", "steps", "outcome"):
        assert light.summary[key] == full.summary[key], key
    assert [c.passed for c in light.checks] == [c.passed for c in full.checks]
    assert len(light.times) <= 3 + simulate.EXTREMES < len(full.times)


# the C's envelope takes every checked point (8 per step), the recorded series a grid of
# thousands: within a window the two maxima of a smooth |e~| differ by a few percent at most
ENVELOPE_GRID_RTOL = 0.5


@pytest.mark.parametrize("name", ["paper_tree_global", "pentagon_rotating_circle",
                                  "line_to_wedge", "docking_funnel"])
def test_the_streamed_growth_envelope_is_that_of_the_edge_errors(name: str,
                                                                 build_root: Path) -> None:
    """The boundedness check's envelope of max |e~| over the last quarter, gathered in C,
    is the envelope of the recorded edge errors e~ = e - e^d(t) (the references at t for a
    moving formation, not their values at t = 0)."""
    scn = load(SCENARIOS / f"{name}.toml")
    h = harness_of(scn, build_root)
    streamed = simulate.stream_continuous(h, Settings(), scn)
    errors = scn.edge_errors(h.positions(streamed.y), streamed.t)
    recorded = simulate.tail_envelope(streamed.t, errors, scn.duration)
    in_c = streamed.stats["tail_error"]
    assert all(r > 0 for r in recorded)
    for c, r in zip(in_c, recorded, strict=True):
        assert r * (1 - SAME_RTOL) <= c <= r * (1 + ENVELOPE_GRID_RTOL), (in_c, recorded)

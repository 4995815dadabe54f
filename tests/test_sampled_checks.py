"""The sampled loop's cheaper bound check (issue 21, part B): a step whose dense output
provably stays inside every bound and above the run's smallest normalized margin so far is
checked at its node only (``prove_inside``); the first violation (time, edge, axis), the
min normalized margin and the verdict are those of checking 8 points in every step."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.sampled import RunStatus, run_sampled
from sim.simulate import Settings
from tests.deployments import harness_of, preset, sampled

# (preset, rate): passing runs at several rates, and paper_undirected_asymmetric at 1 kHz,
# which leaves its funnel between two checked points of a step at t = 2.3 ms
CASES = [("paper_tree_global", 1000.0), ("paper_tree_global", 100.0),
         ("paper_cycle_asymmetric", 2000.0), ("ring4_order3_tan", 500.0),
         ("paper_undirected_asymmetric", 1000.0), ("paper_undirected_asymmetric", 20000.0),
         # moving formations: offsets, the leader and beta(t) are formulas of t, which the
         # proof of a step (made for the exponential funnel of constant offsets) does not see
         ("pentagon_rotating_circle", 200.0), ("docking_funnel", 200.0)]


@pytest.mark.parametrize(("name", "rate"), CASES)
def test_proven_steps_keep_the_first_violation_and_the_minimum(name: str, rate: float,
                                                               build_root: Path) -> None:
    scn = sampled(preset(name), rate=rate)
    h = harness_of(scn, build_root)
    s = Settings()
    runs = {p: run_sampled(h, scn, scn.deployment, rtol=s.rtol, atol=s.atol,
                           max_steps=s.max_steps, record=False, prove_inside=p)
            for p in (False, True)}
    full, proven = runs[False].stats, runs[True].stats
    assert runs[False].status == runs[True].status
    for key in ("violation_t", "violation_edge", "violation_axis", "min_norm", "min_norm_t",
                "min_norm_edge", "min_norm_axis", "n_rhs", "t_end"):
        assert proven[key] == full[key] or (key == "violation_t" and full[key] != full[key]
                                            and proven[key] != proven[key]), key
    assert proven["min_gap"] >= full["min_gap"]  # fewer points: never a smaller minimum
    assert proven["checked_points"] <= full["checked_points"]
    if scn.moving:  # never proven: every point checked
        assert proven["checked_points"] == full["checked_points"]
    elif runs[True].status == RunStatus.OK and rate <= 1000.0:
        assert proven["checked_points"] < full["checked_points"] / 2  # the point of it


def test_a_crossing_inside_a_step_is_still_located(build_root: Path) -> None:
    """paper_undirected_asymmetric at 1 kHz leaves a bound strictly between two samples, at a
    time bisected on the dense output, not at a node or a sample."""
    scn = sampled(preset("paper_undirected_asymmetric"), rate=1000.0)
    h = harness_of(scn, build_root)
    s = Settings()
    r = run_sampled(h, scn, scn.deployment, rtol=s.rtol, atol=s.atol, record=False)
    assert r.status == RunStatus.LEFT_FUNNEL
    t = r.stats["violation_t"]
    assert 0.0 < t and abs(t * 1000.0 - round(t * 1000.0)) > 1e-6

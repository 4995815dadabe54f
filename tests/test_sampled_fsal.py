"""The sampled loop reuses DOPRI5's last stage across a sample boundary (issue 21, part E):
with the held u alone acting on the plant, f(t_{k+1}, x) at the next sample's start is the
previous step's FSAL stage with the new u in place of the old one (``ef_context.terms``
keeps the u-free part), so each sample costs one plant evaluation fewer and every result
keeps its bits. A disturbance that is zero everywhere takes the plant's general path (the
same arithmetic: ``+ 0.0``) without that reuse: the run before the change, to compare."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import sim.sampled
from sim import plant
from sim.sampled import RunStatus, run_sampled
from sim.simulate import Settings
from tests.deployments import harness_of, preset, sampled

# (preset, deployment): the bench's run; one with noise, delay and saturation
CASES = [("paper_tree_global", {"rate": 1000.0}),
         ("paper_tree_global", {"rate": 500.0, "noise": (1e-3, 1e-3), "delay": 1,
                                "u_max": 5.0, "seed": 3}),
         ("paper_cycle_asymmetric", {"rate": 2000.0})]


def zero_disturbance(scn) -> plant.Disturbance:
    """A disturbance of bias and amplitude 0 without noise components: w(t) = +0.0."""
    bias = np.zeros((scn.agents, scn.dim))
    amplitude = np.zeros((scn.agents, scn.dim))
    empty = np.zeros(0)
    phase = np.zeros((scn.agents, scn.dim, 0))
    struct = plant._Disturbance(plant._c(bias), plant._c(amplitude), 1.0, 0, plant._c(empty),
                                plant._c(empty), plant._c(phase))
    return plant.Disturbance(bias, amplitude, 1.0, empty, empty, phase, struct)


@pytest.fixture(scope="module")
def build_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("build")


@pytest.mark.parametrize(("name", "deployment"), CASES)
def test_the_fsal_stage_across_samples_keeps_every_bit(name: str, deployment: dict,
                                                       build_root: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    scn = sampled(preset(name), **deployment)
    assert plant.disturbance(scn) is None  # the common case, where the stage is reused
    h = harness_of(scn, build_root)
    s = Settings()

    def run():
        return run_sampled(h, scn, scn.deployment, rtol=s.rtol, atol=s.atol,
                           max_steps=s.max_steps)

    reused = run()
    monkeypatch.setattr(sim.sampled.plant, "disturbance", zero_disturbance)
    evaluated = run()
    assert reused.status == evaluated.status
    for a, b in ((reused.t, evaluated.t), (reused.y, evaluated.y), (reused.u, evaluated.u),
                 (reused.margin, evaluated.margin)):
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    for key, value in evaluated.stats.items():
        if key != "n_rhs":
            assert reused.stats[key] == value or (value != value and reused.stats[key]
                                                  != reused.stats[key]), key
    # one evaluation fewer at every sample but the first (a restart within a sample, when
    # the step buffer fills, reuses it too)
    if reused.status == RunStatus.OK:
        assert evaluated.stats["n_rhs"] - reused.stats["n_rhs"] >= reused.stats["samples"] - 1
    assert reused.stats["n_rhs"] < evaluated.stats["n_rhs"]

"""[plant]: disturbances and actuator lag in the simulation only.

1. the generated controller C is byte-identical with and without a [plant] table;
2. a continuous run with a disturbance equals an independent integration (scipy, the
   CasADi controllers, the disturbance formula of sim/plant.py);
3. a sampled run with a bias and an actuator lag equals the exact discrete-time solution of
   the double integrator at every sample;
4. the band-limited noise has the std it was given and stays within its bound;
5. continuous runs refuse an actuator lag; the report says what was injected.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from codegen import export
from codegen.backstepping import build_all
from codegen.errors import ScenarioError
from codegen.scenario import Deployment, Scenario, parse
from sim.harness import build, plant_function
from sim.plant import NOISE_COMPONENTS, disturbance
from sim.sampled import run_sampled
from sim.simulate import Settings, run

ROOT = Path(__file__).resolve().parents[1]

#: the C loop (DOPRI5, rtol 1e-10) vs scipy's DOP853 (rtol 1e-11) over 5 s of the same ODE:
#: both within ~1e-9 of the exact solution at these tolerances (measured difference 1.1e-11).
REFERENCE_ATOL = 1e-7

#: sampled states vs the exact solution between samples: the plant integrator's tolerance
#: (rtol 1e-10) over 100 samples of O(1) states (measured 5e-12).
EXACT_ATOL = 1e-8

#: the noise's std over 2000 s vs the requested one: the time average of K sinusoids' squares
#: converges like 1/(T * frequency spacing) (~1e-3 here); 2% leaves wide room.
STD_RTOL = 0.02

PLANT = {"bias": [0.3, -0.2], "amplitude": [[0.2, 0.1]] * 5, "frequency": 0.7,
         "noise": 0.1, "bandwidth": 2.0, "seed": 3}


def _preset(name: str) -> dict:
    with open(ROOT / "scenarios" / f"{name}.toml", "rb") as fh:
        return tomllib.load(fh)


def _with_plant(name: str, plant: dict | None, duration: float | None = None) -> Scenario:
    data = copy.deepcopy(_preset(name))
    if plant is not None:
        data["plant"] = plant
    if duration is not None:
        data["simulation"]["duration"] = duration
    return parse(data, f"<{name}>")


def _harness(scn: Scenario, build_root: Path):
    return build(scn, build_root / "no-generated", build_root, export.ExportOptions())


@pytest.mark.parametrize("real", ["double", "float"])
def test_controller_c_is_the_same_with_and_without_a_plant_table(real):
    options = export.ExportOptions(real=real)
    plain = _with_plant("paper_cycle_asymmetric", None)
    disturbed = _with_plant("paper_cycle_asymmetric", PLANT | {"actuator_lag": 0.01})
    assert disturbed.plant is not None and disturbed.sha256 != plain.sha256
    assert export.controller_key(plain, options) == export.controller_key(disturbed, options)
    a = export.generate(plain, options).files
    b = export.generate(disturbed, options).files
    code = [name for name in a if name.endswith((".c", ".h"))]
    assert code and all(a[name] == b[name] for name in code)


def test_continuous_disturbance_matches_an_independent_integration(build_root: Path):
    scn = _with_plant("paper_tree_global", PLANT, duration=5.0)
    settings = Settings(rtol=1e-10, atol=1e-12)
    result = run(scn, settings, harness=_harness(scn, build_root))
    plain = run(_with_plant("paper_tree_global", None, duration=5.0), settings,
                harness=_harness(scn, build_root))
    assert result.summary["plant"] == scn.plant.as_dict()
    assert "plant" not in plain.summary

    ctrls = build_all(scn)
    w = plant_function(scn)
    dist = disturbance(scn)
    N, nx, nu = scn.agents, scn.order * scn.dim, scn.nu
    theta = np.asarray(scn.theta)

    def rhs(t, y):
        x = y[:N * nx].reshape(N, nx)
        th = y[N * nx:].reshape(N, nu)
        dx, dth = np.empty_like(x), np.empty_like(th)
        extra = dist.values(np.array([t]))[0]
        for i, c in enumerate(ctrls):
            nbr = np.concatenate([x[j - 1] for j in c.neighbours]) if c.neighbours else \
                np.zeros(0)
            u, thd, _ = c.function(t, x[i], nbr, th[i])
            accel = np.asarray(u).ravel() + np.asarray(w(x[i], theta[i])).ravel() + extra[i]
            dx[i] = np.concatenate([x[i][scn.dim:], accel])
            dth[i] = np.asarray(thd).ravel()
        return np.concatenate([dx.ravel(), dth.ravel()])

    ref = solve_ivp(rhs, (0.0, scn.duration), result.states[0], method="DOP853", rtol=1e-11,
                    atol=1e-12, t_eval=[scn.duration])
    np.testing.assert_allclose(result.states[-1], ref.y[:, -1], rtol=0, atol=REFERENCE_ATOL)
    assert np.max(np.abs(result.states[-1] - plain.states[-1])) > 100 * REFERENCE_ATOL


def _chain(plant: dict) -> Scenario:
    """A directed path of 3 agents, double integrators, no regressor."""
    raw = copy.deepcopy(_preset("paper_tree_global"))
    raw |= {"name": "chain", "system": {"agents": 3, "order": 2, "dim": 2}}
    raw["graph"] = {"directed": True, "edges": [[2, 1], [3, 2]]}
    raw["formation"] = {"positions": [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]}
    raw["control"] = {"gains": [2.0, 3.0]}
    raw["model"] = {"regressor": "none"}
    raw["initial"] = {"positions": [[1.3, 0.2], [0.1, 1.2], [-1.1, -0.3]],
                      "velocities": [[0.1, 0.0], [0.0, -0.1], [0.2, 0.1]]}
    raw["simulation"]["duration"] = 2.0
    raw["plant"] = plant
    return parse(raw, "<chain>")


def test_sampled_lag_and_bias_are_exact(build_root: Path):
    """x'' = u_applied + b, u_applied' = (u_k - u_applied) / tau from u_applied(0) = 0: over
    one sample of length h, with D = u_applied(t_k) - u_k and E = 1 - exp(-h / tau),
    v += (u_k + b) h + D tau E and p += v h + (u_k + b) h^2 / 2 + D tau (h - tau E)."""
    tau, bias = 0.05, np.array([[0.3, -0.2], [0.0, 0.1], [-0.4, 0.2]])
    scn = _chain({"bias": bias.tolist(), "actuator_lag": tau})
    rate = 50.0
    h = _harness(scn, build_root)
    r = run_sampled(h, scn, Deployment(rate, noise=(0.0, 0.0)), rtol=1e-10, atol=1e-12)
    assert r.stride == 1 and r.status.name == "OK"
    x = h.states(r.y)  # (K + 1, N, 2, d)
    dt = 1.0 / rate
    decay = 1 - np.exp(-dt / tau)
    applied = np.zeros_like(r.u[0])
    worst = 0.0
    for k in range(len(r.t) - 2):
        p, v = x[k][:, 0], x[k][:, 1]
        gap = applied - r.u[k]
        v_next = v + (r.u[k] + bias) * dt + gap * tau * decay
        p_next = p + v * dt + (r.u[k] + bias) * dt ** 2 / 2 + gap * tau * (dt - tau * decay)
        worst = max(worst, float(np.max(np.abs(x[k + 1][:, 0] - p_next))),
                    float(np.max(np.abs(x[k + 1][:, 1] - v_next))))
        applied = r.u[k] + gap * (1 - decay)
    assert worst < EXACT_ATOL, worst
    without = run_sampled(h, dataclasses.replace(scn, plant=None), Deployment(rate),
                          rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(without.y[-1] - r.y[-1])) > 1e-3  # the lag and bias do act


def test_band_limited_noise_has_its_std_and_bound():
    scn = _with_plant("paper_tree_global", {"noise": 0.2, "bandwidth": 3.0, "seed": 9})
    dist = disturbance(scn)
    t = np.arange(0.0, 2000.0, 0.01)
    values = dist.values(t)  # (T, N, d)
    std = values.std(axis=0)
    np.testing.assert_allclose(std, 0.2, rtol=STD_RTOL)
    assert np.max(np.abs(values)) <= 0.2 * np.sqrt(2 * NOISE_COMPONENTS)
    assert np.all(dist.noise_frequency > 0) and np.all(dist.noise_frequency <= 3.0)
    other = disturbance(_with_plant("paper_tree_global", {"noise": 0.2, "bandwidth": 3.0,
                                                          "seed": 10}))
    assert not np.allclose(other.values(t[:100]), values[:100])  # the seed matters


def test_continuous_runs_refuse_an_actuator_lag(build_root: Path):
    scn = _with_plant("paper_tree_global", {"actuator_lag": 0.01}, duration=1.0)
    with pytest.raises(ScenarioError, match="applies to sampled runs") as info:
        run(scn, Settings(), harness=_harness(scn, build_root))
    assert info.value.key == "plant.actuator_lag"


@pytest.mark.parametrize("plant, key, words", [
    ({"gust": 1.0}, "plant.gust", "unknown key"),
    ({"noise": -0.1}, "plant.noise", "must be >= 0"),
    ({"bias": [1.0]}, "plant.bias", "must have 2 entries"),
    ({"actuator_lag": -1.0}, "plant.actuator_lag", "must be >= 0"),
    ({"frequency": 0.0}, "plant.frequency", "must be > 0"),
])
def test_plant_key_errors(plant, key, words):
    with pytest.raises(ScenarioError) as info:
        _with_plant("paper_tree_global", plant)
    assert info.value.key == key and words in str(info.value)


def test_plant_round_trips():
    scn = _with_plant("paper_tree_global", PLANT | {"actuator_lag": 0.02})
    assert parse(scn.to_dict(), scn.path) == scn
    assert "plant" not in scn.controller_content()

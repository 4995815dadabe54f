"""The adaptation laws beyond the paper's (SPEC 1a, docs/adaptation.md):

1. projection: the Lyapunov property -theta~^T Gamma^-1 (theta_hat_dot - Gamma tau) <= 0 at
   random points, the estimate never leaving its bounds in continuous and in sampled runs
   (with saturation, noise, delay and float; the paper's law leaves them in the same run),
   and with bounds that never become active the trajectory equal to the paper's law;
2. leakage: its formula, and a bounded estimate over a long run with velocity noise where
   the paper's law drifts;
3. anti-windup: in the sampled loop, no sample where u is clipped moves theta_hat in the
   direction that pushes u further into the clip (and without it such samples occur);
4. the loader's keys, and existing scenarios' content unchanged.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import shutil
import subprocess
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from codegen import export
from codegen.backstepping import PROJECTION_LAYER, build_agent, projection
from codegen.errors import ScenarioError
from codegen.scenario import Deployment, Scenario, parse
from sim.harness import build
from sim.sampled import run_sampled
from sim.simulate import Settings, run

ROOT = Path(__file__).resolve().parents[1]

#: with bounds that never become active, the projection's c_j is exactly 0, so its
#: theta_hat_dot is the paper's bit for bit and so is the trajectory: 1e-12 (the brief)
#: leaves room for an FMA contraction in another compiler.
INACTIVE_RTOL = 1e-12

#: how far a continuous run's states may read beyond a bound: the exact solution stays
#: inside (the outward rate vanishes at the bound), but the integrator's dense output is not
#: error-controlled and the right-hand side has a kink where c_j clamps at the bound
#: (measured 1.3e-8 beyond the lower bound in a run starting on it; this run stays 6e-5
#: inside both bounds); a projection that did not hold
#: would leave by Gamma tau h, orders above 1e-6 (the unbounded run passes 0.15 by > 0.05).
CONTINUOUS_BOUND_ATOL = 1e-6

#: leakage vs the paper's law over the second half of a 120 s run with velocity noise: the
#: paper's estimate drifts by ~0.7 there (measured 0.69), leakage's settles (measured 0.014);
#: 0.1 separates them with a wide margin on both sides.
DRIFT_LIMIT = 0.1

#: the probe of the anti-windup and theta_hat's own rounding: a held sample's theta_hat moves
#: by thd / rate; "not into the clip" allows only rounding of theta_hat (~1e-16 * |theta_hat|).
WINDUP_ATOL = 1e-12


def _preset(name: str) -> dict:
    with open(ROOT / "scenarios" / f"{name}.toml", "rb") as fh:
        return tomllib.load(fh)


def _scenario(name: str, control: dict | None = None, model: dict | None = None,
              duration: float | None = None, **initial) -> Scenario:
    data = copy.deepcopy(_preset(name))
    data["control"] |= control or {}
    if model is not None:
        data["model"] = model
    if duration is not None:
        data["simulation"]["duration"] = duration
    data["initial"] |= initial
    return parse(data, f"<{name}>")


def _harness(scn: Scenario, build_root: Path, real: str = "double"):
    return build(scn, build_root / "no-generated", build_root, export.ExportOptions(real=real))


# ---------------------------------------------------------------------- projection
def test_projection_lyapunov_property_on_random_points():
    """With the true theta in the inner box [lower + w, upper - w], every theta_hat in the
    box and every tau: -(theta - theta_hat)^T (Proj(tau) - tau) <= 0, the outward part of
    tau only shrinks, and at a bound nothing points outward."""
    nu = 3
    tau, theta_hat = ca.SX.sym("tau", nu), ca.SX.sym("theta_hat", nu)
    lower, upper = np.array([-1.0, 0.0, 0.2]), np.array([1.0, 0.5, 3.0])
    f = ca.Function("proj", [tau, theta_hat], [projection(tau, theta_hat, ca.DM(lower),
                                                          ca.DM(upper))])
    width = PROJECTION_LAYER * (upper - lower)
    rng = np.random.default_rng(7)
    worst = -np.inf
    for _ in range(5000):
        th_hat = rng.uniform(lower, upper)
        if rng.random() < 0.3:  # on a bound
            j = rng.integers(nu)
            th_hat[j] = lower[j] if rng.random() < 0.5 else upper[j]
        theta = rng.uniform(lower + width, upper - width)
        t = rng.normal(size=nu) * 10 ** rng.uniform(-3, 3)
        p = np.asarray(f(t, th_hat)).ravel()
        worst = max(worst, float(-(theta - th_hat) @ (p - t)))
        assert np.all(p * t >= 0) and np.all(np.abs(p) <= np.abs(t))
        assert np.all(p[th_hat >= upper] <= 0) and np.all(p[th_hat <= lower] >= 0)
        inner = (th_hat >= lower + width) & (th_hat <= upper - width)
        assert np.array_equal(p[inner], t[inner])
    assert worst <= 0.0, worst


def test_projection_with_inactive_bounds_is_the_papers_law(build_root: Path):
    paper = _scenario("paper_tree_global")
    wide = _scenario("paper_tree_global", {"adaptation_law": "projection",
                                           "theta_min": [-10.0, -10.0],
                                           "theta_max": [10.0, 10.0]})
    a = run(paper, Settings(), harness=_harness(paper, build_root))
    b = run(wide, Settings(), harness=_harness(wide, build_root))
    assert a.passed and b.passed
    assert np.abs(b.harness.theta_hat(b.states)).max() < 10 * (1 - 2 * PROJECTION_LAYER)
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_allclose(b.states, a.states, rtol=INACTIVE_RTOL, atol=INACTIVE_RTOL)


def test_projection_keeps_its_bounds_in_continuous_time(build_root: Path):
    """A large gain and bounds [-0.03, 0.08] that the paper's estimate crosses on both sides
    (it spans about [-0.07, 0.13]): the projected estimate reaches the boundary layers and
    stays inside on the dense output."""
    lower, upper = -0.03, 0.08
    control = {"adaptation": 20.0}
    bounded = _scenario("paper_tree_global", control | {
        "adaptation_law": "projection", "theta_min": [lower] * 2, "theta_max": [upper] * 2})
    free = _scenario("paper_tree_global", control)
    result = run(bounded, Settings(), harness=_harness(bounded, build_root))
    theta_hat = result.harness.theta_hat(result.states)
    layer = PROJECTION_LAYER * (upper - lower)
    assert theta_hat.max() > upper - layer and theta_hat.min() < lower + layer
    assert theta_hat.max() <= upper + CONTINUOUS_BOUND_ATOL
    assert theta_hat.min() >= lower - CONTINUOUS_BOUND_ATOL
    unbounded = run(free, Settings(), harness=_harness(free, build_root))
    paper = unbounded.harness.theta_hat(unbounded.states)
    assert paper.max() > upper + 0.01 and paper.min() < lower - 0.01  # the test can fail


def _windup(control: dict, duration: float = 10.0) -> Scenario:
    """The issue's case: six agents in 3-D at 500 Hz, float, 1 mm noise, one sample of
    delay, u saturated at 200."""
    scn = _scenario("octahedron_3d", control, duration=duration)
    return dataclasses.replace(scn, deployment=Deployment(500.0, "float", (1e-3, 0.0), 1,
                                                          200.0, 0))


def test_projection_keeps_its_bounds_in_the_sampled_loop(build_root: Path):
    bounds = {"adaptation_law": "projection", "theta_min": [0.0] * 3, "theta_max": [1.0] * 3}
    for control, inside in ((bounds, True), (bounds | {"anti_windup": True}, True), ({}, False)):
        scn = _windup(control)
        h = _harness(scn, build_root, real="float")
        rec = run_sampled(h, scn, scn.deployment, rtol=1e-8, atol=1e-10, enforce=False)
        theta_hat = h.theta_hat(rec.y)
        assert rec.stats["saturated"] > 0
        within = bool(theta_hat.min() >= 0.0 and theta_hat.max() <= 1.0)
        assert within == inside, (control, theta_hat.min(), theta_hat.max())


# ---------------------------------------------------------------------- leakage
def test_leakage_formula():
    paper = _scenario("paper_cycle_asymmetric")
    leak = _scenario("paper_cycle_asymmetric", {"adaptation_law": "leakage", "sigma": 0.3})
    rng = np.random.default_rng(8)
    a, b = build_agent(paper, 2), build_agent(leak, 2)
    gamma = np.asarray(paper.adaptation)
    for _ in range(20):
        x = rng.uniform(-0.1, 0.1, paper.order * paper.dim) + 1.0
        x_nbr = rng.uniform(-0.1, 0.1, len(a.neighbours) * paper.order * paper.dim)
        th = rng.uniform(-1, 1, paper.nu)
        thd_a = np.asarray(a.function(0.3, x, x_nbr, th)[1]).ravel()
        thd_b = np.asarray(b.function(0.3, x, x_nbr, th)[1]).ravel()
        np.testing.assert_allclose(thd_b, thd_a - gamma * 0.3 * th, rtol=1e-14, atol=1e-15)


def test_leakage_bounds_the_estimate_where_the_papers_law_drifts(build_root: Path):
    """Velocity noise makes E[phi z_n] > 0 at rest (the friction regressor is odd in v, and
    z_n carries the same noise), so the paper's estimate drifts steadily; leakage settles."""
    drift = {}
    for law, control in (("gradient", {}), ("leakage", {"adaptation_law": "leakage",
                                                        "sigma": 0.1})):
        scn = _scenario("paper_tree_global", control, duration=120.0)
        scn = dataclasses.replace(scn, deployment=Deployment(200.0, "double", (0.0, 0.01)))
        h = _harness(scn, build_root)
        rec = run_sampled(h, scn, scn.deployment, rtol=1e-8, atol=1e-10, enforce=False)
        theta_hat = h.theta_hat(rec.y).max(axis=(1, 2))
        half = len(theta_hat) // 2
        drift[law] = float(theta_hat[-1] - theta_hat[half])
    assert drift["gradient"] > DRIFT_LIMIT, drift
    assert abs(drift["leakage"]) < DRIFT_LIMIT, drift


# ---------------------------------------------------------------------- anti-windup
def test_anti_windup_stops_adaptation_into_the_clip(build_root: Path):
    """Bias regressor (u = ... - theta_hat, one component per axis): where u_a is held at
    +u_max the estimate must not fall (that would raise u_a further), at -u_max not rise."""
    model = {"regressor": "bias", "theta": [0.5, -0.5]}
    counts = {}
    for anti_windup in (False, True):
        scn = _scenario("paper_tree_global", {"anti_windup": anti_windup, "adaptation": 5.0},
                        model=model, duration=6.0)
        scn = dataclasses.replace(scn, deployment=Deployment(200.0, "double", (0.0, 0.0),
                                                             0, 1.0, 0))
        h = _harness(scn, build_root)
        rec = run_sampled(h, scn, scn.deployment, rtol=1e-8, atol=1e-10, enforce=False)
        assert rec.stride == 1 and rec.stats["saturated"] > 0
        theta_hat = h.theta_hat(rec.y)  # (R, N, nu); the last record is the end point
        step = theta_hat[1:] - theta_hat[:-1]
        u = rec.u[:-1]
        into = ((u >= 1.0) & (step < -WINDUP_ATOL)) | ((u <= -1.0) & (step > WINDUP_ATOL))
        counts[anti_windup] = int(into.sum())
    assert counts[True] == 0 and counts[False] > 0, counts


# ---------------------------------------------------------------------- the loader
@pytest.mark.parametrize("control, key, words", [
    ({"adaptation_law": "kalman"}, "control.adaptation_law", "must be one of gradient"),
    ({"adaptation_law": "projection", "theta_max": [1.0, 1.0]}, "control.theta_min",
     "missing required key"),
    ({"adaptation_law": "projection", "theta_min": [0.5, 0.0], "theta_max": [0.5, 1.0]},
     "control.theta_max", "agent 1 entry 1: must exceed theta_min"),
    ({"adaptation_law": "projection", "theta_min": [0.1, 0.1], "theta_max": [1.0, 1.0]},
     "initial.theta_hat", "outside the projection bounds"),
    ({"theta_min": [0.0, 0.0]}, "control.theta_min", "applies to adaptation_law"),
    ({"adaptation_law": "leakage"}, "control.sigma", "missing required key"),
    ({"adaptation_law": "leakage", "sigma": -1.0}, "control.sigma", "must be > 0"),
    ({"sigma": 0.1}, "control.sigma", "applies to adaptation_law = \"leakage\" only"),
    ({"anti_windup": 1}, "control.anti_windup", "must be true or false"),
])
def test_adaptation_key_errors(control, key, words):
    with pytest.raises(ScenarioError) as info:
        _scenario("paper_tree_global", control)
    assert info.value.key == key
    assert words in str(info.value)


def test_laws_round_trip_and_leave_existing_content_alone():
    paper = _scenario("paper_tree_global")
    assert not {"adaptation_law", "theta_min", "sigma", "anti_windup"} & set(paper.canonical())
    for control in ({"adaptation_law": "projection", "theta_min": [[0.0, 0.0]] * 5,
                     "theta_max": [[1.0, 2.0]] * 5, "anti_windup": True},
                    {"adaptation_law": "leakage", "sigma": 0.2}):
        scn = _scenario("paper_tree_global", control)
        assert parse(scn.to_dict(), scn.path) == scn
        assert scn.controller_content()["adaptation_law"] == control["adaptation_law"]
        assert export.controller_key(scn, export.ExportOptions()) != export.controller_key(
            paper, export.ExportOptions())


# ---------------------------------------------------------------------- generated C
@pytest.mark.parametrize("real", ["double", "float"])
def test_new_laws_and_expr_regressors_compile_strictly(real, tmp_path: Path):
    """Each law with a user regressor, generated into the per-agent C and compiled with the
    strict C99 flags of SPEC section 2 (float: no silent promotion to double either)."""
    model = {"regressor": "expr", "phi": ["-(tanh(k1*v) - tanh(k2*v))", "1", "sqrt(1 + p^2)"],
             "k1": 10.0, "k2": 100.0, "theta": [0.1] * 6}
    flags = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
    flags += ["-Wdouble-promotion"] if real == "float" else []
    for control in ({"adaptation_law": "projection", "theta_min": [-1.0] * 6,
                     "theta_max": [1.0] * 6}, {"adaptation_law": "leakage", "sigma": 0.1}):
        scn = _scenario("paper_cycle_asymmetric", control, model=model)
        files = export.generate(scn, export.ExportOptions(real=real)).files
        folder = tmp_path / control["adaptation_law"]
        folder.mkdir()
        for name, text in files.items():
            (folder / name).write_text(text)
        for source in sorted(folder.glob("agent_*.c")):
            done = subprocess.run([shutil.which("gcc") or "cc", *flags, "-c", str(source), "-o",
                                   os.devnull], capture_output=True, text=True)
            assert done.returncode == 0, done.stderr


def test_headers_note_the_law_for_the_firmware():
    scn = _scenario("paper_tree_global", {"adaptation_law": "projection",
                                          "theta_min": [[0.0, -1.0]] * 5,
                                          "theta_max": [[1.0, 0.5]] * 5})
    header = export.generate(scn).files["agent_2.h"]
    assert "theta_min = [0.0, -1.0]" in header and "theta_max = [1.0, 0.5]" in header
    assert "clamp" in header
    leak = _scenario("paper_tree_global", {"adaptation_law": "leakage", "sigma": 0.25})
    assert "sigma = 0.25" in export.generate(leak).files["agent_1.h"]
    assert "Adaptation law" not in export.generate(_scenario("paper_tree_global")).files[
        "agent_1.h"]

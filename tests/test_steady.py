"""Issue 17: the steady-state certificate (sim/steady.py) against closed forms, the compiled C
and long simulations; growth detection; --find-rate's two rates."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from deployments import harness_of, preset, sampled

from codegen import export
from codegen.scenario import Deployment, Scenario
from sim import steady
from sim.simulate import Settings, exponential_growth, run

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"

#: ZOH of a double integrator under state feedback: the map's spectral radius at the closed-
#: form stability boundary h* = min(2 k2 / k1, 2 / k2) is 1 up to rounding (the issue's 1e-9).
BOUNDARY_TOL = 1e-9
#: Jacobians of the CasADi agents vs central differences of the compiled C (step 1e-6 on
#: states of size ~1, gains up to ~1e4: truncation ~1e-9, rounding ~1e-16 / 1e-6 * 1e4 = 1e-6).
JACOBIAN_RTOL = 1e-5
#: the measured per-sample growth of a long run against the predicted spectral radius (the
#: issue's 10% on the log-slope).
GROWTH_SLOPE_RTOL = 0.10
#: the predicted stationary std of the edge errors against a long noisy run (the issue's 15%).
STATIONARY_STD_RTOL = 0.15
#: the propagated std along a transient against the spread of noise seeds (the issue's 25%).
TRANSIENT_STD_RTOL = 0.25


# ------------------------------------------------------------------ discretization, closed form
@pytest.mark.parametrize("k1, k2", [(400.0, 5.0), (30.0, 40.0), (100.0, 1.0)])
def test_zoh_stability_boundary_of_a_double_integrator(k1: float, k2: float) -> None:
    """x'' = u, u = -k1 x - k2 x' held over h: Jury's conditions give the exact boundary
    h* = min(2 k2 / k1, 2 / k2); the ZOH map built by steady.zoh has spectral radius 1 there,
    < 1 just below and > 1 just above, and the rate search finds 1 / h*."""
    plant = np.array([[0.0, 1.0], [0.0, 0.0]])
    gain = np.array([[-k1, -k2]])

    def radius(rate: float) -> float:
        ad, bd = steady.zoh(plant, 1, 1.0 / rate)
        return float(np.max(np.abs(np.linalg.eigvals(ad + bd @ gain))))

    h_star = min(2 * k2 / k1, 2 / k2)
    assert abs(radius(1 / h_star) - 1.0) < BOUNDARY_TOL
    assert radius(1 / (h_star * 0.99)) < 1.0 < radius(1 / (h_star * 1.01))
    bound = steady.steady_rate(None, radius=radius)
    assert bound.rate_hz == pytest.approx(1 / h_star, rel=2 * steady.RATE_RTOL)
    assert radius(bound.rate_hz) < 1.0 <= radius(bound.unstable_hz)


def test_zoh_map_equals_the_exact_sampled_solution() -> None:
    """Ad, Bd of a third-order chain with a state-dependent last row against the series
    solution of x' = A x + B u over h (scipy-free reference: 40 Taylor terms)."""
    rng = np.random.default_rng(3)
    a = np.zeros((3, 3))
    a[0, 1] = a[1, 2] = 1.0
    a[2, :] = rng.normal(size=3)
    b = np.array([[0.0], [0.0], [1.0]])
    h = 0.07
    ad, bd = steady.zoh(a, 1, h)
    ref_a, ref_b = np.zeros((3, 3)), np.zeros((3, 1))
    term = np.eye(3)
    for k in range(40):
        ref_a += term * h ** k
        ref_b += term @ b * h ** (k + 1) / (k + 1)
        term = term @ a / (k + 1)
    assert np.allclose(ad, ref_a, atol=1e-14) and np.allclose(bd, ref_b, atol=1e-14)


# ------------------------------------------------------------------ Jacobians vs compiled C
@pytest.mark.parametrize("name", ["paper_tree_global", "paper_undirected_asymmetric",
                                  "ring4_order3_tan"])
def test_agent_jacobians_equal_central_differences_of_the_compiled_c(name: str,
                                                                     build_root: Path) -> None:
    """d u / d y of every agent from the linearizer (smooth regressor) against central
    differences of the compiled C at the converged formation, where v = 0 and the friction
    regressor's sign/abs form has a zero automatic derivative (slope k2 - k1 in truth)."""
    scn = preset(name)
    h = harness_of(scn, build_root)
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float)
    theta_hat = 0.4 * theta
    lz = steady.operating_point(lin, theta_hat, theta)
    t_star = steady.steady_time(scn)
    n, d, N = scn.order, scn.dim, scn.agents
    x0 = np.zeros((N, n * d))
    x0[:, :d] = steady.formation_positions(scn)
    y0 = np.concatenate([x0.reshape(-1), theta_hat.reshape(-1)])
    step = 1e-6
    for i in range(N):
        columns = [range(i * n * d, (i + 1) * n * d)] + [
            range((j - 1) * n * d, j * n * d) for j in lz.neighbours[i]]
        columns.append(range(N * n * d + i * scn.nu, N * n * d + (i + 1) * scn.nu))
        flat = [c for cols in columns for c in cols]
        fd = np.empty((d, len(flat)))
        for col, c in enumerate(flat):
            plus, minus = y0.copy(), y0.copy()
            plus[c] += step
            minus[c] -= step
            u_plus = h.controls(np.array([t_star]), plus[None, :])[0][0, i]
            u_minus = h.controls(np.array([t_star]), minus[None, :])[0][0, i]
            fd[:, col] = (u_plus - u_minus) / (2 * step)
        k = lz.gains[i][:d]
        assert np.allclose(k, fd, rtol=JACOBIAN_RTOL, atol=JACOBIAN_RTOL * np.max(np.abs(fd))), (
            f"agent {i + 1}: max diff {np.max(np.abs(k - fd))}")


def test_friction_slope_at_rest_is_the_true_one() -> None:
    """The plant's d(phi^T theta)/dv at v = 0 is (k2 - k1) theta with the smooth form; the
    exported form's automatic derivative there is 0 (why the linearizer needs the former)."""
    scn = preset("paper_tree_global")
    lin = steady.linearizer(scn)
    k1, k2 = scn.parameters["k1"], scn.parameters["k2"]
    jac = np.asarray(lin.plant_jacobian(np.zeros(scn.order * scn.dim), np.array([0.25, 0.5])))
    assert jac[0, 2] == pytest.approx((k2 - k1) * 0.25) and jac[1, 3] == pytest.approx(
        (k2 - k1) * 0.5)
    from codegen.regressors import phi
    v = ca.SX.sym("v", 2)
    state = ca.vertcat(ca.SX.zeros(1, 2), v.T)
    naive = ca.Function("f", [v], [ca.jacobian(ca.diag(phi("friction", state, scn.parameters)),
                                               v)])
    assert np.all(np.asarray(naive(np.zeros(2))) == 0.0)


# ------------------------------------------------------------------ long runs vs the prediction
def _fast_funnel(scn: Scenario, kick: float) -> Scenario:
    """The preset with a funnel that reaches beta_inf within ~2 s (the certificate's regime
    after that), started at the formation with a kick, theta_hat = theta."""
    perf = tuple(dataclasses.replace(p, decay=6.0) for p in scn.performance)
    x = steady.formation_positions(scn) + kick * np.random.default_rng(5).normal(
        size=(scn.agents, scn.dim))
    return scn.replace(performance=perf, initial_positions=tuple(map(tuple, x)),
                       initial_theta_hat=scn.theta, duration=3.5)


def _log_slope(times: np.ndarray, errors: np.ndarray, start: float) -> float:
    """Per-second log growth of the edge-error envelope after ``start`` while it is in the
    linear regime (1e-13..1e-5): max over edges and axes per sample, then the running maximum
    over 10 samples to step over the oscillation."""
    env = np.max(np.abs(errors).reshape(len(times), -1), axis=1)
    env = np.array([env[max(0, k - 10):k + 1].max() for k in range(len(env))])
    keep = (times >= start) & (env > 1e-13) & (env < 1e-5)
    assert np.sum(keep) > 50
    return float(np.polyfit(times[keep], np.log(env[keep]), 1)[0])


def test_growth_rate_below_and_decay_above_the_steady_state_rate(build_root: Path) -> None:
    """At 0.97x the certified rate a long run's edge error grows per sample as the predicted
    spectral radius says, at 1.03x it decays; a run at 0.97x short enough to stay inside every
    funnel is not passed. (The directed cycle: its identical agents give distinct modes; a
    path of identical followers has a Jordan chain, whose growth over a finite window exceeds
    log rho by (chain length - 1) / k.)"""
    base = preset("paper_cycle_global")
    h = harness_of(_fast_funnel(base, 0.0), build_root)
    theta = np.asarray(base.theta, dtype=float)
    lz = steady.operating_point(h.linearizer(), theta, theta)
    bound = steady.steady_rate(lz)
    assert bound.rate_hz is not None and not bound.below_range
    for factor, kick, grows in ((0.97, 1e-14, True), (1.03, 1e-7, False)):
        rate = factor * bound.rate_hz
        rho = steady.verdict(lz, rate).value
        assert (rho > 1.0) == grows
        result = run(sampled(_fast_funnel(base, kick), rate=rate), Settings(force=True),
                     harness=h)
        slope = _log_slope(result.times, result.errors, 2.0 if grows else 0.5)
        assert (slope > 0) == grows
        if grows:
            assert slope / rate == pytest.approx(math.log(rho), rel=GROWTH_SLOPE_RTOL)
    short = run(sampled(_fast_funnel(base, 1e-14).replace(duration=1.5),
                        rate=0.97 * bound.rate_hz), Settings(), harness=h)
    assert short.check("bounds").passed and short.check("convergence").passed
    assert not short.check("steady_state").passed and not short.passed


def test_exponential_growth_rule() -> None:
    """The envelope test: a clean exponential rise fails, decay, a noise floor and a rise of
    less than GROWTH_RATIO do not, an empty window is not judged."""
    rng = np.random.default_rng(0)
    assert exponential_growth(list(1e-15 * 3.0 ** np.arange(8))) is not None
    assert exponential_growth(list(1e-3 * 0.5 ** np.arange(8))) is None
    assert exponential_growth(list(1e-16 * (1 + rng.random(8)))) is None
    assert exponential_growth(list(1e-9 * 1.2 ** np.arange(8))) is None  # x3.6 only
    assert exponential_growth([-1.0] + list(3.0 ** np.arange(7))) is None


def test_preset_at_its_old_printed_rate_fails_and_at_the_certified_one_passes(
        build_root: Path) -> None:
    """The issue's reproduction: paper_tree_global at 100 Hz over 10 s used to pass; it is
    now failed by the growth test and the steady-state check; at the certified rate a 30 s
    run passes."""
    scn = preset("paper_tree_global")
    h = harness_of(scn, build_root)
    old = run(sampled(scn, rate=100.0), Settings(), harness=h)
    assert old.check("bounds").passed and not old.passed
    assert not old.check("steady_state").passed and not old.check("boundedness").passed
    cert = steady.certificate(h, sampled(scn, rate=100.0), h.theta_hat(old.states[-1]),
                              find_rate=True)
    assert cert.rate_hz > 100.0
    good = run(sampled(scn.replace(duration=30.0), rate=cert.rate_hz * 1.001), Settings(),
               harness=h)
    assert good.passed, [c for c in good.checks if not c.passed]


def _edge_std(result, start: float) -> np.ndarray:
    keep = result.times >= start
    return np.std(result.errors[keep], axis=0)


def test_stationary_noise_prediction_against_a_long_noisy_run(build_root: Path) -> None:
    """paper_cycle_global at 400 Hz with 1 mm / 1 mm/s noise: the predicted stationary std of
    every edge error against a 30 s run's (the last 20 s)."""
    scn = preset("paper_cycle_global").replace(duration=30.0)
    h = harness_of(scn, build_root)
    run_scn = sampled(scn, rate=400.0, noise=(1e-3, 1e-3), seed=4)
    result = run(run_scn, Settings(), harness=h, steady_rate=False)
    cert = steady.certificate(h, run_scn, h.theta_hat(result.states[-1]))
    assert cert.noise is not None
    predicted = cert.noise.std
    measured = _edge_std(result, 10.0)
    pooled = math.sqrt(np.mean(measured ** 2)) / math.sqrt(np.mean(predicted ** 2))
    assert pooled == pytest.approx(1.0, rel=STATIONARY_STD_RTOL)
    assert np.allclose(measured / predicted, 1.0, atol=2 * STATIONARY_STD_RTOL)
    assert cert.noise.margin_in_std > 10 and cert.noise.expected_first_exit_s > 1e6


def test_propagated_noise_against_the_spread_of_seeds(build_root: Path) -> None:
    """Along the transient of paper_cycle_global at 400 Hz with small noise, the propagated
    std (Jacobians at every sample of the noise-free run) against the spread of 16 seeds."""
    scn = preset("paper_cycle_global").replace(duration=2.0)
    h = harness_of(scn, build_root)
    noise = (1e-5, 1e-5)
    clean = run(sampled(scn, rate=400.0), Settings(), harness=h, steady_rate=False)
    states = h.states(clean.states[:-1]).reshape(len(clean.times) - 1, scn.agents, -1)
    pred = steady.propagate_noise(h.linearizer(), clean.times[:-1], states,
                                  h.theta_hat(clean.states[:-1]), np.asarray(scn.theta),
                                  400.0, noise)
    runs = np.stack([run(sampled(scn, rate=400.0, noise=noise, seed=s), Settings(), harness=h,
                         steady_rate=False).errors[:-1] for s in range(16)])
    spread = np.std(runs, axis=0, ddof=1)  # (K, m, d)
    for t in (0.25, 0.5, 1.0, 1.9):
        k = int(round(t * 400))
        ratio = math.sqrt(np.mean(spread[k] ** 2)) / math.sqrt(np.mean(pred.std[k] ** 2))
        assert ratio == pytest.approx(1.0, rel=TRANSIENT_STD_RTOL), (t, ratio)


def test_report_and_rate_json_fields(tmp_path: Path, build_root: Path) -> None:
    """The report's steady_state section and rate.json's two rates (SPEC sections 3, 4), and
    a 30 s run at the reported rate passes."""
    out = tmp_path / "out"
    args = [sys.executable, "-m", "sim", str(SCENARIOS / "paper_tree_global.toml"),
            "--find-rate", "--out", str(out), "--build", str(build_root), "--no-figures"]
    proc = subprocess.run(args, capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rate = json.loads((out / "paper_tree_global" / "rate.json").read_text())
    larger = max(rate["transient_rate_hz"], rate["steady_state_rate_hz"])
    assert larger <= rate["min_rate_hz"] <= larger * (1 + 1e-4)
    assert rate["decided_by"] == "steady_state"
    assert len(rate["controller_sha256"]) == 64
    slower = [t for t in rate["tried"] if t["rate_hz"] < rate["steady_state_rate_hz"]]
    assert not any(t["passed"] for t in slower)
    scn = preset("paper_tree_global").replace(duration=30.0)
    result = run(sampled(scn, rate=rate["min_rate_hz"]), Settings(),
                 harness=harness_of(scn, build_root))
    assert result.passed
    ss = result.summary["steady_state"]
    for key in ("spectral_radius", "stable", "rate_hz", "dominant_mode", "excluded_modes"):
        assert key in ss
    # a directed tree: the root's own motion is excluded (it sees no one; n d + nu coordinates)
    assert ss["stable"] and ss["excluded_modes"]["root"] == scn.order * scn.dim + scn.nu


def test_noise_fields_in_the_report(build_root: Path) -> None:
    scn = preset("paper_cycle_global").replace(duration=3.0)
    result = run(sampled(scn, rate=400.0, noise=(1e-3, 0.0)), Settings(),
                 harness=harness_of(scn, build_root))
    ss = result.summary["steady_state"]
    assert len(ss["predicted_std"]) == scn.graph.m
    for key in ("margin_in_std", "exceedance_per_sample", "expected_first_exit_s"):
        assert key in ss
    assert ss["transient"]["decided_by"] in ("transient", "steady_state")


def test_unseen_modes_are_named_and_the_root_excluded() -> None:
    """A directed tree with unequal estimates: the root's own unforced motion (a friction
    mismatch makes it grow: Stribeck slope k2 - k1 > c_2) is excluded and named, and the
    followers' modes decide."""
    scn = preset("paper_tree_global")
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float)
    theta_hat = np.linspace(0.0, 0.05, scn.agents * scn.nu).reshape(scn.agents, scn.nu)
    cert = steady.certify(lin, theta, None, 0, [("test", theta_hat)], find_rate=False)
    assert cert.stable and cert.excluded["root"] >= 1 and cert.excluded["largest_growth"] > 0
    assert "drifts together" in cert.detail()
    # the same modes at a rate: excluded there too
    sampled_cert = steady.certify(lin, theta, 1000.0, 0, [("test", theta_hat)],
                                  find_rate=False)
    assert sampled_cert.stable


def test_delay_augmentation_is_the_delayed_recurrence() -> None:
    """Phi with delay D applied k times equals the recurrence a firmware runs: x_{k+1} =
    Ad x_k + Bd u_k, u_k from the own state at k and the neighbours' at k - D, theta_hat by
    forward Euler (random start history, every agent)."""
    scn = preset("paper_cycle_global")
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float)
    lz = steady.operating_point(lin, 0.5 * theta, theta)
    rate, delay = 300.0, 2
    phi_m, _, lay = steady.sampled_map(lz, rate, delay)
    rng = np.random.default_rng(1)
    N, nx, d, nu = lz.sizes
    hist = [rng.normal(size=(N, nx)) for _ in range(delay + 1)]  # hist[s] = x_{k-s}
    th = rng.normal(size=(N, nu))
    z = np.concatenate([h.reshape(-1) for h in hist] + [th.reshape(-1)])
    ad, bd = steady.zoh(np.stack(lz.plant), d, 1 / rate)
    for _ in range(4):
        z = phi_m @ z
        x, old = hist[0], hist[delay]
        new_x, new_th = np.empty_like(x), np.empty_like(th)
        for i in range(N):
            arg = np.concatenate([x[i]] + [old[j - 1] for j in lz.neighbours[i]] + [th[i]])
            out = lz.gains[i] @ arg
            new_x[i] = ad[i] @ x[i] + bd[i] @ out[:d]
            new_th[i] = th[i] + out[d:] / rate
        hist = [new_x] + hist[:-1]
        th = new_th
        ref = np.concatenate([h.reshape(-1) for h in hist] + [th.reshape(-1)])
        assert np.allclose(z, ref, rtol=1e-12, atol=1e-12)
    assert lay.size == 3 * N * nx + N * nu


def test_one_edge_error_equilibrium_for_every_performance_function() -> None:
    """The operating point is an equilibrium: every agent's u and theta_hat_dot vanish there
    (s(0) = 0 for sqrt and tan, symmetric or not)."""
    for name in ("paper_undirected_asymmetric", "ring4_order3_tan", "octahedron_3d"):
        scn = preset(name)
        ctrls = export.CONTROLLERS["edge"](scn, "taylor", "")
        x = np.zeros((scn.agents, scn.order * scn.dim))
        x[:, :scn.dim] = steady.formation_positions(scn)
        for c in ctrls:
            nbr = np.concatenate([x[j - 1] for j in c.neighbours]) if c.neighbours else []
            u, thd, _ = c.function(steady.steady_time(scn), x[c.agent - 1], nbr,
                                   np.zeros(scn.nu))
            assert np.max(np.abs(np.asarray(u))) < 1e-9
            assert np.max(np.abs(np.asarray(thd)), initial=0.0) < 1e-9


def test_ensemble_rate_on_a_small_campaign(tmp_path: Path, build_root: Path) -> None:
    """--find-rate --campaign: every start passes at the reported ensemble rate (rerun here
    one by one, outside Dask), and at the bracket's lower end at least one fails."""
    from sim.campaign.draw import draw, run_scenario
    from sim.campaign.spec import load as load_campaign

    campaign = tmp_path / "nearby.toml"
    campaign.write_text(f'name = "tree_nearby"\nscenario = "{SCENARIOS / "paper_tree_global.toml"}"'
                        '\nruns = 6\nseed = 3\n\n[initial.positions]\naround = "scenario"\n'
                        'distribution = "uniform"\nscale = 0.3\n')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "sim", str(SCENARIOS / "paper_tree_global.toml"),
                           "--find-rate", "--campaign", str(campaign), "--workers", "2",
                           "--out", str(out), "--build", str(build_root), "--no-figures"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    record = json.loads((out / "paper_tree_global" / "rate.json").read_text())
    ens = record["ensemble"]
    assert ens["runs"] == 6 and ens["fraction"] == 1.0 and ens["passed_fraction"] == 1.0
    assert record["min_rate_hz"] >= ens["rate_hz"]
    by_rate = {t["rate_hz"]: t for t in ens["tried"]}
    low = ens["bracket"][0]
    assert by_rate[low]["passed"] < by_rate[low]["runs"]
    c = load_campaign(campaign)
    h = harness_of(c.scenario, build_root)
    for k in range(c.runs):
        scn = run_scenario(draw(c, k), Deployment(rate=ens["rate_hz"], noise=(0.0, 0.0)))
        assert run(scn, Settings(), harness=h, record=False).passed, k


def test_noise_raises_the_steady_state_rate_to_keep_five_sigmas() -> None:
    """With measurement noise the certified rate also keeps NOISE_SIGMAS of final margin in
    the measured edge error. The spread is linear in the noise, so pick the noise that
    leaves 1.04 NOISE_SIGMAS at twice the stability rate: near the stability rate the
    near-unstable mode widens the spread, the noise decides, and the rate found has
    NOISE_SIGMAS while the bracket's lower end has not."""
    scn = preset("paper_cycle_global")
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float)
    lz = steady.operating_point(lin, theta, theta)
    quiet = steady.steady_rate(lz)
    reference = (1e-3, 1e-3)
    far = steady.stationary_noise(steady.verdict(lz, 2 * quiet.rate_hz), lz, reference)
    scale = far.margin_in_std / (1.04 * steady.NOISE_SIGMAS)
    noise = (1e-3 * scale, 1e-3 * scale)
    noisy = steady.steady_rate(lz, noise=noise)
    assert quiet.limited_by == "stability" and noisy.limited_by == "noise"
    assert quiet.rate_hz < noisy.rate_hz < 2 * quiet.rate_hz
    at = steady.stationary_noise(steady.verdict(lz, noisy.rate_hz), lz, noise)
    below = steady.stationary_noise(steady.verdict(lz, noisy.unstable_hz), lz, noise)
    assert below.margin_in_std < steady.NOISE_SIGMAS <= at.margin_in_std
    assert np.all(at.measured_std > at.std)


def test_the_estimates_certified() -> None:
    """estimates(): the final estimate and the true theta, once each; for the rate search
    with the projection law also the two corners of its box."""
    scn = preset("paper_tree_global")
    final = np.full((scn.agents, scn.nu), 0.1)
    assert [k for k, _ in steady.estimates(scn, final)] == ["final", "true"]
    assert [k for k, _ in steady.estimates(scn, np.asarray(scn.theta))] == ["final"]
    bounded = scn.replace(adaptation_law="projection", theta_min=((0.0, 0.0),) * scn.agents,
                          theta_max=((1.0, 1.0),) * scn.agents)
    assert [k for k, _ in steady.estimates(bounded, final)] == ["final", "true"]
    labels = dict(steady.estimates(bounded, final, bounds=True))  # the rate search's
    assert set(labels) == {"final", "true", "theta_min", "theta_max"}
    assert np.all(labels["theta_max"] == 1.0)

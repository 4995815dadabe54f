"""Issue 23 item 5: the periodic (monodromy) certificate of a moving formation with a stated
[formation] period (sim/steady.py, docs/rate-certificate.md "A periodic manoeuvre"): its
pieces against the constant-case code, the constant case as a periodic one, the period check,
and the certified rate against long sampled runs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from deployments import harness_of, preset, sampled

from codegen.scenario import Scenario, ScenarioError, load, parse, read_toml
from sim import steady
from sim.simulate import Settings, run

#: expm_batched against scipy.linalg.expm: both are scaling and squaring to double precision
#: (the Taylor remainder is < 3e-18); their rounding differs by eps x 2^squarings x the
#: condition of exp: measured up to 1.4e-13 at 1-norm 10 (six squarings), 3e-19 at 0.01
EXPM_RTOL = 1e-12
#: the batched maps against sampled_map at the same point: only the two expm's rounding
#: (EXPM_RTOL, relative to the map's largest entry: gains times Bd reach ~1e3)
MAPS_RTOL = 1e-12
#: a constant formation's monodromy over K samples is Phi^K: its per-sample growth is the
#: spectral radius (the K-th root of a product of K maps: rounding ~1e-15 per map, relative)
CONSTANT_RTOL = 1e-9
#: ... except on a path of identical followers (paper_tree_global), whose Jordan chain makes
#: the eigenvalues of Phi and of Phi^K alike determined to about eps^(1/r) (r = 3: 6e-6),
#: measured 1.2e-5 apart
JORDAN_RTOL = 1e-4
#: a rate just below and comfortably above the certified one (the constant case's 0.97/1.03)
BELOW, ABOVE = 0.97, 1.03
LONG_RUN = 60.0  # s: ten periods of the triangle, seven times its duration

#: a small periodic manoeuvre: a triangle whose leader circles at 1 rad/s (period 2 pi s)
TRIANGLE = """
name = "triangle_circle"
[system]
agents = 3
order = 2
dim = 2
[graph]
directed = true
edges = [[1, 2], [2, 3]]
[formation]
positions = [["0", "0"], ["-1", "0.5"], ["-1", "-0.5"]]
period = 6.283185307179586
[leader]
trajectory = ["cos(t)", "sin(t)"]
followers = [1]
offsets = [["0", "0"]]
[performance]
function = "sqrt"
delta_lower = 1.0
delta_upper = 1.0
beta0 = 1.0
beta_inf = 0.1
decay = 1.0
[control]
gains = [2.0, 5.0]
adaptation = 1.0
[model]
regressor = "friction"
k1 = 10.0
k2 = 100.0
theta = [0.25, 0.25]
[initial]
positions = [[1.05, 0.0], [0.0, 0.55], [0.05, -0.5]]
[simulation]
duration = 10.0
"""


@pytest.fixture(scope="module")
def build_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("build")


@pytest.fixture(scope="module")
def triangle(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    path = tmp_path_factory.mktemp("scenario") / "triangle_circle.toml"
    path.write_text(TRIANGLE)
    return load(path)


def _theta(scn: Scenario) -> np.ndarray:
    return np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)


# ------------------------------------------------------------------------------ the pieces
def test_expm_batched_is_scipys() -> None:
    """The batched matrix exponential against scipy.linalg.expm over 1-norms 1e-2 .. 10 (a
    ZOH map's h A: the friction's slope 22.5 /s at 10 Hz is 2.25), each its own scaling."""
    rng = np.random.default_rng(3)
    m = rng.normal(size=(40, 6, 6)) * np.geomspace(1e-3, 2.0, 40)[:, None, None]
    ours = steady.expm_batched(m)
    for k in range(len(m)):
        exact = scipy.linalg.expm(m[k])
        assert np.linalg.norm(ours[k] - exact) <= EXPM_RTOL * np.linalg.norm(exact)


@pytest.mark.parametrize("delay", [0, 1])
def test_batched_maps_are_sampled_map(delay: int) -> None:
    """sampled_maps at points of the pentagon's orbit equals sampled_map of the same
    linearizations, with a neighbour delay too."""
    scn = preset("pentagon_rotating_circle")
    lin = steady.linearizer(scn)
    theta = _theta(scn)
    tau, x = steady.periodic_orbit(scn, scn.period, 50, delay)
    th = np.broadcast_to(theta[None], (len(tau), scn.agents, scn.nu))
    gains, plants = steady.jacobian_arrays(lin, tau, x, th, theta, delay)
    maps = steady.sampled_maps(lin, [g[delay:] for g in gains], [p[delay:] for p in plants],
                               150.0, delay)
    lzs = steady.linearize_at(lin, tau, x, th, theta, delay)[delay:]
    for k in (0, 17, 49):
        one = steady.sampled_map(lzs[k], 150.0, delay)[0]
        assert np.max(np.abs(maps[k] - one)) <= MAPS_RTOL * np.max(np.abs(one))


def test_the_orbit_has_every_edge_error_zero() -> None:
    """The converged orbit: positions at the desired ones (graph and leader edges' e~ = 0),
    velocities their time derivatives."""
    scn = preset("pentagon_rotating_circle")
    tau, x = steady.periodic_orbit(scn, scn.period, 64)
    errors = scn.edge_errors(x[:, :, :scn.dim], tau)
    assert np.max(np.abs(errors)) < 1e-12
    step = 1e-6
    _, xp = steady.periodic_orbit(scn.replace(), scn.period, 64)
    ahead = np.array([sig.values(tau + step) for sig in scn.desired_positions]).transpose(1, 0, 2)
    behind = np.array([sig.values(tau - step) for sig in scn.desired_positions]).transpose(1, 0, 2)
    assert np.allclose(xp[:, :, scn.dim:], (ahead - behind) / (2 * step), atol=1e-8)


@pytest.mark.parametrize(("name", "rate", "period", "delay"),
                         [("paper_cycle_global", 150.0, 0.37, 0),
                          ("paper_cycle_global", 400.0, 1.1, 1),
                          ("paper_tree_global", 90.0, 0.5, 0),
                          ("paper_undirected_global", 60.0, 0.45, 0)])
def test_a_constant_formation_as_a_periodic_one_is_the_constant_certificate(
        name: str, rate: float, period: float, delay: int) -> None:
    """For a fixed formation every map is the same Phi: the monodromy over K = T f samples
    is Phi^K, its seen per-sample growth the constant case's spectral radius (per period
    rho^(T f)), and the same modes are excluded (common motion, a tree root, estimates)."""
    scn = preset(name)
    lin = steady.linearizer(scn)
    theta = _theta(scn)
    v = steady.verdict(steady.operating_point(lin, theta, theta), rate, delay)
    m = steady.monodromy(lin, theta, theta, rate, period, delay)
    assert m.steps == round(period * rate)
    rtol = JORDAN_RTOL if name == "paper_tree_global" else CONSTANT_RTOL
    assert m.value == pytest.approx(v.value, rel=rtol)
    assert m.log_multiplier == pytest.approx(m.steps * math.log(v.value), rel=rtol)
    unseen = steady.describe_unseen(v)
    # (with a delay, Phi's zero eigenvalues are a defective block of Phi^K = 0 there, whose
    # eigenvectors, and so "other", are not determined; they do not decide stability)
    for key in ("common_motion", "theta_hat") + (("other",) if delay == 0 else ()):
        assert m.excluded[key] == unseen[key], key
    assert m.excluded["root"] == v.roots.size


# ------------------------------------------------------------------------- the period
def test_the_period_is_checked_against_the_formulas(build_root: Path) -> None:
    """A stated period the formulas do not repeat with (the pentagon's rotation alone, 2 pi /
    0.3 s: the leader's circle does not close) is refused by the certificate, named; without
    a period the certificate does not apply, as before."""
    scn = preset("pentagon_rotating_circle")
    assert steady.period_mismatch(scn, scn.period) is None
    wrong = scn.replace(period=2 * math.pi / 0.3, deployment={"rate": 200.0})
    message = steady.period_mismatch(wrong, wrong.period)
    assert message is not None and "leader.trajectory" in message
    cert = steady.certificate(None, wrong)
    assert cert.applies is False and "do not repeat" in cert.reason
    none = steady.certificate(None, scn.replace(period=None, deployment={"rate": 200.0}))
    assert none.applies is False and "no [formation] period" in none.reason


def test_the_period_key_is_loaded_checked_and_written(tmp_path: Path) -> None:
    """[formation] period: a number > 0, only for a moving formation, written back."""
    scn = preset("pentagon_rotating_circle")
    assert scn.period == pytest.approx(20 * math.pi)
    assert scn.replace(duration=9.0).period == scn.period  # to_dict and back
    data = read_toml(Path(__file__).resolve().parents[1] / "scenarios" / "paper_tree_global.toml")
    data["formation"]["period"] = 3.0
    with pytest.raises(ScenarioError, match="formation.period"):
        parse(data, "fixed")
    data = read_toml(Path(__file__).resolve().parents[1] / "scenarios"
                     / "pentagon_rotating_circle.toml")
    data["formation"]["period"] = -1.0
    with pytest.raises(ScenarioError, match="formation.period"):
        parse(data, "negative")
    # with built-in manoeuvres too (their composed rows replaced the table it was read from,
    # and a period of 0 loaded as no period at all)
    data["formation"]["period"] = 0.0
    data["formation"]["manoeuvre"] = [{"kind": "scale", "start": 1.0, "end": 2.0,
                                       "factor": 1.5}]
    with pytest.raises(ScenarioError, match="formation.period"):
        parse(data, "zero")
    data["formation"]["period"] = 2.0
    assert parse(data, "kept").period == 2.0


# --------------------------------------------------------------- against long simulations
def test_long_runs_fail_below_and_pass_above_the_certified_rate(triangle: Scenario,
                                                                build_root: Path) -> None:
    """The triangle's certified rate: a LONG_RUN sampled run at BELOW x it leaves a funnel,
    one at ABOVE x it passes every check (its steady_state check is the monodromy's)."""
    lin = steady.linearizer(triangle)
    theta = _theta(triangle)
    cert = steady.certify_periodic(lin, theta, 200.0, triangle.period, 0, [("true", theta)])
    rate = cert.rate_hz
    assert rate is not None and 50.0 < rate < 200.0
    h = harness_of(triangle, build_root)
    low = run(sampled(triangle.replace(duration=LONG_RUN), rate=BELOW * rate), Settings(),
              harness=h, record=False)
    assert not low.passed and not low.check("bounds").passed
    assert not low.check("steady_state").passed
    high = run(sampled(triangle.replace(duration=LONG_RUN), rate=ABOVE * rate), Settings(),
               harness=h, record=False)
    assert high.passed, [c for c in high.checks if not c.passed]
    assert high.summary["steady_state"]["periodic"]["period_s"] == triangle.period


#: the pentagon above its multiplier's threshold (104.0 Hz, docs), below and above its
#: certified rate (106.9 Hz double): the multiplier is < 1 at both; the amplification within
#: a period differs (measured e^54 and e^20.6 against the double floor's allowed e^23.0)
AMPLIFYING_HZ, CERTIFIED_HZ = 105.08, 107.16
PENTAGON_RUN = 120.0  # s: the run at AMPLIFYING_HZ leaves at t = 95.6 s (measured)


def test_a_floquet_stable_orbit_that_amplifies_too_much_is_not_certified(
        build_root: Path) -> None:
    """The pentagon at AMPLIFYING_HZ: every Floquet multiplier is inside the unit circle, yet
    a perturbation grows by more than the funnel allows within a period (the friction's
    negative slope where a velocity crosses 0); the certificate refuses it and a
    PENTAGON_RUN s run leaves a funnel. At CERTIFIED_HZ it holds and the run passes."""
    scn = preset("pentagon_rotating_circle")
    lin = steady.linearizer(scn)
    theta = _theta(scn)
    limit = steady.amplification_limit(scn, scn.period, steady.PERTURBATION_FLOOR["double"])
    h = harness_of(scn, build_root)
    outcomes = []
    for rate in (AMPLIFYING_HZ, CERTIFIED_HZ):
        m = steady.monodromy(lin, theta, theta, rate, scn.period)
        assert m.stable
        outcomes.append(m.log_amplification <= limit)
        result = run(sampled(scn.replace(duration=PENTAGON_RUN), rate=rate), Settings(),
                     harness=h, record=False)
        assert result.check("steady_state").passed == outcomes[-1]
        assert result.check("bounds").passed == outcomes[-1]
    assert outcomes == [False, True]

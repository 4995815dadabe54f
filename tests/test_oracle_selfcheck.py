"""Self-checks of the independent SymPy oracle (tests/oracle_sympy.py) on its own terms.

Nothing here uses the production code: the oracle is checked against hand formulas, against
finite differences along explicit polynomial trajectories (for which the integrator-chain
relations x_{j,q}' = x_{j,q+1} hold exactly), and against the closed-loop identities that the
backstepping design is built to satisfy.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
import sympy as sp
from numpy.polynomial import Polynomial
from oracle_sympy import OracleAgent, OracleEdge, oracle_agent, oracle_alpha, performance_inverse

# ----------------------------------------------------------------------------- helpers


def make_edge(index: int, tail: int, head: int, offset: tuple[float, ...], function: str = "sqrt",
              dl: float = 0.8, du: float = 0.9, b0: float = 0.9, binf: float = 0.1,
              lam: float = 1.0) -> OracleEdge:
    return OracleEdge(index=index, tail=tail, head=head, offset=offset, function=function,
                      delta_lower=dl, delta_upper=du, beta0=b0, beta_inf=binf, decay=lam)


class Trajectory:
    """x_{j,1}(t) a polynomial of degree n per agent and axis; x_{j,q} = its (q-1)-th derivative."""

    def __init__(self, agents: tuple[int, ...], order: int, dim: int, base: dict[int, list[float]],
                 seed: int = 0, scale: float = 0.05) -> None:
        rng = np.random.default_rng(seed)
        self.order, self.dim = order, dim
        self.poly: dict[tuple[int, int], Polynomial] = {}
        for j in agents:
            for a in range(dim):
                coef = scale * rng.standard_normal(order + 1)
                coef[0] += base[j][a]
                self.poly[j, a] = Polynomial(coef)

    def derivative(self, j: int, a: int, m: int, t: float) -> float:
        """m-th time derivative of x_{j,1} on axis a (0-based) at t."""
        return float(self.poly[j, a].deriv(m)(t)) if m else float(self.poly[j, a](t))

    def state(self, j: int, t: float) -> np.ndarray:
        """Order-major state [x_{j,1} (d values); ...; x_{j,n}] at time t."""
        return np.array([self.derivative(j, a, q, t)
                         for q in range(self.order) for a in range(self.dim)])

    def arguments(self, oracle: OracleAgent, t: float) -> tuple[np.ndarray, np.ndarray]:
        x = self.state(oracle.agent, t)
        x_nbr = np.concatenate([self.state(j, t) for j in oracle.neighbours])
        return x, x_nbr


def central_difference(f, t: float, h: float = 1e-3) -> np.ndarray:
    """Fourth-order central difference of an array-valued function of t."""
    return (f(t - 2 * h) - 8 * f(t - h) + 8 * f(t + h) - f(t + 2 * h)) / (12 * h)


# ----------------------------------------------------------------------------- scenarios
# Directed: agent 1 with two incoming edges [2, 1] ("sqrt") and [3, 1] ("tan"), 2-D.
DIRECTED_EDGES = (
    make_edge(1, 2, 1, (0.5, -0.2), "sqrt", dl=0.8, du=0.9, b0=0.9, binf=0.1, lam=1.0),
    make_edge(2, 3, 1, (-0.3, 0.4), "tan", dl=0.7, du=1.0, b0=0.95, binf=0.05, lam=0.5),
)
DIRECTED_BASE = {1: [0.0, 0.0], 2: [0.55, -0.25], 3: [-0.2, 0.45]}
# Undirected path 1 - 2 - 3, agent 2 is the head of [1, 2] and the tail of [2, 3], 1-D.
UNDIRECTED_EDGES = (
    make_edge(1, 1, 2, (0.4,), "sqrt", dl=0.9, du=0.6, b0=0.8, binf=0.2, lam=2.0),
    make_edge(2, 2, 3, (0.3,), "sqrt", dl=0.5, du=1.0, b0=1.0, binf=0.1, lam=0.7),
)
UNDIRECTED_BASE = {1: [0.45], 2: [0.0], 3: [-0.25]}
GAINS = (1.5, 2.0, 2.5, 3.0, 3.5)


@cache
def directed_oracle(order: int, regressor: str = "none") -> OracleAgent:
    adaptation = (2.0, 0.5) if regressor == "friction" else ()
    return oracle_agent(1, [2, 3], DIRECTED_EDGES, order=order, dim=2, directed=True,
                        gains=GAINS[:order], regressor=regressor, adaptation=adaptation)


@cache
def undirected_oracle(order: int, regressor: str = "none") -> OracleAgent:
    adaptation = (1.5,) if regressor == "friction" else ()
    return oracle_agent(2, [1, 3], UNDIRECTED_EDGES, order=order, dim=1, directed=False,
                        gains=GAINS[:order], regressor=regressor, adaptation=adaptation,
                        k1=5.0, k2=50.0)


def scenario(kind: str, order: int, regressor: str = "friction", seed: int = 1):
    """Oracle and a trajectory; alpha_q and z_q do not depend on the regressor, so the slow n = 3
    builds are shared between the tests by defaulting to the friction regressor."""
    if kind == "directed":
        oracle = directed_oracle(order, regressor)
        return oracle, Trajectory((1, 2, 3), order, 2, DIRECTED_BASE, seed=seed)
    oracle = undirected_oracle(order, regressor)
    return oracle, Trajectory((1, 2, 3), order, 1, UNDIRECTED_BASE, seed=seed)


SCENARIOS = [("directed", 2), ("directed", 3), ("undirected", 2), ("undirected", 3)]
TIMES = (0.2, 0.7)


def theta_for(oracle: OracleAgent) -> np.ndarray:
    return np.linspace(0.3, -0.4, oracle.nu)


# ----------------------------------------------------------------------------- (0) building blocks


@pytest.mark.parametrize("function", ["sqrt", "tan"])
def test_xi_is_derivative_of_inverse_performance_function(function: str) -> None:
    e = sp.Symbol("e", real=True)
    eta, xi = performance_inverse(function, e)
    forward = {"sqrt": lambda y: y / sp.sqrt(1 - y**2), "tan": sp.tan}[function]
    assert sp.simplify(forward(eta) - e) == 0  # eta really is P^{-1}(e)
    assert sp.simplify(sp.diff(eta, e) - xi) == 0


def test_mu_is_derivative_of_s_with_respect_to_zeta() -> None:
    zeta, dl, du = sp.symbols("zeta dl du", positive=True)
    s = zeta / ((dl + zeta) * (du - zeta))
    mu = (dl * du + zeta**2) / ((dl + zeta) ** 2 * (du - zeta) ** 2)
    assert sp.simplify(sp.diff(s, zeta) - mu) == 0


# ----------------------------------------------------------------------------- (1) hand formula


def hand_ws(edge: OracleEdge, e_tilde: float, t: float) -> tuple[float, float]:
    """W_k and s_k for one edge, written out with plain floats."""
    if edge.function == "sqrt":
        eta, xi = e_tilde / math.sqrt(1 + e_tilde**2), (1 + e_tilde**2) ** -1.5
    else:
        eta, xi = math.atan(e_tilde), 1 / (1 + e_tilde**2)
    beta = (edge.beta0 - edge.beta_inf) * math.exp(-edge.decay * t) + edge.beta_inf
    zeta = eta / beta
    dl, du = edge.delta_lower, edge.delta_upper
    s = zeta / ((dl + zeta) * (du - zeta))
    mu = (dl * du + zeta**2) / ((dl + zeta) ** 2 * (du - zeta) ** 2)
    return mu / beta * xi, s


@pytest.mark.parametrize("function", ["sqrt", "tan"])
def test_alpha1_two_agent_directed_matches_hand_formula(function: str) -> None:
    c1 = 1.7
    edge = make_edge(1, 2, 1, (0.25,), function, dl=0.6, du=0.9, b0=0.8, binf=0.1, lam=1.3)
    oracle = oracle_agent(1, [2], [edge], order=2, dim=1, directed=True, gains=[c1, 2.0],
                          regressor="none")
    t, x1, x2 = 0.4, 0.1, 0.45  # e~ = x_{2,1} - x_{1,1} - ed = 0.1
    w, s = hand_ws(edge, x2 - x1 - 0.25, t)
    values = oracle.evaluate(t, [x1, -0.3], [x2, 0.2], [])
    # agent 1 is the terminal node: M_{1k} = -1, so alpha_1 = +c_1 W s
    assert values.alpha[0, 0] == pytest.approx(c1 * w * s, rel=1e-13, abs=1e-15)
    assert values.margin == pytest.approx(min(values.zeta[0, 0] + 0.6, 0.9 - values.zeta[0, 0]))

    # the same statement symbolically, with the oracle's own symbols
    p = oracle.edge_parameters[1]
    e = oracle.x[2, 1, 1] - oracle.x[1, 1, 1] - p["ed"][0]
    beta = (p["beta0"] - p["beta_inf"]) * sp.exp(-p["lam"] * oracle.t) + p["beta_inf"]
    eta, xi = performance_inverse(function, e)
    zeta = eta / beta
    s_sym = zeta / ((p["dl"] + zeta) * (p["du"] - zeta))
    mu = (p["dl"] * p["du"] + zeta**2) / ((p["dl"] + zeta) ** 2 * (p["du"] - zeta) ** 2)
    alpha1 = oracle_alpha(1, [2], [edge], order=2, dim=1, directed=True, gains=[c1, 2.0])[0][0][0]
    assert sp.simplify(alpha1 - oracle.gain[0] * mu / beta * xi * s_sym) == 0


@pytest.mark.parametrize(("agent", "sign"), [(1, -1.0), (2, +1.0)])
def test_alpha1_undirected_sign_follows_incidence(agent: int, sign: float) -> None:
    """Undirected edge [1, 2]: alpha_1 = -c_1 E_{ik} W s, E = +1 at the tail, -1 at the head."""
    c1 = 0.9
    edge = make_edge(1, 1, 2, (0.3,), "sqrt")
    other = 2 if agent == 1 else 1
    oracle = oracle_agent(agent, [other], [edge], order=2, dim=1, directed=False,
                          gains=[c1, 1.0], regressor="none")
    t, x = 0.3, {1: 0.42, 2: 0.05}
    w, s = hand_ws(edge, x[1] - x[2] - 0.3, t)
    values = oracle.evaluate(t, [x[agent], 0.0], [x[other], 0.0])
    assert values.alpha[0, 0] == pytest.approx(sign * c1 * w * s, rel=1e-13)


def test_alpha1_sums_over_edges() -> None:
    oracle, _ = scenario("directed", 2, "none")
    t = 0.5
    x = np.array([0.02, -0.01, 0.1, 0.2])
    x_nbr = np.array([0.6, -0.3, 0.0, 0.0, -0.25, 0.42, 0.0, 0.0])
    values = oracle.evaluate(t, x, x_nbr)
    for a in range(2):
        expected = 0.0
        for edge, other in zip(DIRECTED_EDGES, (x_nbr[a], x_nbr[4 + a]), strict=True):
            w, s = hand_ws(edge, other - x[a] - edge.offset[a], t)
            expected += GAINS[0] * w * s
        assert values.alpha[a, 0] == pytest.approx(expected, rel=1e-13)


# ----------------------------------------------------------------------------- (2) d(alpha)/dt


@pytest.mark.parametrize(("kind", "order"), SCENARIOS)
def test_alpha_dot_matches_finite_difference(kind: str, order: int) -> None:
    oracle, traj = scenario(kind, order)
    theta_hat = theta_for(oracle)

    def alpha(t: float) -> np.ndarray:
        return oracle.evaluate(t, *traj.arguments(oracle, t), theta_hat).alpha

    for t in TIMES:
        values = oracle.evaluate(t, *traj.arguments(oracle, t), theta_hat)
        assert values.margin > 0.1  # the trajectory stays inside the performance funnel
        numeric = central_difference(alpha, t)
        # every alpha_q (q = 1..n-1), in particular alpha_1
        np.testing.assert_allclose(values.alpha_dot, numeric, rtol=1e-7, atol=1e-8)
        assert np.all(np.abs(values.alpha_dot[:, 0]) > 1e-3)  # a non-trivial comparison


def test_finite_difference_check_detects_a_wrong_derivative() -> None:
    """Guard: the check above would fail if d/dt dropped the neighbours' velocities."""
    oracle, traj = scenario("directed", 2, "none")
    t = TIMES[0]
    x, x_nbr = traj.arguments(oracle, t)
    frozen = x_nbr.reshape(2, 2, 2).copy()
    frozen[:, 1, :] = 0.0  # neighbours at rest: changes d(alpha_1)/dt but not alpha_1
    with_motion = oracle.evaluate(t, x, x_nbr)
    at_rest = oracle.evaluate(t, x, frozen.ravel())
    np.testing.assert_allclose(with_motion.alpha, at_rest.alpha, rtol=1e-15)
    assert np.max(np.abs(with_motion.alpha_dot - at_rest.alpha_dot)) > 1e-3


# ----------------------------------------------------------------------------- (3) closed loop


@pytest.mark.parametrize(("kind", "order"), [("directed", 3), ("undirected", 3)])
def test_intermediate_error_dynamics(kind: str, order: int) -> None:
    """z_2' = -c_2 z_2 + z_3 (and z_q' = -c_q z_q - z_{q-1} + z_{q+1} for 3 <= q <= n-1).

    Exact along any trajectory satisfying the chain relations x_{j,q}' = x_{j,q+1} for q < n:
    z_q' = x_{i,q+1} - alpha_{q-1}' and z_{q+1} = x_{i,q+1} - alpha_q.
    """
    oracle, traj = scenario(kind, order)
    theta_hat = theta_for(oracle)
    c = GAINS

    def z(t: float) -> np.ndarray:
        return oracle.evaluate(t, *traj.arguments(oracle, t), theta_hat).z  # columns z_2 .. z_n

    for t in TIMES:
        zt = z(t)
        dz = central_difference(z, t)
        for q in range(2, order):  # column q-2 holds z_q
            expected = -c[q - 1] * zt[:, q - 2] + zt[:, q - 1]
            if q >= 3:
                expected -= zt[:, q - 3]
            np.testing.assert_allclose(dz[:, q - 2], expected, rtol=1e-7, atol=1e-8)


LAST_STEP_CASES = [
    ("directed", 2, "none"),
    ("directed", 2, "friction"),
    ("undirected", 2, "none"),
    ("undirected", 2, "friction"),
    # n = 3 builds are the slow part of this file: friction only (n = 2 covers "none")
    ("directed", 3, "friction"),
    ("undirected", 3, "friction"),
]


@pytest.mark.parametrize(("kind", "order", "regressor"), LAST_STEP_CASES)
def test_last_step_closes_the_loop(kind: str, order: int, regressor: str) -> None:
    """z_n' = -c_n z_n - [z_{n-1}] + (x_{i,n}' - u - phi^T theta_hat), exact along any trajectory.

    With x_{i,n}' = u + phi^T theta and theta = theta_hat this is the designed z_n' = -c_n z_n -
    z_{n-1}; along a polynomial trajectory x_{i,n}' is known exactly, which checks u (including
    the sign and shape of the regressor term) without simulating the closed loop.
    """
    oracle, traj = scenario(kind, order, regressor)
    theta_hat = theta_for(oracle)
    k1, k2 = (10.0, 100.0) if kind == "directed" else (5.0, 50.0)
    gamma = (2.0, 0.5) if kind == "directed" else (1.5,)

    def zn(t: float) -> np.ndarray:
        return oracle.evaluate(t, *traj.arguments(oracle, t), theta_hat).z[:, -1]

    for t in TIMES:
        x, x_nbr = traj.arguments(oracle, t)
        values = oracle.evaluate(t, x, x_nbr, theta_hat)
        u, theta_dot, margin = oracle(t, x, x_nbr, theta_hat)
        np.testing.assert_array_equal(u, values.u)
        assert margin == values.margin
        v = x[oracle.dim:2 * oracle.dim]  # x_{i,2}
        phi = -(np.tanh(k1 * v) - np.tanh(k2 * v))
        phi_theta = phi * theta_hat if regressor == "friction" else np.zeros(oracle.dim)
        xn_dot = np.array([traj.derivative(oracle.agent, a, order, t) for a in range(oracle.dim)])
        z = values.z
        expected = -GAINS[order - 1] * z[:, -1] + (xn_dot - u - phi_theta)
        if order >= 3:
            expected -= z[:, -2]
        np.testing.assert_allclose(central_difference(zn, t), expected, rtol=1e-7, atol=1e-8)
        if regressor == "friction":
            assert theta_dot.shape == (oracle.dim,)
            np.testing.assert_allclose(theta_dot, np.array(gamma) * phi * z[:, -1], rtol=1e-13)
            assert np.all(np.abs(phi) > 1e-3)
        else:
            assert theta_dot.shape == (0,)


@pytest.mark.parametrize("order", [4, 5])
def test_backstepping_chain_of_an_agent_without_edges(order: int) -> None:
    """Root of a directed tree (alpha_1 = 0): cheap to build for n = 4, 5, so every step
    z_q' = -c_q z_q - z_{q-1} + z_{q+1} (3 <= q <= n-1) and the last step are exercised."""
    oracle = oracle_agent(1, [], [], order=order, dim=1, directed=True, gains=GAINS[:order],
                          regressor="friction", adaptation=(0.7,))
    traj = Trajectory((1,), order, 1, {1: [0.2]}, seed=3, scale=0.5)
    theta_hat = np.array([0.4])

    def evaluate(t: float):
        return oracle.evaluate(t, traj.state(1, t), [], theta_hat)

    for t in TIMES:
        values = evaluate(t)
        z = values.z[0]  # z_2 .. z_n
        assert np.all(np.abs(z) > 1e-3)
        dz = central_difference(lambda s: evaluate(s).z[0], t)
        for q in range(2, order):
            expected = -GAINS[q - 1] * z[q - 2] + z[q - 1] - (z[q - 3] if q >= 3 else 0.0)
            assert dz[q - 2] == pytest.approx(expected, rel=1e-8, abs=1e-9)
        v = traj.derivative(1, 0, 1, t)
        phi_theta = -(math.tanh(10.0 * v) - math.tanh(100.0 * v)) * theta_hat[0]
        xn_dot = traj.derivative(1, 0, order, t)
        expected = -GAINS[order - 1] * z[-1] - z[-2] + (xn_dot - values.u[0] - phi_theta)
        assert dz[-1] == pytest.approx(expected, rel=1e-8, abs=1e-9)


# ----------------------------------------------------------------------------- misc


def test_axes_are_independent() -> None:
    both = directed_oracle(2)
    t = 0.35
    x = np.array([0.02, -0.01, 0.1, 0.2])
    x_nbr = np.array([0.6, -0.3, 0.05, -0.1, -0.25, 0.42, 0.3, 0.0])
    full = both.evaluate(t, x, x_nbr)
    for a in range(2):
        edges = [OracleEdge(**{**e.__dict__, "offset": (e.offset[a],)}) for e in DIRECTED_EDGES]
        single = oracle_agent(1, [2, 3], edges, order=2, dim=1, directed=True, gains=GAINS[:2],
                              regressor="none")
        one = single.evaluate(t, x[a::2], np.concatenate([x_nbr[a:4:2], x_nbr[4 + a::2]]))
        np.testing.assert_allclose(full.u[a], one.u[0], rtol=1e-14)
        np.testing.assert_allclose(full.alpha_dot[a], one.alpha_dot[0], rtol=1e-14)


def test_agent_without_edges() -> None:
    """Root of a directed tree: alpha_1 = 0, u = -c_n z_n - z_{n-1}, margin = +inf."""
    oracle = oracle_agent(1, [], [], order=3, dim=1, directed=True, gains=[1.0, 2.0, 3.0],
                          regressor="none")
    x1, x2, x3 = 0.3, -0.2, 0.5
    u, theta_dot, margin = oracle(0.1, [x1, x2, x3], [], [])
    # alpha_1 = 0, z_2 = x2, alpha_2 = -2 x2, z_3 = x3 + 2 x2, alpha_2' = -2 x3
    assert u[0] == pytest.approx(-3.0 * (x3 + 2 * x2) - x2 - 2 * x3, rel=1e-14)
    assert theta_dot.shape == (0,)
    assert margin == math.inf


def test_margin_reports_the_closest_bound() -> None:
    oracle, traj = scenario("undirected", 2, "none")
    values = oracle.evaluate(0.3, *traj.arguments(oracle, 0.3))
    expected = min(min(values.zeta[k, 0] + e.delta_lower, e.delta_upper - values.zeta[k, 0])
                   for k, e in enumerate(UNDIRECTED_EDGES))
    assert values.margin == expected
    # outside the funnel the margin becomes negative
    x_nbr = np.array([0.45 + 5.0, 0.0, -0.25, 0.0])
    assert oracle.evaluate(0.3, [0.0, 0.0], x_nbr).margin < 0


def test_rejects_inconsistent_input() -> None:
    outgoing = make_edge(1, 1, 2, (0.1,))
    with pytest.raises(ValueError, match="outgoing"):
        oracle_agent(1, [2], [outgoing], order=2, dim=1, directed=True, gains=[1, 1],
                     regressor="none")
    with pytest.raises(ValueError, match="gains"):
        oracle_agent(2, [1], [outgoing], order=2, dim=1, directed=True, gains=[1],
                     regressor="none")
    with pytest.raises(ValueError, match="adaptation"):
        oracle_agent(2, [1], [outgoing], order=2, dim=1, directed=True, gains=[1, 1],
                     regressor="friction")
    oracle = directed_oracle(2)
    with pytest.raises(ValueError, match="x_nbr"):
        oracle(0.0, np.zeros(4), np.zeros(4), [])


def test_build_timing_is_recorded() -> None:
    oracle = directed_oracle(2)
    assert oracle.build_seconds == pytest.approx(oracle.derive_seconds + oracle.lambdify_seconds)
    assert oracle.derive_seconds > 0 and oracle.lambdify_seconds > 0
    assert len(oracle.alpha[0]) == 1 and len(oracle.alpha_dot[1]) == 1

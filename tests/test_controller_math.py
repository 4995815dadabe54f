"""The controller's mathematics (paper sections III-IV) checked four independent ways:

1. every alpha-jet entry alpha_q^(p) equals the numerical time derivative of alpha_q^(p-1)
   along a simulated closed-loop trajectory (Richardson central differences of dense output);
2. the two alpha-dot methods ("taylor", "forward") agree at random states inside the funnel;
3. the controller equals the independent SymPy derivation (tests/oracle_sympy.py);
4. the closed-loop error equations of the proof (Phase I) hold along a trajectory with the
   true theta in the plant;
5. deliberately wrong versions of those equations are rejected (the tolerances bite).

Tolerances: tests/conftest.py. Closed loop: tests/closed_loop.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from closed_loop import (
    ClosedLoop,
    inside_funnel_state,
    relative_error,
    richardson_derivative,
    stencil,
)

from codegen.backstepping import build_agent
from codegen.scenario import Scenario

KINDS = ("tree", "cycle", "undirected")
FUNCTIONS = ("sqrt", "tan")

# ---------------------------------------------------------------------- case tables
# (method, agents, order n, dim d, kind, function, regressor). Taylor: every n in 2..5 with all
# three graph kinds and all three d; every kind with both functions. Forward: n <= 4, every
# kind and function at least once. The cases are shared by tests 1, 4 and 5 (one integration
# per case per session).
TRAJECTORY_CASES = [
    ("taylor", 4, 2, 1, "tree", "sqrt", "friction"),
    ("taylor", 4, 2, 2, "cycle", "tan", "friction"),
    ("taylor", 4, 2, 3, "undirected", "sqrt", "friction"),
    ("taylor", 3, 3, 2, "tree", "tan", "friction"),
    ("taylor", 4, 3, 3, "cycle", "sqrt", "friction"),
    ("taylor", 4, 3, 1, "undirected", "tan", "none"),
    ("taylor", 3, 4, 3, "tree", "sqrt", "friction"),
    ("taylor", 3, 4, 1, "cycle", "tan", "friction"),
    ("taylor", 3, 4, 2, "undirected", "sqrt", "friction"),
    ("taylor", 3, 5, 1, "tree", "tan", "friction"),
    ("taylor", 3, 5, 2, "cycle", "sqrt", "friction"),
    ("taylor", 3, 5, 3, "undirected", "tan", "friction"),
    ("forward", 3, 2, 3, "tree", "tan", "friction"),
    ("forward", 3, 3, 2, "cycle", "tan", "friction"),
    ("forward", 3, 3, 1, "undirected", "sqrt", "friction"),
    ("forward", 3, 4, 2, "tree", "sqrt", "friction"),
    ("forward", 3, 4, 1, "undirected", "tan", "friction"),
    ("forward", 3, 4, 3, "cycle", "sqrt", "friction"),
]


def _case_id(case: tuple) -> str:
    method, agents, n, d, kind, function, regressor = case
    return f"{method}-N{agents}-n{n}-d{d}-{kind}-{function}-{regressor}"


def _method_cases() -> list[tuple[int, int, str, str, str]]:
    """(n, d, kind, function, regressor) for taylor-vs-forward: the full product of d, kind and
    function at n = 2 (cheap), then for every n in 3..6 all three kinds with d and the function
    rotating so that each n sees every d and each kind both functions."""
    cases = []
    for d in (1, 2, 3):
        for kind in KINDS:
            for function in FUNCTIONS:
                regressor = "none" if (d, function) == (1, "tan") else "friction"
                cases.append((2, d, kind, function, regressor))
    for n in range(3, 7):
        for idx, kind in enumerate(KINDS):
            d = 1 + (n + idx) % 3
            function = FUNCTIONS[(n + idx) % 2]
            cases.append((n, d, kind, function, "none" if (n, idx) == (4, 0) else "friction"))
    return cases


# (n, d, kind, function): n <= 3, N = 3, every kind with both functions.
ORACLE_CASES = [
    (2, 3, "tree", "sqrt"),
    (2, 2, "cycle", "tan"),
    (2, 3, "undirected", "sqrt"),
    (3, 1, "tree", "tan"),
    (3, 1, "cycle", "sqrt"),
    (3, 1, "undirected", "tan"),
]


# ---------------------------------------------------------------------- independent graph facts
def incidence(scn: Scenario) -> np.ndarray:
    """E (N x m) from the edge list: +1 at the tail i, -1 at the head j of edge [i, j]."""
    E = np.zeros((scn.agents, len(scn.edges)))
    for k, (i, j) in enumerate(scn.edges):
        E[i - 1, k], E[j - 1, k] = 1.0, -1.0
    return E


def alpha1_matrix(scn: Scenario, directed: bool | None = None) -> np.ndarray:
    """M of alpha_1 = -c_1 M W z_1: E_odot (eq. alpha1, directed) or E (eq. alpha1undirected)."""
    directed = scn.directed if directed is None else directed
    E = incidence(scn)
    return np.minimum(E, 0.0) if directed else E


def expected_edges(scn: Scenario, agent: int) -> tuple[int, ...]:
    """1-based edges agent i uses: incoming [j, i] (directed), every incident one (undirected)."""
    return tuple(k + 1 for k, (i, j) in enumerate(scn.edges)
                 if j == agent or (not scn.directed and i == agent))


def expected_neighbours(scn: Scenario, agent: int) -> tuple[int, ...]:
    others = {a for k in expected_edges(scn, agent) for a in scn.edges[k - 1] if a != agent}
    return tuple(sorted(others))


def friction_terms(scn: Scenario, x: np.ndarray) -> np.ndarray:
    """f (N, d) with phi_i = diag(f_i) (SPEC: phi_i = -diag(tanh(k1 v) - tanh(k2 v)),
    v = x_{i,2}); shape (N, 0) for the "none" regressor."""
    if scn.regressor == "none":
        return np.zeros((scn.agents, 0))
    k1, k2 = scn.parameters["k1"], scn.parameters["k2"]
    v = x[:, 1, :]
    return -(np.tanh(k1 * v) - np.tanh(k2 * v))


def friction_rounding_scale(scn: Scenario, inputs: tuple, z_n: np.ndarray) -> float:
    """max_a Gamma_a |z_n,a| (|tanh(k1 v_a)| + |tanh(k2 v_a)|): the size of the two terms whose
    difference the SPEC's friction formula takes. theta_hat_dot = Gamma phi z_n inherits
    rounding ~eps times this, not times |theta_hat_dot| (catastrophic cancellation once
    k1 |v| >~ 5; see test_friction_regressor_is_accurate_at_large_velocity)."""
    if scn.regressor == "none":
        return 0.0
    k1, k2 = scn.parameters["k1"], scn.parameters["k2"]
    v = np.asarray(inputs[1]).reshape(scn.order, scn.dim)[1]
    terms = np.abs(np.tanh(k1 * v)) + np.abs(np.tanh(k2 * v))
    return float(np.max(np.asarray(scn.adaptation) * np.abs(z_n) * terms))


def agent_scale(values: list[np.ndarray], floor: float) -> list[float]:
    """Per-agent norm scale max(||v_i||, floor * max_j ||v_j||) (conftest.SCALE_FLOOR)."""
    norms = [float(np.max(np.abs(v), initial=0.0)) for v in values]
    top = max(norms, default=0.0)
    return [max(nrm, floor * top) for nrm in norms]


def scaled_error(actual: np.ndarray, expected: np.ndarray, scale: float) -> float:
    diff = float(np.max(np.abs(np.asarray(actual) - np.asarray(expected)), initial=0.0))
    if diff == 0.0:
        return 0.0
    return diff / scale if scale > 0 else float("inf")


def oracle_edges(oracle_module: Any, scn: Scenario, agent: int) -> list[Any]:
    return [oracle_module.OracleEdge(
        k, *scn.edges[k - 1], tuple(scn.offsets[k - 1]), p.function, p.delta_lower,
        p.delta_upper, p.beta0, p.beta_inf, p.decay)
        for k in expected_edges(scn, agent) for p in (scn.performance[k - 1],)]


def build_oracle(oracle_module: Any, scn: Scenario, agent: int, gains=None) -> Any:
    params = scn.parameters
    return oracle_module.oracle_agent(
        agent, expected_neighbours(scn, agent), oracle_edges(oracle_module, scn, agent),
        order=scn.order, dim=scn.dim, directed=scn.directed,
        gains=scn.gains if gains is None else gains, regressor=scn.regressor,
        k1=params.get("k1", 10.0), k2=params.get("k2", 100.0), adaptation=scn.adaptation)


# ---------------------------------------------------------------------- along-trajectory sampling
class Samples:
    """Signals at t0 and on the Richardson stencil t0 +- h/2^l along the dense output."""

    def __init__(self, loop: ClosedLoop, sol: Any, t0: float, h: float, levels: int) -> None:
        self.loop, self.t0, self.h, self.levels = loop, t0, h, levels
        times = stencil(t0, h, levels).ravel()  # order (l, +/-)
        self.ys = sol.sol(times)  # ny x 2L
        vectors = loop.signal_vector(times, self.ys)
        self.stencil = [loop.split(vectors[:, c]) for c in range(vectors.shape[1])]
        self.y0 = sol.sol(t0)
        self.center = loop.signals_at(t0, self.y0)

    def _richardson(self, values: list[Any]) -> np.ndarray:
        values = np.array(values, dtype=float)
        return richardson_derivative(values.reshape(self.levels, 2, *values.shape[1:]),
                                     self.h)[0]

    def derivative(self, getter) -> np.ndarray:
        """Richardson d/dt at t0 of getter(signals) (signals: the per-agent list)."""
        return self._richardson([getter(s) for s in self.stencil])

    def state_derivative(self) -> np.ndarray:
        """Richardson d/dt of the state y itself."""
        return self._richardson(list(self.ys.T))

    def explicit_time_derivative(self, getter) -> np.ndarray:
        """Richardson d/dt at t0 of getter(signals(t, y(t0))) with the state frozen: the partial
        derivative with respect to explicit time (through beta)."""
        times = stencil(self.t0, self.h, self.levels).ravel()
        frozen = np.repeat(self.y0[:, None], times.size, axis=1)
        vectors = self.loop.signal_vector(times, frozen)
        return self._richardson([getter(self.loop.split(vectors[:, c]))
                                 for c in range(times.size)])


def _keep_worst(worst: dict[str, tuple[float, str]], key: str, err: float, where: str) -> None:
    if key not in worst or err > worst[key][0]:
        worst[key] = (err, where)


def alpha_dot_errors(loop: ClosedLoop, sol: Any, tol: Any, mutate: str | None = None
                     ) -> dict[str, tuple[float, str]]:
    """Worst relative error of alpha_q^(p) (jet, at t0) vs d/dt alpha_q^(p-1) (Richardson along
    the trajectory), per jet entry "alpha_q^(p)", over agents and CHECK_TIMES.

    mutate = "no_explicit_t": alpha_1' with its explicit time derivative (through beta')
    removed, i.e. the derivative along the chains only (a plausible implementation slip).
    """
    n, N = loop.n, loop.N
    worst: dict[str, tuple[float, str]] = {}
    for t0 in tol.check_times:
        smp = Samples(loop, sol, t0, tol.fd_step, tol.fd_levels)
        for q in range(1, n):
            for p in range(1, n - q + 1):
                fds = [smp.derivative(lambda s, i=i, q=q, p=p: s[i].alpha[q - 1][p - 1])
                       for i in range(N)]
                refs = [smp.center[i].alpha[q - 1][p] for i in range(N)]
                if mutate == "no_explicit_t" and (q, p) == (1, 1):
                    refs = [refs[i] - smp.explicit_time_derivative(
                        lambda s, i=i: s[i].alpha[0][0]) for i in range(N)]
                scales = agent_scale(refs, tol.scale_floor)
                for i in range(N):
                    _keep_worst(worst, f"alpha_{q}^({p})",
                                scaled_error(fds[i], refs[i], scales[i]),
                                f"agent {i + 1}, t = {t0}")
    return worst


def error_equation_errors(loop: ClosedLoop, sol: Any, tol: Any, mutate: str | None = None
                          ) -> dict[str, tuple[float, str]]:
    """Worst relative residuals of the proof's closed-loop equations along the trajectory.

    Families (left sides by Richardson differences, right sides at the same time):
    "dS" s_k' = W_k (x_{i,2} - x_{j,2}) + D_k (eq. dS, edge k = [i, j]);
    "z1" z_1' = W E^T (z_2 - c_1 M W z_1) + D, M = E_odot (directed) or E (undirected);
    "z2" z_2' = z_3 - c_2 z_2 (n >= 3);
    "zq" z_q' = z_{q+1} - c_q z_q - z_{q-1} (3 <= q <= n-1);
    "zn" z_n' = -c_n z_n - z_{n-1} + phi^T (theta - theta_hat) (no z_{n-1} term at n = 2);
    "theta_hat" theta_hat' = Gamma phi z_n.

    mutate: "c1", "c2", "cn" (that gain times 1.01 in its equation); "theta" (theta~ := 0,
    i.e. the plant's phi^T theta ignored); "no_zq_minus_1" (z_q' = z_{q+1} - c_q z_q for all
    2 <= q <= n-1, as displayed in the paper's Phase I); "E_odot" (M = E_odot also for an
    undirected graph, as displayed in the paper's Phase I).
    """
    scn = loop.scn
    n, N = loop.n, loop.N
    c = np.array(scn.gains)
    factor = {key: 1.01 if mutate == key else 1.0 for key in ("c1", "c2", "cn")}
    E = incidence(scn)
    M = alpha1_matrix(scn, directed=True if mutate == "E_odot" else None)
    theta = np.asarray(scn.theta, dtype=float).reshape(N, loop.nu)
    gamma = np.asarray(scn.adaptation, dtype=float)
    m = len(scn.edges)
    reporter: dict[int, tuple[int, int]] = {}  # edge (0-based) -> (agent index, row)
    for i, ctrl in enumerate(loop.controllers):
        for row, k in enumerate(ctrl.edges):
            reporter.setdefault(k - 1, (i, row))
    assert sorted(reporter) == list(range(m)), "some edge is used by no agent"

    def edge_signal(signals: list[Any], name: str) -> np.ndarray:  # m x d
        return np.array([getattr(signals[i], name)[row]
                         for i, row in (reporter[k] for k in range(m))])

    worst: dict[str, tuple[float, str]] = {}
    for t0 in tol.check_times:
        smp = Samples(loop, sol, t0, tol.fd_step, tol.fd_levels)

        def record(key: str, lhs: np.ndarray, rhs: np.ndarray, what: str,
                   t0: float = t0) -> None:
            scales = agent_scale(list(lhs), tol.scale_floor)
            for idx in range(len(lhs)):
                _keep_worst(worst, key, scaled_error(rhs[idx], lhs[idx], scales[idx]),
                            f"{what} {idx + 1}, t = {t0}")

        sig = smp.center
        x, theta_hat = loop.unpack(smp.y0)
        S, W, D = (edge_signal(sig, name) for name in ("s", "W", "D"))
        Z = np.array([s.z for s in sig])  # N x (n-1) x d: rows z_2..z_n
        dS = smp.derivative(lambda s: edge_signal(s, "s"))  # m x d
        dZ = smp.derivative(lambda s: np.array([a.z for a in s]))  # N x (n-1) x d
        dtheta_hat = loop.unpack(smp.state_derivative())[1]  # N x nu
        record("dS", dS, W * (E.T @ x[:, 1, :]) + D, "edge")
        record("z1", dS, W * (E.T @ (Z[:, 0] - factor["c1"] * c[0] * (M @ (W * S)))) + D,
               "edge")
        for q in range(2, n):
            rhs = Z[:, q - 1] - c[q - 1] * (factor["c2"] if q == 2 else 1.0) * Z[:, q - 2]
            if q >= 3 and mutate != "no_zq_minus_1":
                rhs = rhs - Z[:, q - 3]
            record("z2" if q == 2 else "zq", dZ[:, q - 2], rhs, f"(q = {q}) agent")
        f = friction_terms(scn, x)  # phi_i = diag(f_i)
        rhs = -factor["cn"] * c[n - 1] * Z[:, n - 2]
        if n >= 3:
            rhs = rhs - Z[:, n - 3]
        if loop.nu:
            rhs = rhs + f * ((theta_hat if mutate == "theta" else theta) - theta_hat)
            record("theta_hat", dtheta_hat, gamma * f * Z[:, n - 2], "agent")
        record("zn", dZ[:, n - 2], rhs, "agent")
    return worst


# ---------------------------------------------------------------- 1. alpha-dot along a trajectory
@pytest.mark.parametrize("case", TRAJECTORY_CASES, ids=_case_id)
def test_alpha_jet_matches_trajectory_derivative(case, simulated, tol, record_worst):
    loop, sol = simulated(*case)
    worst = alpha_dot_errors(loop, sol, tol)
    assert len(worst) == loop.n * (loop.n - 1) // 2  # every jet entry of order >= 1
    for key, (err, where) in worst.items():
        record_worst(f"1 alpha-dot along trajectory ({case[0]})", err, f"{_case_id(case)} {key}")
        assert err <= tol.alpha_dot, f"{key}: relative error {err:.3e} at {where}"


# ---------------------------------------------------------------------- 2. taylor vs forward
def _outputs(ctrl: Any, inputs: tuple) -> tuple[np.ndarray, float, np.ndarray]:
    """([u; theta_hat_dot], margin, [alpha_jet; z]) of one controller at one input."""
    u, theta_hat_dot, margin = (np.asarray(v, dtype=float).ravel()
                                for v in ctrl.function(*inputs))
    jet, z = (np.asarray(v, dtype=float).ravel() for v in ctrl.internals(*inputs)[:2])
    return np.concatenate([u, theta_hat_dot]), float(margin[0]), np.concatenate([jet, z])


@pytest.mark.parametrize("n, d, kind, function, regressor", _method_cases(),
                         ids=lambda v: str(v))
def test_taylor_matches_forward(n, d, kind, function, regressor, scenario_of, tol,
                                record_worst):
    scn = scenario_of(3, n, d, kind, function, regressor)
    rng = np.random.default_rng(n * 100 + d * 10 + KINDS.index(kind))
    draws = []
    for _ in range(3):
        t = float(rng.uniform(0.0, 2.0))
        draws.append((t, *inside_funnel_state(scn, rng, t)))
    for agent in range(1, scn.agents + 1):
        taylor, forward = build_agent(scn, agent, "taylor"), build_agent(scn, agent, "forward")
        for t, x, theta_hat in draws:
            inputs = ClosedLoop.inputs_for(taylor.neighbours, t, x, theta_hat, agent)
            out_t, margin_t, sig_t = _outputs(taylor, inputs)
            out_f, margin_f, sig_f = _outputs(forward, inputs)
            assert margin_t == margin_f  # same code path in both methods
            assert np.isinf(margin_t) == (not taylor.edges)
            if np.isfinite(margin_t):
                assert margin_t > 0  # the draw is inside the funnel
                out_t, out_f = np.append(out_t, margin_t), np.append(out_f, margin_f)
            where = f"n={n} d={d} {kind} {function} agent {agent} t={t:.3f}"
            err = relative_error(out_t, out_f)
            err_jet = relative_error(sig_t, sig_f)
            record_worst("2 taylor vs forward (u, theta_hat_dot, margin)", err, where)
            record_worst("2 taylor vs forward (alpha jets, z)", err_jet, where)
            assert err <= tol.methods, f"outputs {err:.3e} at {where}"
            assert err_jet <= tol.methods, f"jets {err_jet:.3e} at {where}"


# ---------------------------------------------------------------------- 3. SymPy oracle
@pytest.fixture(scope="module")
def oracle_module() -> Any:
    return pytest.importorskip("oracle_sympy")


@pytest.mark.parametrize("n, d, kind, function", ORACLE_CASES, ids=lambda v: str(v))
def test_controller_matches_sympy_oracle(n, d, kind, function, oracle_module, scenario_of,
                                         tol, record_worst):
    scn = scenario_of(3, n, d, kind, function, "friction")
    rng = np.random.default_rng(7 + n * 10 + d)
    # alpha_q and alpha_q' sit at rows sum_{r<q} (n-r+1) and +1 of alpha_jet
    first = np.cumsum([0] + [n - q + 1 for q in range(1, n - 1)])
    for agent in range(1, scn.agents + 1):
        ctrl = build_agent(scn, agent, "taylor")
        oracle = build_oracle(oracle_module, scn, agent)
        for _ in range(3):
            t = float(rng.uniform(0.0, 2.0))
            x, theta_hat = inside_funnel_state(scn, rng, t)
            inputs = ClosedLoop.inputs_for(ctrl.neighbours, t, x, theta_hat, agent)
            u, theta_hat_dot, margin = (np.asarray(v, dtype=float).ravel()
                                        for v in ctrl.function(*inputs))
            jet, z = (np.asarray(v, dtype=float).reshape(-1, d)
                      for v in ctrl.internals(*inputs)[:2])
            ref = oracle.evaluate(*inputs)
            errors = {
                "u": relative_error(u, ref.u),
                "theta_hat_dot": scaled_error(theta_hat_dot, ref.theta_hat_dot, max(
                    float(np.max(np.abs(ref.theta_hat_dot), initial=0.0)),
                    friction_rounding_scale(scn, inputs, ref.z[:, -1]))),
                "margin": 0.0 if margin[0] == ref.margin else relative_error(margin,
                                                                             [ref.margin]),
                "alpha": relative_error(jet[first].T, ref.alpha),
                "alpha_dot": relative_error(jet[first + 1].T, ref.alpha_dot),
                "z": relative_error(z.T, ref.z),
            }
            where = f"n={n} d={d} {kind} {function} agent {agent} t={t:.3f}"
            for key, err in errors.items():
                record_worst(f"3 oracle {key}", err, where)
                assert err <= tol.oracle, f"{key}: {err:.3e} at {where}"


# ---------------------------------------------------------------------- 4. error equations
@pytest.mark.parametrize("case", TRAJECTORY_CASES, ids=_case_id)
def test_closed_loop_error_equations(case, simulated, tol, record_worst):
    loop, sol = simulated(*case)
    scn = loop.scn
    # the edges and neighbours each agent uses (SPEC section 2), from the edge list
    for i, ctrl in enumerate(loop.controllers, start=1):
        assert ctrl.edges == expected_edges(scn, i)
        assert ctrl.neighbours == expected_neighbours(scn, i)
    for t0 in tol.check_times:
        y = sol.sol(t0)
        sig = loop.signals_at(t0, y)
        f = friction_terms(scn, loop.unpack(y)[0])
        for i in range(loop.N):
            # the closed loop's phi (codegen.regressors) is the SPEC's friction regressor
            expected_phi = np.diag(f[i]) if loop.nu else np.zeros((0, loop.d))
            np.testing.assert_allclose(sig[i].phi, expected_phi, rtol=tol.shared_edge, atol=0)
            assert sig[i].margin > 0  # the trajectory stays strictly inside the funnel
        # every agent using an edge reports the same s, zeta, W, D (undirected: both ends)
        for k in range(len(scn.edges)):
            rows = [(i, ctrl.edges.index(k + 1)) for i, ctrl in enumerate(loop.controllers)
                    if k + 1 in ctrl.edges]
            assert len(rows) == (1 if scn.directed else 2)
            for name in ("s", "zeta", "W", "D"):
                values = [getattr(sig[i], name)[row] for i, row in rows]
                for v in values[1:]:
                    record_worst("4 shared undirected edge s/zeta/W/D",
                                 relative_error(v, values[0]), _case_id(case))
                    np.testing.assert_allclose(v, values[0], rtol=tol.shared_edge, atol=0,
                                               err_msg=f"edge {k + 1} {name}")
    worst = error_equation_errors(loop, sol, tol)
    expected = {"dS", "z1", "zn"} | ({"z2"} if loop.n >= 3 else set()) \
        | ({"zq"} if loop.n >= 4 else set()) | ({"theta_hat"} if loop.nu else set())
    assert set(worst) == expected
    for key, (err, where) in worst.items():
        record_worst(f"4 error equation {key}", err, f"{_case_id(case)} {where}")
        assert err <= tol.error_equation, f"{key}: relative residual {err:.3e} at {where}"


# ---------------------------------------------------------------------- 5. the tests can fail
MUTANT_CASES = [  # (case, mutation, the equation family that must fail)
    (TRAJECTORY_CASES[1], "c1", "z1"),  # n = 2 cycle
    (TRAJECTORY_CASES[4], "c2", "z2"),  # n = 3 cycle
    (TRAJECTORY_CASES[6], "cn", "zn"),  # n = 4 tree
    (TRAJECTORY_CASES[3], "theta", "zn"),  # n = 3 tree: the true theta matters
    (TRAJECTORY_CASES[8], "no_zq_minus_1", "zq"),  # n = 4 undirected: paper's Phase I display
    (TRAJECTORY_CASES[2], "E_odot", "z1"),  # n = 2 undirected with the directed alpha_1 matrix
]


@pytest.mark.parametrize("case, mutation, family", MUTANT_CASES,
                         ids=[f"{m}-{_case_id(c)}" for c, m, _ in MUTANT_CASES])
def test_wrong_error_equation_is_detected(case, mutation, family, simulated, tol,
                                          record_worst):
    loop, sol = simulated(*case)
    err = error_equation_errors(loop, sol, tol, mutate=mutation)[family][0]
    record_worst(f"5 mutant residual ({mutation})", err, _case_id(case))
    assert err >= tol.mutant_factor * tol.error_equation, \
        f"mutation {mutation!r} not detected in {family}: residual {err:.3e}"


@pytest.mark.parametrize("case", [TRAJECTORY_CASES[3], TRAJECTORY_CASES[13]], ids=_case_id)
def test_alpha_dot_without_explicit_time_term_is_detected(case, simulated, tol, record_worst):
    loop, sol = simulated(*case)
    worst = alpha_dot_errors(loop, sol, tol, mutate="no_explicit_t")
    record_worst("5 mutant residual (no explicit d/dt)", worst["alpha_1^(1)"][0], _case_id(case))
    assert worst["alpha_1^(1)"][0] >= tol.mutant_factor * tol.alpha_dot
    assert all(err <= tol.alpha_dot for key, (err, _) in worst.items() if key != "alpha_1^(1)")


def test_alpha_dot_tolerance_detects_a_small_jet_error(simulated, tol, record_worst):
    """A jet entry off by a relative MUTANT_FACTOR * ALPHA_DOT_RTOL (1e-4) is seen as such:
    the differencing resolves relative errors far below ALPHA_DOT_RTOL."""
    loop, sol = simulated(*TRAJECTORY_CASES[9])  # n = 5
    smp = Samples(loop, sol, tol.check_times[1], tol.fd_step, tol.fd_levels)
    i = max(range(loop.N), key=lambda a: float(np.max(np.abs(smp.center[a].alpha[0][1]))))
    for q in range(1, loop.n):
        fd = smp.derivative(lambda s, q=q: s[i].alpha[q - 1][0])
        ref = smp.center[i].alpha[q - 1][1]
        assert relative_error(fd, ref) <= tol.alpha_dot
        bump = tol.mutant_factor * tol.alpha_dot
        err = relative_error(fd, ref * (1 + bump))
        record_worst("5 mutant residual (jet x (1 + 1e-4))", err, f"alpha_{q}'")
        assert err >= 0.5 * bump


def test_methods_tolerance_detects_a_tiny_gain_change(scenario_of, tol, record_worst):
    """taylor vs forward at METHODS_RTOL is not vacuous: a relative 1e-8 change of the gains
    (forward built from the bent scenario) is caught."""
    scn = scenario_of(3, 4, 2, "undirected", "sqrt", "friction")
    bent = scenario_of(3, 4, 2, "undirected", "sqrt", "friction", gains_scale=1 + 1e-8)
    assert scn.gains != bent.gains
    x, theta_hat = inside_funnel_state(scn, np.random.default_rng(3), 0.4)
    a, b = build_agent(scn, 1, "taylor"), build_agent(bent, 1, "forward")
    inputs = ClosedLoop.inputs_for(a.neighbours, 0.4, x, theta_hat, 1)
    err = relative_error(_outputs(a, inputs)[0], _outputs(b, inputs)[0])
    record_worst("5 mutant residual (gains x (1 + 1e-8), methods)", err, "agent 1")
    assert err >= tol.mutant_factor * tol.methods


def test_oracle_tolerance_detects_a_tiny_gain_change(oracle_module, scenario_of, tol,
                                                     record_worst):
    """The oracle comparison at ORACLE_RTOL catches a relative 1e-6 change of c_1."""
    scn = scenario_of(3, 2, 2, "cycle", "tan", "friction")
    agent = 1
    ctrl = build_agent(scn, agent, "taylor")
    oracle = build_oracle(oracle_module, scn, agent,
                          gains=(scn.gains[0] * (1 + 1e-6), *scn.gains[1:]))
    x, theta_hat = inside_funnel_state(scn, np.random.default_rng(5), 0.3)
    inputs = ClosedLoop.inputs_for(ctrl.neighbours, 0.3, x, theta_hat, agent)
    u = np.asarray(ctrl.function(*inputs)[0], dtype=float).ravel()
    err = relative_error(u, oracle(*inputs)[0])
    record_worst("5 mutant residual (c1 x (1 + 1e-6), oracle)", err, "agent 1")
    assert err >= tol.mutant_factor * tol.oracle


def test_friction_regressor_is_accurate_at_large_velocity():
    """phi = -diag(tanh(k1 v) - tanh(k2 v)) is well conditioned in v (condition ~2 k1 |v|), so a
    double evaluation should be accurate to ~1e-14 relative; mpmath is the reference."""
    import casadi as ca
    import mpmath

    from codegen.regressors import phi

    state = ca.SX.sym("x", 2, 3)
    fn = ca.Function("phi", [state], [phi("friction", state, {"k1": 10.0, "k2": 100.0})])
    v = np.array([0.3, 1.0, 1.5])
    got = np.diag(np.asarray(fn(np.vstack([np.zeros(3), v]))))
    with mpmath.workdps(50):
        exact = np.array([float(mpmath.tanh(100 * mpmath.mpf(a)) - mpmath.tanh(10 * mpmath.mpf(a)))
                          for a in v])
    assert np.max(np.abs(got - exact) / np.abs(exact)) <= 1e-12

"""A closed-loop simulator for the controller-math tests (not the product's harness).

Every agent's controller is the symbolic CasADi Function of :func:`codegen.backstepping.
build_agent` (or of another design's ``build_all``, e.g. :func:`codegen.consensus.build_all`);
they are called on SX symbols, so the whole multi-agent closed loop

    x_{i,q}' = x_{i,q+1} (q < n),   x_{i,n}' = u_i + phi_i(xbar_i)^T theta_i,
    theta_hat_i' = theta_hat_dot_i

(true theta_i from the scenario, phi_i from :mod:`codegen.regressors`) becomes ONE flat CasADi
Function ``rhs(t, y) -> ydot``, integrated with scipy's DOP853 at tight tolerances with dense
output. A second flat Function, ``signals(t, y)``, evaluates every agent's internals (alpha jets,
z, s, zeta, W, D) plus u, theta_hat_dot and phi at one closed-loop state, so that the tests can
read the design's signals along the dense-output trajectory.

State layout: y = [x_1 (n d), ..., x_N (n d), theta_hat_1 (nu), ..., theta_hat_N (nu)], each
x_i order-major like the controller's input x: [x_{i,1} (d); x_{i,2} (d); ...; x_{i,n} (d)].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from codegen import backstepping
from codegen.backstepping import AgentController
from codegen.scenario import Scenario

#: integration tolerances of :meth:`ClosedLoop.simulate` (DOP853): near the double-precision
#: floor, so dense-output errors (~1e-12 relative) are negligible next to the differencing errors
RTOL = 1e-13
ATOL = 1e-13


@dataclass(frozen=True)
class AgentSignals:
    """One agent's design signals at one time (numpy arrays, shapes noted)."""

    alpha: list[np.ndarray]  # alpha[q-1] (n-q+1, d): rows alpha_q, alpha_q', ..., alpha_q^(n-q)
    z: np.ndarray  # (n-1, d): rows z_2..z_n
    s: np.ndarray  # (m_i, d): per used edge, ascending edge number
    zeta: np.ndarray  # (m_i, d)
    W: np.ndarray  # (m_i, d)
    D: np.ndarray  # (m_i, d)
    u: np.ndarray  # (d,)
    theta_hat_dot: np.ndarray  # (nu,)
    margin: float
    phi: np.ndarray  # (nu, d)


class ClosedLoop:
    """The scenario's N agents in closed loop with their CasADi controllers, built by
    ``build_all(scn, method)`` (default: the paper's edge controller). :meth:`split` reads the
    edge controller's internals; :meth:`named` reads any design's by name."""

    def __init__(self, scn: Scenario, method: str = "taylor",
                 build_all: Callable[[Scenario, str], tuple[AgentController, ...]]
                 = backstepping.build_all) -> None:
        self.scn = scn
        self.method = method
        n, d, nu, N = scn.order, scn.dim, scn.nu, scn.agents
        self.n, self.d, self.nu, self.N = n, d, nu, N
        self.controllers: tuple[AgentController, ...] = tuple(build_all(scn, method))
        self.ny = N * n * d + N * nu

        t = ca.SX.sym("t")
        y = ca.SX.sym("y", self.ny)
        xs = [y[i * n * d:(i + 1) * n * d] for i in range(N)]
        hats = [y[N * n * d + i * nu:N * n * d + (i + 1) * nu] for i in range(N)]

        xdot, hatdot, signals = [], [], []
        self.layout: list[dict[str, slice]] = []
        offset = 0
        for i, ctrl in enumerate(self.controllers):
            x_nbr = ca.vertcat(*[xs[j - 1] for j in ctrl.neighbours]) if ctrl.neighbours \
                else ca.SX(0, 1)
            args = [t, xs[i], x_nbr, hats[i]]
            u, theta_hat_dot, margin = ctrl.function(*args)
            internals = ctrl.internals(*args)
            state = ca.reshape(xs[i], d, n).T  # rows x_{i,1}..x_{i,n}
            regressor = scn.phi(state)  # nu x d
            theta = ca.DM(list(scn.theta[i])) if nu else ca.DM(0, 1)
            accel = u + ca.mtimes(regressor.T, theta) if nu else u
            xdot.append(ca.vertcat(xs[i][d:], accel))
            hatdot.append(theta_hat_dot)
            parts = dict(zip(ctrl.internals.name_out(), internals, strict=True))
            parts |= {"u": u, "theta_hat_dot": theta_hat_dot, "margin": margin,
                      "phi": ca.vec(regressor)}
            layout = {}
            for key, value in parts.items():
                layout[key] = slice(offset, offset + value.numel())
                offset += value.numel()
                signals.append(ca.vec(value))
            self.layout.append(layout)
        ydot = ca.vertcat(*xdot, *hatdot)
        self.rhs = ca.Function("closed_loop_rhs", [t, y], [ydot])
        self.signals = ca.Function("closed_loop_signals", [t, y], [ca.vertcat(*signals)])
        self.n_signals = offset

    # ------------------------------------------------------------------ states
    def initial(self) -> np.ndarray:
        """y(0) from the scenario's initial state and initial theta_hat."""
        x0 = self.scn.initial_state()  # (N, n, d)
        hats = np.asarray(self.scn.initial_theta_hat, dtype=float).reshape(self.N, self.nu)
        return np.concatenate([x0.reshape(-1), hats.reshape(-1)])

    def pack(self, x: np.ndarray, theta_hat: np.ndarray) -> np.ndarray:
        """y from x (N, n, d) and theta_hat (N, nu)."""
        return np.concatenate([np.asarray(x, float).reshape(-1),
                               np.asarray(theta_hat, float).reshape(-1)])

    def unpack(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x (N, n, d), theta_hat (N, nu)) from y (ny,)."""
        y = np.asarray(y, dtype=float)
        cut = self.N * self.n * self.d
        return y[:cut].reshape(self.N, self.n, self.d), y[cut:].reshape(self.N, self.nu)

    def agent_inputs(self, t: float, y: np.ndarray, agent: int) -> tuple[Any, ...]:
        """Agent ``agent`` (1-based)'s controller inputs (t, x, x_nbr, theta_hat) at y."""
        x, hats = self.unpack(y)
        return self.inputs_for(self.controllers[agent - 1].neighbours, t, x, hats, agent)

    @staticmethod
    def inputs_for(neighbours: tuple[int, ...], t: float, x: np.ndarray,
                   theta_hat: np.ndarray, agent: int) -> tuple[Any, ...]:
        """(t, x_i, x_nbr, theta_hat_i) of agent ``agent`` (1-based) from the network state
        x (N, n, d) and theta_hat (N, nu); x_nbr stacks ``neighbours`` in the given order."""
        x = np.asarray(x, dtype=float)
        x_nbr = np.concatenate([x[j - 1].reshape(-1) for j in neighbours]) \
            if neighbours else np.zeros(0)
        return (float(t), x[agent - 1].reshape(-1), x_nbr,
                np.asarray(theta_hat, dtype=float)[agent - 1])

    # ------------------------------------------------------------------ simulation
    def ydot(self, t: float, y: np.ndarray) -> np.ndarray:
        return np.asarray(self.rhs(t, y)).ravel()

    def simulate(self, duration: float, y0: np.ndarray | None = None, rtol: float = RTOL,
                 atol: float = ATOL) -> Any:
        """scipy ``solve_ivp`` (DOP853, dense output) over [0, duration]; raises on failure."""
        y0 = self.initial() if y0 is None else np.asarray(y0, dtype=float)
        sol = solve_ivp(self.ydot, (0.0, duration), y0, method="DOP853", rtol=rtol, atol=atol,
                        dense_output=True)
        if not sol.success:
            raise RuntimeError(f"closed-loop integration failed: {sol.message}")
        return sol

    # ------------------------------------------------------------------ signals
    def signal_vector(self, times: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """All agents' signals at K (t, y) pairs: times (K,), ys (ny, K) -> (n_signals, K)."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        ys = np.asarray(ys, dtype=float).reshape(self.ny, times.size)
        return np.asarray(self.signals.map(times.size)(times[None, :], ys))

    def split(self, vector: np.ndarray) -> list[AgentSignals]:
        """Per-agent :class:`AgentSignals` from one column of :meth:`signal_vector`."""
        n, d = self.n, self.d
        out = []
        for layout in self.layout:
            def get(key: str, layout: dict[str, slice] = layout) -> np.ndarray:
                return np.asarray(vector[layout[key]], dtype=float)

            flat = get("alpha_jet").reshape(-1, d)
            alpha, row = [], 0
            for q in range(1, n):
                alpha.append(flat[row:row + n - q + 1])
                row += n - q + 1
            out.append(AgentSignals(
                alpha=alpha, z=get("z").reshape(n - 1, d),
                s=get("s").reshape(-1, d), zeta=get("zeta").reshape(-1, d),
                W=get("W").reshape(-1, d), D=get("D").reshape(-1, d),
                u=get("u"), theta_hat_dot=get("theta_hat_dot"), margin=float(get("margin")[0]),
                phi=get("phi").reshape(d, self.nu).T))  # ca.vec is column-major
        return out

    def named(self, signals: np.ndarray, agent: int, key: str) -> np.ndarray:
        """Rows of signal ``key`` (an internal's name, or u, theta_hat_dot, margin, phi) of
        agent ``agent`` (1-based) in a :meth:`signal_vector` result (n_signals, K)."""
        return np.asarray(signals)[self.layout[agent - 1][key]]

    def signals_at(self, t: float, y: np.ndarray) -> list[AgentSignals]:
        """Every agent's signals at one closed-loop state."""
        return self.split(self.signal_vector(np.array([t]), np.asarray(y)[:, None])[:, 0])


# ---------------------------------------------------------------------- numerical helpers
def richardson_derivative(values: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """d/dt at t0 from samples at t0 +- h/2^l, l = 0..L-1: Richardson-extrapolated central
    differences with Ridders' choice of the best table entry.

    ``values`` has shape (L, 2, ...): values[l, 0] at t0 + h/2^l, values[l, 1] at t0 - h/2^l.
    The central difference's error expands in even powers of the step, so the Neville table
    T[l][j] = T[l][j-1] + (T[l][j-1] - T[l-1][j-1]) / (4^j - 1) removes h^2, h^4, ... Each
    entry's error is estimated by its distance to the two entries it was built from; per
    element the entry with the smallest estimate is returned, with that estimate. Big steps
    win where the signal is smooth (rounding noise ~1/step stays small), small steps where a
    fast transient (e.g. tanh(k2 v) with v crossing 0) spoils the high-order terms.
    """
    values = np.asarray(values, dtype=float)
    levels = values.shape[0]
    table = [[(values[lev, 0] - values[lev, 1]) / (2 * h / 2**lev)] for lev in range(levels)]
    best = table[0][0]
    error = np.full_like(best, np.inf)
    for lev in range(1, levels):
        for j in range(1, lev + 1):
            prev, coarse = table[lev][j - 1], table[lev - 1][j - 1]
            entry = prev + (prev - coarse) / (4**j - 1)
            table[lev].append(entry)
            estimate = np.maximum(np.abs(entry - prev), np.abs(entry - coarse))
            better = estimate < error
            best, error = np.where(better, entry, best), np.where(better, estimate, error)
    return best, error


def stencil(t0: float, h: float, levels: int) -> np.ndarray:
    """The sample times of :func:`richardson_derivative`, shape (levels, 2)."""
    steps = h / 2.0 ** np.arange(levels)
    return np.stack([t0 + steps, t0 - steps], axis=1)


def formation_positions(scn: Scenario) -> np.ndarray:
    """Positions p (N, d) with p_i - p_j = e^d_k on every edge (least squares; exact for the
    admissible formations of the scenarios)."""
    E = scn.graph.incidence  # N x m
    p, *_ = np.linalg.lstsq(E.T, np.asarray(scn.offsets, dtype=float), rcond=None)
    return p


def zeta_ratio(scn: Scenario, positions: np.ndarray, t: float) -> float:
    """max over edges and axes of zeta/delta_upper and -zeta/delta_lower (numpy, eq. zeta)."""
    errors = scn.edge_errors(positions)  # m x d
    worst = 0.0
    for k, perf in enumerate(scn.performance):
        if perf.function == "sqrt":
            eta = errors[k] / np.sqrt(1 + errors[k] ** 2)
        else:
            eta = np.arctan(errors[k])
        beta = (perf.beta0 - perf.beta_inf) * np.exp(-perf.decay * t) + perf.beta_inf
        zeta = eta / beta
        worst = max(worst, float(np.max(zeta / perf.delta_upper)),
                    float(np.max(-zeta / perf.delta_lower)))
    return worst


def inside_funnel_state(scn: Scenario, rng: np.random.Generator, t: float,
                        ratio: float = 0.5, spread: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """A random network state (x (N, n, d), theta_hat (N, nu)) at time t whose every edge and
    axis has -ratio delta_lower <= zeta <= ratio delta_upper: the formation plus a random
    displacement scaled so that the worst edge sits at a random fraction in [0.3, 1] of
    ``ratio``; higher chain states are N(0, spread^2)."""
    N, n, d = scn.agents, scn.order, scn.dim
    base = formation_positions(scn)
    noise = rng.normal(size=(N, d))
    target = ratio * float(rng.uniform(0.3, 1.0))
    scale = 1.0
    for _ in range(60):  # secant-like rescaling; zeta is monotone and near-linear in the scale
        r = zeta_ratio(scn, base + scale * noise, t)
        if abs(r - target) < 1e-3 * target:
            break
        scale *= target / r
    while zeta_ratio(scn, base + scale * noise, t) > ratio:
        scale *= 0.9
    x = np.zeros((N, n, d))
    x[:, 0] = base + scale * noise
    x[:, 1:] = spread * rng.normal(size=(N, n - 1, d))
    theta_hat = rng.uniform(-0.5, 0.5, size=(N, scn.nu))
    return x, theta_hat


def relative_error(actual: np.ndarray, expected: np.ndarray, floor: float = 0.0) -> float:
    """Normwise (infinity norm) relative error ||actual - expected|| / max(||expected||, floor);
    0 when both are exactly zero."""
    actual = np.asarray(actual, dtype=float).ravel()
    expected = np.asarray(expected, dtype=float).ravel()
    diff = float(np.max(np.abs(actual - expected), initial=0.0))
    scale = max(float(np.max(np.abs(expected), initial=0.0)), floor)
    if diff == 0.0:
        return 0.0
    return diff / scale if scale > 0 else float("inf")

"""The steady-state certificate: the closed loop linearized at the converged formation.

Once beta(t) has reached beta_inf the closed loop is time-invariant, and its local behaviour at
the converged formation is decided by its linearization there (docs/rate-certificate.md):

* the operating point: every edge error e~_k = 0 (the formation reached; s(0) = 0 for every
  performance function, so it is an equilibrium), every higher derivative 0, theta_hat given
  (the run's final estimate, the true theta, ...), t so large that beta = beta_inf exactly;
* the Jacobians of every agent's controller (:mod:`codegen.backstepping`, built with the
  regressor's smooth formulation so that automatic derivatives are exact at v = 0) with respect
  to its own state, its neighbours' and its estimate, and of the plant's phi^T theta;
* sampled: the exact zero-order-hold discretization of each agent's linearized plant
  (``scipy.linalg.expm`` of the augmented matrix), the neighbours' ``delay`` by state
  augmentation, theta_hat by the firmware's forward Euler step; the one-sample map Phi and its
  noise input Gamma; continuous: the Jacobian of the closed loop's right-hand side;
* the modes no edge error sees (the largest Phi-invariant subspace inside the kernel of the
  edge-error map: the formation's common translation, estimates the regressor does not feed at
  the operating point) are excluded and named; the verdict is on the quotient, whose
  eigenvalues are those of Q^T Phi Q for an orthonormal complement Q of that subspace.

Noise: the stationary covariance of the seen part solves a discrete Lyapunov equation
(``scipy.linalg.solve_discrete_lyapunov``); the same Jacobians along a noise-free run propagate
the covariance sample by sample (an extended Kalman filter's prediction step).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.special
from threadpoolctl import ThreadpoolController

from codegen import export
from codegen.graph import SPARSE_POSITIONS
from codegen.scenario import Scenario

LOWEST_HZ = 10.0
HIGHEST_HZ = 100_000.0
GRID_POINTS = 21  # log-spaced rates scanned from the top before the bisection (ratio 1.58)
RATE_RTOL = 1e-4  # the bisection stops when the bracket's ratio is below 1 + this
SEEN_TOL = 1e-9  # singular values below this (relative to the map's norm) count as zero
HIDDEN_TOL = 1e-10  # a quotient eigenvector whose edge errors are below this is unseen too
COMMON_SHARE = 0.99  # ... and one whose states are this much the team moving together
PARTICIPATION = 0.1  # agents and edges named in a mode: at least this share of the largest
LIKELY = 0.01  # a per-sample exceedance probability from which leaving is "likely"
NOISE_SIGMAS = 5.0  # with noise, the steady-state rate keeps this final margin (in std)
EXP_ZERO = 800.0  # exp(-800) is 0 in double: beta(t) = beta_inf exactly at decay * t >= this
#: above this many states (the map's size: delay slots and estimates included) the dense path
#: (eig O(s^3) per rate: 8.5 s per certificate at N = 200, 1,200 states) gives way to the
#: block-circulant one for a ring of identical agents (:func:`ring_blocks`), and for any other
#: loop to ARPACK on the sparse map (:func:`sparse_verdict`; docs/rate-certificate.md)
DENSE_STATES = 1500
#: a loop above DENSE_STATES that the sparse path cannot decide (ARPACK not converging, its
#: searches disagreeing) gets the dense verdict up to this many states rather than "not
#: computed": a 300-agent ring's final estimate (1,800 states) took 15.6 s continuous and
#: 26.2 s at 1 kHz dense (measured beside a test run), one verdict, no rate search in a run
DENSE_FALLBACK_STATES = 2400
#: agents' linearized blocks count as identical when they differ by at most this relative to
#: the largest entry: the formation's positions (a least-squares solve) leave edge errors of
#: rounding size, which enter the Jacobians at ~1e-15 relative
STRUCTURE_RTOL = 1e-10
#: from this many agents on, the Jacobians are built once per agent structure
#: (codegen.kernels.structure) with the agent's numbers as an input p, instead of once per
#: agent (26 s at N = 1,000); below it per agent, as before (every preset)
SHARED_JACOBIANS = 100


#: a moving formation without a leader whose formulas of t have settled by this time (their
#: values at it and at twice it equal, every derivative up to order n exactly 0 in double: a
#: manoeuvre that ends, such as a tanh step) is time-invariant from there on: the certificate
#: linearizes at its final formation as for a fixed one (docs/moving-formations.md)
SETTLE_TIME = 1e4


def settles(scn: Scenario) -> bool:
    """Whether every formula of t (offsets, beta) is constant from SETTLE_TIME on (no leader:
    its edges are not in the certificate's edge map)."""
    if scn.leader_trajectory:
        return False
    from codegen import reference
    rows = list(scn.offset_terms) + [(p.beta_expr,) for p in scn.performance
                                     if p.beta_expr is not None]
    for row in rows:
        sig = reference.signal(row)
        at = sig.values(np.array([SETTLE_TIME, 2 * SETTLE_TIME]))
        if not np.array_equal(at[0], at[1]):
            return False
        for q in range(1, scn.order + 1):
            if np.any(sig.values(np.array([SETTLE_TIME, 2 * SETTLE_TIME]), q) != 0.0):
                return False
    return True


def steady_time(scn: Scenario) -> float:
    """A time at which every edge's beta(t) equals beta_inf in double precision (a settled
    moving formation: SETTLE_TIME, where its formulas are constant)."""
    if scn.moving:
        return SETTLE_TIME
    return EXP_ZERO / min(p.decay for p in scn.performance)


def formation_positions(scn: Scenario) -> np.ndarray:
    """Positions (N, d) at which every edge error e~_k = 0 (least squares on E^T p = e^d; the
    offsets are consistent, so the residual is rounding); a settled moving formation's at
    steady_time."""
    if scn.offset_terms:
        t = steady_time(scn)
        return np.array([sig.values(t) for sig in scn.desired_positions])
    offsets = np.asarray(scn.offsets, dtype=float)
    if scn.agents >= SPARSE_POSITIONS:
        return scn.graph.tree_positions(offsets)
    et = np.zeros((scn.graph.m, scn.agents))
    for k, (tail, head) in enumerate(scn.edges):
        et[k, tail - 1] += 1.0
        et[k, head - 1] -= 1.0
    return np.linalg.lstsq(et, offsets, rcond=None)[0]


@dataclass(frozen=True, eq=False)
class Linearizer:
    """Jacobian functions of one controller set: per agent d[u; theta_hat_dot] / d[x, x_nbr,
    theta_hat] (CasADi, exact), and the plant's d(phi^T theta) / dx."""

    scenario: Scenario
    neighbours: tuple[tuple[int, ...], ...]  # 1-based, ascending (the C's x_nbr order)
    agent_jacobians: tuple[ca.Function, ...]
    plant_jacobian: ca.Function
    _mapped: dict = field(default_factory=dict, repr=False)
    # certify's rows by their inputs: a campaign's runs share the true theta's (ROWS_KEPT)
    _rows: dict = field(default_factory=dict, repr=False)
    #: per agent its numbers p when its function is a structure's, shared (SHARED_JACOBIANS)
    numbers: tuple[np.ndarray, ...] = ()

    def mapped(self, which: int, count: int) -> Callable[..., object]:
        """The Jacobian function of agent ``which`` (or the plant, -1) mapped over count
        points, called with (t, x, x_nbr, theta_hat) (a shared one with the agent's p)."""
        f = self.plant_jacobian if which < 0 else self.agent_jacobians[which]
        key = (id(f), count)
        if key not in self._mapped:
            self._mapped[key] = f.map(count)
        m = self._mapped[key]
        if which < 0 or not self.numbers:
            return m
        p = np.tile(self.numbers[which][:, None], (1, count))
        return lambda *args: m(*args, p)


def _jacobian(f: ca.Function, name: str, wrt: int) -> ca.Function:
    """d[u; theta_hat_dot] / d[inputs 1..wrt] of a controller function, dense."""
    f = f if f.is_a("SXFunction") else f.expand()
    args = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    out = f(*args)
    jac = ca.jacobian(ca.vertcat(out[0], out[1]), ca.vertcat(*args[1:wrt + 1]))
    return ca.Function(name, args, [ca.densify(jac)])


def _shared_jacobians(scn: Scenario, method: str) -> tuple[tuple[ca.Function, ...],
                                                             tuple[np.ndarray, ...]]:
    """One Jacobian function per agent structure (inputs t, x, x_nbr, theta_hat, p) and
    every agent's p (codegen.kernels: the same graph as each agent's own, numbers as input)."""
    from codegen.backstepping import build_agent
    from codegen.kernels import Numbers, numbers_of, structure
    from codegen.signals import deferred

    built: dict[tuple, ca.Function] = {}
    functions, numbers = [], []
    for i in range(1, scn.agents + 1):
        key = structure(scn, i, method)
        if key not in built:
            with deferred():
                ctrl = build_agent(scn, i, method, f"structure_{len(built) + 1}",
                                   smooth=True, numbers=Numbers(scn, i))
            built[key] = _jacobian(ctrl.function, f"structure_{len(built) + 1}_jacobian", 3)
        functions.append(built[key])
        numbers.append(np.array(numbers_of(scn, i), dtype=float))
    return tuple(functions), tuple(numbers)


ROWS_KEPT = 64  # certify's rows a linearizer keeps (the oldest go first)
_THREADPOOLS: list[ThreadpoolController] = []


def threadpool_limits(limits: int):
    """threadpoolctl's limit on the BLAS threads, from one controller made on first use
    (``threadpoolctl.threadpool_limits`` looks up the loaded libraries on every call: 0.9 ms
    measured, once per run of a campaign; this 0.02 ms)."""
    if not _THREADPOOLS:
        _THREADPOOLS.append(ThreadpoolController())
    return _THREADPOOLS[0].limit(limits=limits)


def linearizer(scn: Scenario, controller: str = "edge", method: str = "taylor") -> Linearizer:
    """The Jacobian functions of scn's controllers (``controller`` as in
    :data:`codegen.export.CONTROLLERS`), built symbolically with the smooth regressor."""
    numbers: tuple[np.ndarray, ...] = ()
    if controller == "edge" and not scn.moving and scn.agents >= SHARED_JACOBIANS:
        jacobians, numbers = _shared_jacobians(scn, method)
        neighbours = tuple(scn.graph.neighbours(i) for i in range(1, scn.agents + 1))
    else:
        ctrls = export.CONTROLLERS[controller](scn, method, "", smooth=True)
        jacobians = tuple(_jacobian(c.function, f"{c.function.name()}_jacobian", 3)
                          for c in ctrls)
        neighbours = tuple(c.neighbours for c in ctrls)
    n, d = scn.order, scn.dim
    x = ca.SX.sym("x", n * d)
    theta = ca.SX.sym("theta", scn.nu)
    w = ca.mtimes(scn.phi(ca.reshape(x, d, n).T, smooth=True).T, theta) if scn.nu \
        else ca.SX.zeros(d)
    plant = ca.Function("plant_jacobian", [x, theta], [ca.densify(ca.jacobian(w, x))])
    return Linearizer(scn, neighbours, jacobians, plant, numbers=numbers)


@dataclass(frozen=True, eq=False)
class Linearization:
    """The closed loop's pieces at one point: per agent K = d[u; theta_hat_dot] / d[x_i,
    x_nbr, theta_hat_i] ((d + nu) x (nx + |N_i| nx + nu)) and the plant's continuous-time
    Jacobian A_i (nx x nx: the integrator chain plus d(phi^T theta)/dx in its last rows)."""

    scenario: Scenario
    neighbours: tuple[tuple[int, ...], ...]
    gains: tuple[np.ndarray, ...]
    plant: tuple[np.ndarray, ...]

    @property
    def sizes(self) -> tuple[int, int, int, int]:
        s = self.scenario
        return s.agents, s.order * s.dim, s.dim, s.nu


def _chain(n: int, d: int) -> np.ndarray:
    a = np.zeros((n * d, n * d))
    a[: (n - 1) * d, d:] = np.eye((n - 1) * d)
    return a


def linearize_at(lin: Linearizer, t: np.ndarray, x: np.ndarray, theta_hat: np.ndarray,
                 theta: np.ndarray, delay: int = 0) -> list[Linearization]:
    """The linearizations at T points: t (T,), x (T, N, n*d) order-major per agent, theta_hat
    (T, N, nu), true theta (N, nu); the neighbours' states ``delay`` points late (clamped at
    the first), as the sampled loop reads them."""
    gains, plants = jacobian_arrays(lin, t, x, theta_hat, theta, delay)
    return [Linearization(lin.scenario, lin.neighbours, tuple(g[k] for g in gains),
                          tuple(p[k] for p in plants)) for k in range(len(t))]


def jacobian_arrays(lin: Linearizer, t: np.ndarray, x: np.ndarray, theta_hat: np.ndarray,
                    theta: np.ndarray, delay: int = 0
                    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """:func:`linearize_at`'s pieces stacked over the T points: per agent its K (T, d + nu,
    columns) and its plant's A (T, nx, nx)."""
    scn = lin.scenario
    T = len(t)
    N, n, d, nu = scn.agents, scn.order, scn.dim, scn.nu
    late = np.maximum(np.arange(T) - delay, 0)
    if lin.numbers:  # shared: one call per structure and one for every plant
        return _linearize_batched(lin, t, x, theta_hat, theta, late)
    gains = []
    for i in range(N):
        nbr = lin.neighbours[i]
        xn = (x[late][:, [j - 1 for j in nbr], :].reshape(T, -1) if nbr
              else np.zeros((T, 0)))
        out = lin.mapped(i, T)(t[None, :], x[:, i, :].T, xn.T, theta_hat[:, i, :].T)
        gains.append(np.asarray(out).reshape(d + nu, T, -1).transpose(1, 0, 2))
    plants = []
    chain = _chain(n, d)
    for i in range(N):
        out = np.asarray(lin.mapped(-1, T)(x[:, i, :].T, np.tile(theta[i][:, None], (1, T))))
        jw = out.reshape(d, T, n * d).transpose(1, 0, 2)
        a = np.repeat(chain[None], T, axis=0)
        a[:, (n - 1) * d:, :] += jw
        plants.append(a)
    return gains, plants


def _linearize_batched(lin: Linearizer, t: np.ndarray, x: np.ndarray, theta_hat: np.ndarray,
                       theta: np.ndarray, late: np.ndarray
                       ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """:func:`jacobian_arrays` with the calls of each structure's function (and of the plant's)
    mapped over all its agents and points at once (10,000 separate calls took 9.7 s)."""
    scn = lin.scenario
    T = len(t)
    N, n, d, nu = scn.agents, scn.order, scn.dim, scn.nu
    nx = n * d
    groups: dict[int, list[int]] = {}
    for i in range(N):
        groups.setdefault(id(lin.agent_jacobians[i]), []).append(i)
    gains: list[np.ndarray] = [np.zeros(0)] * N
    for agents in groups.values():
        f = lin.agent_jacobians[agents[0]]
        calls = len(agents) * T
        key = (id(f), calls)
        if key not in lin._mapped:
            lin._mapped[key] = f.map(calls)
        xn = np.concatenate([x[late][:, [j - 1 for j in lin.neighbours[i]], :].reshape(T, -1)
                             for i in agents])
        own = x[:, agents, :].transpose(1, 0, 2).reshape(-1, nx)
        hats = theta_hat[:, agents, :].transpose(1, 0, 2).reshape(-1, nu)
        p = np.repeat(np.array([lin.numbers[i] for i in agents]), T, axis=0)
        out = np.asarray(lin._mapped[key](np.tile(t, len(agents))[None, :], own.T, xn.T,
                                          hats.T, p.T))
        res = out.reshape(d + nu, len(agents), T, -1)
        for r, i in enumerate(agents):
            gains[i] = res[:, r].transpose(1, 0, 2)
    key = (id(lin.plant_jacobian), N * T)
    if key not in lin._mapped:
        lin._mapped[key] = lin.plant_jacobian.map(N * T)
    out = np.asarray(lin._mapped[key](x.transpose(1, 0, 2).reshape(-1, nx).T,
                                      np.repeat(np.asarray(theta).reshape(N, nu), T, axis=0).T))
    jw = out.reshape(d, N, T, nx)
    chain = _chain(n, d)
    plants = []
    for i in range(N):
        a = np.repeat(chain[None], T, axis=0)
        a[:, (n - 1) * d:, :] += jw[:, i].transpose(1, 0, 2)
        plants.append(a)
    return gains, plants


def operating_point(lin: Linearizer, theta_hat: np.ndarray, theta: np.ndarray
                    ) -> Linearization:
    """The linearization at the converged formation, beta = beta_inf, with estimate
    theta_hat (N, nu) and true theta (N, nu)."""
    scn = lin.scenario
    N, n, d = scn.agents, scn.order, scn.dim
    if lin.numbers:  # a structure's shared Jacobians: linearize_at's batched calls
        x = np.zeros((1, N, n * d))
        x[0, :, :d] = formation_positions(scn)
        return linearize_at(lin, np.array([steady_time(scn)]), x,
                            np.asarray(theta_hat, dtype=float).reshape(1, N, scn.nu),
                            np.asarray(theta, dtype=float).reshape(N, scn.nu))[0]
    if "operating" not in lin._mapped:
        lin._mapped["operating"] = _operating_function(lin)
    f, x0, shapes = lin._mapped["operating"]
    flat = np.asarray(f(x0, np.asarray(theta_hat, dtype=float).reshape(-1),
                        np.asarray(theta, dtype=float).reshape(-1))).reshape(-1)
    return _from_flat(lin, flat, shapes)


def _from_flat(lin: Linearizer, flat: np.ndarray, shapes: list) -> Linearization:
    """The Linearization of _operating_function's column ``flat`` (blocks of ``shapes``)."""
    scn = lin.scenario
    N, n, d = scn.agents, scn.order, scn.dim
    blocks, start = [], 0
    for rows, cols in shapes:
        blocks.append(flat[start:start + rows * cols].reshape(rows, cols, order="F"))
        start += rows * cols
    chain = _chain(n, d)
    plants = []
    for i in range(N):
        a = chain.copy()
        a[(n - 1) * d:, :] += blocks[N + i]
        plants.append(a)
    return Linearization(scn, lin.neighbours, tuple(blocks[:N]), tuple(plants))


def _operating_function(lin: Linearizer) -> tuple[ca.Function, np.ndarray]:
    """Every agent's and plant's Jacobian at the converged formation in one CasADi call of
    (x, theta_hat, theta) (the per-agent functions called inside it, as linearize_at calls
    them one by one: the same values) as one column (each block column-major), that x (N n d,
    agent-major) and the blocks' shapes."""
    scn = lin.scenario
    N, n, d, nu = scn.agents, scn.order, scn.dim, scn.nu
    x0 = np.zeros((N, n * d))
    x0[:, :d] = formation_positions(scn)
    t = ca.MX(steady_time(scn))
    x = ca.MX.sym("x", N * n * d)
    th = ca.MX.sym("theta_hat", max(N * nu, 1))
    true = ca.MX.sym("theta", max(N * nu, 1))
    xs = [x[i * n * d:(i + 1) * n * d] for i in range(N)]
    ths = [th[i * nu:(i + 1) * nu] for i in range(N)]
    outs = [lin.agent_jacobians[i](t, xs[i], ca.vertcat(*[xs[j - 1] for j in lin.neighbours[i]])
                                   if lin.neighbours[i] else ca.MX(0, 1), ths[i])
            for i in range(N)]
    outs += [lin.plant_jacobian(xs[i], true[i * nu:(i + 1) * nu]) for i in range(N)]
    f = ca.Function("operating_point", [x, th, true], [ca.vertcat(*[ca.vec(o) for o in outs])])
    return f, x0.reshape(-1), [o.shape for o in outs]


@dataclass(frozen=True)
class Layout:
    """Index layout of the sampled map's state z = [x_k; x_{k-1}; ...; x_{k-delay};
    theta_hat_k] (x agent-major, order-major per agent, as the continuous layout)."""

    agents: int
    nx: int
    nu: int
    delay: int

    @property
    def size(self) -> int:
        return (self.delay + 1) * self.agents * self.nx + self.agents * self.nu

    def x(self, agent: int, slot: int = 0) -> slice:
        """Agent ``agent``'s (0-based) state x, ``slot`` samples ago."""
        start = (slot * self.agents + agent) * self.nx
        return slice(start, start + self.nx)

    def theta(self, agent: int) -> slice:
        """Agent ``agent``'s (0-based) estimate."""
        start = (self.delay + 1) * self.agents * self.nx + agent * self.nu
        return slice(start, start + self.nu)


def edge_map(scn: Scenario, layout: Layout) -> np.ndarray:
    """C: z -> e~ (m*d, edge-major), the current positions' edge errors."""
    d = scn.dim
    c = np.zeros((scn.graph.m * d, layout.size))
    for k, (tail, head) in enumerate(scn.edges):
        for a in range(d):
            c[k * d + a, layout.x(tail - 1).start + a] += 1.0
            c[k * d + a, layout.x(head - 1).start + a] -= 1.0
    return c


def zoh(plant: np.ndarray, d: int, h: float,
        expm: Callable[[np.ndarray], np.ndarray] = scipy.linalg.expm
        ) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of x' = A x + B u, B = [0; I_d] (the last d rows), u held over h (``expm``
    of the augmented matrix, or of a stack of them)."""
    nx = plant.shape[-1]
    m = np.zeros(plant.shape[:-2] + (nx + d, nx + d))
    m[..., :nx, :nx] = plant * h
    m[..., nx - d:nx, nx:] = np.eye(d) * h
    e = expm(m)
    return e[..., :nx, :nx], e[..., :nx, nx:]


def sampled_map(lz: Linearization, rate: float, delay: int = 0
                ) -> tuple[np.ndarray, np.ndarray, Layout]:
    """The one-sample map z_{k+1} = Phi z_k + Gamma w_k of the sampled loop, and the layout.
    w_k: per agent its own measured state (nx), then each neighbour's (nx), as the C draws."""
    N, nx, d, nu = lz.sizes
    h = 1.0 / rate
    lay = Layout(N, nx, nu, delay)
    phi_m = np.zeros((lay.size, lay.size))
    widths = [nx * (1 + len(nb)) for nb in lz.neighbours]
    gamma = np.zeros((lay.size, sum(widths)))
    ad, bd = zoh(np.stack(lz.plant), d, h)
    col = 0
    for i in range(N):
        k = lz.gains[i]
        ku, kt = k[:d], k[d:]
        xi, ti = lay.x(i), lay.theta(i)
        phi_m[xi, xi] += ad[i]
        blocks = [(lay.x(i), slice(0, nx))] + [
            (lay.x(j - 1, delay), slice(nx * (p + 1), nx * (p + 2)))
            for p, j in enumerate(lz.neighbours[i])]
        for p, (target, cols) in enumerate(blocks):
            phi_m[xi, target] += bd[i] @ ku[:, cols]
            phi_m[ti, target] += h * kt[:, cols]
            gamma[xi, col + p * nx: col + (p + 1) * nx] = bd[i] @ ku[:, cols]
            gamma[ti, col + p * nx: col + (p + 1) * nx] = h * kt[:, cols]
        own = slice(widths[i], widths[i] + nu)
        phi_m[xi, ti] += bd[i] @ ku[:, own]
        phi_m[ti, ti] += np.eye(nu) + h * kt[:, own]
        col += widths[i]
    for slot in range(1, delay + 1):
        for i in range(N):
            phi_m[lay.x(i, slot), lay.x(i, slot - 1)] = np.eye(nx)
    return phi_m, gamma, lay


def continuous_matrix(lz: Linearization) -> tuple[np.ndarray, Layout]:
    """The Jacobian of the continuous closed loop's right-hand side in y = [x; theta_hat]."""
    N, nx, d, nu = lz.sizes
    lay = Layout(N, nx, nu, 0)
    j = np.zeros((lay.size, lay.size))
    for i in range(N):
        k = lz.gains[i]
        xi, ti = lay.x(i), lay.theta(i)
        j[xi, xi] += lz.plant[i]
        targets = [lay.x(i)] + [lay.x(q - 1) for q in lz.neighbours[i]] + [ti]
        start = 0
        for target in targets:
            width = target.stop - target.start
            block = k[:, start:start + width]
            j[xi.start + nx - d:xi.stop, target] += block[:d]
            j[ti, target] += block[d:]
            start += width
    return j, lay


def noise_covariance(lz: Linearization, noise: Sequence[float]) -> np.ndarray:
    """Sigma_w (diagonal) of the measurement noise w of :func:`sampled_map`."""
    N, nx, d, nu = lz.sizes
    per_state = np.array([float(noise[c // d]) ** 2 for c in range(nx)])
    return np.diag(np.concatenate([np.tile(per_state, 1 + len(nb)) for nb in lz.neighbours]))


def _null(m: np.ndarray, scale: float) -> np.ndarray:
    """Orthonormal basis of the (numerical) null space of m, singular values below
    SEEN_TOL * scale counting as zero."""
    if m.shape[1] == 0:
        return np.zeros((0, 0))
    if m.shape[0] == 0:
        return np.eye(m.shape[1])
    _, s, vt = np.linalg.svd(m, full_matrices=True)
    rank = int(np.sum(s > SEEN_TOL * scale))
    return vt[rank:].conj().T.copy()  # conj: complex blocks of a ring (ring_verdict)


def common_motion(lay: Layout, order: int, dim: int) -> np.ndarray:
    """The candidates for modes no edge error sees, as exact orthonormal columns: per delay
    slot, order q and axis, every agent's x_{.,q} moving together; and every estimate."""
    cols = []
    for slot in range(lay.delay + 1):
        for q in range(order):
            for a in range(dim):
                v = np.zeros(lay.size)
                for i in range(lay.agents):
                    v[lay.x(i, slot).start + q * dim + a] = 1.0
                cols.append(v / math.sqrt(lay.agents))
    for i in range(lay.agents):
        for p in range(lay.nu):
            v = np.zeros(lay.size)
            v[lay.theta(i).start + p] = 1.0
            cols.append(v)
    return np.array(cols).T if cols else np.zeros((lay.size, 0))


def unseen_subspace(a: np.ndarray, c: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the largest a-invariant subspace of span(candidates) inside
    ker c (the unobservable modes of (a, c) among the candidates), by the fixed point
    V <- {v in V : a v in V} from V = ker c within the candidates' span."""
    scale = max(1.0, float(np.linalg.norm(a, 1)))
    v = candidates @ _null(c @ candidates, max(1.0, float(np.linalg.norm(c, 1))))
    while v.shape[1]:
        av = a @ v
        w = _null(av - v @ (v.conj().T @ av), scale)
        if w.shape[1] == v.shape[1]:
            break
        v = v @ w
    return v


@dataclass(frozen=True, eq=False)
class Modes:
    """The map's seen part: Q (orthonormal, complement of the unseen subspace V), the
    eigenvalues and right eigenvectors of Q^T A Q (the ones an edge error sees), and V; modes
    of the quotient that no edge error sees either (``hidden``: their eigenvalues) are kept
    out of ``eigenvalues``."""

    q: np.ndarray
    v: np.ndarray
    eigenvalues: np.ndarray
    vectors: np.ndarray  # in z coordinates (Q w), unit norm
    reduced: np.ndarray  # Q^T A Q
    hidden: np.ndarray


def _still_invariant(a: np.ndarray, c: np.ndarray, v: np.ndarray) -> bool:
    """Whether basis v (of an earlier rate) is still a-invariant inside ker c."""
    if v.shape[1] == 0:
        return True
    av = a @ v
    scale = max(1.0, float(np.linalg.norm(a, 1)))
    return bool(np.linalg.norm(c @ v, 1) <= SEEN_TOL * max(1.0, float(np.linalg.norm(c, 1)))
                and np.linalg.norm(av - v @ (v.T @ av), 1) <= SEEN_TOL * scale)


def modes(a: np.ndarray, c: np.ndarray, candidates: np.ndarray, motion: int,
          basis: tuple[np.ndarray, np.ndarray] | None = None) -> Modes:
    """The seen part of a (candidates: :func:`common_motion`, its first ``motion`` columns
    the team moving together). A quotient mode counts as unseen too when its edge errors
    vanish, or when it is the team moving together (COMMON_SHARE of its states): a spanning
    tree root's own unforced motion, which its followers track, or the common motion of a
    team whose estimates differ (its edge errors are a small by-product)."""
    if basis is not None and _still_invariant(a, c, basis[0]):
        unseen, q = basis
    else:
        unseen = unseen_subspace(a, c, candidates)
        q = _null(unseen.T, 1.0) if unseen.shape[1] else np.eye(a.shape[0])
    reduced = q.T @ a @ q
    values, vectors = np.linalg.eig(reduced)
    full = q @ vectors
    seen = np.linalg.norm(c @ full, axis=0) > HIDDEN_TOL * np.linalg.norm(c, 2)
    xs = slice(0, a.shape[0] - (candidates.shape[1] - motion))  # the x part of z
    together = candidates[xs, :motion]
    states = full[xs]
    share = (np.sum(np.abs(together.T @ states) ** 2, axis=0)
             / np.maximum(np.sum(np.abs(states) ** 2, axis=0), 1e-300))
    seen &= share < COMMON_SHARE
    return Modes(q, unseen, values[seen], full[:, seen], reduced, values[~seen])


def describe_unseen(v: Verdict) -> dict:
    """The excluded modes: how many are the formation's common motion (translation and its
    derivatives, moving together), estimates, a tree root's own motion, or other modes of
    the quotient no edge error sees, with the largest growth among them (|lambda| sampled,
    Re lambda continuous)."""
    m, lay, sampled = v.modes, v.layout, v.rate is not None
    basis = m.v
    # the kept estimate coordinates come after the kept x coordinates
    xs = int(np.sum(v.keep < (lay.delay + 1) * lay.agents * lay.nx))
    n_th = (int(np.sum(np.linalg.svd(basis[xs:], compute_uv=False) > 1 - 1e-6))
            if basis.size else 0)
    n_motion = basis.shape[1] - n_th
    values = np.concatenate([np.linalg.eigvals(basis.T @ v.matrix @ basis)
                             if basis.shape[1] else np.zeros(0), m.hidden, v.roots])
    growth = np.abs(values) if sampled else values.real
    return excluded_modes(n_motion, n_th, len(v.roots), len(m.hidden), growth,
                          f"the team moving together ({len(m.hidden)}: common motion under "
                          "unequal estimates, its edge errors a small by-product)")


def excluded_modes(motion: int, n_th: int, roots: int, other: int, growth: np.ndarray,
                   other_text: str) -> dict:
    """The ``excluded`` entry of a verdict (dense or sparse): the counts of each kind of
    excluded mode, the largest growth among them, and a description (``other_text``: the
    path's words for its other hidden modes)."""
    parts = []
    if motion:
        parts.append(f"the formation's common motion ({motion}: translation and its "
                     "derivatives, every agent alike)")
    if n_th:
        parts.append(f"estimates the regressor does not feed at the operating point ({n_th})")
    if roots:
        parts.append(f"a tree root's own unforced motion ({roots}: it sees no one, its "
                     "followers track it)")
    if other:
        parts.append(other_text)
    return {"count": int(motion + n_th + roots + other), "common_motion": int(motion),
            "theta_hat": int(n_th), "root": int(roots), "other": int(other),
            "largest_growth": float(np.max(growth)) if len(growth) else None,
            "description": "; ".join(parts) if parts else "none"}


def _dominant(v: Verdict, scn: Scenario) -> dict:
    """The mode that decides: its eigenvalue, the agents and edges it lives on."""
    m, lay, rate = v.modes, v.layout, v.rate
    if len(m.eigenvalues) == 0:
        return {"agents": [], "edges": [], "growth_per_sample": None}
    if rate is None:
        k = int(np.argmax(m.eigenvalues.real))
    else:
        k = int(np.argmax(np.abs(m.eigenvalues)))
    lam = complex(m.eigenvalues[k])
    vec = v.full(m.vectors[:, k])
    agent_share = np.array([np.linalg.norm(vec[lay.x(i)]) for i in range(lay.agents)])
    edge_share = np.linalg.norm((v.edges @ m.vectors[:, k]).reshape(scn.graph.m, scn.dim),
                                axis=1)

    def named(share: np.ndarray) -> list[int]:
        top = float(np.max(share)) if share.size else 0.0
        order = np.argsort(-share)
        return [int(i) + 1 for i in order if top > 0 and share[i] >= PARTICIPATION * top]

    out = {"agents": named(agent_share), "edges": named(edge_share)}
    if rate is None:
        out |= {"eigenvalue": [lam.real, lam.imag],
                "frequency_hz": abs(lam.imag) / (2 * math.pi)}
    else:
        out |= {"growth_per_sample": abs(lam), "eigenvalue": [lam.real, lam.imag],
                "frequency_hz": abs(math.atan2(lam.imag, lam.real)) * rate / (2 * math.pi)}
    return out


@dataclass(frozen=True, eq=False)
class Verdict:
    """The loop at one rate (None: continuous time) and operating point."""

    rate: float | None
    value: float  # spectral radius (sampled) or max real eigenvalue (continuous)
    modes: Modes
    layout: Layout
    edges: np.ndarray  # C, on the kept coordinates
    matrix: np.ndarray  # Phi or the continuous Jacobian, on the kept coordinates
    gamma: np.ndarray | None  # the noise input, on the kept coordinates
    keep: np.ndarray  # the layout's coordinates kept: every agent's but a tree root's
    roots: np.ndarray  # the eigenvalues of the roots' own (autonomous) block

    @property
    def stable(self) -> bool:
        return self.value < 1.0 if self.rate is not None else self.value < 0.0

    def full(self, vectors: np.ndarray) -> np.ndarray:
        """Vectors on the kept coordinates laid out on every coordinate (roots' 0)."""
        out = np.zeros((self.layout.size,) + vectors.shape[1:], dtype=vectors.dtype)
        out[self.keep] = vectors
        return out


def root_coordinates(lay: Layout, neighbours: Sequence[Sequence[int]]) -> np.ndarray:
    """The coordinates of agents that see no one (a directed tree's root): their block of
    the map is autonomous (no other agent enters it), so its eigenvalues are the root's own
    unforced motion, which its followers track; the certificate is on the others."""
    idx: list[int] = []
    for i, nbrs in enumerate(neighbours):
        if not nbrs:
            for slot in range(lay.delay + 1):
                idx += range(lay.x(i, slot).start, lay.x(i, slot).stop)
            idx += range(lay.theta(i).start, lay.theta(i).stop)
    return np.array(sorted(idx), dtype=int)


def verdict(lz: Linearization, rate: float | None, delay: int = 0,
            basis: tuple[np.ndarray, np.ndarray] | None = None) -> Verdict:
    """The seen part's spectral radius at ``rate`` (continuous: max real eigenvalue);
    ``basis``: (V, Q) of an earlier rate, reused while V stays invariant."""
    if rate is None:
        a, lay = continuous_matrix(lz)
        gamma = None
    else:
        a, gamma, lay = sampled_map(lz, rate, delay)
    c = edge_map(lz.scenario, lay)
    scn = lz.scenario
    roots = root_coordinates(lay, lz.neighbours)
    keep = np.setdiff1d(np.arange(lay.size), roots)
    root_values = np.linalg.eigvals(a[np.ix_(roots, roots)]) if roots.size else np.zeros(0)
    a, c = a[np.ix_(keep, keep)], c[:, keep]
    gamma = gamma[keep] if gamma is not None else None
    candidates = common_motion(lay, scn.order, scn.dim)[keep]
    motion = (delay + 1) * scn.order * scn.dim if rate is not None else scn.order * scn.dim
    if roots.size:  # with the root held, the team no longer moves together
        candidates, motion = candidates[:, motion:], 0
    candidates = candidates[:, np.linalg.norm(candidates, axis=0) > 0]
    m = modes(a, c, candidates, motion, basis)
    if len(m.eigenvalues) == 0:
        value = 0.0 if rate is not None else -math.inf
    else:
        value = (float(np.max(np.abs(m.eigenvalues))) if rate is not None
                 else float(np.max(m.eigenvalues.real)))
    return Verdict(rate, value, m, lay, c, a, gamma, keep, root_values)


class TooLarge(Exception):
    """The certificate is not computed: the loop has more than DENSE_STATES states and no
    structure the scalable path uses; the message says what and the cutoff."""


def state_count(scn: Scenario, delay: int = 0) -> int:
    """The size of the sampled map (delay slots and estimates included)."""
    return (delay + 1) * scn.agents * scn.order * scn.dim + scn.agents * scn.nu


def too_large(scn: Scenario, delay: int, why: str) -> TooLarge:
    """The cutoff's message for scn (why: what the structured path lacks)."""
    return TooLarge(
        f"not computed: {scn.agents} agents make a {state_count(scn, delay)}-state loop, above "
        f"the dense cutoff of {DENSE_STATES} states (O(states^3) eigenvalues), and {why} "
        "(docs/rate-certificate.md, \"Above the dense cutoff\")")


@dataclass(frozen=True, eq=False)
class RingBlocks:
    """A directed ring whose agents' linearized blocks are identical (verified): agent
    order[a] sees order[a - 1] (cyclically); the map of any rate is block-circulant in that
    order, so its eigenvalues are those of D + w^-k S, w = exp(2 pi i / N), k = 0..N-1
    (the k-th Fourier mode, every agent alike up to the phase w^(a k))."""

    order: tuple[int, ...]  # 0-based agents along the ring
    proxy: Linearization  # the same blocks on a ring of three agents


@dataclass(frozen=True)
class _Sizes:
    """The stand-in scenario of a RingBlocks proxy (Linearization.sizes reads these)."""

    agents: int
    order: int
    dim: int
    nu: int


def ring_blocks(lz: Linearization) -> RingBlocks | None:
    """The block-circulant structure of lz, or None: every agent sees exactly one other, the
    edges form one directed cycle through all agents, and every agent's controller and plant
    Jacobians equal the first's to STRUCTURE_RTOL relative (checked, not assumed)."""
    scn = lz.scenario
    N = scn.agents
    if N < 3 or any(len(nb) != 1 for nb in lz.neighbours):
        return None
    follower: dict[int, int] = {}
    for i, (j,) in enumerate(lz.neighbours):
        if j - 1 in follower or j - 1 == i:
            return None
        follower[j - 1] = i
    order = [0]
    while len(order) < N:
        nxt = follower.get(order[-1])
        if nxt is None or nxt == 0:
            return None
        order.append(nxt)
    if follower.get(order[-1]) != 0:
        return None
    ring_edges = {(order[a - 1] + 1, order[a] + 1) for a in range(N)}
    if len(scn.edges) != N or set(map(tuple, scn.edges)) != ring_edges:
        return None
    for parts in (lz.gains, lz.plant):
        stack = np.stack(parts)
        scale = max(1.0, float(np.max(np.abs(stack[0]))))
        if float(np.max(np.abs(stack - stack[0]))) > STRUCTURE_RTOL * scale:
            return None
    first = order[0]
    proxy = Linearization(_Sizes(3, scn.order, scn.dim, scn.nu), ((3,), (1,), (2,)),
                          (lz.gains[first],) * 3, (lz.plant[first],) * 3)
    return RingBlocks(tuple(order), proxy)


def _agent_coordinates(lay: Layout, agent: int) -> np.ndarray:
    idx = [c for slot in range(lay.delay + 1) for c in range(lay.x(agent, slot).start,
                                                             lay.x(agent, slot).stop)]
    return np.array(idx + list(range(lay.theta(agent).start, lay.theta(agent).stop)))


@dataclass(frozen=True, eq=False)
class RingVerdict:
    """:class:`Verdict`'s numbers for a ring of identical agents, from its N Fourier blocks:
    the same seen spectrum (the unseen subspace and the hidden modes decided block by block,
    with the dense path's tolerances), the dominant mode and the excluded ones."""

    rate: float | None
    value: float
    dominant: dict
    excluded: dict

    @property
    def stable(self) -> bool:
        return self.value < 1.0 if self.rate is not None else self.value < 0.0


def ring_verdict(lz: Linearization, ring: RingBlocks, rate: float | None, delay: int = 0
                 ) -> RingVerdict:
    """The verdict of :func:`verdict` from the Fourier blocks A_k = D + w^-k S (see
    :class:`RingBlocks`); equal to the dense one to rounding (tests/test_scaling.py).

    Per block, as the dense path on the whole: the candidates for unseen modes are, at k = 0,
    every coordinate (the team moving together, and the estimates), elsewhere the estimates,
    unseen when the block maps them into themselves (else :class:`TooLarge`: not decomposed);
    the edge map is (w^-k - 1) times the block's positions (zero at k = 0: block 0 is the
    formation's common motion, all excluded); a quotient mode is hidden when its edge errors
    are below HIDDEN_TOL of the whole edge map's norm."""
    scn = lz.scenario
    N, d, nu = scn.agents, scn.dim, scn.nu
    if rate is None:
        a3, lay = continuous_matrix(ring.proxy)
    else:
        a3, _, lay = sampled_map(ring.proxy, rate, delay)
    own, prev, other = (_agent_coordinates(lay, i) for i in (0, 2, 1))
    dblock, sblock = a3[np.ix_(own, own)], a3[np.ix_(own, prev)]
    assert not np.any(a3[np.ix_(own, other)]), "a ring proxy's agent sees one neighbour"
    nb = len(own)
    xs = np.arange(nb - nu)  # the block's x coordinates (slots), then its estimates
    th = np.arange(nb - nu, nb)
    k = np.arange(N)
    phase = np.exp(-2j * np.pi * k / N)
    blocks = dblock[None] + phase[:, None, None] * sblock[None]
    c_gain = np.abs(phase - 1.0)  # |w^-k - 1|: the edge map on a block's positions
    c_norm = float(np.max(c_gain))  # ||C||_2
    scale = max(1.0, float(np.max(np.sum(np.abs(dblock), axis=0)
                                  + np.sum(np.abs(sblock), axis=0))))  # ||A||_1
    # the estimates are unseen in block k != 0 when A_k maps them into themselves
    leak = np.abs(dblock[np.ix_(xs, th)]).sum() + np.abs(sblock[np.ix_(xs, th)]).sum()
    if leak > SEEN_TOL * scale:  # the estimates feed the loop here: not decomposed
        raise too_large(scn, delay, "its estimates feed the loop at the operating point (the "
                        "block-circulant form takes them as unseen)")
    unseen_values = [np.linalg.eigvals(blocks[0])]  # block 0: every coordinate unseen
    values, vectors = np.linalg.eig(blocks[1:][:, xs[:, None], xs[None, :]])
    unseen_values.append(np.linalg.eigvals(blocks[1:][:, th[:, None], th[None, :]]).ravel()
                         if nu else np.zeros(0))
    n_theta = N * nu
    edge = c_gain[1:, None] * np.linalg.norm(vectors[:, :d, :], axis=1)
    seen = edge > HIDDEN_TOL * c_norm
    hidden = values[~seen]
    seen_values = values[seen]
    seen_k = np.broadcast_to(k[1:, None], seen.shape)[seen]
    if len(seen_values) == 0:
        value = 0.0 if rate is not None else -math.inf
        dominant: dict = {"agents": [], "edges": [], "growth_per_sample": None}
    else:
        best = int(np.argmax(np.abs(seen_values) if rate is not None else seen_values.real))
        lam = complex(seen_values[best])
        value = abs(lam) if rate is not None else lam.real
        everyone = list(range(1, N + 1))  # a Fourier mode: every agent and edge alike
        dominant = {"agents": everyone, "edges": everyone, "fourier_mode": int(seen_k[best])}
        if rate is None:
            dominant |= {"eigenvalue": [lam.real, lam.imag],
                         "frequency_hz": abs(lam.imag) / (2 * math.pi)}
        else:
            dominant |= {"growth_per_sample": abs(lam), "eigenvalue": [lam.real, lam.imag],
                         "frequency_hz": abs(math.atan2(lam.imag, lam.real)) * rate
                         / (2 * math.pi)}
    unseen = np.concatenate([*unseen_values, hidden])
    growth = np.abs(unseen) if rate is not None else unseen.real
    n_motion = nb - nu
    count_v = n_motion + n_theta  # block 0 whole, then the estimates of the others
    parts = [f"the formation's common motion ({n_motion}: translation and its derivatives, "
             "every agent alike)"]
    if n_theta:
        parts.append(f"estimates the regressor does not feed at the operating point ({n_theta})")
    if len(hidden):
        parts.append(f"the team moving together ({len(hidden)}: common motion under unequal "
                     "estimates, its edge errors a small by-product)")
    excluded = {"count": int(count_v + len(hidden)), "common_motion": n_motion,
                "theta_hat": n_theta, "root": 0, "other": len(hidden),
                "largest_growth": float(np.max(growth)) if len(growth) else None,
                "description": "; ".join(parts)}
    return RingVerdict(rate, float(value), dominant, excluded)


# --- The sparse certificate (docs/rate-certificate.md, "Above the dense cutoff") -------------

#: eigenvalues ARPACK computes per search (each of the two searches of :func:`sparse_verdict`)
SPARSE_EIGENVALUES = 24
#: ARPACK's relative residual tolerance (0 would be machine precision: slower, not needed for a
#: verdict this far from its threshold; SPARSE_MARGIN keeps the threshold's neighbourhood out)
SPARSE_TOL = 1e-12
#: Arnoldi restarts at most, per search: enough for every case the tests compare with the dense
#: path (300 is not); the benchmark ring's 6,000-state loop at its final estimate does not
#: converge within 20,000 either (42 s of CPU for "not computed"), so more only costs time
SPARSE_MAXITER = 2_000
#: Arnoldi vectors per search (ARPACK's default 2k + 1 stalled with "no shifts could be
#: applied" on a 30-agent ring at 1 kHz)
SPARSE_VECTORS = 64
#: a sparse verdict this close to its threshold (relative: |rho - 1| sampled, |Re lambda| / the
#: largest |lambda| found, continuous) is "not computed": ARPACK's eigenvalues are accurate to
#: about its tolerance times the matrix norm, not to the last digit of the dense path
SPARSE_MARGIN = 1e-9


@dataclass(frozen=True, eq=False)
class SparseVerdict(RingVerdict):
    """:class:`Verdict`'s numbers for a loop above DENSE_STATES from ARPACK on the sparse map
    (or Jacobian) taken to the quotient by the unseen subspace: the seen eigenvalue that decides,
    the dominant mode and the excluded ones (``other``: hidden modes among the eigenvalues
    computed, ``computed``: how many). The fields and ``stable`` of :class:`RingVerdict`."""


def _triplets(rows: list, cols: list, vals: list, r: slice | np.ndarray, c: slice | np.ndarray,
              block: np.ndarray) -> None:
    """Append a dense block at rows r, columns c to COO lists."""
    ri = np.arange(r.start, r.stop) if isinstance(r, slice) else np.asarray(r)
    ci = np.arange(c.start, c.stop) if isinstance(c, slice) else np.asarray(c)
    rr, cc = np.meshgrid(ri, ci, indexing="ij")
    rows.append(rr.ravel())
    cols.append(cc.ravel())
    vals.append(np.asarray(block, dtype=float).ravel())


def sparse_map(lz: Linearization, rate: float | None, delay: int = 0):
    """:func:`sampled_map`'s Phi (or, rate None, :func:`continuous_matrix`'s Jacobian) as a
    scipy.sparse CSR matrix, built from the agents' blocks (O(N) memory), and the layout; the
    ZOH by :func:`zoh_batched` (equal to scipy's expm to 1e-12, tests/test_steady.py)."""
    import scipy.sparse as sp
    N, nx, d, nu = lz.sizes
    delay = delay if rate is not None else 0
    lay = Layout(N, nx, nu, delay)
    rows: list = []
    cols: list = []
    vals: list = []
    if rate is not None:
        h = 1.0 / rate
        ad, bd = zoh_batched(np.stack(lz.plant), d, h)
    for i in range(N):
        k = lz.gains[i]
        xi, ti = lay.x(i), lay.theta(i)
        targets = [(lay.x(i), slice(0, nx))] + [
            (lay.x(j - 1, delay), slice(nx * (p + 1), nx * (p + 2)))
            for p, j in enumerate(lz.neighbours[i])]
        own = slice(nx * (1 + len(lz.neighbours[i])), nx * (1 + len(lz.neighbours[i])) + nu)
        targets.append((ti, own))
        if rate is None:
            last = slice(xi.stop - d, xi.stop)
            _triplets(rows, cols, vals, xi, xi, lz.plant[i])
            for target, c in targets:
                _triplets(rows, cols, vals, last, target, k[:d, c])
                _triplets(rows, cols, vals, ti, target, k[d:, c])
        else:
            _triplets(rows, cols, vals, xi, xi, ad[i])
            for target, c in targets:
                _triplets(rows, cols, vals, xi, target, bd[i] @ k[:d, c])
                _triplets(rows, cols, vals, ti, target, h * k[d:, c])
            _triplets(rows, cols, vals, ti, ti, np.eye(nu))
            for slot in range(1, delay + 1):
                _triplets(rows, cols, vals, lay.x(i, slot), lay.x(i, slot - 1), np.eye(nx))
    a = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(lay.size, lay.size)).tocsr()  # duplicates summed
    a.eliminate_zeros()
    return a, lay


def sparse_edge_map(scn: Scenario, lay: Layout):
    """:func:`edge_map` as a sparse matrix."""
    import scipy.sparse as sp
    d = scn.dim
    rows, cols, vals = [], [], []
    for k, (tail, head) in enumerate(scn.edges):
        for a in range(d):
            rows += [k * d + a, k * d + a]
            cols += [lay.x(tail - 1).start + a, lay.x(head - 1).start + a]
            vals += [1.0, -1.0]
    return sp.csr_matrix((vals, (rows, cols)), shape=(scn.graph.m * d, lay.size))


def _null_thin(m: np.ndarray, scale: float) -> np.ndarray:
    """:func:`_null` of a tall m (rows >= columns) by the thin SVD."""
    if m.shape[1] == 0:
        return np.zeros((0, 0))
    _, s, vt = np.linalg.svd(m, full_matrices=False)
    rank = int(np.sum(s > SEEN_TOL * scale))
    return vt[rank:].conj().T.copy()


def _components(lay: Layout, order: int, dim: int, keep_x: np.ndarray) -> np.ndarray:
    """Per (delay slot, order, axis) the kept x positions of every agent's coordinate:
    (components, N) indices into the kept x coordinates."""
    where = np.full(lay.size, -1)
    where[keep_x] = np.arange(len(keep_x))
    out = []
    for slot in range(lay.delay + 1):
        for q in range(order):
            for a in range(dim):
                out.append([where[lay.x(i, slot).start + q * dim + a]
                            for i in range(lay.agents)])
    return np.array(out, dtype=int)


def _arpack(a, k: int, sampled: bool) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Eigenpairs of a sparse matrix from two ARPACK searches that must agree:

    * by shift-invert, the k eigenvalues nearest 1 (sampled) or 0 (continuous), where a
      ring's slow formation modes cluster (inverted, they are far apart: fast and accurate);
    * the outermost: sampled, the k of largest |mu| of the map itself; continuous, the k of
      largest |mu| of the Cayley transform mu = (sigma + lambda) / (sigma - lambda) with
      sigma a quarter of the largest |lambda| (|mu| >= 1 exactly when Re lambda >= 0).

    In a cluster ARPACK's outermost search can return converged Ritz values that are not the
    outermost (seen at N = 1,000 with k = 12); when the shift-invert search finds an
    eigenvalue further out than the outermost search's largest, the searches disagree and
    ArpackNoConvergence is raised (the verdict is then "not computed")."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    n = a.shape[0]
    k = max(1, min(k, n - 2))
    eye = sp.identity(n, format="csc")
    start = np.full(n, 1.0 / math.sqrt(n))  # ARPACK's start vector: the same verdict every run
    ncv = min(n, max(2 * k + 1, SPARSE_VECTORS))  # Lanczos vectors (ARPACK error 3 with 2k+1)
    near, near_w = sla.eigs(a.tocsc(), k=k, sigma=1.0 if sampled else 0.0, which="LM",
                            tol=SPARSE_TOL, maxiter=SPARSE_MAXITER, v0=start, ncv=ncv)
    if sampled:
        out, out_w = sla.eigs(a, k=k, which="LM", tol=SPARSE_TOL, maxiter=SPARSE_MAXITER,
                              v0=start, ncv=ncv)
        size_out, size_near = np.abs(out), np.abs(near)
        how = ["nearest 1 (shift-invert)", "largest |mu|"]
    else:
        big = float(np.max(np.abs(sla.eigs(a, k=2, which="LM", tol=1e-3,
                                           maxiter=SPARSE_MAXITER, v0=start,
                                           return_eigenvectors=False))))
        sigma = max(1.0, big / 4.0)
        lu = sla.splu((sigma * eye - a).tocsc())
        plus = (sigma * eye + a).tocsr()
        op = sla.LinearOperator((n, n), matvec=lambda x: lu.solve(plus @ x),
                                dtype=complex if np.iscomplexobj(a.data) else float)
        mu, out_w = sla.eigs(op, k=k, which="LM", tol=SPARSE_TOL, maxiter=SPARSE_MAXITER,
                             v0=start, ncv=ncv)
        out = sigma * (mu - 1.0) / (mu + 1.0)
        size_out = np.abs(mu)
        size_near = np.abs((sigma + near) / (sigma - near))
        how = ["nearest 0 (shift-invert)", f"largest |mu| of the Cayley transform, sigma = "
               f"{sigma:.6g}"]
    if float(np.max(size_near)) > float(np.max(size_out)) * (1.0 + SPARSE_MARGIN):
        raise sla.ArpackNoConvergence(
            f"the outermost search's largest ({float(np.max(size_out)):.12g}) is inside an "
            f"eigenvalue the shift-invert search found ({float(np.max(size_near)):.12g})",
            out, out_w)
    return np.concatenate([near, out]), np.concatenate([near_w, out_w], axis=1), how


def _estimate_values(a, index: np.ndarray, nu: int) -> np.ndarray:
    """Eigenvalues of the estimates' block a[index, index], which is block diagonal (an
    agent's theta_hat' reads its own theta_hat only): one nu x nu block per agent."""
    block = a[index][:, index].tocoo()
    if np.any(block.row // nu != block.col // nu):
        raise AssertionError("an agent's estimate update reads another agent's estimate")
    dense = np.zeros((len(index) // nu, nu, nu))
    np.add.at(dense, (block.row // nu, block.row % nu, block.col % nu), block.data)
    return np.linalg.eigvals(dense).ravel()


def sparse_verdict(lz: Linearization, rate: float | None, delay: int = 0) -> SparseVerdict:
    """The verdict of :func:`verdict` for a loop above DENSE_STATES whose agents differ: the
    sparse map (:func:`sparse_map`) taken exactly to the quotient by the dense path's unseen
    subspace, then ARPACK (:func:`_arpack`) on the quotient.

    As the dense path: a tree root's coordinates are held (its block's eigenvalues named); the
    estimates are unseen when no state's row reads them (phi(0) = 0: they map into themselves,
    a block per agent; else TooLarge: not decomposed); the team moving together is the
    largest invariant subspace inside ker C of the per-(slot, order, axis) common motions (the
    same fixed point, on a dozen columns). The quotient by it is built sparse in the
    coordinates y_i = x_i - x_ref (i != ref) and the common motion's complement, so its
    eigenvalues are those of Q^T A Q. A computed eigenvector that no edge error sees, or that
    is COMMON_SHARE the team moving together, is hidden, as in :func:`modes`. ARPACK that does
    not converge, or a verdict within SPARSE_MARGIN of its threshold, raises TooLarge."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    scn = lz.scenario
    sampled = rate is not None
    delay = delay if sampled else 0
    a, lay = sparse_map(lz, rate, delay)
    c = sparse_edge_map(scn, lay)
    roots = root_coordinates(lay, lz.neighbours)
    keep = np.setdiff1d(np.arange(lay.size), roots)
    root_values = (np.linalg.eigvals(a[roots][:, roots].toarray()) if roots.size
                   else np.zeros(0))
    n_x = (delay + 1) * lay.agents * lay.nx
    keep_x, keep_t = keep[keep < n_x], keep[keep >= n_x]
    scale = max(1.0, float(sla.norm(a, 1)))
    if keep_t.size and float(abs(a[keep_x][:, keep_t]).sum()) > SEEN_TOL * scale:
        raise too_large(scn, delay, "its estimates feed the loop at the operating point (the "
                        "sparse path takes them as unseen)")
    theta_values = _estimate_values(a, keep_t, lay.nu) if keep_t.size else np.zeros(0)
    axx, cx = a[keep_x][:, keep_x].tocsr(), c[:, keep_x].tocsr()
    nk = len(keep_x)
    comps = _components(lay, scn.order, scn.dim, keep_x) if not roots.size else np.zeros((0, 0))
    # the candidates: per component, every agent alike (orthonormal columns)
    cand = sp.csr_matrix((np.full(comps.size, 1 / math.sqrt(lay.agents)),
                          (comps.ravel(), np.repeat(np.arange(len(comps)), lay.agents))),
                         shape=(nk, len(comps)))
    c_scale = max(1.0, float(sla.norm(cx, 1)))
    w = _null_thin(np.asarray((cx @ cand).todense()), c_scale) if len(comps) else np.zeros((0, 0))
    v = np.asarray(cand @ w) if w.size else np.zeros((nk, 0))
    while v.shape[1]:
        av = np.asarray(axx @ v)
        keep_w = _null_thin(av - v @ (v.T @ av), scale)
        if keep_w.shape[1] == v.shape[1]:
            break
        v, w = v @ keep_w, w @ keep_w
    r = v.shape[1]
    unseen_values = [theta_values, root_values]
    if r:
        unseen_values.append(np.linalg.eigvals(v.T @ np.asarray(axx @ v)))
        # coordinates y_i = x_i - x_ref (per component), and m = x_ref; S: (y, m) -> x
        ref = comps[:, -1]
        others = comps[:, :-1]
        y_index = np.full(nk, -1)
        is_ref = np.zeros(nk, dtype=bool)
        is_ref[ref] = True
        y_index[~is_ref] = np.arange(nk - len(ref))
        ny = nk - len(ref)
        # S = [S_y, S_m]: x_{i,c} = y_{i,c} + m_c, x_{ref,c} = m_c
        s_rows = np.concatenate([np.flatnonzero(~is_ref), comps.ravel()])
        s_cols = np.concatenate([y_index[~is_ref],
                                 ny + np.repeat(np.arange(len(comps)), lay.agents)])
        s_mat = sp.csr_matrix((np.ones(len(s_rows)), (s_rows, s_cols)), shape=(nk, nk))
        # T = S^-1: y_{i,c} = x_{i,c} - x_{ref,c}, m_c = x_{ref,c}
        t_rows = np.concatenate([y_index[others.ravel()], y_index[others.ravel()],
                                 ny + np.arange(len(comps))])
        t_cols = np.concatenate([others.ravel(), np.repeat(ref, others.shape[1]), ref])
        t_vals = np.concatenate([np.ones(others.size), -np.ones(others.size),
                                 np.ones(len(comps))])
        t_mat = sp.csr_matrix((t_vals, (t_rows, t_cols)), shape=(nk, nk))
        w_perp = _null(w.T, 1.0)  # the complement of W in the components' space
        e_mat = sp.block_diag([sp.identity(ny), sp.csr_matrix(w_perp)]).tocsr()
        quotient = (e_mat.T @ (t_mat @ axx @ s_mat) @ e_mat).tocsr()
        back = (s_mat @ e_mat).tocsr()  # quotient coordinates -> a representative x
    else:
        quotient, back = axx, sp.identity(nk, format="csr")
    try:
        values, vectors, how = _arpack(quotient, SPARSE_EIGENVALUES, sampled)
    except (sla.ArpackNoConvergence, sla.ArpackError) as exc:
        raise too_large(scn, delay, f"ARPACK did not converge on its sparse quotient "
                        f"({exc.args[0] if exc.args else exc})") from exc
    states = np.asarray(back @ vectors)
    if r:
        states = states - v @ (v.T @ states)  # the representative orthogonal to V (dense Q)
    states /= np.maximum(np.linalg.norm(states, axis=0), 1e-300)
    c_norm = math.sqrt(float(sla.eigsh((cx @ cx.T).tocsr(), k=1, which="LA",
                                       return_eigenvectors=False)[0]))
    edge = np.linalg.norm(np.asarray(cx @ states), axis=0)
    seen = edge > HIDDEN_TOL * c_norm
    if len(comps):
        share = (np.sum(np.abs(np.asarray(cand.T @ states)) ** 2, axis=0)
                 / np.maximum(np.sum(np.abs(states) ** 2, axis=0), 1e-300))
        seen &= share < COMMON_SHARE
    # the two searches overlap: one eigenvalue once (a conjugate pair stays a pair)
    order = np.argsort(-(np.abs(values) if sampled else values.real))
    distinct: list[int] = []
    for i in order:
        if not any(abs(values[i] - values[j]) <= 1e-9 * max(1.0, abs(values[j]))
                   for j in distinct):
            distinct.append(i)
    distinct_arr = np.array(distinct, dtype=int)
    hidden = values[distinct_arr][~seen[distinct_arr]]
    seen_idx = distinct_arr[seen[distinct_arr]]
    if seen_idx.size == 0:
        raise too_large(scn, delay, f"none of the {len(distinct_arr)} eigenvalues ARPACK "
                        "computed on its sparse quotient is seen by an edge error")
    best = int(seen_idx[0])
    lam = complex(values[best])
    value = abs(lam) if sampled else lam.real
    near = abs(value - 1.0) if sampled else abs(value) / max(1.0, float(np.max(np.abs(values))))
    if near <= SPARSE_MARGIN:
        raise too_large(scn, delay, f"its sparse verdict {value:.12g} is within "
                        f"{SPARSE_MARGIN:g} of the threshold (ARPACK's accuracy)")
    vec = np.zeros(lay.size, dtype=complex)
    vec[keep_x] = states[:, best]
    agent_share = np.array([np.linalg.norm(vec[lay.x(i)]) for i in range(lay.agents)])
    edge_share = np.linalg.norm((c @ vec).reshape(scn.graph.m, scn.dim), axis=1)
    dominant = {"agents": _named(agent_share), "edges": _named(edge_share),
                "eigenvalue": [lam.real, lam.imag]}
    if sampled:
        dominant |= {"growth_per_sample": abs(lam),
                     "frequency_hz": abs(math.atan2(lam.imag, lam.real)) * rate / (2 * math.pi)}
    else:
        dominant["frequency_hz"] = abs(lam.imag) / (2 * math.pi)
    unseen = np.concatenate([*unseen_values, hidden])
    growth = np.abs(unseen) if sampled else unseen.real
    n_th = len(keep_t)
    excluded = excluded_modes(r, n_th, int(roots.size), len(hidden), growth,
                              f"the team moving together ({len(hidden)} among the "
                              f"{len(distinct_arr)} eigenvalues computed: common motion "
                              "under unequal estimates)")
    excluded.update(computed=int(len(distinct_arr)), searches=how)
    return SparseVerdict(rate, float(value), dominant, excluded)


def seen_verdict(lz: Linearization, rate: float | None, delay: int = 0,
                 basis: tuple[np.ndarray, np.ndarray] | None = None,
                 ring: RingBlocks | None = None) -> Verdict | RingVerdict:
    """:func:`verdict` up to DENSE_STATES states; above, :func:`ring_verdict` for a ring of
    identical agents (``ring``: its verified blocks), else :func:`sparse_verdict` (which
    raises :class:`TooLarge` where it cannot decide; up to DENSE_FALLBACK_STATES the dense
    :func:`verdict` decides then)."""
    scn = lz.scenario
    if state_count(scn, delay if rate is not None else 0) <= DENSE_STATES:
        return verdict(lz, rate, delay, basis)
    ring = ring or ring_blocks(lz)
    if ring is None:
        try:
            return sparse_verdict(lz, rate, delay)
        except TooLarge:
            if state_count(scn, delay if rate is not None else 0) > DENSE_FALLBACK_STATES:
                raise
            return verdict(lz, rate, delay, basis)  # the reference path, slower
    return ring_verdict(lz, ring, rate, delay)


@dataclass(frozen=True)
class RateBound:
    """The smallest rate with spectral radius < 1 (None: not even HIGHEST_HZ)."""

    rate_hz: float | None
    below_range: bool  # stable at LOWEST_HZ already: the rate is at most LOWEST_HZ
    unstable_hz: float | None  # the bracket's unstable end
    radius_below: float | None  # the spectral radius there
    evaluations: int
    limited_by: str = "stability"  # what fails at the unstable end: "stability" or "noise"


def steady_rate(lz: Linearization, delay: int = 0,
                radius: Callable[[float], float] | None = None,
                noise: Sequence[float] | None = None) -> RateBound:
    """Scan GRID_POINTS log-spaced rates down from HIGHEST_HZ to the first that fails, then
    bisect (geometrically) to RATE_RTOL: the rate above which every scanned rate holds. A
    rate holds when the spectral radius is < 1 and, with ``noise``, the predicted final
    margin is at least NOISE_SIGMAS standard deviations of the measured edge error."""
    basis: list = [None]
    ring = (ring_blocks(lz) if radius is None
            and state_count(lz.scenario, delay) > DENSE_STATES else None)

    def check(rate: float) -> tuple[bool, float, str]:
        if radius is not None:
            r = radius(rate)
            return r < 1.0, r, "stability"
        v = seen_verdict(lz, rate, delay, basis[0], ring)
        if isinstance(v, Verdict):
            basis[0] = (v.modes.v, v.modes.q)
        if v.value >= 1.0:
            return False, v.value, "stability"
        if noise is not None and any(noise):
            if not isinstance(v, Verdict):
                raise too_large(lz.scenario, delay, "the noise prediction needs the dense "
                                "covariance")
            if stationary_noise(v, lz, noise).margin_in_std < NOISE_SIGMAS:
                return False, v.value, "noise"
        return True, v.value, "stability"

    grid = np.geomspace(HIGHEST_HZ, LOWEST_HZ, GRID_POINTS)
    count = 0
    stable_at = None
    for rate in grid:
        ok, r, why = check(float(rate))
        count += 1
        if not ok:
            if stable_at is None:
                return RateBound(None, False, float(rate), r, count, why)
            return _bisect(check, float(rate), stable_at, r, why, RATE_RTOL, count)
        stable_at = float(rate)
    return RateBound(LOWEST_HZ, True, None, None, count)


def _gaussian_tail(z: np.ndarray) -> np.ndarray:
    """P(X > z) for a standard normal X, accurate far in the tail."""
    return scipy.special.ndtr(-z)


@dataclass(frozen=True, eq=False)
class NoisePrediction:
    """Stationary edge-error statistics under the deployment's measurement noise."""

    std: np.ndarray  # (m, d) of the true edge errors
    measured_std: np.ndarray  # (m, d) of an agent's measurement of them (+ 2 noise[0]^2)
    margin_in_std: float  # the final margin in measured_std (the stop cue fires there)
    at: dict  # edge, axis, side
    exceedance_per_sample: float
    expected_first_exit_s: float  # inf when the crossing rate underflows

    def to_dict(self) -> dict:
        """The report's noise fields of ``steady_state``."""
        return {"predicted_std": self.std.tolist(),
                "predicted_measured_std": self.measured_std.tolist(),
                "margin_in_std": self.margin_in_std,
                "margin_in_std_at": self.at,
                "exceedance_per_sample": self.exceedance_per_sample,
                "expected_first_exit_s": self.expected_first_exit_s}


def final_bounds(scn: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) at t -> infinity per edge (m,)."""
    t = steady_time(scn)
    pairs = [p.bounds(t) for p in scn.performance]
    return (np.array([float(lo) for lo, _ in pairs]), np.array([float(up) for _, up in pairs]))


def _exceedance(mean: np.ndarray, std: np.ndarray, lower: np.ndarray, upper: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per edge and axis (..., m, d): the margins to each bound in standard deviations
    (lower side, upper side) and the probability of being outside at one sample."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z_low = np.where(std > 0, (mean - lower[..., None]) / std, np.inf)
        z_up = np.where(std > 0, (upper[..., None] - mean) / std, np.inf)
    return z_low, z_up, _gaussian_tail(z_low) + _gaussian_tail(z_up)


def stationary_noise(v: Verdict, lz: Linearization, noise: Sequence[float]) -> NoisePrediction:
    """The stationary covariance of the seen part under the noise, its edge errors' standard
    deviations, the final funnel margin in them, the per-sample probability of being outside
    (union over edges, axes and sides) and the expected time to the first exit (Rice's
    up-crossing rate of a Gaussian sequence, with the derivative variance from the lag-one
    covariance, summed over every edge, axis and side: a Poisson approximation for rare
    exits)."""
    assert v.rate is not None and v.gamma is not None
    scn = lz.scenario
    q = v.modes.q
    noise_in = q.T @ v.gamma @ noise_covariance(lz, noise) @ v.gamma.T @ q
    p = scipy.linalg.solve_discrete_lyapunov(v.modes.reduced, noise_in)
    cq = v.edges @ q
    cov = cq @ p @ cq.T
    lag = cq @ v.modes.reduced @ p @ cq.T
    var = np.clip(np.diag(cov), 0.0, None)
    std = np.sqrt(var).reshape(scn.graph.m, scn.dim)
    # what an agent measures of an edge: the true error plus its two position readings' noise
    var_measured = var + 2 * float(noise[0]) ** 2
    measured = np.sqrt(var_measured).reshape(scn.graph.m, scn.dim)
    lower, upper = final_bounds(scn)
    zeros = np.zeros_like(std)
    z_low, z_up, outside = _exceedance(zeros, measured, lower, upper)
    sides = np.stack([z_low, z_up])
    k = int(np.argmin(sides))
    side, edge, axis = np.unravel_index(k, sides.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho1 = np.where(var_measured > 0, np.diag(lag) / var_measured, 1.0).reshape(
            scn.graph.m, scn.dim)
    # up-crossings per second of level z sigma: sqrt(2 (1 - rho1)) rate / (2 pi) exp(-z^2/2)
    base = np.sqrt(np.clip(2 * (1 - rho1), 0.0, None)) * v.rate / (2 * math.pi)
    with np.errstate(over="ignore", under="ignore"):
        crossings = float(np.sum(base * (np.exp(-0.5 * np.minimum(z_low, 1e3) ** 2)
                                         + np.exp(-0.5 * np.minimum(z_up, 1e3) ** 2))))
    return NoisePrediction(std, measured, float(sides.flat[k]),
                           {"edge": int(edge) + 1, "axis": int(axis) + 1,
                            "side": "lower" if side == 0 else "upper"},
                           float(np.sum(outside)),
                           1.0 / crossings if crossings > 0 else math.inf)


@dataclass(frozen=True, eq=False)
class TransientNoise:
    """The covariance propagated along a noise-free sampled run (EKF prediction step)."""

    t: np.ndarray  # (K,)
    std: np.ndarray  # (K, m, d) of the true edge errors
    margin_in_std: np.ndarray  # (K,) min over edges, axes and sides, in the measured std
    exceedance: np.ndarray  # (K,) per-sample probability of being outside (union)

    def summary(self, steady: NoisePrediction | None) -> dict:
        """The worst point, where leaving first becomes likely, and which regime decides."""
        k = int(np.argmin(self.margin_in_std))
        likely = np.nonzero(self.exceedance >= LIKELY)[0]
        out = {"min_margin_in_std": float(self.margin_in_std[k]), "at_t": float(self.t[k]),
               "max_exceedance_per_sample": float(np.max(self.exceedance)),
               "first_likely_t": float(self.t[likely[0]]) if likely.size else None,
               "expected_samples_outside": float(np.sum(self.exceedance))}
        if steady is not None:
            out["decided_by"] = ("transient" if self.margin_in_std[k] < 0.9 * steady.margin_in_std
                                 else "steady_state")
        return out


def propagate_noise(lin: Linearizer, times: np.ndarray, x: np.ndarray, theta_hat: np.ndarray,
                    theta: np.ndarray, rate: float, noise: Sequence[float], delay: int = 0,
                    progress: Callable[[float], None] | None = None) -> TransientNoise:
    """The covariance of the sampled loop's state along a noise-free run recorded at every
    sample: times (K,), x (K, N, n*d), theta_hat (K, N, nu); P_0 = 0 (the start is known),
    P_{k+1} = Phi_k P_k Phi_k^T + Gamma_k Sigma Gamma_k^T with the Jacobians at sample k."""
    with threadpool_limits(1):
        return _propagate(lin, times, x, theta_hat, theta, rate, noise, delay, progress)


def _propagate(lin: Linearizer, times: np.ndarray, x: np.ndarray, theta_hat: np.ndarray,
               theta: np.ndarray, rate: float, noise: Sequence[float], delay: int,
               progress: Callable[[float], None] | None) -> TransientNoise:
    scn = lin.scenario
    lzs = linearize_at(lin, times, x, theta_hat, theta, delay)
    first = sampled_map(lzs[0], rate, delay)
    lay = first[2]
    # without a tree root's own motion, or else the team's common motion (as the steady
    # state excludes them): where it is unstable (the friction's negative slope at rest
    # under an estimate below theta) its linear prediction grows without bound while the
    # edge errors see little or nothing of it
    roots = root_coordinates(lay, lzs[0].neighbours)
    if roots.size:
        q = np.eye(lay.size)[:, np.setdiff1d(np.arange(lay.size), roots)]
    else:
        motion = common_motion(lay, scn.order, scn.dim)[:, :(delay + 1) * scn.order * scn.dim]
        q = _null(motion.T, 1.0)
    c = edge_map(scn, lay) @ q
    sigma = noise_covariance(lzs[0], noise)
    cov = np.zeros((q.shape[1], q.shape[1]))
    var = np.zeros((len(times), scn.graph.m * scn.dim))
    for k in range(len(times) - 1):
        a, g, _ = first if k == 0 else sampled_map(lzs[k], rate, delay)
        a, g = q.T @ a @ q, q.T @ g
        cov = a @ cov @ a.T + g @ sigma @ g.T
        var[k + 1] = np.einsum("ij,jk,ik->i", c, cov, c)
        if progress is not None and k % 500 == 0:
            progress(k / len(times))
    std = np.sqrt(np.clip(var, 0.0, None)).reshape(len(times), scn.graph.m, scn.dim)
    measured = np.sqrt(std ** 2 + 2 * float(noise[0]) ** 2)  # as stationary_noise
    errors = scn.edge_errors(x[:, :, :scn.dim], times)
    lower = np.empty((len(times), scn.graph.m))
    upper = np.empty_like(lower)
    for k, perf in enumerate(scn.performance):
        lower[:, k], upper[:, k] = perf.bounds(times)
    z_low, z_up, outside = _exceedance(errors, measured, lower, upper)
    margin = np.minimum(z_low, z_up).reshape(len(times), -1).min(axis=1)
    return TransientNoise(times, std, margin, outside.reshape(len(times), -1).sum(axis=1))


@dataclass(frozen=True, eq=False)
class Certificate:
    """The steady-state verdict of one deployment (rate None: continuous time) over a set of
    estimates at the operating point: the worst one decides and is named."""

    rate: float | None
    delay: int
    value: float  # spectral radius (sampled) or max real eigenvalue (continuous), worst
    theta_hat_used: str
    candidates: tuple[dict, ...]  # per estimate: label, value, rate_hz
    rate_bound: RateBound | None
    dominant: dict
    excluded: dict
    noise: NoisePrediction | None = None
    transient: dict | None = None
    periodic: dict | None = None  # a periodic manoeuvre's monodromy (certify_periodic)
    skipped: tuple[dict, ...] = ()  # estimates not certified (TooLarge), with why
    rate_skipped: tuple[dict, ...] = ()  # estimates certified without a rate search, with why

    @property
    def stable(self) -> bool:
        """The verdict holds for every estimate: an estimate not computed (``skipped``) is
        not certified, so the check does not pass (docs/scaling.md); a periodic manoeuvre's
        amplification within its period must also keep its bound."""
        if self.periodic is not None and not self.periodic["amplification_ok"]:
            return False
        return (self.value < 1.0 if self.rate is not None else self.value < 0.0) \
            and not self.skipped

    @property
    def rate_hz(self) -> float | None:
        return self.rate_bound.rate_hz if self.rate_bound is not None else None

    def to_dict(self) -> dict:
        """report.json's ``steady_state`` (SPEC section 4)."""
        out: dict = {"stable": self.stable, "theta_hat_used": self.theta_hat_used,
                     "candidates": list(self.candidates), "dominant_mode": self.dominant,
                     "excluded_modes": self.excluded, "delay": self.delay}
        if self.rate is not None:
            out |= {"rate": self.rate, "spectral_radius": self.value}
        else:
            out |= {"max_real_eigenvalue": self.value}
        if self.rate_bound is not None:
            out |= {"rate_hz": self.rate_bound.rate_hz,
                    "rate_limited_by": self.rate_bound.limited_by,
                    "rate_below_range": self.rate_bound.below_range,
                    "rate_bracket": [self.rate_bound.unstable_hz, self.rate_bound.rate_hz]}
        if self.noise is not None:
            out |= self.noise.to_dict()
        if self.transient is not None:
            out["transient"] = self.transient
        if self.periodic is not None:
            out["periodic"] = self.periodic
        if self.skipped:
            out["skipped"] = list(self.skipped)
        if self.rate_skipped:
            out["rate_skipped"] = list(self.rate_skipped)
        return out

    def detail(self) -> str:
        """The steady_state check's one line."""
        what = (f"spectral radius {self.value:.6g} at {self.rate:g} Hz" if self.rate is not None
                else f"max real eigenvalue {self.value:.6g}")
        others = [f"{c['label']} {c['value']:.6g}" for c in self.candidates
                  if c["label"] != self.theta_hat_used and "value" in c]
        where = ("at the converged formation (beta = beta_inf)" if self.periodic is None else
                 f"along the converged orbit over its period {self.periodic['period_s']:.6g} s "
                 f"(monodromy of {self.periodic['samples']} samples; per-sample growth)")
        text = (f"the loop linearized {where}: {what} "
                f"with theta_hat = {self.theta_hat_used}"
                + (f" ({', '.join(others)})" if others else "")
                + f"; {self.excluded['count']} unseen mode(s) excluded")
        if self.rate_hz is not None:
            text += (f"; stable from {self.rate_hz:.5g} Hz" if not self.rate_bound.below_range
                     else f"; stable down to {LOWEST_HZ:g} Hz")
            if self.rate_bound.limited_by == "noise":
                text += (f" (with this noise: the final margin >= {NOISE_SIGMAS:g} standard "
                         "deviations of the measured edge error from there)")
        elif self.rate_bound is not None and self.rate_bound.limited_by == "noise":
            text += (f"; with this noise no rate up to {HIGHEST_HZ:g} Hz keeps "
                     f"{NOISE_SIGMAS:g} standard deviations of final margin")
        elif self.rate_bound is not None:
            text += f"; unstable even at {HIGHEST_HZ:g} Hz"
        if self.periodic is not None:
            per = self.periodic
            text += (f"; largest amplification within a period e^{per['log_amplification']:.3g}"
                     f" (t = {per['amplification_window_s'][0]:.4g} .. "
                     f"{per['amplification_window_s'][1]:.4g} s of it), allowed "
                     f"e^{per['log_amplification_limit']:.3g} (a {per['perturbation_floor']:g} "
                     f"perturbation within {AMPLIFIED_SHARE:g} of the funnel margin)")
        grows = self.value >= 1.0 if self.rate is not None else self.value >= 0.0
        amplifies = self.periodic is not None and not self.periodic["amplification_ok"]
        if (grows or amplifies) and self.dominant.get("edges"):
            text += (f"; growing mode on edge(s) {self.dominant['edges'][:4]}, agent(s) "
                     f"{self.dominant['agents'][:4]}")
        for skip in self.skipped:
            text += f"; theta_hat = {skip['label']} {skip['skipped']}"
        for skip in self.rate_skipped:
            text += f"; the rate of theta_hat = {skip['label']} {skip['reason']}"
        growth = self.excluded.get("largest_growth")
        if growth is not None and (growth > 1.0 + 1e-9 if self.rate is not None else growth > 1e-9):
            text += (f"; note: an unseen mode grows ({growth:.4g}"
                     f"{' per sample' if self.rate is not None else ' /s'}): the team drifts "
                     "together, which no edge error shows")
        return text


def estimates(scn: Scenario, final: np.ndarray | None, bounds: bool = False
              ) -> list[tuple[str, np.ndarray]]:
    """The estimates a certificate covers: the run's final estimate (when given: where the
    run converged to), the true theta (where an estimate that goes on converging would go)
    and, with ``bounds`` and the projection law, its bounds' two corners theta_min and
    theta_max (the rate search: every estimate the projection allows); duplicates once. The
    initial estimate is not an operating point: the run leaves it while the formation is far
    from converged."""
    items = ([("final", np.asarray(final, dtype=float))] if final is not None else []) + [
        ("true", np.asarray(scn.theta, dtype=float))]
    if bounds and scn.adaptation_law == "projection":  # the estimates it allows lie inside
        items += [("theta_min", np.asarray(scn.theta_min, dtype=float)),
                  ("theta_max", np.asarray(scn.theta_max, dtype=float))]
    out: list[tuple[str, np.ndarray]] = []
    for label, value in items:
        value = value.reshape(scn.agents, scn.nu)
        if not any(np.array_equal(value, v) for _, v in out):
            out.append((label, value))
    return out


def certify(lin: Linearizer, theta: np.ndarray, rate: float | None, delay: int = 0,
            theta_hats: Sequence[tuple[str, np.ndarray]] = (), find_rate: bool = True,
            noise: Sequence[float] | None = None,
            rate_hats: Sequence[tuple[str, np.ndarray]] | None = None,
            sparse_search: bool = True) -> Certificate:
    """The steady-state certificate with true theta (N, nu) over the estimates
    ``theta_hats`` (label, (N, nu)); the worst decides. ``find_rate``: also the smallest
    stable rate (the largest over ``rate_hats``, default ``theta_hats``); ``noise``
    (sampled, nonzero): the stationary prediction at the first estimate (the run's own
    operating point). ``sparse_search`` False: an estimate whose verdict takes the sparse path
    (:func:`sparse_verdict`, seconds per rate) gets its verdict but no rate search (listed in
    ``rate_skipped``)."""
    scn = lin.scenario
    theta = np.asarray(theta, dtype=float).reshape(scn.agents, scn.nu)
    with threadpool_limits(1):  # small dense matrices: threads only contend
        rows = []
        skipped: list[dict] = []
        labels = {label for label, _ in theta_hats}
        for label, th in [*theta_hats, *((k, t) for k, t in (rate_hats or ())
                                         if k not in labels)]:
            try:
                rows.append((label, *_row(lin, th, theta, rate, delay, label in labels,
                                          find_rate, noise, sparse_search)))
            except TooLarge as exc:  # this estimate's blocks differ: said, never guessed
                skipped.append({"label": label, "skipped": str(exc)})
        if not any(r[2] is not None for r in rows):
            raise TooLarge(skipped[0]["skipped"])
        bounds = [r[3] for r in rows if r[3] is not None]
        listed = tuple({"label": r[0], **({"value": r[2].value} if r[2] is not None else {}),
                        **({"rate_hz": r[3].rate_hz} if r[3] is not None else {}),
                        **({"rate_skipped": r[4]} if r[4] else {})}
                       for r in rows) + tuple(skipped)
        rate_skipped = tuple({"label": r[0], "reason": r[4]} for r in rows if r[4])
        rows = [r for r in rows if r[2] is not None]
        worst = max(rows, key=lambda r: r[2].value)
        label, lz, v, _, _ = worst
        bound = None
        if bounds:
            bound = (next((b for b in bounds if b.rate_hz is None), None)
                     or max(bounds, key=lambda b: b.rate_hz))
        prediction = None
        own = rows[0][2]
        if noise is not None and rate is not None and any(noise) and own.stable:
            if not isinstance(own, Verdict):
                raise too_large(scn, delay, "the noise prediction needs the dense covariance")
            prediction = stationary_noise(own, rows[0][1], noise)
        if isinstance(v, Verdict):
            dominant, excluded = _dominant(v, scn), describe_unseen(v)
        else:
            dominant, excluded = v.dominant, v.excluded
        return Certificate(rate, delay, v.value, label, listed, bound, dominant, excluded,
                           prediction, skipped=tuple(skipped), rate_skipped=rate_skipped)


def _row(lin: Linearizer, th: np.ndarray, theta: np.ndarray, rate: float | None, delay: int,
         judge: bool, find_rate: bool, noise: Sequence[float] | None,
         sparse_search: bool = True) -> tuple:
    """(linearization, verdict if judge, rate bound if find_rate, why the rate search was
    skipped or "") at estimate th: a pure function of its inputs, kept on the linearizer (a
    campaign's runs share the true theta's row; each run's final estimate is its own)."""
    noise = tuple(noise) if noise is not None and rate is not None else None
    th = np.asarray(th, dtype=float)
    key = _row_key(th, theta, rate, delay, judge, find_rate, noise, sparse_search)
    if key not in lin._rows:
        lz = operating_point(lin, th, theta)
        v = seen_verdict(lz, rate, delay) if judge else None
        note = ""
        if (find_rate and not sparse_search and state_count(lin.scenario, delay) > DENSE_STATES
                and ring_blocks(lz) is None):
            find_rate = False
            note = ("not searched in a run: this estimate's verdict takes the sparse path "
                    "(ARPACK, seconds per rate at 1,000 agents); --find-rate searches it")
        bound = steady_rate(lz, delay, noise=noise) if find_rate else None
        if len(lin._rows) >= ROWS_KEPT:
            lin._rows.pop(next(iter(lin._rows)), None)
        lin._rows[key] = (lz, v, bound, note)
    return lin._rows[key]


def _row_key(th: np.ndarray, theta: np.ndarray, rate: float | None, delay: int, judge: bool,
             find_rate: bool, noise: tuple | None, sparse_search: bool = True) -> tuple:
    """The key of :func:`_row`'s cache (``noise`` as _row makes it: a tuple or None)."""
    # DENSE_STATES too: the same inputs above and below the scale cutoff are other verdicts;
    # sparse_search only changes a row with a rate search
    return (th.shape, th.tobytes(), theta.tobytes(), rate, delay, judge, find_rate, noise,
            DENSE_STATES, sparse_search or not find_rate)


@dataclass(frozen=True)
class NotApplicable:
    """The certificate of a moving formation (time-varying offsets, a leader or a funnel
    formula): the closed loop is not time-invariant at a fixed operating point, so the
    linearization at a converged formation (and the rate it certifies) does not exist.
    The steady_state check passes with this said; the rate search is the transient one."""

    rate: float | None
    reason: str = ("does not apply: the scenario moves without settling (a leader, or formulas "
                   "of t still changing at t = 1e4 s), so there is no fixed operating point to "
                   "linearize at, and no [formation] period is stated for the periodic "
                   "(monodromy) certificate")
    applies = False
    rate_hz = None
    rate_bound = None
    noise = None

    @property
    def stable(self) -> bool:
        return True  # nothing to refute; the simulated checks decide

    def to_dict(self) -> dict:
        """report.json's and rate.json's ``steady_state``: why there is none."""
        out: dict = {"applies": False, "stable": None, "reason": self.reason}
        return out | ({"rate": self.rate, "spectral_radius": None} if self.rate is not None
                      else {"max_real_eigenvalue": None})

    def detail(self) -> str:
        """The steady_state check's one line."""
        return self.reason


@dataclass(frozen=True)
class NotComputed(NotApplicable):
    """A certificate that exists but is not computed at this size (:class:`TooLarge`): not
    certified, so the steady_state check fails with the reason (never a guess)."""

    reason: str = "not computed"

    @property
    def stable(self) -> bool:
        return False

    def to_dict(self) -> dict:
        """report.json's ``steady_state``: NotApplicable's fields with computed false."""
        return super().to_dict() | {"computed": False}


def certificate(harness, scn: Scenario, final_theta_hat: np.ndarray | None = None,
                find_rate: bool = False,
                noise_free: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                periodic_search: bool = False) -> Certificate:
    """The certificate of one run of scn on the harness's controllers: at the run's rate
    (continuous: eigenvalues), over its final estimate and the true theta;
    with the deployment's noise, the stationary prediction, and along ``noise_free`` (times,
    x (K, N, n*d), theta_hat (K, N, nu) at every sample of the same run without noise) the
    propagated one. A periodic manoeuvre's rate search (tens of monodromies of T rate
    samples each) runs only with ``periodic_search`` (``--find-rate``), not in every run; so
    does the rate search of an estimate on the sparse path (:func:`sparse_verdict`)."""
    dep = scn.deployment
    if scn.moving and not settles(scn):
        if scn.period is None:
            return NotApplicable(dep.rate if dep else None)
        return periodic_certificate(harness, scn, final_theta_hat,
                                    find_rate and periodic_search)
    final = None
    if final_theta_hat is not None and np.all(np.isfinite(final_theta_hat)):
        final = final_theta_hat
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    lin = harness.linearizer()
    try:
        cert = certify(lin, theta, dep.rate if dep else None, dep.delay if dep else 0,
                       estimates(scn, final), find_rate, dep.noise if dep else None,
                       estimates(scn, final, bounds=True), sparse_search=periodic_search)
    except TooLarge as exc:
        return NotComputed(dep.rate if dep else None, str(exc))
    if noise_free is not None and dep is not None and any(dep.noise):
        if state_count(scn, dep.delay) > DENSE_STATES:
            return dataclasses.replace(cert, transient={"skipped": str(too_large(
                scn, dep.delay, "the propagated covariance is dense"))})
        times, x, theta_hat = noise_free
        transient = propagate_noise(lin, times, x, theta_hat, theta, dep.rate, dep.noise,
                                    dep.delay)
        cert = dataclasses.replace(cert, transient=transient.summary(cert.noise))
    return cert


# --- A campaign row's verdict (issue 21: a run's CPU near its C's) --------------------------

#: quick_certificate claims stability only when every eigenvalue of the quotient by an
#: earlier verdict's unseen subspace lies this far inside (real part below -QUICK_MARGIN *
#: max(1, ||A||_1) continuous, modulus below 1 - QUICK_MARGIN * max(1, ||Phi||_1) sampled).
#: The seen eigenvalues of the full verdict are among the eigenvalues of its own quotient, a
#: quotient of the same matrix by a subspace at least as large; the two are backward-stable
#: computations of eigenvalues (LAPACK's QR algorithm, each exact for a matrix within about
#: n eps ||A|| of its own), on subspaces invariant to SEEN_TOL: they differ by far less than
#: this margin unless an eigenvalue's condition number exceeds about 1e3. Closer calls (and
#: an unstable estimate) take the full verdict.
QUICK_MARGIN = 1e-6
#: ... and stops trying (for a rate and delay) once its bound has failed this many times more
#: often than it decided (the team's unstable common motion under unequal estimates, which
#: only the full verdict's modes exclude, in every run): then each run costs what it did
QUICK_GIVE_UP = 8


@dataclass(frozen=True)
class QuickCertificate:
    """:func:`quick_certificate`'s answer when every estimate's loop is stable by the margin:
    the verdict is ``stable`` (the full certificate's), its value and modes not computed."""

    rate: float | None
    delay: int
    bound: float  # the largest quotient eigenvalue's real part (continuous) or modulus
    theta_hat_used: str  # the estimate with that bound

    stable = True

    def to_dict(self) -> dict:
        """A campaign run's ``steady_state``: the verdict and the bound, no modes."""
        what = "spectral_radius_bound" if self.rate is not None else "max_real_eigenvalue_bound"
        return {"stable": True, "quick": True, "theta_hat_used": self.theta_hat_used,
                "delay": self.delay,
                what: self.bound if math.isfinite(self.bound) else None,  # none seen: None
                **({"rate": self.rate} if self.rate is not None else {})}

    def detail(self) -> str:
        """The steady_state check's one line."""
        what = (f"spectral radius <= {self.bound:.6g} at {self.rate:g} Hz"
                if self.rate is not None else f"max real eigenvalue <= {self.bound:.6g}")
        return (f"the loop linearized at the converged formation (beta = beta_inf): {what} "
                f"with theta_hat = {self.theta_hat_used} (the quotient by the unseen modes; "
                "python -m sim names the dominant mode)")


QUICK_SCATTER_ENTRIES = 20_000  # the operating column's entries mapped by probing, at most


def _quick_scatter(lin: Linearizer, keep: np.ndarray) -> tuple | None:
    """(base, src, dst): continuous_matrix(operating point)[keep][:, keep] is base plus the
    operating column's entries src placed at the flat positions dst. continuous_matrix
    places each entry of that column once, unscaled, the plants' before the agents' gains
    where both add to one place (found once per linearizer block by block, each by a column
    of distinct integers; checked bitwise on a random column); None for a structure's shared
    Jacobians, a column above QUICK_SCATTER_ENTRIES, or another placement."""
    key = ("quick_certificate scatter", keep.tobytes())
    if key not in lin._mapped:
        lin._mapped[key] = None
        if lin.numbers:
            return None
        if "operating" not in lin._mapped:
            lin._mapped["operating"] = _operating_function(lin)
        _f, _x0, shapes = lin._mapped["operating"]
        size = sum(r * c for r, c in shapes)
        if size > QUICK_SCATTER_ENTRIES:
            return None
        kept = np.ix_(keep, keep)

        def matrix(column: np.ndarray) -> np.ndarray:
            return continuous_matrix(_from_flat(lin, column, shapes))[0][kept]

        base = matrix(np.zeros(size))
        starts = np.cumsum([0] + [r * c for r, c in shapes])
        N = lin.scenario.agents
        srcs, dsts = [], []
        for b in [*range(N, len(shapes)), *range(N)]:  # the plants', then the agents' blocks
            column = np.zeros(size)
            column[starts[b]:starts[b + 1]] = np.arange(1.0, starts[b + 1] - starts[b] + 1.0)
            moved = (matrix(column) - base).ravel()
            where = np.flatnonzero(moved)
            entry = moved[where] - 1.0
            if (np.any(entry != np.round(entry)) or np.any(entry < 0)
                    or np.any(entry >= starts[b + 1] - starts[b])
                    or len(np.unique(entry)) != len(entry)):
                return None
            srcs.append(starts[b] + entry.astype(int))
            dsts.append(where)
        src, dst = np.concatenate(srcs), np.concatenate(dsts)
        column = np.random.default_rng(0).uniform(-1.0, 1.0, size)
        if not np.array_equal(matrix(column),
                              base + np.bincount(dst, column[src], base.size).reshape(base.shape)):
            return None
        lin._mapped[key] = (base, src, dst)
    return lin._mapped[key]


def _quick_bound(lin: Linearizer, th: np.ndarray, theta: np.ndarray, rate: float | None,
                 delay: int, basis: tuple) -> float | None:
    """The largest eigenvalue (real part, or modulus sampled) of the loop's quotient at
    estimate th by ``basis``'s unseen subspace (keep, C, V, Q of an earlier verdict at this
    rate and delay) when it is inside by QUICK_MARGIN; None when not (or V no longer
    invariant)."""
    keep, c, v, q = basis
    scatter = _quick_scatter(lin, keep) if rate is None else None
    if scatter is not None:  # the kept continuous matrix straight from the CasADi column
        base, src, dst = scatter
        f, x0, _shapes = lin._mapped["operating"]
        flat = np.asarray(f(x0, np.asarray(th, dtype=float).reshape(-1),
                            np.asarray(theta, dtype=float).reshape(-1))).reshape(-1)
        a = base + np.bincount(dst, flat[src], base.size).reshape(base.shape)
    else:
        lz = operating_point(lin, th, theta)
        a = continuous_matrix(lz)[0] if rate is None else sampled_map(lz, rate, delay)[0]
        a = a[np.ix_(keep, keep)]
    if not _still_invariant(a, c, v):
        return None
    values = np.linalg.eigvals(q.T @ a @ q) if q.shape[1] else np.zeros(0)
    margin = QUICK_MARGIN * max(1.0, float(np.linalg.norm(a, 1)))
    if rate is None:
        bound = float(np.max(values.real)) if len(values) else -math.inf
        return bound if bound < -margin else None
    bound = float(np.max(np.abs(values))) if len(values) else 0.0
    return bound if bound < 1.0 - margin else None


def quick_certificate(harness, scn: Scenario, final_theta_hat: np.ndarray | None = None
                      ) -> Certificate | NotApplicable | QuickCertificate:
    """What a campaign row keeps of :func:`certificate` (``harness, scn, final_theta_hat``,
    no rate search): its ``stable``, the same verdict, cheaper. Each estimate's loop is
    bounded on the quotient by an earlier run's unseen subspace (one matrix, its eigenvalues
    without vectors, no modes named) while that subspace is still invariant; a
    :class:`QuickCertificate` when every estimate is stable by QUICK_MARGIN, else (and for a
    first run, a moving formation, a loop above DENSE_STATES) the full certificate, whose
    unseen subspace later runs reuse. The true theta's row is computed once per campaign."""
    dep = scn.deployment
    rate, delay = (dep.rate, dep.delay) if dep is not None else (None, 0)
    if (scn.moving and not settles(scn)) or state_count(scn, delay) > DENSE_STATES:
        return certificate(harness, scn, final_theta_hat)
    final = None
    if final_theta_hat is not None and np.all(np.isfinite(final_theta_hat)):
        final = final_theta_hat
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    lin = harness.linearizer()
    noise = tuple(dep.noise) if dep is not None else None
    quick = lin._mapped.setdefault("quick_certificate", {})  # row key -> bound
    basis = lin._mapped.get(("quick_certificate", rate, delay))
    tally = lin._mapped.setdefault(("quick_certificate tally", rate, delay), [0, 0])
    if tally[1] > tally[0] + QUICK_GIVE_UP:  # [decided, failed]
        basis = None
    worst: tuple[float, str] | None = None
    items = [(label, th, _row_key(th, theta, rate, delay, True, False, noise))
             for label, th in estimates(scn, final)]
    if any(key in lin._rows and not lin._rows[key][1].stable for _, _, key in items):
        return certificate(harness, scn, final_theta_hat)  # an estimate known unstable
    with threadpool_limits(1):
        for label, th, key in items:
            if key in lin._rows:  # the full verdict of this estimate (the true theta's)
                bound = lin._rows[key][1].value
            elif key in quick:
                bound = quick[key]
            else:
                bound = (_quick_bound(lin, th, theta, rate, delay, basis)
                         if basis is not None else None)
                if basis is not None:
                    tally[bound is None] += 1
                if bound is None:  # the full verdict decides (and lends its subspace)
                    cert = certificate(harness, scn, final_theta_hat)
                    v = lin._rows.get(key, (None, None))[1]
                    if isinstance(v, Verdict):
                        lin._mapped[("quick_certificate", rate, delay)] = (
                            v.keep, v.edges, v.modes.v, v.modes.q)
                    return cert
                if len(quick) >= ROWS_KEPT:
                    quick.pop(next(iter(quick)))
                quick[key] = bound
            if worst is None or bound > worst[0]:
                worst = (bound, label)
    assert worst is not None  # the true theta is always an estimate
    return QuickCertificate(rate, delay, worst[0], worst[1])


def radius_curves(harness, scn: Scenario, final_theta_hat: np.ndarray | None,
                  rates: Sequence[float]) -> dict[str, list[float]]:
    """The seen spectral radius against the rate for each estimate of :func:`estimates`
    (for the rate figure)."""
    lin = harness.linearizer()
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    delay = scn.deployment.delay if scn.deployment else 0
    out = {}
    with threadpool_limits(1):
        for label, th in estimates(scn, final_theta_hat):
            lz = operating_point(lin, th, theta)
            try:
                out[label] = [seen_verdict(lz, float(r), delay).value for r in rates]
            except TooLarge:  # that estimate's certificate says so; no curve
                continue
    return out


# --- The periodic certificate (docs/rate-certificate.md, "A periodic manoeuvre") -------------

PERIOD_RTOL = 1e-9  # the formulas repeat to this, relative to their largest value over a period
PERIOD_CHECKS = 97  # times per period at which the repetition is checked (values, derivatives)
PERIOD_REPEATS = 3  # ... against each of this many later periods
#: the samples of one period the monodromy is built from, at most: a rate above
#: MAX_PERIOD_STEPS / T is not evaluated (the run's check says so; the rate search stops
#: there: 398 Hz for the pentagon's 62.8 s). A sample costs ~0.3 ms (Jacobians, ZOH, product)
MAX_PERIOD_STEPS = 25_000
CHUNK = 1024  # one-sample maps built at once
#: a period's maps (K size^2 numbers: 200 MB) up to this are kept between passes
CACHE_ENTRIES = 25_000_000
PERIODIC_CONFIRM = 2  # grid rates above the first stable one that must hold too


def _time_rows(scn: Scenario) -> list[tuple[str, tuple[str, ...]]]:
    """Every formula of t the closed loop reads, with where it is written."""
    rows = [(f"the offset of edge {k + 1}", row) for k, row in enumerate(scn.offset_terms)]
    if scn.leader_trajectory:
        rows.append(("leader.trajectory", tuple(scn.leader_trajectory)))
    rows += [(f"the funnel beta of edge {k + 1}", (p.beta_expr,))
             for k, p in enumerate(scn.performance) if p.beta_expr is not None]
    return rows


def orbit_start(scn: Scenario, period: float) -> float:
    """A multiple of the period at which every exponential beta(t) equals beta_inf."""
    decays = [p.decay for p in scn.performance if p.beta_expr is None and p.decay > 0]
    settled = EXP_ZERO / min(decays) if decays else 0.0
    return period * max(1.0, math.ceil(settled / period))


def period_mismatch(scn: Scenario, period: float) -> str | None:
    """None when every formula of t (values and derivatives up to order n) repeats with
    ``period`` to PERIOD_RTOL at PERIOD_CHECKS times of a period over PERIOD_REPEATS later
    periods; else what differs, where."""
    from codegen import reference
    t0 = orbit_start(scn, period)
    ts = t0 + period * np.arange(PERIOD_CHECKS) / PERIOD_CHECKS
    for where, row in _time_rows(scn):
        sig = reference.signal(row)
        for q in range(scn.order + 1):
            base = sig.values(ts, q)
            scale = max(1.0, float(np.max(np.abs(base))))
            for p in range(1, PERIOD_REPEATS + 1):
                diff = np.abs(sig.values(ts + p * period, q) - base)
                k = int(np.argmax(np.max(diff, axis=1)))
                if not float(np.max(diff)) <= PERIOD_RTOL * scale:
                    what = "its value" if q == 0 else f"its derivative of order {q}"
                    return (f"[formation] period = {period:.10g} s, but {where}: {what} at "
                            f"t = {ts[k]:.6g} s and {p} period(s) later differ by "
                            f"{float(np.max(diff)):.3g} (tolerance {PERIOD_RTOL:g} x "
                            f"{scale:.3g}): the formulas do not repeat with that period")
    return None


def periodic_orbit(scn: Scenario, period: float, steps: int, delay: int = 0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The converged orbit at ``steps`` evenly spaced times of one period (and ``delay``
    before it): every edge error 0, x_{i,q} = d^(q-1)/dt^(q-1) p^d_i; times (delay + steps,)
    from orbit_start - delay T / steps, x (delay + steps, N, n*d)."""
    n, d = scn.order, scn.dim
    tau = orbit_start(scn, period) + period * np.arange(-delay, steps) / steps
    x = np.zeros((len(tau), scn.agents, n * d))
    for i, sig in enumerate(scn.desired_positions):
        for q in range(n):
            x[:, i, q * d:(q + 1) * d] = sig.values(tau, q)
    return tau, x


def sampled_maps(lin: Linearizer, gains: Sequence[np.ndarray], plants: Sequence[np.ndarray],
                 rate: float, delay: int = 0) -> np.ndarray:
    """:func:`sampled_map`'s Phi at K points at once (K, size, size) from
    :func:`jacobian_arrays`' stacked pieces."""
    scn = lin.scenario
    N, nx, d, nu = scn.agents, scn.order * scn.dim, scn.dim, scn.nu
    h = 1.0 / rate
    lay = Layout(N, nx, nu, delay)
    count = plants[0].shape[0]
    phi = np.zeros((count, lay.size, lay.size))
    widths = [nx * (1 + len(nb)) for nb in lin.neighbours]
    for i in range(N):
        ad, bd = zoh_batched(plants[i], d, h)
        ku, kt = gains[i][:, :d], gains[i][:, d:]
        xi, ti = lay.x(i), lay.theta(i)
        phi[:, xi, xi] += ad
        blocks = [(lay.x(i), slice(0, nx))] + [
            (lay.x(j - 1, delay), slice(nx * (p + 1), nx * (p + 2)))
            for p, j in enumerate(lin.neighbours[i])]
        for target, cols in blocks:
            phi[:, xi, target] += bd @ ku[:, :, cols]
            phi[:, ti, target] += h * kt[:, :, cols]
        own = slice(widths[i], widths[i] + nu)
        phi[:, xi, ti] += bd @ ku[:, :, own]
        phi[:, ti, ti] += np.eye(nu) + h * kt[:, :, own]
    for slot in range(1, delay + 1):
        for i in range(N):
            phi[:, lay.x(i, slot), lay.x(i, slot - 1)] = np.eye(nx)
    return phi


EXPM_THETA = 0.25  # scaled to this 1-norm, the degree-EXPM_DEGREE Taylor remainder is < 1e-17
EXPM_DEGREE = 12


def expm_batched(m: np.ndarray) -> np.ndarray:
    """exp of each matrix of m (K, s, s) at once by scaling and squaring a Taylor polynomial
    (remainder <= theta^13 / 13! e^theta < 3e-18 at theta = 0.25 in the 1-norm); scipy's expm
    takes a stack too, but one matrix at a time (0.2 ms per 6 x 6 matrix, measured), too slow
    for the tens of thousands of maps of a period. Tested against scipy.linalg.expm."""
    norm = np.max(np.sum(np.abs(m), axis=-2), axis=-1)  # per matrix
    with np.errstate(divide="ignore"):
        squarings = np.maximum(0, np.ceil(np.log2(norm / EXPM_THETA))).astype(int)
    a = m / (2.0 ** squarings)[..., None, None]
    eye = np.eye(m.shape[-1])
    out = eye + a / EXPM_DEGREE
    for k in range(EXPM_DEGREE - 1, 0, -1):  # Horner: I + a/1 (I + a/2 (I + ...))
        out = eye + (a @ out) / k
    for r in range(int(np.max(squarings, initial=0))):  # each matrix its own squarings
        more = squarings > r
        out[more] = out[more] @ out[more]
    return out


def zoh_batched(plant: np.ndarray, d: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`zoh` of a stack of plants (K, nx, nx) with :func:`expm_batched`."""
    return zoh(plant, d, h, expm_batched)


def ordered_product(mats: np.ndarray) -> tuple[np.ndarray, float]:
    """(P, s) with mats[-1] @ ... @ mats[0] = exp(s) P: pairwise products level by level,
    each level rescaled to max |entry| 1 (no overflow over many samples)."""
    log = 0.0
    while len(mats) > 1:
        carry = mats[-1:] if len(mats) % 2 else mats[:0]
        even = mats[: len(mats) - len(carry)]
        mats = np.concatenate([even[1::2] @ even[0::2], carry])
        norms = np.max(np.abs(mats), axis=(1, 2))
        norms[norms == 0] = 1.0
        mats = mats / norms[:, None, None]
        log += float(np.sum(np.log(norms)))
    return mats[0], log


def _leader_edge_map(scn: Scenario, lay: Layout) -> np.ndarray:
    """C with the leader's edges [0, j] too: e~ = p_j - p_0(t) - e^d linearizes to p_j."""
    rows = [edge_map(scn, lay)]
    for j in scn.leader_followers:
        r = np.zeros((scn.dim, lay.size))
        r[:, lay.x(j - 1).start:lay.x(j - 1).start + scn.dim] = np.eye(scn.dim)
        rows.append(r)
    return np.vstack(rows)


@dataclass(frozen=True, eq=False)
class Monodromy:
    """The sampled loop over one period of the orbit: its seen Floquet multipliers."""

    rate: float
    period: float
    steps: int  # K = round(T rate) one-sample maps
    phase_error_s: float  # |K / rate - T|: the largest phase shift of a map's evaluation time
    value: float  # the seen per-sample growth exp(max log|mu| / K) (<1: stable)
    log_multiplier: float  # max log|mu| over the seen multipliers (-inf: none)
    dominant: dict
    excluded: dict
    log_amplification: float = 0.0  # log of the largest ||C Phi(k, j)||_2 found (a window)
    window_s: tuple[float, float] = (0.0, 0.0)  # that window's [start, end] in the period

    @property
    def stable(self) -> bool:
        return self.value < 1.0


def monodromy(lin: Linearizer, theta_hat: np.ndarray, theta: np.ndarray, rate: float,
              period: float, delay: int = 0, steps: int | None = None) -> Monodromy:
    """The monodromy of the sampled loop linearized along the converged orbit with estimate
    theta_hat (N, nu) (held: at e~ = 0 the adaptation is still) over one period of K =
    round(T rate) samples (``steps`` overrides K), the maps at K evenly spaced times of the
    period; its quotient by the modes no edge error sees at any sample (the largest subspace
    of the candidates inside ker C invariant under every map) and their multipliers."""
    with threadpool_limits(1):  # small dense matrices: threads only contend
        return _monodromy(lin, theta_hat, theta, rate, period, delay, steps)


def _monodromy(lin: Linearizer, theta_hat: np.ndarray, theta: np.ndarray, rate: float,
               period: float, delay: int, steps: int | None) -> Monodromy:
    scn = lin.scenario
    N, n, d, nu = scn.agents, scn.order, scn.dim, scn.nu
    K = steps if steps is not None else max(1, round(period * rate))
    lay = Layout(N, n * d, nu, delay)
    followers = set(scn.leader_followers)
    roots = root_coordinates(lay, [nb or ((0,) if i + 1 in followers else ())
                                   for i, nb in enumerate(lin.neighbours)])
    keep = np.setdiff1d(np.arange(lay.size), roots)
    c = _leader_edge_map(scn, lay)[:, keep]
    candidates = common_motion(lay, n, d)[keep]
    motion = (delay + 1) * n * d
    if roots.size or scn.leader_trajectory:  # the team moving together is seen (or held)
        candidates, motion = candidates[:, motion:], 0
    candidates = candidates[:, np.linalg.norm(candidates, axis=0) > 0]
    v = candidates @ _null(c @ candidates, max(1.0, float(np.linalg.norm(c, 1))))
    tau, x = periodic_orbit(scn, period, K, delay)
    th = np.broadcast_to(np.asarray(theta_hat, dtype=float).reshape(1, N, nu),
                         (len(tau), N, nu))
    theta = np.asarray(theta, dtype=float).reshape(N, nu)
    cache: list | None = [] if K * lay.size ** 2 <= CACHE_ENTRIES else None
    for _ in range(v.shape[1] + 1):
        q = _null(v.T, 1.0) if v.shape[1] else np.eye(len(keep))
        sweep = _sweep(lin, tau, x, th, theta, rate, delay, keep, roots, q, v, cache)
        w = _null(sweep["residual"], sweep["scale"]) if v.shape[1] else v[:0, :0]
        if w.shape[1] == v.shape[1]:
            break
        v = v @ w
    mu, vec = np.linalg.eig(sweep["seen"][0])
    full = q @ vec
    seen = np.linalg.norm(c @ full, axis=0) > HIDDEN_TOL * np.linalg.norm(c, 2)
    if motion:
        xs = slice(0, len(keep) - (candidates.shape[1] - motion))
        together, states = candidates[xs, :motion], full[xs]
        share = (np.sum(np.abs(together.T @ states) ** 2, axis=0)
                 / np.maximum(np.sum(np.abs(states) ** 2, axis=0), 1e-300))
        seen &= share < COMMON_SHARE
    with np.errstate(divide="ignore"):
        logs = np.log(np.abs(mu)) + sweep["seen"][1]
    best = float(np.max(logs[seen])) if np.any(seen) else -math.inf
    dominant: dict = {"agents": [], "edges": [], "growth_per_sample": None}
    if np.any(seen):
        k = int(np.flatnonzero(seen)[np.argmax(logs[seen])])
        vz = np.zeros(lay.size, dtype=complex)
        vz[keep] = full[:, k]
        agent_share = np.array([np.linalg.norm(vz[lay.x(i)]) for i in range(N)])
        m_all = len(scn.all_edges)
        edge_share = np.linalg.norm((c @ full[:, k]).reshape(m_all, d), axis=1)
        dominant = {"agents": _named(agent_share), "edges": _named(edge_share),
                    "growth_per_sample": math.exp(best / K),
                    "log_floquet_multiplier": best,
                    "multiplier_angle": float(np.angle(mu[k]))}
    hidden = logs[~seen]
    unseen_logs = [hidden]
    for key in ("unseen", "roots"):
        if sweep[key] is not None:
            with np.errstate(divide="ignore"):
                unseen_logs.append(np.log(np.abs(np.linalg.eigvals(sweep[key][0])))
                                   + sweep[key][1])
    logs_u = np.concatenate(unseen_logs)
    xs_kept = int(np.sum(keep < (delay + 1) * N * n * d))
    n_th = (int(np.sum(np.linalg.svd(v[xs_kept:], compute_uv=False) > 1 - 1e-6))
            if v.size else 0)
    parts = []
    if v.shape[1] - n_th:
        parts.append(f"the formation's common motion ({v.shape[1] - n_th}: every agent alike)")
    if n_th:
        parts.append(f"estimates the regressor does not feed along the orbit ({n_th})")
    if roots.size:
        parts.append(f"a tree root's own unforced motion ({roots.size})")
    if len(hidden):
        parts.append(f"the team moving together ({len(hidden)})")
    excluded = {"count": int(v.shape[1] + len(hidden) + roots.size),
                "common_motion": int(v.shape[1] - n_th), "theta_hat": n_th,
                "root": int(roots.size), "other": int(len(hidden)),
                "largest_growth": (math.exp(float(np.max(logs_u)) / K) if len(logs_u)
                                   else None),
                "description": "; ".join(parts) if parts else "none"}
    def reduced(index: int) -> np.ndarray:
        if sweep["reduced"] is not None:
            return sweep["reduced"][index]
        phi = _chunk(lin, tau, x, th, theta, rate, delay, index)[:, keep][:, :, keep]
        return q.T[None] @ phi @ q[None]

    amp, window = (_amplification(reduced, K, c @ q) if best < 0.0  # unstable: the
                   else (math.inf, (0, K)))  # multiplier decides already
    return Monodromy(rate, period, K, abs(K / rate - period),
                     math.exp(best / K) if best > -math.inf else 0.0, best, dominant, excluded,
                     amp, (window[0] * period / K, window[1] * period / K))


AMPLIFICATION_STARTS = 64  # starts j on an even grid of the period, then as many again
AMPLIFICATION_REFINE = 32  # ... evenly over the two grid intervals around the best start


def _amplification(chunk: Callable[[int], np.ndarray], steps: int, cq: np.ndarray
                   ) -> tuple[float, tuple[int, int]]:
    """log max ||C Phi(k, j)||_F over windows j < k <= j + one period and the best window:
    every start of an even grid of AMPLIFICATION_STARTS over the period is multiplied out
    over a period at once (batched), with C applied at every sample; then
    AMPLIFICATION_REFINE starts evenly over the grid intervals either side of the best one.
    The Frobenius norm bounds the 2-norm from above (by <= sqrt(rank)); the grid of starts
    from below (a burst that begins between two starts is entered late: the refinement's
    spacing, K / (16 AMPLIFICATION_STARTS) samples, times its growth rate). ``chunk(i)``: the
    seen maps of samples [i CHUNK, (i + 1) CHUNK) of the period."""
    held: dict[int, np.ndarray] = {}

    def at(k: int) -> np.ndarray:
        index = (k % steps) // CHUNK
        if index not in held:
            held.clear()
            held[index] = chunk(index)
        return held[index][(k % steps) - index * CHUNK]

    def run(starts: np.ndarray) -> tuple[float, tuple[int, int]]:
        s = cq.shape[1]
        starts = np.unique(starts % steps)
        p = np.zeros((len(starts), s, s))
        logs = np.zeros(len(starts))
        active = np.zeros(len(starts), dtype=bool)
        best, window = -math.inf, (0, 0)
        first, last = int(starts[0]), int(starts[-1])
        for k in range(first, first + 2 * steps):
            if k > last and not active.any():
                break  # every start has run its period
            new = starts == k % steps
            new &= (k - starts) < steps  # each start once
            p[new] = np.eye(s)
            active |= new
            idx = np.flatnonzero(active)
            if idx.size == 0:
                continue
            q = at(k) @ p[idx]
            n = np.max(np.abs(q), axis=(1, 2))
            n[n == 0] = 1.0
            q /= n[:, None, None]
            logs[idx] += np.log(n)
            p[idx] = q
            with np.errstate(divide="ignore"):
                value = logs[idx] + np.log(np.linalg.norm(cq[None] @ q, axis=(1, 2)))
            b = int(np.argmax(value))
            if value[b] > best:
                j = int(starts[idx[b]])
                best, window = float(value[b]), (j, j + (k - j) % steps + 1)
            ended = idx[((k - starts[idx]) % steps) + 1 >= steps]
            active[ended] = False
        return best, window

    grid = max(1, steps // AMPLIFICATION_STARTS)
    best, window = run(np.arange(0, steps, grid))
    fine = max(1, 2 * grid // AMPLIFICATION_REFINE)
    refined = run(np.arange(window[0] - grid, window[0] + grid + 1, fine))
    return max((best, window), refined)


def _named(share: np.ndarray) -> list[int]:
    """1-based indices with at least PARTICIPATION of the largest share, largest first."""
    top = float(np.max(share)) if share.size else 0.0
    return [int(i) + 1 for i in np.argsort(-share) if top > 0 and share[i] >= PARTICIPATION * top]


def _chunk(lin: Linearizer, tau: np.ndarray, x: np.ndarray, th: np.ndarray,
           theta: np.ndarray, rate: float, delay: int, index: int) -> np.ndarray:
    """The one-sample maps of samples [index CHUNK, (index + 1) CHUNK) of the orbit."""
    start, stop = index * CHUNK, min(len(tau) - delay, (index + 1) * CHUNK)
    part = slice(start, stop + delay)
    gains, plants = jacobian_arrays(lin, tau[part], x[part], th[part], theta, delay)
    return sampled_maps(lin, [g[delay:] for g in gains], [p[delay:] for p in plants], rate,
                        delay)


def _sweep(lin: Linearizer, tau: np.ndarray, x: np.ndarray, th: np.ndarray, theta: np.ndarray,
           rate: float, delay: int, keep: np.ndarray, roots: np.ndarray, q: np.ndarray,
           v: np.ndarray, cache: list | None = None) -> dict:
    """One pass over the period's maps: the ordered products of Q^T Phi Q (seen), V^T Phi V
    (unseen) and the roots' block, each as (P, log scale); the R factor of the stacked
    (I - V V^T) Phi V (V is invariant under every map iff it is 0) and the largest 1-norm.
    ``cache``: a list that keeps the maps for the next pass (empty on the first)."""
    K = len(tau) - delay
    acc: dict = {"seen": None, "unseen": None, "roots": None}
    residual = np.zeros((0, v.shape[1]))
    scale = 1.0
    kept: list[np.ndarray] = []

    def fold(key: str, mats: np.ndarray) -> None:
        p, log = ordered_product(mats)
        if acc[key] is not None:
            p, log2 = ordered_product(np.stack([acc[key][0], p]))
            log += acc[key][1] + log2
        acc[key] = (p, log)

    for index in range(-(-K // CHUNK)):
        if cache is not None and index < len(cache):
            full = cache[index]
        else:
            full = _chunk(lin, tau, x, th, theta, rate, delay, index)
            if cache is not None:
                cache.append(full)
        if roots.size:
            fold("roots", full[:, roots][:, :, roots])
        phi = full[:, keep][:, :, keep]
        scale = max(scale, float(np.max(np.sum(np.abs(phi), axis=1))))
        reduced = q.T[None] @ phi @ q[None]
        fold("seen", reduced)
        if cache is not None:
            kept.append(reduced)
        if v.shape[1]:
            pv = phi @ v[None]
            vt_pv = v.T[None] @ pv
            fold("unseen", vt_pv)
            res = (pv - v[None] @ vt_pv).reshape(-1, v.shape[1])
            residual = np.linalg.qr(np.vstack([residual, res]), mode="r")
    acc |= {"residual": residual, "scale": scale,
            "reduced": kept if cache is not None else None}
    return acc


PERIODIC_RTOL = 1e-3  # the periodic rate's bisection stops at this bracket ratio - 1
#: a periodic orbit can be Floquet-stable and still amplify a perturbation by e^27 within a
#: period (the pentagon at 105 Hz: the friction's negative slope where a velocity crosses 0);
#: a rate holds when the largest amplification found keeps the perturbations every run has
#: (this floor, or the deployment's noise) below this share of the smallest funnel margin
AMPLIFIED_SHARE = 0.1
#: the perturbations a run always has: double, the sampled run's integration error (rtol
#: 1e-10 on states of size ~1, 1e-12 measured as the error floor); float, its rounding of
#: states of size ~10 (6e-8 x 10 = 6e-7, rounded up)
PERTURBATION_FLOOR = {"double": 1e-12, "float": 1e-6}


def periodic_highest(period: float) -> float:
    """The highest rate whose monodromy is evaluated (MAX_PERIOD_STEPS samples a period)."""
    return min(HIGHEST_HZ, MAX_PERIOD_STEPS / period)


def periodic_rate(check: Callable[[float], tuple[bool, float, str]], period: float
                  ) -> RateBound:
    """The smallest stable rate of a periodic orbit: the GRID_POINTS log-spaced rates of
    [LOWEST_HZ, HIGHEST_HZ] up to :func:`periodic_highest` scanned upwards to the first
    that holds (``check(rate)``: (holds, per-sample growth, what fails)) whose next
    PERIODIC_CONFIRM grid rates hold too (a failing one restarts the scan above it), then
    geometric bisection below it to PERIODIC_RTOL. Upwards, because a monodromy costs
    T rate samples."""
    grid = [float(f) for f in np.geomspace(LOWEST_HZ, HIGHEST_HZ, GRID_POINTS)
            if f <= periodic_highest(period) * (1 + 1e-12)]
    count = 0
    values: dict[int, tuple[bool, float, str]] = {}

    def holds(i: int) -> bool:
        nonlocal count
        if i not in values:
            values[i] = check(grid[i])
            count += 1
        return values[i][0]

    i = 0
    while i < len(grid):
        if not holds(i):
            i += 1
            continue
        bad = next((j for j in range(i + 1, min(len(grid), i + 1 + PERIODIC_CONFIRM))
                    if not holds(j)), None)
        if bad is None:
            break
        i = bad + 1
    if i >= len(grid):
        last = values.get(len(grid) - 1, (False, None, "stability"))
        return RateBound(None, False, grid[-1] if grid else None, last[1], count, last[2])
    if i == 0:
        return RateBound(LOWEST_HZ, True, None, None, count)
    _, r_low, why = values[i - 1]
    return _bisect(check, grid[i - 1], grid[i], r_low, why, PERIODIC_RTOL, count)


def _bisect(check: Callable[[float], tuple], low: float, high: float, r_low: float | None,
            why: str, rtol: float, count: int) -> RateBound:
    """The rate bound between a failing ``low`` (its value r_low, failed check why) and a
    passing ``high``, bisected geometrically to ``rtol``; ``count``: the checks so far."""
    while high / low > 1 + rtol:
        mid = math.sqrt(low * high)
        ok, r, why_mid = check(mid)
        count += 1
        if not ok:
            low, r_low, why = mid, r, why_mid
        else:
            high = mid
    return RateBound(high, False, low, r_low, count, why)


def amplification_limit(scn: Scenario, period: float, floor: float) -> float:
    """log of the largest amplification a certified orbit may have: AMPLIFIED_SHARE of the
    smallest funnel margin along the orbit (where every e~ = 0) over the perturbation floor."""
    tau = orbit_start(scn, period) + period * np.arange(PERIOD_CHECKS) / PERIOD_CHECKS
    margin = min(float(min(np.min(-lo), np.min(up)))
                 for lo, up in (p.bounds(tau) for p in scn.performance))
    return math.log(AMPLIFIED_SHARE * margin / floor)


def perturbation_floor(real: str, noise: Sequence[float]) -> float:
    """The size of the perturbations a run always has (PERTURBATION_FLOOR of its precision)
    or the deployment's position noise, the larger."""
    return max(PERTURBATION_FLOOR[real], float(noise[0]) if noise else 0.0)


def certify_periodic(lin: Linearizer, theta: np.ndarray, rate: float, period: float,
                     delay: int = 0, theta_hats: Sequence[tuple[str, np.ndarray]] = (),
                     find_rate: bool = True,
                     rate_hats: Sequence[tuple[str, np.ndarray]] | None = None,
                     floor: float = PERTURBATION_FLOOR["double"]) -> Certificate:
    """:func:`certify` for a periodic manoeuvre: the monodromy over one period along the
    converged orbit at ``rate``, per estimate (the worst decides); a rate holds when the
    monodromy is stable and the largest amplification within a period keeps a perturbation
    of ``floor`` below AMPLIFIED_SHARE of the funnel margin. ``find_rate``: also the smallest
    rate that holds (:func:`periodic_rate`, the largest over ``rate_hats``)."""
    scn = lin.scenario
    theta = np.asarray(theta, dtype=float).reshape(scn.agents, scn.nu)
    limit = amplification_limit(scn, period, floor)

    def check(th: np.ndarray, f: float) -> tuple[bool, float, str]:
        m = monodromy(lin, th, theta, f, period, delay)
        if not m.stable:
            return False, m.value, "stability"
        return m.log_amplification <= limit, m.value, "amplification"

    labels = {label for label, _ in theta_hats}
    rows = []
    for label, th in [*theta_hats, *((k, t) for k, t in (rate_hats or ()) if k not in labels)]:
        m = monodromy(lin, th, theta, rate, period, delay) if label in labels else None
        bound = (periodic_rate(lambda f, th=th: check(th, f), period) if find_rate else None)
        rows.append((label, m, bound))
    bounds = [r[2] for r in rows if r[2] is not None]
    listed = tuple({"label": r[0], **({"value": r[1].value} if r[1] is not None else {}),
                    **({"rate_hz": r[2].rate_hz} if r[2] is not None else {})} for r in rows)
    label, m, _ = max((r for r in rows if r[1] is not None),
                      key=lambda r: (r[1].value, r[1].log_amplification))
    bound = None
    if bounds:
        bound = (next((b for b in bounds if b.rate_hz is None), None)
                 or max(bounds, key=lambda b: b.rate_hz))
    facts = {"period_s": period, "samples": m.steps, "phase_error_s": m.phase_error_s,
             "log_floquet_multiplier": m.log_multiplier,
             "log_amplification": m.log_amplification, "amplification_window_s": m.window_s,
             "log_amplification_limit": limit, "perturbation_floor": floor,
             "amplification_ok": bool(max(r[1].log_amplification for r in rows
                                          if r[1] is not None) <= limit),
             "highest_rate_evaluated_hz": periodic_highest(period)}
    return Certificate(rate, delay, m.value, label, listed, bound, m.dominant, m.excluded,
                       periodic=facts)


def periodic_certificate(harness, scn: Scenario, final_theta_hat: np.ndarray | None = None,
                         find_rate: bool = False) -> Certificate | NotApplicable:
    """:func:`certificate` of a scenario with a stated [formation] period: the monodromy at
    the run's rate over its final estimate and the true theta; NotApplicable (saying why) when
    the formulas do not repeat with the period, in continuous time, or above the highest rate
    evaluated."""
    dep = scn.deployment
    rate = dep.rate if dep else None
    period = float(scn.period)
    mismatch = period_mismatch(scn, period)
    if mismatch is not None:
        return NotApplicable(rate, "does not apply: " + mismatch)
    if rate is None:
        return NotApplicable(None, "does not apply in continuous time: the periodic "
                                   "(monodromy) certificate is of the sampled loop")
    if rate > periodic_highest(period) * (1 + 1e-12):
        return NotApplicable(rate, f"not evaluated: at {rate:g} Hz a period of {period:g} s "
                                   f"is {round(rate * period)} samples, more than "
                                   f"{MAX_PERIOD_STEPS} (rates up to "
                                   f"{periodic_highest(period):.6g} Hz are evaluated)")
    final = None
    if final_theta_hat is not None and np.all(np.isfinite(final_theta_hat)):
        final = final_theta_hat
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    return certify_periodic(harness.linearizer(), theta, rate, period, dep.delay,
                            estimates(scn, final), find_rate, estimates(scn, final, bounds=True),
                            perturbation_floor(dep.real, dep.noise))

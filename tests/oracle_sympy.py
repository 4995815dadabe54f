"""Independent SymPy oracle for the edge-Laplacian prescribed-performance formation controller.

This module re-derives, by hand and with plain SymPy, the distributed adaptive backstepping
controller of the paper (``/work/shared/paper/edge_laplacian_ppc.tex``, eqs. (s), (zeta), (ds),
(alpha1), (alpha1undirected), (alpha2), (alphaq), (u), (adaptive)) for ONE agent ``i``.  It
deliberately shares no code with the production (CasADi) code generator: everything is written
out the straightforward way a researcher would do it on paper.

Conventions (all indices 1-based, every axis ``a = 1..d`` treated independently):

* agent ``j`` has an ``n``-th order integrator chain per axis,
  ``x_{j,q}' = x_{j,q+1}`` (``q < n``) and ``x_{j,n}' = u_j + phi_j^T theta_j``;
* edge ``k = [i0, j0]`` has the formation error ``e~_k = x_{i0,1} - x_{j0,1} - ed_k``;
* performance map ``P`` (``"sqrt"``: ``y / sqrt(1 - y^2)``; ``"tan"``: ``tan``),
  ``eta = P^{-1}(e~)``, ``xi = dP^{-1}/de``,
  ``beta(t) = (beta0 - beta_inf) exp(-lam t) + beta_inf``,
  ``zeta = eta / beta``, ``s = zeta / ((dl + zeta)(du - zeta))``,
  ``mu = (dl du + zeta^2) / ((dl + zeta)^2 (du - zeta)^2)``, ``J = mu / beta``, ``W = J xi``;
* ``alpha_1 = -c_1 sum_k M_{ik} W_k s_k`` with ``M`` the in-incidence matrix ``E_odot``
  (directed) or the incidence matrix ``E`` (undirected);
* ``z_2 = x_{i,2} - alpha_1``, ``alpha_2 = -c_2 z_2 + d(alpha_1)/dt``,
  ``z_q = x_{i,q} - alpha_{q-1}``, ``alpha_q = -c_q z_q - z_{q-1} + d(alpha_{q-1})/dt``
  (``3 <= q <= n-1``), ``z_n = x_{i,n} - alpha_{n-1}``,
  ``u = -c_n z_n - [z_{n-1} if n >= 3] + d(alpha_{n-1})/dt - phi_i^T theta_hat_i``,
  ``theta_hat' = Gamma_i phi_i z_n``;
* ``d/dt`` is the total derivative along the integrator chains (explicit ``t`` through ``beta``
  plus ``x_{j,q+1} df/dx_{j,q}`` for ``q = 1..n-1``); it never involves any ``u_j``.

All design parameters are kept as SymPy symbols in the derived expressions (so the expressions
can be inspected and compared with hand formulas) and their numerical values are passed in at
evaluation time.  Evaluation is done with ``lambdify(modules="mpmath")`` at ``dps`` decimal digits
(30 by default) and only the final results are rounded to double precision.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mpmath
import numpy as np
import sympy as sp

__all__ = [
    "OracleAgent",
    "OracleEdge",
    "OracleValues",
    "oracle_agent",
    "oracle_alpha",
    "performance_inverse",
]

PERFORMANCE_FUNCTIONS = ("sqrt", "tan")
REGRESSORS = ("none", "friction")


@dataclass(frozen=True)
class OracleEdge:
    """One edge ``k = [tail, head]`` with its offset and performance specification."""

    index: int  # 1-based edge number k
    tail: int  # initial node i0
    head: int  # terminal node j0
    offset: tuple[float, ...]  # desired offset ed_k, one value per axis
    function: str  # "sqrt" | "tan"
    delta_lower: float
    delta_upper: float
    beta0: float
    beta_inf: float
    decay: float


@dataclass(frozen=True)
class OracleValues:
    """Everything the oracle computes at one instant (double precision)."""

    u: np.ndarray  # (d,)
    theta_hat_dot: np.ndarray  # (nu,)
    margin: float
    zeta: np.ndarray  # (m_used, d)
    s: np.ndarray  # (m_used, d)
    alpha: np.ndarray  # (d, n-1): alpha_1 .. alpha_{n-1}
    alpha_dot: np.ndarray  # (d, n-1): d(alpha_1)/dt .. d(alpha_{n-1})/dt
    z: np.ndarray  # (d, n-1): z_2 .. z_n


def performance_inverse(function: str, e: sp.Expr) -> tuple[sp.Expr, sp.Expr]:
    """Return ``(P^{-1}(e), xi(e) = dP^{-1}/de)`` for the named performance function."""
    if function == "sqrt":
        # P(y) = y / sqrt(1 - y^2)  <=>  y = e / sqrt(1 + e^2)
        return e / sp.sqrt(1 + e**2), (1 + e**2) ** sp.Rational(-3, 2)
    if function == "tan":
        return sp.atan(e), 1 / (1 + e**2)
    raise ValueError(f"unknown performance function {function!r}; expected one of "
                     f"{PERFORMANCE_FUNCTIONS}")


class OracleAgent:
    """Symbolic controller of one agent plus a high-precision numerical evaluator.

    Calling the object as ``oracle(t, x, x_nbr, theta_hat)`` returns
    ``(u (d,), theta_hat_dot (nu,), margin)``.  :meth:`evaluate` returns all intermediate signals.

    Symbolic attributes (parameters are symbols; see :attr:`parameter_values`):

    * ``alpha[a][q-1]``     -- alpha_q for axis ``a`` (0-based list index), q = 1..n-1
    * ``alpha_dot[a][q-1]`` -- d(alpha_q)/dt
    * ``z[a][q-2]``         -- z_q, q = 2..n
    * ``u_expr[a]``, ``theta_hat_dot_expr[r]``, ``zeta_expr[k][a]``, ``s_expr[k][a]``,
      ``W_expr[k][a]``
    * ``x[(j, q, a)]`` (1-based j, q, a), ``t``, ``theta_hat[r]``, ``gain[q-1]`` = c_q,
      ``adaptation_gain[r]`` = Gamma_r, ``edge_parameters[k_index]`` (dict of symbols)

    Timings: ``derive_seconds`` (symbolic derivation), ``lambdify_seconds`` (code generation for
    the mpmath evaluator) and ``build_seconds`` = their sum (wall clock, ``time.perf_counter``);
    ``build_cpu_seconds`` is the same span in process CPU time (less sensitive to machine load).
    """

    def __init__(
        self,
        agent: int,
        neighbours: Sequence[int],
        edges: Sequence[OracleEdge],
        *,
        order: int,
        dim: int,
        directed: bool,
        gains: Sequence[float],
        regressor: str,
        k1: float = 10.0,
        k2: float = 100.0,
        adaptation: Sequence[float] = (),
        dps: int = 30,
        evaluator: bool = True,
    ) -> None:
        self.agent = int(agent)
        self.neighbours = tuple(int(j) for j in neighbours)
        self.edges = tuple(edges)
        self.order = int(order)
        self.dim = int(dim)
        self.directed = bool(directed)
        self.regressor = regressor
        self.dps = int(dps)
        self._validate(gains, adaptation)
        self.nu = self.dim if regressor == "friction" else 0

        cpu_start = time.process_time()
        start = time.perf_counter()
        self._derive(gains, k1, k2, adaptation)
        self.derive_seconds = time.perf_counter() - start

        self.lambdify_seconds = 0.0
        if evaluator:
            start = time.perf_counter()
            self._lambdify()
            self.lambdify_seconds = time.perf_counter() - start
        self.build_seconds = self.derive_seconds + self.lambdify_seconds
        self.build_cpu_seconds = time.process_time() - cpu_start

    # ------------------------------------------------------------------ validation
    def _validate(self, gains: Sequence[float], adaptation: Sequence[float]) -> None:
        n, d, i = self.order, self.dim, self.agent
        if n < 2:
            raise ValueError("order must be >= 2")
        if d < 1:
            raise ValueError("dim must be >= 1")
        if len(gains) != n:
            raise ValueError(f"need {n} gains c_1..c_n, got {len(gains)}")
        if i in self.neighbours or len(set(self.neighbours)) != len(self.neighbours):
            raise ValueError("neighbours must be distinct and must not contain the agent")
        if self.regressor not in REGRESSORS:
            raise ValueError(f"unknown regressor {self.regressor!r}; expected one of {REGRESSORS}")
        if self.regressor == "friction" and len(adaptation) != d:
            raise ValueError(f"friction regressor needs {d} adaptation gains, got "
                             f"{len(adaptation)}")
        if len({edge.index for edge in self.edges}) != len(self.edges):
            raise ValueError("edge indices must be distinct")
        for edge in self.edges:
            if edge.function not in PERFORMANCE_FUNCTIONS:
                raise ValueError(f"edge {edge.index}: unknown function {edge.function!r}")
            if len(edge.offset) != d:
                raise ValueError(f"edge {edge.index}: offset must have {d} entries")
            if edge.tail == edge.head:
                raise ValueError(f"edge {edge.index}: self loop")
            if i not in (edge.tail, edge.head):
                raise ValueError(f"edge {edge.index} = [{edge.tail}, {edge.head}] does not "
                                 f"contain agent {i}")
            if self.directed and edge.head != i:
                raise ValueError(f"directed graph: agent {i} only uses incoming edges, "
                                 f"edge {edge.index} = [{edge.tail}, {edge.head}] is outgoing")
            other = edge.tail if edge.head == i else edge.head
            if other not in self.neighbours:
                raise ValueError(f"edge {edge.index}: node {other} is not among the neighbours")

    def _incidence(self, edge: OracleEdge) -> int:
        """M_{ik}: in-incidence E_odot (directed) or incidence E (undirected)."""
        i = self.agent
        if self.directed:
            return -1 if edge.head == i else 0
        if edge.tail == i:
            return 1
        if edge.head == i:
            return -1
        return 0

    # ------------------------------------------------------------------ derivation
    def _derive(self, gains: Sequence[float], k1: float, k2: float,
                adaptation: Sequence[float]) -> None:
        n, d, i = self.order, self.dim, self.agent
        agents = (i, *self.neighbours)
        t = self.t = sp.Symbol("t")
        x = self.x = {
            (j, q, a): sp.Symbol(f"x{j}_{q}_{a}")
            for j in agents
            for q in range(1, n + 1)
            for a in range(1, d + 1)
        }
        values: dict[sp.Symbol, float] = {}

        def parameter(name: str, value: float, positive: bool = True) -> sp.Symbol:
            symbol = sp.Symbol(name)
            values[symbol] = float(value)
            return symbol

        c = self.gain = [parameter(f"c{q}", gains[q - 1]) for q in range(1, n + 1)]

        def ddt(f: sp.Expr) -> sp.Expr:
            """Total time derivative along the integrator chains of every agent."""
            free = f.free_symbols
            out = sp.diff(f, t)
            for j in agents:
                for a in range(1, d + 1):
                    for q in range(1, n):
                        if x[j, q, a] in free:
                            out += x[j, q + 1, a] * sp.diff(f, x[j, q, a])
            return out

        # ---- step 1: transformed errors and alpha_1 (per edge, per axis)
        self.edge_parameters: dict[int, dict[str, Any]] = {}
        zeta_expr: list[list[sp.Expr]] = []
        s_expr: list[list[sp.Expr]] = []
        w_expr: list[list[sp.Expr]] = []
        alpha1 = [sp.Integer(0)] * d
        for edge in self.edges:
            k = edge.index
            dl = parameter(f"dl{k}", edge.delta_lower)
            du = parameter(f"du{k}", edge.delta_upper)
            b0 = parameter(f"b0_{k}", edge.beta0)
            binf = parameter(f"binf{k}", edge.beta_inf)
            lam = parameter(f"lam{k}", edge.decay)
            ed = [parameter(f"ed{k}_{a}", edge.offset[a - 1], positive=False)
                  for a in range(1, d + 1)]
            self.edge_parameters[k] = {"dl": dl, "du": du, "beta0": b0, "beta_inf": binf,
                                       "lam": lam, "ed": ed}
            beta = (b0 - binf) * sp.exp(-lam * t) + binf
            m_ik = self._incidence(edge)
            zetas, ss, ws = [], [], []
            for a in range(1, d + 1):
                e_tilde = x[edge.tail, 1, a] - x[edge.head, 1, a] - ed[a - 1]
                eta, xi = performance_inverse(edge.function, e_tilde)
                zeta = eta / beta
                s = zeta / ((dl + zeta) * (du - zeta))
                mu = (dl * du + zeta**2) / ((dl + zeta) ** 2 * (du - zeta) ** 2)
                jac = mu / beta
                w = jac * xi
                alpha1[a - 1] += -c[0] * m_ik * w * s
                zetas.append(zeta)
                ss.append(s)
                ws.append(w)
            zeta_expr.append(zetas)
            s_expr.append(ss)
            w_expr.append(ws)
        self.zeta_expr, self.s_expr, self.W_expr = zeta_expr, s_expr, w_expr

        # ---- regressor phi_i (one entry per axis for "friction")
        if self.regressor == "friction":
            k1s = parameter("k1", k1)
            k2s = parameter("k2", k2)
            gamma = self.adaptation_gain = [parameter(f"Gamma{a}", adaptation[a - 1])
                                            for a in range(1, d + 1)]
            theta_hat = self.theta_hat = [sp.Symbol(f"thetahat{a}")
                                          for a in range(1, d + 1)]
            phi = [-(sp.tanh(k1s * x[i, 2, a]) - sp.tanh(k2s * x[i, 2, a]))
                   for a in range(1, d + 1)]
        else:
            gamma, theta_hat, phi = [], [], []
            self.adaptation_gain, self.theta_hat = [], []

        # ---- steps 2..n: backstepping per axis
        self.alpha, self.alpha_dot, self.z = [], [], []
        self.u_expr, self.theta_hat_dot_expr = [], []
        for a in range(1, d + 1):
            alpha = {1: alpha1[a - 1]}
            alpha_dot = {1: ddt(alpha[1])}
            z: dict[int, sp.Expr] = {}
            for q in range(2, n):
                z[q] = x[i, q, a] - alpha[q - 1]
                if q == 2:
                    alpha[q] = -c[q - 1] * z[q] + alpha_dot[q - 1]
                else:
                    alpha[q] = -c[q - 1] * z[q] - z[q - 1] + alpha_dot[q - 1]
                alpha_dot[q] = ddt(alpha[q])
            z[n] = x[i, n, a] - alpha[n - 1]
            u = -c[n - 1] * z[n] + alpha_dot[n - 1]
            if n >= 3:
                u -= z[n - 1]
            if self.regressor == "friction":
                u -= phi[a - 1] * theta_hat[a - 1]
                self.theta_hat_dot_expr.append(gamma[a - 1] * phi[a - 1] * z[n])
            self.alpha.append([alpha[q] for q in range(1, n)])
            self.alpha_dot.append([alpha_dot[q] for q in range(1, n)])
            self.z.append([z[q] for q in range(2, n + 1)])
            self.u_expr.append(u)
        self.phi_expr = phi
        self.parameter_values = values

    # ------------------------------------------------------------------ evaluation
    def state_symbols(self) -> list[sp.Symbol]:
        """State symbols in the order of the callable's (x, x_nbr) arguments."""
        n, d = self.order, self.dim
        return [self.x[j, q, a]
                for j in (self.agent, *self.neighbours)
                for q in range(1, n + 1)
                for a in range(1, d + 1)]

    def numeric(self, expr: sp.Expr) -> sp.Expr:
        """``expr`` with the design parameters replaced by their (exact binary) values."""
        return expr.xreplace({k: sp.Float(v, 30) for k, v in self.parameter_values.items()})

    def _lambdify(self) -> None:
        self._parameter_symbols = list(self.parameter_values)
        self._parameter_numbers = list(self.parameter_values.values())
        args = [self.t, *self.state_symbols(), *self.theta_hat, *self._parameter_symbols]
        outputs: list[sp.Expr] = [*self.u_expr, *self.theta_hat_dot_expr]
        outputs += [zeta for row in self.zeta_expr for zeta in row]
        outputs += [s for row in self.s_expr for s in row]
        for a in range(self.dim):
            outputs += [*self.alpha[a], *self.alpha_dot[a], *self.z[a]]
        self._function = sp.lambdify(args, outputs, modules="mpmath", cse=True)

    def _evaluate_mp(self, t: float, x: Any, x_nbr: Any, theta_hat: Any) -> list[Any]:
        if not hasattr(self, "_function"):
            raise RuntimeError("this oracle was built with evaluator=False")
        n, d = self.order, self.dim
        x = np.asarray(x, dtype=float).ravel()
        x_nbr = np.asarray(x_nbr, dtype=float).ravel()
        theta_hat = np.asarray(theta_hat, dtype=float).ravel()
        if x.size != n * d:
            raise ValueError(f"x must have {n * d} entries, got {x.size}")
        if x_nbr.size != len(self.neighbours) * n * d:
            raise ValueError(f"x_nbr must have {len(self.neighbours) * n * d} entries, "
                             f"got {x_nbr.size}")
        if theta_hat.size != self.nu:
            raise ValueError(f"theta_hat must have {self.nu} entries, got {theta_hat.size}")
        numbers = [float(t), *x, *x_nbr, *theta_hat, *self._parameter_numbers]
        with mpmath.workdps(self.dps):
            return list(self._function(*(mpmath.mpf(v) for v in numbers)))

    def evaluate(self, t: float, x: Any, x_nbr: Any, theta_hat: Any = ()) -> OracleValues:
        """All signals at time ``t`` (computed at ``dps`` digits, returned as doubles)."""
        n, d, m = self.order, self.dim, len(self.edges)
        out = [float(v) for v in self._evaluate_mp(t, x, x_nbr, theta_hat)]
        pos = 0

        def take(count: int) -> list[float]:
            nonlocal pos
            chunk = out[pos:pos + count]
            pos += count
            return chunk

        u = np.array(take(d))
        theta_hat_dot = np.array(take(self.nu))
        zeta = np.array(take(m * d)).reshape(m, d)
        s = np.array(take(m * d)).reshape(m, d)
        alpha = np.empty((d, n - 1))
        alpha_dot = np.empty((d, n - 1))
        z = np.empty((d, n - 1))
        for a in range(d):
            alpha[a] = take(n - 1)
            alpha_dot[a] = take(n - 1)
            z[a] = take(n - 1)
        margin = math.inf
        for k, edge in enumerate(self.edges):
            for a in range(d):
                margin = min(margin, zeta[k, a] + edge.delta_lower,
                             edge.delta_upper - zeta[k, a])
        return OracleValues(u=u, theta_hat_dot=theta_hat_dot, margin=float(margin), zeta=zeta,
                            s=s, alpha=alpha, alpha_dot=alpha_dot, z=z)

    def __call__(self, t: float, x: Any, x_nbr: Any,
                 theta_hat: Any = ()) -> tuple[np.ndarray, np.ndarray, float]:
        values = self.evaluate(t, x, x_nbr, theta_hat)
        return values.u, values.theta_hat_dot, values.margin


def oracle_agent(
    agent: int,
    neighbours: Sequence[int],
    edges: Sequence[OracleEdge],
    *,
    order: int,
    dim: int,
    directed: bool,
    gains: Sequence[float],
    regressor: str,
    k1: float = 10.0,
    k2: float = 100.0,
    adaptation: Sequence[float] = (),
    dps: int = 30,
) -> OracleAgent:
    """Build the oracle controller of ``agent``; see :class:`OracleAgent`.

    ``edges`` are the edges the agent uses (incoming ones for a directed graph, all incident ones
    for an undirected graph).  The returned callable takes ``(t, x, x_nbr, theta_hat)``: ``x`` has
    ``order * dim`` entries laid out order-major ``[x_{i,1} (d values); ...; x_{i,n}]``, ``x_nbr``
    stacks the neighbours' states (each laid out like ``x``) in the order of ``neighbours``,
    ``theta_hat`` has ``nu`` entries (``dim`` for ``"friction"``, 0 for ``"none"``).  It returns
    ``(u (dim,), theta_hat_dot (nu,), margin)``.
    """
    return OracleAgent(agent, neighbours, edges, order=order, dim=dim, directed=directed,
                       gains=gains, regressor=regressor, k1=k1, k2=k2, adaptation=adaptation,
                       dps=dps)


def oracle_alpha(
    agent: int,
    neighbours: Sequence[int],
    edges: Sequence[OracleEdge],
    *,
    order: int,
    dim: int,
    directed: bool,
    gains: Sequence[float],
) -> tuple[list[list[sp.Expr]], list[list[sp.Expr]]]:
    """Symbolic ``(alpha, alpha_dot)``: ``alpha[a][q-1]`` = alpha_q of axis ``a+1``, q = 1..n-1."""
    oracle = OracleAgent(agent, neighbours, edges, order=order, dim=dim, directed=directed,
                         gains=gains, regressor="none", evaluator=False)
    return oracle.alpha, oracle.alpha_dot

"""The consensus-error baseline (SPEC section 6): the conventional prescribed-performance
design the paper argues against, Bechlioulis and Rovithakis' "low-complexity" PPC on the
consensus error, built through the same graph, performance and export modules.

Per agent i and axis (the d axes are independent):

* consensus error ``eps_i = sum_k M_ik e~_k`` over the edges k agent i uses, M the paper's
  alpha_1 matrix (E_odot directed, E undirected: ``SensingGraph.alpha_matrix``); with
  e~_k = x_tail - x_head - e^d_k this is sum_j (x_i - x_j - e^d_ij), the classic form;
* xi_1 = eps_i, alpha_1 = -k_1 T_1(xi_1); xi_q = x_{i,q} - alpha_{q-1} and
  alpha_q = -k_q T_q(xi_q) for q = 2..n; u_i = alpha_n. T_q is the transformation of the
  paper (eqs. zeta, s: eta = P^-1(xi), zeta = eta / beta_q(t), s = zeta / ((dl + zeta)
  (du - zeta))) with xi_q's own funnel. No derivative of any virtual control, no regressor,
  no adaptation: theta_hat_dot = 0 (theta_hat is an input only for the common signature).
* gains k_q = the scenario's ``[control] gains`` (c_1..c_n); no extra table.

The funnels, a rule a user can read off the scenario:

* **consensus funnel** (on xi_1 = eps_i, every agent): the scenario's ``[performance]``
  bound, P(-delta_lower beta(t)) < eps_i < P(delta_upper beta(t)). The Scenario keeps only
  per-edge bounds, so the bound used is the one most edges share (ties: the lowest edge
  number), which is the [performance] table itself unless per-edge overrides outnumber it
  (:func:`consensus_performance`). It depends on the controller content only.
* **xi_2..xi_n funnels**: the consensus funnel made global, same function, beta_inf and decay
  with delta_lower = delta_upper = 1 and beta0 = iota (``EdgePerformance.global_funnel``).
  At t = 0 it is the whole real line, so it contains xi_q(0) for EVERY initial state: the C
  needs no initial state (its reuse key is the controller content only) and nothing about
  these funnels has to be checked before a run; after that it shrinks like the consensus
  funnel to |xi_q| < P(beta_inf). In low-complexity PPC's theory (stated for a leader-pinned
  graph) any gains k_q > 0 keep every xi_q in its funnel once each funnel contains its initial
  value, so the only initial constraint left is the consensus funnel's
  (:func:`initial_violations`, as the edge controller's); tests/test_consensus.py checks the
  closed loops of the presets against exactly that.

A directed tree's root uses no edge: it has no consensus error, alpha_1 = 0, and the same
recursion from xi_2 = x_{i,2} holds its velocity (and higher states) at zero inside the
xi funnels, as the edge controller's root holds them from its z-terms. Its margin is +inf.

``margin`` measures the consensus funnels only (not the xi funnels), as SPEC section 2 does
for the edges: min over axes of min(zeta_1 + delta_lower, delta_upper - zeta_1) (+inf without
edges), and NaN when t < 0 or NaN or when any input or output is not finite (or so large that
the sum of their magnitudes overflows; :func:`codegen.backstepping.guarded_margin`). Inputs
count because theta_hat and the neighbours' higher states do not enter the baseline's u: a
NaN there stops the firmware as it does with the edge controller, which uses them.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .backstepping import INPUTS, OUTPUTS, AgentController, _nan_min, guarded_margin
from .errors import ScenarioError
from .performance import CASADI, EdgePerformance
from .scenario import Scenario
from .signals import deferred

#: the internals of :func:`build_agent` (``AgentController.internals`` outputs), in order
INTERNALS = ("eps", "zeta_eps", "xi", "zeta_xi", "alpha")


@dataclass(frozen=True)
class AgentViolation:
    """A consensus error outside its initial bound (1-based agent and axis)."""

    agent: int
    axis: int
    error: float
    lower: float
    upper: float


def consensus_performance(scn: Scenario) -> EdgePerformance:
    """The funnel imposed on every agent's consensus error: the scenario's [performance]
    bound, i.e. the per-edge bound most edges share (ties: the lowest edge number)."""
    counts = Counter(scn.performance)
    return max(scn.performance, key=lambda p: counts[p])  # max keeps the first of equal counts


def xi_performance(scn: Scenario) -> EdgePerformance:
    """The funnel of xi_2..xi_n: the consensus funnel made global (contains every xi_q(0))."""
    return consensus_performance(scn).global_funnel()


def consensus_errors(scn: Scenario, positions: np.ndarray) -> np.ndarray:
    """eps_i = sum_k M_ik e~_k for positions (..., N, d); returns (..., N, d). A directed
    tree's root row is 0 (it has no edge)."""
    return np.einsum("ik,...kd->...id", scn.graph.alpha_matrix, scn.edge_errors(positions))


def initial_violations(scn: Scenario) -> tuple[AgentViolation, ...]:
    """Every agent (with an edge) and axis whose eps_i(0) is outside the consensus funnel at
    t = 0: the baseline's initial constraint, which the scenario's state must satisfy."""
    perf = consensus_performance(scn)
    lower, upper = (float(b) for b in perf.bounds(0.0))
    eps = consensus_errors(scn, np.asarray(scn.initial_positions, dtype=float))
    found = []
    for i in range(1, scn.agents + 1):
        if not scn.graph.used_edges(i):
            continue
        for a in range(scn.dim):
            e = float(eps[i - 1, a])
            if not lower < e < upper:
                found.append(AgentViolation(i, a + 1, e, lower, upper))
    return tuple(found)


def build_agent(scn: Scenario, agent: int, name: str | None = None) -> AgentController:
    """CasADi function <name>(t, x, x_nbr, theta_hat) -> (u, theta_hat_dot, margin) of the
    baseline, with SPEC section 2's signature; ``internals`` (:data:`INTERNALS`):

    * ``eps``, ``zeta_eps``: the consensus error and its modulated error zeta (d each; size 0
      for an agent without edges);
    * ``xi``, ``zeta_xi``: xi_2..xi_n and their zeta ((n-1) d, order-major);
    * ``alpha``: alpha_1..alpha_n (n d; alpha_1 = 0 without edges, alpha_n = u).
    """
    n, d, nu = scn.order, scn.dim, scn.nu
    graph = scn.graph
    nbrs = graph.neighbours(agent)
    used = graph.used_edges(agent)
    local = {agent: 0} | {j: p + 1 for p, j in enumerate(nbrs)}
    first, later = consensus_performance(scn), xi_performance(scn)
    k = scn.gains_of(agent)

    t = ca.SX.sym("t")
    x = ca.SX.sym("x", n * d)
    x_nbr = ca.SX.sym("x_nbr", len(nbrs) * n * d)
    theta_hat = ca.SX.sym("theta_hat", nu)
    positions = [x[:d]] + [x_nbr[p * n * d:p * n * d + d] for p in range(len(nbrs))]
    own = [x[q * d:(q + 1) * d] for q in range(n)]  # own[q - 1] = x_{i,q}

    margin = ca.SX(float("inf"))
    eps = zeta_eps = ca.SX(0, 1)
    alpha = ca.SX.zeros(d)
    if used:
        eps = 0
        for edge in used:
            tail, head = scn.edges[edge]
            e = positions[local[tail]] - positions[local[head]] - ca.DM(scn.offsets[edge])
            eps = eps + float(graph.alpha_matrix[agent - 1, edge]) * e
        tr = first.transform(CASADI, eps, t)
        zeta_eps = tr.zeta
        alpha = -k[0] * tr.s  # alpha_1 = -k_1 T(eps)
        zeta_sat = first.P.P_inv_saturating(tr.eta, eps) * tr.inv_beta
        for a in range(d):
            pair = _nan_min(zeta_sat[a] + first.delta_lower, first.delta_upper - zeta_sat[a])
            margin = pair if margin.is_constant() else _nan_min(margin, pair)
    alphas, xis, zetas = [alpha], [], []
    for q in range(2, n + 1):
        xi = own[q - 1] - alpha  # xi_q = x_{i,q} - alpha_{q-1}
        tr = later.transform(CASADI, xi, t)
        alpha = -k[q - 1] * tr.s  # alpha_q = -k_q T(xi_q)
        xis.append(xi)
        zetas.append(tr.zeta)
        alphas.append(alpha)
    u = alpha  # u_i = alpha_n
    theta_hat_dot = ca.SX.zeros(nu)  # no adaptation

    fname = name or f"agent_{agent}"
    inputs = [t, x, x_nbr, theta_hat]
    # every input counts, not only the outputs: theta_hat and the neighbours' higher states
    # do not enter u here, but a firmware fed a NaN there should stop as with the edge design
    guarded = guarded_margin(margin, t, [u, theta_hat_dot, x, x_nbr, theta_hat])
    outputs = ca.cse([u, theta_hat_dot, guarded])
    function = ca.Function(fname, inputs, list(outputs), list(INPUTS), list(OUTPUTS))
    internals = ca.Function(f"{fname}_internals", inputs,
                            [eps, zeta_eps, ca.vertcat(*xis), ca.vertcat(*zetas),
                             ca.vertcat(*alphas)], list(INPUTS), list(INTERNALS))
    return AgentController(agent, nbrs, tuple(e + 1 for e in used), function, internals)


def build_all(scn: Scenario, method: str = "taylor", prefix: str = "", smooth: bool = False
              ) -> tuple[AgentController, ...]:
    """Every agent's baseline controller, agent 1..N, named ``<prefix>agent_<i>``; the same
    signature as :func:`codegen.backstepping.build_all`. ``method`` (the alpha-dot method) is
    accepted and unused: the baseline differentiates nothing; ``smooth`` too (it has no
    regressor)."""
    del method, smooth
    if scn.moving:
        raise ScenarioError(scn.path, "--controller", "the consensus baseline is built for "
                            "fixed formations; this scenario moves (offsets, a leader or a "
                            "funnel as formulas of t): use the edge controller")
    built = []
    for i in range(1, scn.agents + 1):
        with deferred():  # see codegen.signals
            built.append(build_agent(scn, i, f"{prefix}agent_{i}"))
    return tuple(built)


"""The distributed adaptive backstepping controller of one agent (paper section IV-A).

z_1 = S lives on edges, z_2..z_n on agents. The virtual controls are propagated as jets
(value and time derivatives along the integrator chains): alpha_1's jet comes from
:mod:`codegen.derivatives`, and every later alpha_q is linear in x_{i,q}, the z's and
alpha_{q-1}'s jet (eqs. alpha2, alphaq), so its jet follows by shifting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca

from .derivatives import jet_kernel, time_jet
from .performance import CASADI, EdgePerformance
from .scenario import Scenario
from .signals import deferred

# Above this many instructions of the straight-line function (about 45 kB of x86 code, more
# than a 32 kB instruction cache holds), taylor emits alpha_1's jet as one Taylor kernel per
# performance function, called in a loop over the edges (all d axes per call), instead
# (see docs/benchmarks.md: n = 8).
KERNEL_THRESHOLD_OPS = 3000

INPUTS = ("t", "x", "x_nbr", "theta_hat")
OUTPUTS = ("u", "theta_hat_dot", "margin")


@dataclass(frozen=True)
class AgentController:
    """Agent i's controller: ``function`` has SPEC section 2's signature; ``internals`` the
    same inputs and the design's intermediate signals, for tests and reports:

    * ``alpha_jet``: [alpha_1, alpha_1', ..., alpha_1^(n-1); alpha_2, ..., alpha_2^(n-2); ...;
      alpha_{n-1}, alpha_{n-1}'], each a d-vector (empty jets of an agent without edges are 0);
    * ``z``: z_2..z_n of this agent (d each);
    * ``s``, ``zeta``, ``W``, ``D``: per used edge (ascending edge number), d each, with
      D_k = -J_k beta_k' zeta_k (the D of eq. dS).
    """

    agent: int
    neighbours: tuple[int, ...]
    edges: tuple[int, ...]  # 1-based edges agent i uses
    function: ca.Function
    internals: ca.Function


def _nan_min(a: ca.SX, b: ca.SX) -> ca.SX:
    """min(a, b) that returns NaN when either is NaN (fmin would drop it)."""
    return 0.5 * (a + b - ca.fabs(a - b))


def guarded_margin(margin: ca.SX, t: ca.SX, outputs: list[ca.SX]) -> ca.SX:
    """The margin output, NaN where it must not read as "inside": t outside the controller's
    domain (t < 0 or NaN: beta(t) is defined for t >= 0) or any other output not finite (the
    sum of their magnitudes is NaN or inf; 0.5 s < s is false for both). A firmware that
    stops on ``!(margin > 0)`` then stops on a NaN input anywhere, not only in positions."""
    magnitude = ca.sum1(ca.fabs(ca.vertcat(*outputs))) if outputs else ca.SX(0)
    finite = ca.logic_or(0.5 * magnitude < magnitude, magnitude == 0)
    return ca.if_else(ca.logic_and(t >= 0, finite), margin, ca.SX(float("nan")))


#: the projection's boundary layer, as a fraction of each bound's width theta_max - theta_min:
#: inside [theta_min + w, theta_max - w] the law is the paper's; across the layer the outward
#: rate falls smoothly to 0 at the bound (docs/adaptation.md). 10% keeps the layer wide
#: against a sampled loop's Euler step and leaves 80% of the box to the paper's law.
PROJECTION_LAYER = 0.1


def _smoothstep(s: ca.SX) -> ca.SX:
    """0 for s <= 0, 1 for s >= 1, 3 s^2 - 2 s^3 between: C^1, nondecreasing."""
    s = ca.fmin(ca.fmax(s, 0), 1)
    return s * s * (3 - 2 * s)


def projection(tau: ca.SX, theta_hat: ca.SX, lower: ca.DM, upper: ca.DM) -> ca.SX:
    """The smooth projection of tau onto the box [lower, upper] (componentwise; with a
    diagonal Gamma, Proj(Gamma tau) = Gamma Proj(tau)): the outward part of tau_j is scaled
    by 1 - c_j, c_j rising from 0 at the inner edge of the boundary layer to 1 at the bound.

    Krstic, Kanellakopoulos and Kokotovic, Nonlinear and Adaptive Control Design (1995),
    Appendix E (Lemma E.1), with c(theta) made C^1 as in Cai, de Queiroz and Dawson, "A
    sufficiently smooth projection operator", IEEE TAC 51(1), 2006: theta_hat stays in the
    box, and -theta~^T Gamma^-1 Gamma (Proj(tau) - tau) <= 0 (theta~ = theta - theta_hat)
    whenever the true theta lies in the inner box, so the paper's V-dot bound survives."""
    width = PROJECTION_LAYER * (upper - lower)
    c_up = _smoothstep((theta_hat - (upper - width)) / width)
    c_low = _smoothstep(((lower + width) - theta_hat) / width)
    return tau - c_up * ca.fmax(tau, 0) - c_low * ca.fmin(tau, 0)


def adaptive_law(scn: Scenario, agent: int, theta_hat: ca.SX, tau: ca.SX) -> ca.SX:
    """theta_hat_dot of agent i from tau = phi_i z_{i,n}: eq. (adaptive) Gamma tau (the
    paper's "gradient", built exactly as before), or its projection, or with leakage
    Gamma (tau - sigma theta_hat) (SPEC 1a)."""
    gamma = _column(scn.adaptation_of(agent))
    if scn.adaptation_law == "projection":
        return gamma * projection(tau, theta_hat, _column(scn.theta_min[agent - 1]),
                                  _column(scn.theta_max[agent - 1]))
    if scn.adaptation_law == "leakage":
        return gamma * (tau - scn.sigma * theta_hat)  # sigma-modification
    return gamma * tau  # eq. (adaptive)


def _edge_weighted_s(function: str):
    """W s of one edge and axis with its bound's parameters as symbols (for jet_kernel)."""
    def f(ops, tau, e, p):
        return EdgePerformance(function, p[0], p[1], p[2], p[3], p[4]).weighted_s(ops, e, tau)
    return f


def _kernel_alpha1_jet(scn: Scenario, agent: int, fname: str, used: tuple[int, ...],
                       local: dict, coefficient: dict, t: ca.MX, x: ca.MX, x_nbr: ca.MX
                       ) -> ca.MX:
    """alpha_1's jet [alpha_1; alpha_1'; ...; alpha_1^(n-1)] (n*d) of eq. (alpha1) as MX,
    -c_1 sum_k M_ik (W s)_k, each edge's (W s)_k jet (all d axes) from a Taylor kernel mapped
    over the edges.

    The normalised Taylor coefficients of e~_k along the chains are
    (x_{tail,p+1} - x_{head,p+1}) / p!, minus e^d_k at p = 0."""
    n, d = scn.order, scn.dim
    states = [ca.reshape(x, d, n).T] + [ca.reshape(x_nbr[p * n * d:(p + 1) * n * d], d, n).T
                                        for p in range(len(local) - 1)]  # n x d each
    scale = ca.DM([1.0 / math.factorial(p) for p in range(n)])
    jet = ca.MX(n, d)
    for fn in sorted({scn.performance[k].function for k in used}):
        edges = [k for k in used if scn.performance[k].function == fn]
        blocks, params = [], []
        for k in edges:
            tail, head = scn.edges[k]
            perf = scn.performance[k]
            offset = ca.DM.zeros(n, d)
            offset[0, :] = ca.DM(scn.offsets[k]).T
            blocks.append((states[local[tail]] - states[local[head]] - offset)
                          * ca.repmat(scale, 1, d))
            params.append([perf.delta_lower, perf.delta_upper, perf.beta0, perf.beta_inf,
                           perf.decay])
        kernel = jet_kernel(f"{fname}_jet_{fn}", _edge_weighted_s(fn), n - 1, d, 5)
        values = kernel.map(len(edges))(t, ca.horzcat(*blocks), ca.DM(params).T)
        c1 = scn.gains_of(agent)[0]
        for e_idx, k in enumerate(edges):  # n x (d * edges): edge e_idx in columns e_idx*d..
            jet = jet - c1 * coefficient[k] * values[:, e_idx * d:(e_idx + 1) * d]
    return ca.vec(jet.T)


def _column(value) -> ca.SX | ca.DM:
    """A vector of numbers as a DM; a kernel's symbols (:mod:`codegen.kernels`) as they are."""
    return value if isinstance(value, ca.SX) else ca.DM(value)


def build_agent(scn: Scenario, agent: int, method: str = "taylor",
                name: str | None = None, smooth: bool = False,
                numbers=None) -> AgentController:
    """CasADi function agent_<i>(t, x, x_nbr, theta_hat) -> (u, theta_hat_dot, margin).
    ``smooth``: the regressor's smooth formulation (same values, exact automatic derivatives:
    :func:`codegen.regressors.phi`), for linearizations; the exported C never uses it.
    ``numbers`` (:class:`codegen.kernels.Numbers`): agent i's gains, coefficients, offsets,
    bounds and adaptation settings become a fifth input p (a structure's kernel)."""
    p = None if numbers is None else ca.SX.sym("p", numbers.size)
    if p is not None:
        scn = numbers.bind(scn, agent, p)
    n, d, nu = scn.order, scn.dim, scn.nu
    graph = scn.graph
    nbrs = graph.neighbours(agent)
    # the leader's edges [0, agent] follow the graph's (0-based in all_edges): agent i is
    # their terminal node, so M_ik = -1 as in E_odot and E (docs/moving-formations.md)
    leader_edges = tuple(graph.m + r for r, j in enumerate(scn.leader_followers) if j == agent)
    used = graph.used_edges(agent) + leader_edges
    local = {agent: 0} | {j: p + 1 for p, j in enumerate(nbrs)}

    t = ca.SX.sym("t")
    x = ca.SX.sym("x", n * d)
    x_nbr = ca.SX.sym("x_nbr", len(nbrs) * n * d)
    theta_hat = ca.SX.sym("theta_hat", nu)
    states = [x] + [x_nbr[p * n * d:(p + 1) * n * d] for p in range(len(nbrs))]
    chains = [[s[q * d:(q + 1) * d] for q in range(n)] for s in states]

    c = scn.gains_of(agent)
    coefficient = {k: (lambda v: v if isinstance(v, ca.SX) else float(v))(
        graph.alpha_coefficient(agent, k)) for k in used if k < graph.m}
    coefficient |= {k: -1.0 for k in leader_edges}

    def edge_error(positions, k, ops=CASADI, time=t):
        """e~_k = x_{tail,1} - x_{head,1} - e^d_k(t); the leader's x_{0,1} = p_0(t). With
        constant offsets exactly today's expression (e^d_k a DM constant, or a kernel's
        symbols: codegen.kernels)."""
        tail, head = scn.all_edges[k]
        start = positions[local[tail]] if tail else scn.leader_at(ops, time)
        offset = scn.offset_at(ops, time, k) if scn.offset_terms else _column(scn.offsets[k])
        return start - positions[local[head]] - offset

    def alpha1(ops, time, positions):
        """eq. (alpha1) / (alpha1undirected): -c_1 sum_k M_ik W_k s_k."""
        total = 0.0
        for k in used:
            total = total + coefficient[k] * scn.performance[k].weighted_s(
                ops, edge_error(positions, k, ops, time), time)
        if scn.offset_terms:  # a moving formation: + p^d_i'(t), the desired velocity
            return -c[0] * total + scn.desired_positions[agent - 1].at(ops, time, 1)
        return -c[0] * total

    own = chains[0]

    def recursion(alpha: list) -> tuple[list, list, ca.SX, ca.SX]:
        """alpha_2..alpha_{n-1} jets (eqs. alpha2, alphaq), z_2..z_n, u (eq. u) and the
        adaptive law (eq. adaptive) from alpha_1's jet."""
        alphas = [alpha]
        zs: list[list[ca.SX]] = []  # zs[q-2] = jet of z_q
        for q in range(2, n + 1):
            length = n - q + 1  # derivatives of x_{i,q} the chain gives
            z = [own[q - 1 + p] - alpha[p] for p in range(length)]  # eq. (zq)
            zs.append(z)
            if q == n:
                break
            nxt = [-c[q - 1] * z[p] + alpha[p + 1] for p in range(length)]  # eq. (alpha2)
            if q >= 3:
                nxt = [nxt[p] - zs[-2][p] for p in range(length)]  # eq. (alphaq)
            alpha = nxt
            alphas.append(alpha)
        state = ca.reshape(x, d, n).T  # rows x_{i,1}..x_{i,n}
        regressor = scn.phi(state, smooth)  # nu x d
        z_n = zs[-1][0]
        u = -c[n - 1] * z_n + alpha[1] - ca.mtimes(regressor.T, theta_hat)  # eq. (u)
        if n >= 3:
            u = u - zs[-2][0]
        theta_hat_dot = adaptive_law(scn, agent, theta_hat, ca.mtimes(regressor, z_n))
        return alphas, zs, u, theta_hat_dot

    if used or scn.offset_terms:
        alpha1_jet = time_jet(method, alpha1, t, chains, n - 1)
    else:
        alpha1_jet = [ca.SX.zeros(d) for _ in range(n)]
    alphas, zs, u, theta_hat_dot = recursion(alpha1_jet)

    margin = ca.SX(float("inf"))
    per_edge: dict[str, list[ca.SX]] = {"s": [], "zeta": [], "W": [], "D": []}
    for k in used:
        perf = scn.performance[k]
        e = edge_error([ch[0] for ch in chains], k)
        tr = perf.transform(CASADI, e, t)
        per_edge["s"].append(tr.s)
        per_edge["zeta"].append(tr.zeta)
        per_edge["W"].append(tr.W)
        per_edge["D"].append(-tr.J * perf.beta_dot(CASADI, t) * tr.zeta)  # D = J diag(-beta') zeta
        zeta = perf.P.P_inv_saturating(tr.eta, e) * tr.inv_beta
        for a in range(d):
            pair = _nan_min(zeta[a] + perf.delta_lower, perf.delta_upper - zeta[a])
            margin = pair if margin.is_constant() else _nan_min(margin, pair)

    fname = name or f"agent_{agent}"
    inputs = [t, x, x_nbr, theta_hat] + ([] if p is None else [p])
    names = list(INPUTS) + ([] if p is None else ["p"])
    outputs = ca.cse([u, theta_hat_dot, guarded_margin(margin, t, [u, theta_hat_dot])])
    function = ca.Function(fname, inputs, list(outputs), names, list(OUTPUTS))
    if (method == "taylor" and used and p is None and not scn.moving
            and function.n_instructions() > KERNEL_THRESHOLD_OPS):
        mx = [ca.MX.sym(nm, v.sparsity()) for nm, v in zip(INPUTS, inputs, strict=True)]
        jet = _kernel_alpha1_jet(scn, agent, fname, used, local, coefficient, *mx[:3])
        # the rest of the design, one straight-line function of alpha_1's jet
        jet_in = ca.SX.sym("alpha1_jet", n * d)
        _, _, u_k, thd_k = recursion([jet_in[p * d:(p + 1) * d] for p in range(n)])
        rest = ca.Function(f"{fname}_backstepping", [*inputs, jet_in],
                           list(ca.cse([u_k, thd_k, guarded_margin(margin, t, [u_k, thd_k])])))
        function = ca.Function(fname, mx, rest(*mx, jet), list(INPUTS), list(OUTPUTS))

    internal_names = ["alpha_jet", "z", *per_edge]
    internal_values = [
        ca.vertcat(*[ca.vertcat(*jet) for jet in alphas]),
        ca.vertcat(*[z[0] for z in zs]),
        *[ca.vertcat(*v) if v else ca.SX(0, 1) for v in per_edge.values()],
    ]
    internals = ca.Function(f"{fname}_internals", inputs, internal_values, names,
                            internal_names)
    return AgentController(agent, nbrs, tuple(k + 1 for k in used), function, internals)


def build_all(scn: Scenario, method: str = "taylor", prefix: str = "", smooth: bool = False
              ) -> tuple[AgentController, ...]:
    """Every agent's controller, agent 1..N, named ``<prefix>agent_<i>`` (a signal waits
    for the agent being built, see :mod:`codegen.signals`); ``smooth`` as in
    :func:`build_agent`."""
    built = []
    for i in range(1, scn.agents + 1):
        with deferred():
            built.append(build_agent(scn, i, method, f"{prefix}agent_{i}", smooth))
    return tuple(built)

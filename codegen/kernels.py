"""Structure-shared controllers: one parametric kernel per agent structure (issue 21).

Agents whose controllers have the same expression graph -- same order, dimension, regressor,
adaptation law and method, the same number of neighbours and, edge by edge (ascending), the
same roles (which local state is tail and head), performance function and constraint kind --
differ only in numbers: gains, the coefficients M_ik, offsets, the bounds' parameters, the
adaptation gains and projection bounds. :func:`structure` is that key.

For each structure the controller is built once with those numbers as a symbol vector p
(:func:`codegen.backstepping.build_agent` with ``numbers``). The per-agent C folds every
subexpression of numbers only into one literal (CasADi evaluates it in double when the graph
is built, and ``--real float`` rounds the result); so that the shared kernel computes the
same bits, its purely parametric subexpressions are extracted (``casadi.extract_parametric``)
into an input q, and each agent's q is evaluated in double here, once, and stored in its row
of the table. The kernel is ``core(t, x, x_nbr, theta_hat, q)``; agent i's row is
``derive(p_i)``. Where the per-agent controller is not one straight-line function (above
:data:`codegen.backstepping.KERNEL_THRESHOLD_OPS`, alpha_1's jet is a loop of Taylor kernels)
the agent is exported per agent, as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .backstepping import INPUTS, KERNEL_THRESHOLD_OPS, build_agent
from .performance import EdgePerformance
from .scenario import Scenario
from .signals import deferred

BOUND_FIELDS = ("delta_lower", "delta_upper", "beta0", "beta_inf", "decay")


def structure(scn: Scenario, agent: int, method: str = "taylor") -> tuple:
    """What the expression graph of agent i's controller depends on besides its numbers
    (hashable; equal keys, one kernel). Numbers that change the graph are in it: the
    regressor's parameters and the leakage gain (one value per scenario), the constraint kind
    of every edge (global, one-sided, symmetric or asymmetric) and, by construction, which
    coefficients are zero (a zero coefficient is an unused edge)."""
    graph = scn.graph
    nbrs = graph.neighbours(agent)
    local = {agent: 0} | {j: p + 1 for p, j in enumerate(nbrs)}
    roles = tuple((local[scn.edges[k][0]], local[scn.edges[k][1]], scn.performance[k].function,
                   scn.performance[k].kind) for k in graph.used_edges(agent))
    return (method, scn.order, scn.dim, scn.nu, scn.regressor, scn.regressor_parameters,
            tuple(scn.terms), scn.adaptation_law,
            scn.sigma if scn.adaptation_law == "leakage" else None, len(nbrs), roles)


def describe(key: tuple) -> dict:
    """A structure key as plain data (the manifest's ``kernels[].structure``)."""
    method, n, d, nu, regressor, _params, _terms, law, _sigma, nbrs, roles = key
    return {"alpha_dot": method, "order": n, "dim": d, "nu": nu, "regressor": regressor,
            "adaptation_law": law, "neighbours": nbrs,
            "edges": [{"tail": a, "head": b, "function": f, "kind": kind}
                      for a, b, f, kind in roles]}


def numbers_of(scn: Scenario, agent: int) -> list[float]:
    """Agent i's p, in the order :class:`Numbers` reads it: gains c_1..c_n; per used edge
    (ascending) M_ik, the offset (d), delta_lower, delta_upper, beta0, beta_inf, decay;
    Gamma's diagonal (nu); with projection theta_min and theta_max (nu each)."""
    out = [float(v) for v in scn.gains_of(agent)]
    for k in scn.graph.used_edges(agent):
        out.append(scn.graph.alpha_coefficient(agent, k))
        out += [float(v) for v in scn.offsets[k]]
        out += [float(getattr(scn.performance[k], f)) for f in BOUND_FIELDS]
    if scn.nu:
        out += [float(v) for v in scn.adaptation_of(agent)]
        if scn.adaptation_law == "projection":
            out += [float(v) for v in scn.theta_min[agent - 1]]
            out += [float(v) for v in scn.theta_max[agent - 1]]
    return out


class Numbers:
    """The numbers of one structure as slices of a symbol vector (``build_agent``'s
    ``numbers``): :meth:`bind` gives a view of the scenario whose gains, coefficients,
    offsets, bounds and adaptation settings of ``agent`` are those symbols."""

    def __init__(self, scn: Scenario, agent: int) -> None:
        self.size = len(numbers_of(scn, agent))

    def bind(self, scn: Scenario, agent: int, p: ca.SX) -> _View:
        """scn as agent i's controller sees it, its numbers read from p."""
        return _View(scn, agent, p)


class _Graph:
    """The sensing graph with agent i's coefficients M_ik replaced by symbols."""

    def __init__(self, graph: Any, agent: int, coefficients: dict[int, ca.SX]) -> None:
        self._graph, self._agent, self._coefficients = graph, agent, coefficients
        self.alpha_matrix = self

    def __getitem__(self, index: tuple[int, int]) -> ca.SX:
        row, k = index
        if row != self._agent - 1 or k not in self._coefficients:
            raise KeyError(index)
        return self._coefficients[k]

    def alpha_coefficient(self, agent: int, k: int) -> ca.SX:
        """M_ik as the symbol of p (SensingGraph.alpha_coefficient)."""
        return self[agent - 1, k]

    def __getattr__(self, name: str) -> Any:
        return getattr(self._graph, name)


class _View:
    """``scn`` with agent i's numbers read from p (see :func:`numbers_of` for the order)."""

    def __init__(self, scn: Scenario, agent: int, p: ca.SX) -> None:
        self._scn, self._agent = scn, agent
        n, d, nu = scn.order, scn.dim, scn.nu
        pos = 0

        def take(count: int) -> ca.SX:
            nonlocal pos
            pos += count
            return p[pos - count:pos]

        self._gains = [take(1) for _ in range(n)]
        coefficients: dict[int, ca.SX] = {}
        self.offsets = list(scn.offsets)
        self.performance = list(scn.performance)
        for k in scn.graph.used_edges(agent):
            coefficients[k] = take(1)
            self.offsets[k] = take(d)
            fields = [take(1) for _ in BOUND_FIELDS]
            self.performance[k] = EdgePerformance(scn.performance[k].function, *fields)
        self.graph = _Graph(scn.graph, agent, coefficients)
        self._gamma = take(nu) if nu else ca.SX(0, 1)
        self.theta_min, self.theta_max = list(scn.theta_min), list(scn.theta_max)
        if nu and scn.adaptation_law == "projection":
            self.theta_min[agent - 1] = take(nu)
            self.theta_max[agent - 1] = take(nu)
        if pos != p.numel():
            raise ValueError(f"p has {p.numel()} entries, the structure reads {pos}")

    def gains_of(self, agent: int) -> list[ca.SX]:
        assert agent == self._agent
        return self._gains

    def adaptation_of(self, agent: int) -> ca.SX:
        assert agent == self._agent
        return self._gamma

    def __getattr__(self, name: str) -> Any:
        return getattr(self._scn, name)


@dataclass(frozen=True)
class Kernel:
    """One structure's controller: ``function`` = name(t, x, x_nbr, theta_hat, q) -> (u,
    theta_hat_dot, margin); ``table`` row r = q of ``agents[r]`` (double)."""

    index: int  # 1-based structure number
    key: tuple
    agents: tuple[int, ...]
    function: ca.Function
    derive: ca.Function  # p -> q
    table: np.ndarray  # len(agents) x nq

    @property
    def name(self) -> str:
        return self.function.name()

    def row(self, agent: int) -> int:
        """Agent i's row of the table."""
        return self.agents.index(agent)


@dataclass(frozen=True)
class KernelSet:
    """Every kernel of a scenario and the agents exported per agent (not shareable)."""

    kernels: tuple[Kernel, ...]
    per_agent: tuple[int, ...]

    def kernel_of(self, agent: int) -> Kernel | None:
        """The kernel agent i runs, None when it is exported per agent."""
        return next((k for k in self.kernels if agent in k.agents), None)


def parametric(scn: Scenario, agent: int, method: str, name: str) -> tuple[ca.Function,
                                                                          ca.Function] | None:
    """(core, derive) of agent i's structure, built from agent i; None when the controller
    is not one straight-line function (export it per agent). The parametric function has at
    least as many instructions as any agent's folded one (folding only replaces parametric
    subexpressions by constants and drops identity operations), so an agent whose per-agent
    controller takes the Taylor-kernel loop is never given a straight-line kernel."""
    numbers = Numbers(scn, agent)
    with deferred():
        ctrl = build_agent(scn, agent, method, f"{name}_p", numbers=numbers)
    f = ctrl.function
    if not f.is_a("SXFunction") or f.n_instructions() > KERNEL_THRESHOLD_OPS:
        return None
    ins = f.sx_in()
    outs = f.call(ins)
    sizes = [int(o.numel()) for o in outs]
    expr, symbols, values = ca.extract_parametric(ca.vertcat(*outs), ins[4])
    # q = [p; the extracted subexpressions]: expressions keep the bare p_j they use
    q = ca.vertcat(ins[4], *symbols)
    g = ca.vertcat(ins[4], *values)
    split = ca.vertsplit(expr, list(np.cumsum([0, *sizes])))
    core = ca.Function(name, [*ins[:4], q], split, [*INPUTS, "q"],
                       [f.name_out(k) for k in range(f.n_out())])
    derive = ca.Function(f"{name}_derive", [ins[4]], [g], ["p"], ["q"])
    return core, derive


def build_kernels(scn: Scenario, method: str = "taylor", prefix: str = "") -> KernelSet:
    """The kernels of scn, ``<prefix>kernel_<s>`` numbered by first agent, and their tables.
    A moving formation (offsets, a leader or funnels as formulas of t: their values are part
    of the expression graph, not numbers of a table) is exported per agent."""
    if scn.moving:  # a leader's edges have offsets of t too: moving
        return KernelSet((), tuple(range(1, scn.agents + 1)))
    groups: dict[tuple, list[int]] = {}
    for i in range(1, scn.agents + 1):
        groups.setdefault(structure(scn, i, method), []).append(i)
    kernels, per_agent = [], []
    for key, agents in groups.items():
        built = parametric(scn, agents[0], method, f"{prefix}kernel_{len(kernels) + 1}")
        if built is None:
            per_agent += agents
            continue
        core, derive = built
        p = np.array([numbers_of(scn, i) for i in agents], dtype=float)
        table = np.asarray(derive.map(len(agents))(p.T)).T.reshape(len(agents), -1)
        kernels.append(Kernel(len(kernels) + 1, key, tuple(agents), core, derive, table))
    return KernelSet(tuple(kernels), tuple(sorted(per_agent)))

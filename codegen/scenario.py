"""The scenario file (SPEC section 1): TOML in, one frozen, validated Scenario out.

Every rule of SPEC sections 1 and 5 is checked here, once; errors name the file, the key
(or edge/axis) and what is allowed. After loading nothing re-checks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
import os
import re
import stat
import sys
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import casadi as ca
import networkx as nx
import numpy as np
import tomli_w

from . import expressions, reference, regressors
from .errors import ScenarioError
from .graph import GraphError, SensingGraph, leader_condition
from .performance import CASADI as CASADI_OPS
from .performance import FUNCTIONS, NUMPY, EdgePerformance
from .regressors import EXPR, REGRESSORS

NAME_PATTERN = re.compile(r"[a-z][a-z0-9_]*")
PERFORMANCE_KEYS = ("function", "delta_lower", "delta_upper", "beta0", "beta_inf", "decay")
EXP_KEYS = ("beta0", "beta_inf", "decay")  # the paper's exponential beta(t)
#: formulas of t (offsets, the leader, beta) are checked at this many times over [0, duration]:
#: values and derivatives up to order n finite, beta > 0, offsets closing around every cycle
TIME_GRID = 401
#: [[formation.manoeuvre]] tables a formation may have (each composes into every formula)
MAX_MANOEUVRES = 16
MANOEUVRE_KINDS = ("rotate", "scale", "blend")
SECTIONS = {
    "name": True, "description": False, "system": True, "graph": True, "formation": True,
    "performance": True, "control": True, "model": True, "initial": True, "simulation": True,
    "deployment": False, "plant": False, "leader": False, "tune": False,
}
REALS = ("double", "float")
DEPLOYMENT_KEYS = ("rate", "real", "noise", "delay", "u_max", "seed")
#: [control] adaptation_law (SPEC 1a); the first is the paper's and the default
ADAPTATION_LAWS = ("gradient", "projection", "leakage")
MAX_TERMS = 64  # formulas of an expr regressor (nu = terms * d unknowns per agent)
PLANT_KEYS = ("bias", "amplitude", "frequency", "noise", "bandwidth", "seed", "actuator_lag")
TUNE_KEYS = ("gains", "adaptation", "decay", "beta_inf", "spectral_radius", "budget")

# Every table the loader reads and its keys: True required, False optional, NU required when
# the regressor has parameters (nu > 0; optional and unused otherwise). [model] also takes
# the regressor's own parameters (REGRESSORS[name].parameters). The loader checks each table
# against this, and docs/scenario-file.md documents every key (tests/test_docs.py walks it).
NU = "when nu > 0"
BETA = "unless beta"  # beta0, beta_inf, decay: required without a formula beta, refused with one
SCHEMA: dict[str, dict[str, bool | str]] = {
    "": SECTIONS,
    "system": {"agents": True, "order": True, "dim": True},
    "graph": {"directed": True, "edges": True},
    "formation": {"positions": False, "offsets": False,  # exactly one of them
                  "manoeuvre": False,
                  "period": False},  # a moving formation's period (the periodic certificate)
    # built-in manoeuvres, applied in file order to the positions (or offsets) and the
    # leader's offsets (docs/moving-formations.md section 1a)
    "formation.manoeuvre": {"kind": True, "start": True, "end": False, "rate": False,
                            "factor": False, "positions": False, "offsets": False,
                            "leader_offsets": False, "centre": False, "axes": False},
    "performance": {k: (BETA if k in EXP_KEYS else True) for k in PERFORMANCE_KEYS}
    | {"beta": False, "schedule": False, "edges": False},
    "performance.edges": {"edge": True} | {k: False for k in PERFORMANCE_KEYS}
    | {"beta": False, "schedule": False},
    "control": {"gains": True, "adaptation": NU, "adaptation_law": False, "theta_min": False,
                "theta_max": False, "sigma": False, "anti_windup": False},
    # phi only with regressor = "expr", whose other numbers are the formulas' parameters
    "model": {"regressor": True, "theta": NU, "phi": False},
    "initial": {"positions": True, "velocities": False, "theta_hat": False},
    "simulation": {"duration": True},
    "deployment": {"rate": True} | {k: False for k in DEPLOYMENT_KEYS[1:]},
    "plant": {k: False for k in PLANT_KEYS},
    "leader": {"trajectory": False, "waypoints": False,  # exactly one of them
               "followers": True, "offsets": True},
    "tune": {k: False for k in TUNE_KEYS},
}


def allowed_keys(table: str, nu: int = 0, regressor: str | None = None, beta: bool = False
                 ) -> dict[str, bool]:
    """SCHEMA[table] with NU resolved for a regressor of ``nu`` parameters, BETA for a table
    with (``beta``) or without a formula beta (and, for [model], that regressor's parameters
    added as optional keys)."""
    keys = {k: (nu > 0 if v == NU else (not beta) if v == BETA else bool(v))
            for k, v in SCHEMA[table].items()}
    if table == "model" and regressor is not None:
        keys |= {k: False for k in REGRESSORS[regressor].parameters}
    return keys

# Sizes edgeform can build: each limit says why (the loader refuses larger inputs).
MAX_NAME = 64  # output folders, temporary folders and library names stay under 255 bytes
MAX_AGENTS = 10_000  # the steady certificate and the graph analysis scale to here (docs/scaling.md)
MAX_EDGES = 20_000  # the design report's eigenvalues are sparse from graph.SPARSE_EDGES on
MAX_ORDER = 35  # the C carries p! and 1/p! for p < n; float holds 34! = 3.0e38, not 35!
MAX_FILE_BYTES = 4 << 20  # a scenario is a small text file; larger input is refused unread
MAX_DURATION = 1e6  # seconds of simulated time
MAX_RATE = 1e6  # Hz
MAX_SAMPLES = 10**8  # duration * rate of a sampled run
MAX_DELAY = 10**5  # samples of delay (the C keeps delay + 1 past states per agent)


@dataclass(frozen=True)
class Violation:
    """An edge error outside its initial bound (1-based edge and axis)."""

    edge: int
    axis: int
    error: float
    lower: float
    upper: float


@dataclass(frozen=True)
class Deployment:
    """How the firmware runs the controller (SPEC section 1, ``[deployment]``): sampled at
    ``rate`` Hz with a zero-order hold, in ``real`` precision, with Gaussian measurement noise
    of std ``noise[q-1]`` on every measured x_{j,q}, neighbours' states ``delay`` samples
    late, per-axis saturation ``u_max`` (None: none) and the noise stream ``seed``."""

    rate: float
    real: str = "double"
    noise: tuple[float, ...] = ()
    delay: int = 0
    u_max: float | None = None
    seed: int = 0

    def as_dict(self) -> dict[str, Any]:
        """The settings as the report writes them (section 4's ``deployment``)."""
        return {"rate": self.rate, "real": self.real, "noise": list(self.noise),
                "delay": self.delay, "u_max": self.u_max, "seed": self.seed}

    def table(self) -> dict[str, Any]:
        """The settings as a scenario file's ``[deployment]`` table (no u_max: none)."""
        return {k: v for k, v in self.as_dict().items() if k != "u_max" or v is not None}


@dataclass(frozen=True)
class Plant:
    """What the simulated plant has and the controller does not know (``[plant]``; never in
    the controller or its C): an acceleration disturbance on every agent's x_{i,n}' per axis,
    bias + amplitude sin(2 pi frequency t) + band-limited noise (std ``noise``, spectrum flat
    on (0, bandwidth] Hz, stream ``seed``), and a first-order actuator lag of time constant
    ``actuator_lag`` s between the commanded and the applied u (sampled runs). A parameter
    mismatch is ``[model] theta`` itself (the plant's true theta), e.g. outside the
    projection's bounds."""

    bias: tuple[tuple[float, ...], ...]  # N rows of d
    amplitude: tuple[tuple[float, ...], ...]
    frequency: float = 1.0
    noise: float = 0.0
    bandwidth: float = 1.0
    seed: int = 0
    actuator_lag: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """What was injected, as the report writes it (and the file's table)."""
        return {"bias": [list(r) for r in self.bias],
                "amplitude": [list(r) for r in self.amplitude], "frequency": self.frequency,
                "noise": self.noise, "bandwidth": self.bandwidth, "seed": self.seed,
                "actuator_lag": self.actuator_lag}

    def describe(self) -> str:
        """One line for the console: what the plant adds to the model."""
        parts = []
        if any(any(r) for r in self.bias):
            parts.append(f"bias up to {max(abs(v) for r in self.bias for v in r):g}")
        if any(any(r) for r in self.amplitude):
            parts.append(f"sinusoid up to {max(abs(v) for r in self.amplitude for v in r):g} "
                         f"at {self.frequency:g} Hz")
        if self.noise:
            parts.append(f"band-limited noise std {self.noise:g} on (0, {self.bandwidth:g}] Hz "
                         f"(seed {self.seed})")
        if self.actuator_lag:
            parts.append(f"actuator lag {self.actuator_lag:g} s")
        return ", ".join(parts) or "nothing"


#: [tune] defaults (docs/tuning.md): the box of every gain and of the adaptation gain, the
#: spectral radius a candidate's steady-state loop must stay below at the target rate, and the
#: candidates one search compiles and runs
TUNE_GAINS = (0.01, 100.0)
TUNE_ADAPTATION = (0.01, 100.0)
TUNE_SPECTRAL_RADIUS = 0.98
TUNE_BUDGET = 20
MAX_TUNE_BUDGET = 100_000


@dataclass(frozen=True)
class Tune:
    """``[tune]``: what ``python -m sim.tune`` may change and within which bounds: each gain
    c_q in ``gains[q-1]``, the adaptation gain (Gamma = gamma I) in ``adaptation``, and the
    funnel's decay and beta_inf (every edge) only when a range is given (None: kept as the
    file has them); a candidate's steady-state loop must have a spectral radius below
    ``spectral_radius`` at the target rate; ``budget`` candidates compiled and run per search."""

    gains: tuple[tuple[float, float], ...]
    adaptation: tuple[float, float] = TUNE_ADAPTATION
    decay: tuple[float, float] | None = None
    beta_inf: tuple[float, float] | None = None
    spectral_radius: float = TUNE_SPECTRAL_RADIUS
    budget: int = TUNE_BUDGET

    @classmethod
    def defaults(cls, order: int) -> Tune:
        """The ranges searched when the file has no [tune] table."""
        return cls((TUNE_GAINS,) * order)

    def table(self) -> dict[str, Any]:
        """As the file's [tune] table."""
        out: dict[str, Any] = {"gains": [list(g) for g in self.gains],
                               "adaptation": list(self.adaptation)}
        out |= {k: list(v) for k, v in (("decay", self.decay), ("beta_inf", self.beta_inf))
                if v is not None}
        return out | {"spectral_radius": self.spectral_radius, "budget": self.budget}


@dataclass(frozen=True)
class Scenario:
    """One multi-agent problem, validated. Agents and edges are 1-based, as in the paper."""

    path: str
    name: str
    description: str
    agents: int
    order: int
    dim: int
    directed: bool
    edges: tuple[tuple[int, int], ...]
    offsets: tuple[tuple[float, ...], ...]  # e^d_k, m rows of d
    performance: tuple[EdgePerformance, ...]  # one per edge
    gains: tuple[float, ...]
    adaptation: tuple[float, ...]  # Gamma_i diagonal, nu entries
    regressor: str
    regressor_parameters: tuple[tuple[str, float], ...]
    theta: tuple[tuple[float, ...], ...]  # true theta_i, N rows of nu
    initial_positions: tuple[tuple[float, ...], ...]
    initial_velocities: tuple[tuple[float, ...], ...]
    initial_theta_hat: tuple[tuple[float, ...], ...]
    duration: float
    deployment: Deployment | None = None
    # SPEC 1a: an expr regressor's formulas, and the adaptation law with its settings
    regressor_terms: tuple[str, ...] = ()
    adaptation_law: str = "gradient"
    theta_min: tuple[tuple[float, ...], ...] = ()  # projection bounds, N rows of nu
    theta_max: tuple[tuple[float, ...], ...] = ()
    sigma: float = 0.0  # leakage gain
    anti_windup: bool = False  # the sampled loop stops adaptation that saturation blocks
    plant: Plant | None = None  # the simulation's disturbances (never the controller's)
    # per-agent design (N rows) when the agents differ; then gains / adaptation are agent 1's
    # and every consumer asks gains_of(i) / adaptation_of(i)
    agent_gains: tuple[tuple[float, ...], ...] = ()
    agent_adaptation: tuple[tuple[float, ...], ...] = ()
    # [tune]: the ranges python -m sim.tune searches (not the problem itself: not compared)
    tune: Tune | None = field(default=None, compare=False, repr=False)
    # where each edge's bound parameters were written (PERFORMANCE_KEYS order), for messages
    # that name the key to change: "performance.delta_lower" or "performance.edges[2].decay"
    performance_keys: tuple[tuple[str, ...], ...] = field(default=(), compare=False,
                                                           repr=False)
    # the file's formation.positions when it gave them (the offsets derive from them), so that
    # to_dict writes the formation as the user wrote it; ignored once the offsets differ
    formation_positions: tuple[tuple[float, ...], ...] | None = field(default=None,
                                                                       compare=False, repr=False)
    # SPEC 1a, moving formations (docs/moving-formations.md). offsets (above) and performance
    # cover every edge of all_edges: the graph's, then the leader's [0, j] in followers order.
    # offset_terms: e^d_k(t) of every edge as formulas of t (all_edges rows of d), when any
    # is time-varying or there is a leader; empty otherwise (offsets are then the constants,
    # else their values at t = 0)
    offset_terms: tuple[tuple[str, ...], ...] = ()
    leader_trajectory: tuple[str, ...] = ()  # p_0(t), d formulas; empty: no leader
    leader_followers: tuple[int, ...] = ()
    leader_offsets: tuple[tuple[str, ...], ...] = ()  # desired p_j - p_0, as written
    # [formation] as written when it has formulas: ("positions" | "offsets", rows of texts)
    formation_texts: tuple[str, tuple[tuple[str, ...], ...]] | None = field(
        default=None, compare=False, repr=False)
    # [formation] period: the stated period T of a periodic manoeuvre (sim.steady checks that
    # every formula of t repeats with it); None: not stated
    period: float | None = None

    @property
    def all_edges(self) -> tuple[tuple[int, int], ...]:
        """The graph's edges, then the leader's [0, j] (agent 0 = the leader)."""
        return self.edges + tuple((0, j) for j in self.leader_followers)

    @property
    def moving(self) -> bool:
        """Any offset, the leader or a funnel given as a formula of t: the operating point is
        a trajectory, not a fixed formation."""
        return bool(self.offset_terms) or any(p.beta_expr is not None
                                              for p in self.performance)

    def offset_at(self, ops: Any, time: Any, k: int) -> Any:
        """e^d_k(time) (0-based k of all_edges) in the type of ``ops``; the constant as a
        CasADi DM when it does not depend on t (today's controller, byte for byte)."""
        if not self.offset_terms:
            return (np.asarray(self.offsets[k]) if ops.name == "numpy"
                    else ca.DM(self.offsets[k]))
        return reference.signal(self.offset_terms[k]).at(ops, time)

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the cached signals (CasADi expressions do not pickle; they are
        rebuilt on first use): a campaign ships scenarios to its workers."""
        return {k: v for k, v in self.__dict__.items() if k != "desired_positions"}

    @cached_property
    def desired_positions(self) -> tuple[reference.TimeSignal, ...]:
        """p^d_i(t) of every agent (d each) with E^T p^d = e^d(t) on all_edges: from the
        leader's p_0(t) along a spanning tree of the graph with its edges, else the file's
        positions, else from p = 0 at edges[0]'s tail. Their time derivatives are the
        velocity feedforward of alpha_1 (docs/moving-formations.md)."""
        t = ca.SX.sym(reference.TIME)
        if not self.leader_trajectory and self.formation_texts is not None and \
                self.formation_texts[0] == "positions":
            return tuple(reference.TimeSignal.from_expr(t, reference.signal(row).at(CASADI_OPS, t))
                         for row in self.formation_texts[1])
        position: dict[int, ca.SX] = {}
        root = 0 if self.leader_trajectory else self.edges[0][0]
        position[root] = (self.leader_at(CASADI_OPS, t) if self.leader_trajectory
                          else ca.SX.zeros(self.dim))
        adjacency: dict[int, list[tuple[int, int, float]]] = {}
        for k, (i, j) in enumerate(self.all_edges):
            adjacency.setdefault(i, []).append((j, k, -1.0))  # p_j = p_i - e^d_k
            adjacency.setdefault(j, []).append((i, k, 1.0))
        queue = [root]
        while queue:
            a = queue.pop(0)
            for b, k, sign in adjacency[a]:
                if b not in position:
                    offset = ca.SX(self.offset_at(CASADI_OPS, t, k))
                    position[b] = position[a] + sign * offset
                    queue.append(b)
        return tuple(reference.TimeSignal.from_expr(t, position[i])
                     for i in range(1, self.agents + 1))

    def leader_at(self, ops: Any, time: Any) -> Any:
        """p_0(time) in the type of ``ops``."""
        return reference.signal(self.leader_trajectory).at(ops, time)

    @cached_property
    def graph(self) -> SensingGraph:
        """The sensing graph with its incidence matrices and neighbour sets."""
        return SensingGraph(self.agents, self.edges, self.directed)

    @property
    def nu(self) -> int:
        return regressors.nu(self.regressor, self.dim, self.regressor_terms)

    def gains_of(self, agent: int) -> tuple[float, ...]:
        """c_1..c_n of agent i (1-based)."""
        return self.agent_gains[agent - 1] if self.agent_gains else self.gains

    def adaptation_of(self, agent: int) -> tuple[float, ...]:
        """Gamma_i's diagonal (nu entries) of agent i (1-based)."""
        return self.agent_adaptation[agent - 1] if self.agent_adaptation else self.adaptation

    @property
    def terms(self) -> tuple[str, ...]:
        """The formulas of an expression regressor (the scenario's, or its preset's); empty
        for one written in Python."""
        return self.regressor_terms if self.regressor == EXPR else REGRESSORS[
            self.regressor].terms

    def phi(self, state: Any, smooth: bool = False) -> Any:
        """phi_i (nu x d) at one agent's state (n x d CasADi): the controller's and the
        plant's regressor (both call this); ``smooth``: the formulation with exact automatic
        derivatives everywhere (:func:`codegen.regressors.phi`), for linearizations."""
        return regressors.phi(self.regressor, state, self.parameters, self.regressor_terms,
                              smooth)

    def adaptation_content(self) -> dict[str, Any]:
        """The adaptation law's settings as plain data; empty for the paper's law (so every
        existing scenario's content, hash and manifest stay as they were)."""
        out: dict[str, Any] = {}
        if self.adaptation_law != "gradient":
            out["adaptation_law"] = self.adaptation_law
        if self.adaptation_law == "projection":
            out |= {"theta_min": [list(r) for r in self.theta_min],
                    "theta_max": [list(r) for r in self.theta_max]}
        if self.adaptation_law == "leakage":
            out["sigma"] = self.sigma
        return out

    @property
    def parameters(self) -> dict[str, float]:
        return dict(self.regressor_parameters)

    @property
    def real(self) -> str:
        """The precision a run of it computes in: its deployment's, else double."""
        return self.deployment.real if self.deployment is not None else "double"

    def initial_state(self) -> np.ndarray:
        """x(0) as an (N, n, d) array: positions, velocities, zero higher derivatives."""
        x = np.zeros((self.agents, self.order, self.dim))
        x[:, 0, :] = self.initial_positions
        x[:, 1, :] = self.initial_velocities
        return x

    def edge_errors(self, positions: np.ndarray, times: Any = None) -> np.ndarray:
        """e~_k = x_{i,1} - x_{j,1} - e^d_k(t) for positions (..., N, d) at ``times`` (the
        leading shape, or one time; None: t = 0), every edge of all_edges (the leader's tail
        x_{0,1} = p_0(t)); returns (..., m, d)."""
        tails = [i - 1 for i, _ in self.edges]
        heads = [j - 1 for _, j in self.edges]
        if not self.offset_terms:
            return positions[..., tails, :] - positions[..., heads, :] - np.asarray(self.offsets)
        positions = np.asarray(positions, dtype=float)
        lead = positions.shape[:-2]
        ts = np.broadcast_to(np.asarray(0.0 if times is None else times, dtype=float),
                             lead).reshape(-1)
        offsets = np.stack([reference.signal(row).values(ts) for row in self.offset_terms],
                           axis=-2).reshape(*lead, len(self.offset_terms), self.dim)
        if self.leader_trajectory:
            p0 = reference.signal(self.leader_trajectory).values(ts).reshape(*lead, 1, self.dim)
            positions = np.concatenate([positions, p0], axis=-2)  # the leader at index N
        tails = [i - 1 if i else self.agents for i, _ in self.all_edges]
        heads = [j - 1 for _, j in self.all_edges]
        return positions[..., tails, :] - positions[..., heads, :] - offsets

    def initial_violations(self) -> tuple[Violation, ...]:
        """Every edge and axis outside P(-delta_lower beta0) < e~_k(0) < P(delta_upper beta0);
        computed once per scenario (it is frozen; a campaign run asks five times: 0.6 ms)."""
        cached = self.__dict__.get("_initial_violations")
        if cached is None:
            cached = self._violations()
            object.__setattr__(self, "_initial_violations", cached)
        return cached

    def _violations(self) -> tuple[Violation, ...]:
        errors = self.edge_errors(np.asarray(self.initial_positions, dtype=float))
        found = []
        for k, perf in enumerate(self.performance):
            lower, upper = perf.bounds(0.0)
            for a in range(self.dim):
                e = float(errors[k, a])
                if not lower < e < upper:
                    found.append(Violation(k + 1, a + 1, e, float(lower), float(upper)))
        return tuple(found)

    def fix_keys(self, parameter: str) -> tuple[str, ...]:
        """The keys a change of ``parameter`` (delta_lower, delta_upper or beta0) must be made
        at to reach every edge whose initial error violates a bound it moves."""
        index = PERFORMANCE_KEYS.index(parameter)
        sides = {"delta_lower": ("lower",), "delta_upper": ("upper",),
                 "beta0": ("lower", "upper")}[parameter]
        keys: list[str] = []
        for v in self.initial_violations():
            side = "lower" if v.error <= v.lower else "upper"
            sources = (self.performance_keys[v.edge - 1] if self.performance_keys
                       else tuple(f"performance.{k}" for k in PERFORMANCE_KEYS))
            if side in sides and sources[index] not in keys:
                keys.append(sources[index])
        return tuple(keys)

    def feasibility_fixes(self) -> dict[str, float]:
        """For infeasible initial states: thresholds of delta_lower, delta_upper and beta0.

        Each value is the smallest setting (for every edge, the others as given) that strictly
        contains every initial edge error; any value above it works. A parameter is left out
        when changing it alone cannot make the scenario feasible (its range would be exceeded).
        """
        errors = self.edge_errors(np.asarray(self.initial_positions, dtype=float))
        zeta0 = [p.P.P_inv(NUMPY, errors[k]) / p.beta0 for k, p in enumerate(self.performance)]
        below = max(float(np.max(-z)) for z in zeta0)  # delta_lower must exceed this
        above = max(float(np.max(z)) for z in zeta0)  # delta_upper must exceed this
        upper_ok = all(np.all(z < p.delta_upper) for z, p in zip(zeta0, self.performance,
                                                                   strict=True))
        lower_ok = all(np.all(-z < p.delta_lower) for z, p in zip(zeta0, self.performance,
                                                                    strict=True))
        beta0 = max(float(max(np.max(-z) / p.delta_lower, np.max(z) / p.delta_upper)) * p.beta0
                    for z, p in zip(zeta0, self.performance, strict=True))
        fixes: dict[str, float] = {}
        if upper_ok and below < 1:
            fixes["delta_lower"] = below
        if lower_ok and above < 1:
            fixes["delta_upper"] = above
        beta0 = max(beta0, max(p.beta_inf for p in self.performance))  # beta_inf < beta0
        if beta0 < min(p.P.iota for p in self.performance) and not any(
                p.beta_expr is not None for p in self.performance):  # a formula has no beta0
            fixes["beta0"] = beta0
        return fixes

    @property
    def sha256(self) -> str:
        """SHA-256 of :meth:`canonical`: the whole validated content (not the file's text, so
        comments and formatting do not count, and ``dataclasses.replace`` changes it)."""
        text = json.dumps(self.canonical(), sort_keys=True, allow_nan=False)
        return hashlib.sha256(text.encode()).hexdigest()

    def controller_content(self) -> dict[str, Any]:
        """The part of :meth:`canonical` that enters the controllers (and so their C): not the
        true theta, the initial state, the duration or the deployment, which are run-time
        data of a simulation."""
        c = self.canonical()
        keep = ("name", "agents", "order", "dim", "directed", "edges", "offsets", "performance",
                "gains", "regressor", "regressor_parameters")
        extra = {"regressor_terms": list(self.terms)} if self.terms else {}
        extra |= {k: c[k] for k in ("agent_gains", "agent_adaptation", "offset_terms", "leader")
                  if k in c}
        return ({k: c[k] for k in keep} | {"adaptation": c["adaptation"] if self.nu else []}
                | extra | self.adaptation_content())

    def canonical(self) -> dict[str, Any]:
        """The scenario's content as plain data (for the manifest)."""
        return {
            "name": self.name, "description": self.description, "agents": self.agents,
            "order": self.order, "dim": self.dim,
            "directed": self.directed, "edges": [list(e) for e in self.edges],
            "offsets": [list(o) for o in self.offsets],
            "performance": [p.fields() for p in self.performance],
            "gains": list(self.gains), "adaptation": list(self.adaptation),
            "regressor": self.regressor, "regressor_parameters": dict(self.regressor_parameters),
            "theta": [list(t) for t in self.theta],
            "initial_positions": [list(p) for p in self.initial_positions],
            "initial_velocities": [list(v) for v in self.initial_velocities],
            "initial_theta_hat": [list(t) for t in self.initial_theta_hat],
            "duration": self.duration,
            "deployment": self.deployment.as_dict() if self.deployment else None,
        } | ({"regressor_terms": list(self.regressor_terms)} if self.regressor_terms else {}) \
            | self.adaptation_content() | ({"anti_windup": True} if self.anti_windup else {}) \
            | ({"plant": self.plant.as_dict()} if self.plant is not None else {}) \
            | ({"agent_gains": [list(g) for g in self.agent_gains]} if self.agent_gains
               else {}) \
            | ({"agent_adaptation": [list(g) for g in self.agent_adaptation]}
               if self.agent_adaptation else {}) \
            | ({"offset_terms": [list(r) for r in self.offset_terms]} if self.offset_terms
               else {}) \
            | ({"leader": self._leader()} if self.leader_trajectory else {})

    def _leader(self) -> dict[str, Any]:
        """[leader] as the file writes it."""
        return {"trajectory": list(self.leader_trajectory),
                "followers": list(self.leader_followers),
                "offsets": [[_number_or_text(v) for v in row] for row in self.leader_offsets]}

    def _formation(self) -> dict[str, Any]:
        """[formation] as written: the positions when the file gave them and they still give
        this scenario's offsets exactly, else the offsets."""
        if self.formation_texts is not None:
            key, rows = self.formation_texts
            return {key: [[_number_or_text(v) for v in row] for row in rows]} | (
                {"period": self.period} if self.period is not None else {})
        p = self.formation_positions
        if p is not None and len(p) == self.agents:
            derived = tuple(tuple(float(v) for v in np.asarray(p[i - 1]) - np.asarray(p[j - 1]))
                            for i, j in self.edges)
            if derived == tuple(tuple(o) for o in self.offsets):
                return {"positions": [list(row) for row in p]}
        return {"offsets": [list(o) for o in self.offsets]}

    def to_dict(self) -> dict[str, Any]:
        """The scenario as a TOML-shaped dict that :func:`parse` reads back to an equal
        Scenario (the formation as the file gave it, positions or offsets; every per-edge
        bound that differs from edge 1's as an override, per-agent lists)."""
        first = self.performance[0]
        fields = first.fields()
        overrides = []
        for k, p in enumerate(self.performance, start=1):
            values = p.fields()
            changed = {key: v for key, v in values.items() if v != fields.get(key)}
            if changed:
                overrides.append({"edge": k, **changed})
        data: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "system": {"agents": self.agents, "order": self.order, "dim": self.dim},
            "graph": {"directed": self.directed, "edges": [list(e) for e in self.edges]},
            "formation": self._formation(),
            "performance": fields | ({"edges": overrides} if overrides else {}),
            "control": {"gains": [list(self.gains_of(i)) for i in range(1, self.agents + 1)]
                        if self.agent_gains else list(self.gains)}
            | ({"adaptation": [list(self.adaptation_of(i)) for i in range(1, self.agents + 1)]
                if self.agent_adaptation else list(self.adaptation)} if self.nu else {})
            | self.adaptation_content() | ({"anti_windup": True} if self.anti_windup else {}),
            "model": {"regressor": self.regressor, **dict(self.regressor_parameters)}
            | ({"phi": list(self.regressor_terms)} if self.regressor == EXPR else {})
            | ({"theta": [list(t) for t in self.theta]} if self.nu else {}),
            "initial": {"positions": [list(p) for p in self.initial_positions],
                        "velocities": [list(v) for v in self.initial_velocities]}
            | ({"theta_hat": [list(t) for t in self.initial_theta_hat]} if self.nu else {}),
            "simulation": {"duration": self.duration},
        }
        if self.deployment is not None:
            data["deployment"] = self.deployment.table()
        if self.plant is not None:
            data["plant"] = self.plant.as_dict()
        if self.leader_trajectory:
            data["leader"] = self._leader()
        if self.tune is not None:
            data["tune"] = self.tune.table()
        return data

    def to_toml(self) -> str:
        """:meth:`to_dict` as TOML text, laid out as the presets are (a matrix one row per
        line when it does not fit on one; floats written exactly, as Python's repr)."""
        return _toml_text(self.to_dict())

    def replace(self, **changes: Any) -> Scenario:
        """A copy with ``changes`` applied to its fields, validated like a loaded file (the
        checked counterpart of ``dataclasses.replace``; ScenarioError names the field)."""
        fields = {f.name for f in dataclasses.fields(self)} - {"path", "performance_keys",
                                                               "formation_positions",
                                                               "formation_texts"}
        for key in changes:
            if key not in fields:
                raise ScenarioError(self.path, key, f"not a field of a Scenario; fields: "
                                                    f"{', '.join(sorted(fields))}")
        deployment = changes.pop("deployment", self.deployment)
        if not isinstance(deployment, Deployment | dict | None):
            raise ScenarioError(self.path, "deployment", "must be a Deployment, a dict of "
                                "the [deployment] table or None, got "
                                f"{type(deployment).__name__}")
        data = dataclasses.replace(self, deployment=None, **changes).to_dict()
        if deployment is not None:  # a dict as the file's table, checked by its rules
            data["deployment"] = (deployment.table() if isinstance(deployment, Deployment)
                                  else deployment)
        return parse(data, self.path)


def is_number(value: Any) -> bool:
    """An int or float, numpy's scalars included (np.float32(100), np.int64(1)); never a
    bool (True is not 1.0 in a scenario)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def is_integer(value: Any) -> bool:
    """An int, numpy's integer scalars included; never a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)


class _Reader:
    """Type and range checks that raise ScenarioError with the file and a dotted key.

    Every list index in a key counts from 1, like agents, edges, axes and gains c_1..c_n:
    ``initial.positions[3][2]`` is agent 3's second coordinate."""

    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, message: str) -> ScenarioError:
        """A ScenarioError for this file at ``key``."""
        return ScenarioError(self.file, key, message)

    def table(self, data: dict, key: str, allowed: dict[str, bool]) -> None:
        """Unknown and missing keys of one table; allowed maps key -> required."""
        for k in data:
            if k not in allowed:
                raise self.fail(f"{key}{k}" if key else k,
                                f"unknown key; allowed here: {', '.join(allowed)}")
        for k, required in allowed.items():
            if required and k not in data:
                raise self.fail(f"{key}{k}" if key else k, "missing required key")

    def section(self, data: dict, key: str) -> dict:
        """data[key], which must be a table."""
        value = data[key]
        if not isinstance(value, dict):
            raise self.fail(key, f"must be a table ([{key}]), got {type(value).__name__}")
        return value

    def integer(self, value: Any, key: str, minimum: int, maximum: int | None = None,
                why: str = "") -> int:
        """An integer >= minimum (and <= maximum, with the reason ``why``)."""
        if not is_integer(value):
            raise self.fail(key, f"must be an integer >= {minimum}, got {value!r}")
        value = int(value)
        if value < minimum:
            raise self.fail(key, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.fail(key, f"must be <= {maximum}{why}, got {value}")
        return value

    def real(self, value: Any, key: str) -> float:
        """A finite number (ints accepted)."""
        if not is_number(value):
            raise self.fail(key, f"must be a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:
            raise self.fail(key, "must be a finite number, got an integer too large for a "
                                 "float") from None
        if not math.isfinite(value):
            raise self.fail(key, f"must be a finite number, got {value}")
        return value

    def positive(self, value: Any, key: str, maximum: float | None = None, why: str = ""
                 ) -> float:
        """A finite number > 0 (and <= maximum)."""
        value = self.real(value, key)
        if value <= 0:
            raise self.fail(key, f"must be > 0, got {value}")
        if maximum is not None and value > maximum:
            raise self.fail(key, f"must be <= {maximum:g}{why}, got {value!r}")
        return value

    def vector(self, value: Any, key: str, length: int, what: str) -> tuple[float, ...]:
        """A list of ``length`` finite numbers; entries are keyed from 1."""
        if not isinstance(value, list):
            raise self.fail(key, f"must be a list of {length} numbers ({what}), got {value!r}")
        if len(value) != length:
            raise self.fail(key, f"must have {length} entries ({what}), got {len(value)}")
        return tuple(self.real(v, f"{key}[{i}]") for i, v in enumerate(value, start=1))

    def matrix(self, value: Any, key: str, rows: int, cols: int, what: str
               ) -> tuple[tuple[float, ...], ...]:
        """A list of ``rows`` lists of ``cols`` finite numbers; keyed from 1."""
        if not isinstance(value, list) or len(value) != rows:
            got = len(value) if isinstance(value, list) else repr(value)
            raise self.fail(key, f"must be a list of {rows} rows ({what}), got {got}")
        return tuple(self.vector(r, f"{key}[{i}]", cols, f"{cols} per row")
                     for i, r in enumerate(value, start=1))


def _toml_inline(value: Any) -> str:
    """One TOML value on one line (tomli_w escapes strings and writes numbers exactly)."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml_inline(v) for v in value) + "]"
    return tomli_w.dumps({"v": value})[len("v = "):-1]


def _toml_entry(key: str, value: Any) -> str:
    key = tomli_w.dumps({key: 0})[:-len(" = 0\n")]  # quoted when not a bare key
    line = f"{key} = {_toml_inline(value)}"
    if len(line) <= 100 or not (isinstance(value, list) and value
                                and all(isinstance(v, list) for v in value)):
        return line
    return f"{key} = [\n" + "".join(f"    {_toml_inline(v)},\n" for v in value) + "]"


def _toml_text(data: dict[str, Any]) -> str:
    """A scenario dict (scalars, then tables of scalars and lists, arrays of tables of
    scalars inside them) as TOML text that tomllib reads back to the same dict."""
    out = [_toml_entry(k, v) for k, v in data.items() if not isinstance(v, dict)]
    for name, table in data.items():
        if not isinstance(table, dict):
            continue
        out.append(f"\n[{name}]")
        arrays = {k: v for k, v in table.items()
                  if isinstance(v, list) and v and all(isinstance(r, dict) for r in v)}
        out += [_toml_entry(k, v) for k, v in table.items() if k not in arrays]
        for key, rows in arrays.items():
            for row in rows:
                out.append(f"\n[[{name}.{key}]]")
                out += [_toml_entry(k, v) for k, v in row.items()]
    return "\n".join(out) + "\n"


def read_toml(path: str | Path, what: str = "scenario") -> dict[str, Any]:
    """The TOML document of a small regular file; ScenarioError (key ``file``) for anything
    else: missing, unreadable, not a regular file (a FIFO or device is never opened, so it
    cannot block), larger than :data:`MAX_FILE_BYTES`, not UTF-8, not TOML, nested too deep."""
    file = str(path)
    try:
        info = os.stat(path)
    except OSError as exc:
        raise ScenarioError(file, "file", f"cannot read: {exc.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        kind = ("a directory" if stat.S_ISDIR(info.st_mode) else "a FIFO"
                if stat.S_ISFIFO(info.st_mode) else "a device or socket")
        raise ScenarioError(file, "file", f"is {kind}, not a regular file; a {what} file is "
                                          "a TOML text file")
    if info.st_size > MAX_FILE_BYTES:
        raise ScenarioError(file, "file", f"is {info.st_size} bytes; a {what} file is at most "
                                          f"{MAX_FILE_BYTES} bytes of TOML")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(file, "file", f"cannot read: {exc.strerror}") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(file, "file", f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(file, "file", "not valid TOML here: nested too deeply") from None


def load(path: str | Path) -> Scenario:
    """Read and validate one scenario file; ScenarioError on any bad input."""
    return parse(read_toml(path), str(path))


def parse(data: dict[str, Any], file: str, r: _Reader | None = None) -> Scenario:
    """Validate an already parsed TOML document (see :func:`load`)."""
    r = r or _Reader(file)
    r.table(data, "", allowed_keys(""))

    name = data["name"]
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise r.fail("name", f"must match [a-z][a-z0-9_]*, got {name!r}")
    if len(name) > MAX_NAME:
        raise r.fail("name", f"must be at most {MAX_NAME} characters (it names folders and "
                             f"libraries), got {len(name)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise r.fail("description", f"must be a string, got {description!r}")

    system = r.section(data, "system")
    r.table(system, "system.", allowed_keys("system"))
    N = r.integer(system["agents"], "system.agents", 2, MAX_AGENTS,
                  " (the largest swarm measured end to end, docs/scaling.md)")
    n = r.integer(system["order"], "system.order", 2, MAX_ORDER,
                  " (the C carries (n-1)! and 1/(n-1)!, which must stay representable in "
                  "single precision)")
    d = r.integer(system["dim"], "system.dim", 1)

    graph_t = r.section(data, "graph")
    r.table(graph_t, "graph.", allowed_keys("graph"))
    directed = graph_t["directed"]
    if not isinstance(directed, bool):
        raise r.fail("graph.directed", f"must be true or false, got {directed!r}")
    edges = _edges(r, graph_t["edges"], N, directed)
    try:
        SensingGraph(N, edges, directed).kind  # noqa: B018  (classification raises)
    except GraphError as exc:
        raise r.fail("graph.edges", str(exc)) from None
    m = len(edges)
    if m * max(N, m) * d > 4 * 10**8:
        raise r.fail("graph.edges", f"{m} edges of {N} agents in {d} dimensions are too many "
                                    "for the dense graph analysis (m * max(N, m) * d <= 4e8)")

    # the duration first: formulas of t are checked over [0, duration]
    simulation = r.section(data, "simulation")
    r.table(simulation, "simulation.", allowed_keys("simulation"))
    duration = r.positive(simulation["duration"], "simulation.duration", MAX_DURATION,
                          " s of simulated time")

    formation = r.section(data, "formation")
    r.table(formation, "formation.", allowed_keys("formation"))
    if ("positions" in formation) == ("offsets" in formation):
        raise r.fail("formation", "give exactly one of positions (N rows of d) or offsets "
                                  "(m rows of d)")
    formation_texts = None
    leader = (_leader(r, r.section(data, "leader"), N, d, n, edges, directed, duration)
              if "leader" in data else None)
    key = "positions" if "positions" in formation else "offsets"
    stated = formation  # the file's table (the lines below replace formation's rows)
    if "manoeuvre" in formation:
        base = _time_matrix(r, formation[key], f"formation.{key}", N if key == "positions"
                            else m, d, f"{N} agents" if key == "positions" else f"{m} edges")
        composed, leader_offsets = _manoeuvres(r, formation["manoeuvre"], key, base,
                                               leader[2] if leader else None, n, duration)
        formation = {key: [list(row) for row in composed]}
        if leader is not None:
            _check_signal_rows(r, leader_offsets, "leader.offsets", "follower", n, duration)
            leader = (leader[0], leader[1], leader_offsets)
    rows_t = (_time_matrix(r, formation[key], f"formation.{key}", N if key == "positions"
                           else m, d, f"{N} agents" if key == "positions" else f"{m} edges")
              if _has_text(formation[key]) else None)
    if rows_t is not None and not leader and all(reference.is_constant_text(v)
                                                 for row in rows_t for v in row):
        # formulas without t are numbers: the fixed formation, exactly as if written so
        formation = {key: [[float(v) for v in row] for row in rows_t]}
        rows_t = None
    if rows_t is not None or leader:
        if rows_t is None:
            rows_t = _time_matrix(r, formation[key], f"formation.{key}", N if key ==
                                  "positions" else m, d, f"{N} agents" if key == "positions"
                                  else f"{m} edges")
        _check_signal_rows(r, rows_t, f"formation.{key}", "agent" if key == "positions"
                           else "edge", n, duration)
        formation_texts = (key, rows_t)
        terms = (tuple(tuple(_difference(rows_t[i - 1][a], rows_t[j - 1][a]) for a in range(d))
                       for i, j in edges) if key == "positions" else rows_t)
        if leader is not None:
            terms += tuple(tuple(_negated(v) for v in row) for row in leader[2])
        offset_terms = tuple(terms)
        offsets = tuple(tuple(float(v) for v in reference.signal(row).values(0.0))
                        for row in offset_terms)
        _check_closing(r, edges + tuple((0, j) for j in (leader[1] if leader else ())),
                       offset_terms, "leader.offsets" if leader and key == "positions"
                       else f"formation.{key}", duration)
        formation_positions = None
    elif "positions" in formation:
        p = np.array(r.matrix(formation["positions"], "formation.positions", N, d,
                              f"{N} agents"))
        with np.errstate(over="ignore", invalid="ignore"):
            rows = [p[i - 1] - p[j - 1] for i, j in edges]
        for k, row in enumerate(rows, start=1):
            if not np.all(np.isfinite(row)):
                i, j = edges[k - 1]
                raise r.fail("formation.positions", f"p_{i} - p_{j} (edge {k}) overflows; "
                                                    "positions must differ by a finite number")
        offsets = tuple(tuple(float(v) for v in row) for row in rows)
        formation_positions = tuple(tuple(float(v) for v in row) for row in p)
    else:
        formation_positions = None
        offsets = r.matrix(formation["offsets"], "formation.offsets", m, d, f"{m} edges")
        _check_reachable(r, edges, offsets)
    if formation_texts is None:
        offset_terms = ()
    period = (r.positive(stated["period"], "formation.period", MAX_DURATION, " s")
              if "period" in stated else None)
    if period is not None and formation_texts is None:
        raise r.fail("formation.period", "states the period of a moving formation: give it "
                                         "with formulas of t in [formation] or a [leader]")

    m_all = m + (len(leader[1]) if leader else 0)
    performance, performance_keys = _performance(r, r.section(data, "performance"), m_all,
                                                 n, duration)

    model = r.section(data, "model")
    reg_name, terms, reg_params = _model(r, model, n)
    nu = regressors.nu(reg_name, d, terms)
    theta = _per_agent(r, model.get("theta", []), "model.theta", N, nu)

    control = r.section(data, "control")
    # Gamma is optional (and ignored) when the regressor has no parameters
    r.table(control, "control.", allowed_keys("control", nu))
    gains_raw = control["gains"]
    per_agent = (isinstance(gains_raw, list) and bool(gains_raw)
                 and all(isinstance(row, list) for row in gains_raw))
    if per_agent and len(gains_raw) != N:
        raise r.fail("control.gains", f"per-agent gains need N = {N} lists of n = {n} gains, "
                                      f"got {len(gains_raw)} lists")
    rows_raw = gains_raw if per_agent else [gains_raw]
    gain_rows = []
    for a, row in enumerate(rows_raw, start=1):
        key = f"control.gains[{a}]" if per_agent else "control.gains"
        if not isinstance(row, list) or len(row) != n:
            got = f"{len(row)} entries" if isinstance(row, list) else repr(row)
            raise r.fail(key, f"must be a list of exactly n = {n} gains c_1..c_n > 0 (or "
                              f"N = {N} such lists, one per agent), got {got}")
        gain_rows.append(tuple(r.positive(g, f"{key}[{i}]") for i, g in enumerate(row, 1)))
    adaptation_rows: list[tuple[float, ...]] = [()]
    if nu:
        adaptation_raw = control["adaptation"]
        if (isinstance(adaptation_raw, list) and adaptation_raw
                and all(isinstance(row, list) for row in adaptation_raw)):
            if len(adaptation_raw) != N:
                raise r.fail("control.adaptation", f"per-agent rates need N = {N} lists of "
                                                   f"nu = {nu}, got {len(adaptation_raw)} lists")
            adaptation_rows = [_adaptation(r, row, f"control.adaptation[{a}]", nu)
                               for a, row in enumerate(adaptation_raw, start=1)]
        else:
            adaptation_rows = [_adaptation(r, adaptation_raw, "control.adaptation", nu)]
    # per agent only where the agents differ: a uniform design keeps its content as before
    gains, adaptation = gain_rows[0], adaptation_rows[0]
    agent_gains = tuple(gain_rows) if len(set(gain_rows)) > 1 else ()
    agent_adaptation = tuple(adaptation_rows) if len(set(adaptation_rows)) > 1 else ()

    initial = r.section(data, "initial")
    r.table(initial, "initial.", allowed_keys("initial"))
    x0 = r.matrix(initial["positions"], "initial.positions", N, d, f"{N} agents")
    x0_all = {i: np.asarray(x0[i - 1]) for i in range(1, N + 1)}
    if leader is not None:
        x0_all[0] = reference.signal(leader[0]).values(0.0)
    with np.errstate(over="ignore", invalid="ignore"):
        e0 = np.asarray([x0_all[i] - x0_all[j] - np.asarray(o)
                         for (i, j), o in zip(edges + tuple((0, j) for j in (leader[1] if leader
                                                                             else ())),
                                              offsets, strict=True)])
    if not np.all(np.isfinite(e0)):
        k = int(np.argwhere(~np.isfinite(e0))[0][0])
        i, j = (edges + tuple((0, f) for f in (leader[1] if leader else ())))[k]
        raise r.fail("initial.positions", f"the initial error of edge {k + 1} [{i}, {j}] "
                                          "overflows; positions must differ by a finite number")
    v0 = (r.matrix(initial["velocities"], "initial.velocities", N, d, f"{N} agents")
          if "velocities" in initial else ((0.0,) * d,) * N)
    theta_hat0 = _per_agent(r, initial.get("theta_hat", [0.0] * nu), "initial.theta_hat", N, nu)
    law, theta_min, theta_max, sigma, anti_windup = _adaptation_law(r, control, N, nu,
                                                                    theta_hat0)

    deployment = None
    if "deployment" in data:
        table = r.section(data, "deployment")
        r.table(table, "deployment.", allowed_keys("deployment"))
        deployment = deployment_from(r, {k: (v, f"deployment.{k}") for k, v in table.items()},
                                     n, duration)

    return Scenario(
        path=file, name=name, description=description, agents=N, order=n, dim=d,
        directed=directed, edges=edges, offsets=offsets, performance=performance, gains=gains,
        adaptation=adaptation, regressor=reg_name, regressor_parameters=reg_params, theta=theta,
        initial_positions=x0, initial_velocities=v0, initial_theta_hat=theta_hat0,
        duration=duration, deployment=deployment, performance_keys=performance_keys,
        formation_positions=formation_positions, formation_texts=formation_texts,
        offset_terms=offset_terms, period=period,
        leader_trajectory=leader[0] if leader else (),
        leader_followers=leader[1] if leader else (),
        leader_offsets=leader[2] if leader else (),
        regressor_terms=terms, adaptation_law=law, theta_min=theta_min, theta_max=theta_max,
        sigma=sigma, anti_windup=anti_windup, agent_gains=agent_gains,
        agent_adaptation=agent_adaptation,
        plant=_plant(r, r.section(data, "plant"), N, d) if "plant" in data else None,
        tune=_tune(r, r.section(data, "tune"), n, performance) if "tune" in data else None,
    )


def _plant(r: _Reader, table: dict, N: int, d: int) -> Plant:
    """[plant]: every key optional; lists per axis (one for all agents, or N lists)."""
    r.table(table, "plant.", allowed_keys("plant"))
    zero = [0.0] * d
    bias = _per_agent(r, table.get("bias", zero), "plant.bias", N, d, "d")
    amplitude = _per_agent(r, table.get("amplitude", zero), "plant.amplitude", N, d, "d")
    frequency = r.positive(table.get("frequency", 1.0), "plant.frequency", MAX_RATE, " Hz")
    noise = r.real(table.get("noise", 0.0), "plant.noise")
    if noise < 0:
        raise r.fail("plant.noise", f"must be >= 0 (a standard deviation), got {noise}")
    bandwidth = r.positive(table.get("bandwidth", 1.0), "plant.bandwidth", MAX_RATE, " Hz")
    seed = r.integer(table.get("seed", 0), "plant.seed", 0, 2**63 - 1)
    lag = r.real(table.get("actuator_lag", 0.0), "plant.actuator_lag")
    if lag < 0:
        raise r.fail("plant.actuator_lag", f"must be >= 0 (a time constant in s), got {lag}")
    return Plant(bias, amplitude, frequency, noise, bandwidth, seed, lag)


def _range(r: _Reader, raw: Any, key: str, below: float = math.inf) -> tuple[float, float]:
    """[low, high] with 0 < low <= high (< below)."""
    if not isinstance(raw, list) or len(raw) != 2:
        raise r.fail(key, f"must be a range [low, high] of two numbers, got {raw!r}")
    low, high = (r.positive(v, f"{key}[{i}]") for i, v in enumerate(raw, start=1))
    if low > high:
        raise r.fail(key, f"must have low <= high, got [{low!r}, {high!r}]")
    if high >= below:
        raise r.fail(f"{key}[2]", f"must be < {below!r} (the smallest beta0 of the edges), "
                                  f"got {high!r}")
    return low, high


def _tune(r: _Reader, table: dict, n: int, performance: tuple[EdgePerformance, ...]) -> Tune:
    """[tune]: every key optional (docs/tuning.md); gains one range for every c_q, or n."""
    r.table(table, "tune.", allowed_keys("tune"))
    raw = table.get("gains", list(TUNE_GAINS))
    if isinstance(raw, list) and raw and all(isinstance(row, list) for row in raw):
        if len(raw) != n:
            raise r.fail("tune.gains", f"must be one range [low, high] for every gain, or n = "
                                       f"{n} ranges (c_1..c_n), got {len(raw)} ranges")
        gains = tuple(_range(r, row, f"tune.gains[{q}]") for q, row in enumerate(raw, 1))
    else:
        gains = (_range(r, raw, "tune.gains"),) * n
    beta0 = min(p.beta0 for p in performance)
    radius = r.positive(table.get("spectral_radius", TUNE_SPECTRAL_RADIUS),
                        "tune.spectral_radius")
    if radius > 1:
        raise r.fail("tune.spectral_radius", f"must be in (0, 1] (1: the stability limit "
                                             f"itself), got {radius!r}")
    return Tune(gains, _range(r, table.get("adaptation", list(TUNE_ADAPTATION)),
                              "tune.adaptation"),
                _range(r, table["decay"], "tune.decay") if "decay" in table else None,
                _range(r, table["beta_inf"], "tune.beta_inf", beta0)
                if "beta_inf" in table else None, radius,
                r.integer(table.get("budget", TUNE_BUDGET), "tune.budget", 1, MAX_TUNE_BUDGET,
                          " candidates"))


def _adaptation(r: _Reader, raw: Any, key: str, nu: int) -> tuple[float, ...]:
    """Gamma's diagonal: one number for every entry, or a list of nu numbers > 0."""
    if not isinstance(raw, list):
        return (r.positive(raw, key),) * nu
    values = r.vector(raw, key, nu, f"nu = {nu} entries")
    for i, g in enumerate(values, start=1):
        if g <= 0:
            raise r.fail(f"{key}[{i}]", f"must be > 0, got {g}")
    return values


def _model(r: _Reader, model: dict, order: int
           ) -> tuple[str, tuple[str, ...], tuple[tuple[str, float], ...]]:
    """[model]: the regressor's name, an expr regressor's formulas (checked against the
    grammar at this order) and the parameters (name, value), in file or registry order."""
    reg_name = model.get("regressor")
    if not isinstance(reg_name, str) or reg_name not in regressors.known():
        if "regressor" not in model:
            raise r.fail("model.regressor", "missing required key")
        raise r.fail("model.regressor", f"unknown regressor {reg_name!r}; known: "
                                        f"{', '.join(regressors.known())}")
    if reg_name != EXPR:
        reg = REGRESSORS[reg_name]
        nu = reg.nu(1)
        r.table(model, "model.", {"regressor": True, "theta": nu > 0,
                                  **{k: False for k in reg.parameters}})
        number = r.real if reg.terms else r.positive  # friction's k1, k2 are rates > 0
        params = tuple((k, number(model.get(k, v), f"model.{k}"))
                       for k, v in reg.parameters.items())
        try:
            regressors.check_terms(reg.terms, dict(params), order)
        except expressions.ExpressionError as exc:
            raise r.fail("model.regressor", f"the preset {reg_name!r} does not fit this "
                                            f"scenario (order n = {order}): {exc}") from None
        return reg_name, (), params
    raw = model.get("phi")
    if raw is None:
        raise r.fail("model.phi", "missing required key (regressor = \"expr\" needs its "
                                  "formulas, e.g. phi = [\"-v\", \"1\"])")
    if (not isinstance(raw, list) or not raw or len(raw) > MAX_TERMS
            or not all(isinstance(t, str) for t in raw)):
        raise r.fail("model.phi", f"must be a list of 1..{MAX_TERMS} formulas (strings), "
                                  f"got {raw!r}")
    params: list[tuple[str, float]] = []
    for key, value in model.items():
        if key in ("regressor", "phi", "theta"):
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise r.fail(f"model.{key}", "unknown key; allowed here: regressor, phi, theta "
                                         "and numbers (named parameters of the formulas)")
        params.append((key, r.real(value, f"model.{key}")))
    if "theta" not in model:
        raise r.fail("model.theta", "missing required key")
    terms = tuple(raw)
    try:
        regressors.check_terms(terms, dict(params), order)
    except expressions.ExpressionError as exc:
        raise r.fail(f"model.phi[{getattr(exc, 'term', 0) + 1}]", str(exc)) from None
    except ValueError as exc:
        raise r.fail(f"model.{getattr(exc, 'parameter', 'phi')}", str(exc)) from None
    return EXPR, terms, tuple(params)


def _adaptation_law(r: _Reader, control: dict, N: int, nu: int,
                    theta_hat0: tuple[tuple[float, ...], ...]
                    ) -> tuple[str, tuple, tuple, float, bool]:
    """[control] adaptation_law and its settings (SPEC 1a): (law, theta_min, theta_max,
    sigma, anti_windup); each setting only with the law that uses it."""
    law = control.get("adaptation_law", "gradient")
    if law not in ADAPTATION_LAWS:
        raise r.fail("control.adaptation_law", f"must be one of {', '.join(ADAPTATION_LAWS)}, "
                                               f"got {law!r}")
    if law != "gradient" and nu == 0:
        raise r.fail("control.adaptation_law", f"{law!r} needs unknown parameters; the "
                                               "regressor has none (nu = 0)")
    for key, owner in (("theta_min", "projection"), ("theta_max", "projection"),
                       ("sigma", "leakage")):
        if law == owner and key not in control:
            raise r.fail(f"control.{key}", f"missing required key (adaptation_law = "
                                           f"\"{owner}\")")
        if law != owner and key in control:
            raise r.fail(f"control.{key}", f"applies to adaptation_law = \"{owner}\" only "
                                           f"(this scenario's law is \"{law}\")")
    theta_min: tuple = ()
    theta_max: tuple = ()
    sigma = 0.0
    if law == "projection":
        theta_min = _per_agent(r, control["theta_min"], "control.theta_min", N, nu)
        theta_max = _per_agent(r, control["theta_max"], "control.theta_max", N, nu)
        for i in range(N):
            for j in range(nu):
                lo, hi = theta_min[i][j], theta_max[i][j]
                if not lo < hi:
                    raise r.fail("control.theta_max", f"agent {i + 1} entry {j + 1}: must "
                                                      f"exceed theta_min = {lo!r}, got {hi!r}")
                if not lo <= theta_hat0[i][j] <= hi:
                    raise r.fail("initial.theta_hat", f"agent {i + 1} entry {j + 1}: "
                                                      f"{theta_hat0[i][j]!r} is outside the "
                                                      f"projection bounds [{lo!r}, {hi!r}]; "
                                                      "the estimate must start inside them")
    if law == "leakage":
        sigma = r.positive(control["sigma"], "control.sigma")
    anti_windup = control.get("anti_windup", False)
    if not isinstance(anti_windup, bool):
        raise r.fail("control.anti_windup", f"must be true or false, got {anti_windup!r}")
    if anti_windup and nu == 0:
        raise r.fail("control.anti_windup", "needs unknown parameters; the regressor has "
                                            "none (nu = 0)")
    return law, theta_min, theta_max, sigma, anti_windup


def deployment_from(r: _Reader, raw: dict[str, tuple[Any, str]], order: int, duration: float
                    ) -> Deployment:
    """A validated Deployment from (value, key) pairs: the key is where the value was written
    (``deployment.rate`` in the file, ``--rate`` on the command line)."""
    value = {k: v for k, (v, _) in raw.items()}
    where = {k: key for k, (_, key) in raw.items()}
    if "rate" not in raw:
        raise r.fail("--rate", "a sampled run needs a sample rate: give --rate HZ (rate= in "
                               "the Python API) or a [deployment] table with rate")
    rate = r.positive(value["rate"], where["rate"], MAX_RATE, " Hz")
    if not math.isfinite(1.0 / rate):
        raise r.fail(where["rate"], f"its sample period 1/rate is not a finite number (rate "
                                    f"{rate!r} Hz); give a rate > {1 / sys.float_info.max:.3g} Hz")
    if duration * rate > MAX_SAMPLES:
        raise r.fail(where["rate"], f"{rate:g} Hz over {duration:g} s is {duration * rate:.3g} "
                                    f"samples; at most {MAX_SAMPLES:.0e} per run")
    real = value.get("real", "double")
    if real not in REALS:
        raise r.fail(where.get("real", "real"), f"must be one of {', '.join(REALS)}, "
                                                f"got {real!r}")
    noise = (r.vector(value["noise"], where["noise"], order,
                      f"one std >= 0 per order q = 1..n = {order}")
             if "noise" in value else (0.0,) * order)
    for q, sigma in enumerate(noise, start=1):
        if sigma < 0:
            raise r.fail(f"{where['noise']}[{q}]", f"must be >= 0 (a standard deviation), "
                                                   f"got {sigma}")
    delay = r.integer(value.get("delay", 0), where.get("delay", "delay"), 0, MAX_DELAY,
                      " samples")
    u_max = (r.positive(value["u_max"], where["u_max"]) if value.get("u_max") is not None
             else None)
    seed = r.integer(value.get("seed", 0), where.get("seed", "seed"), 0, 2**64 - 1)
    return Deployment(rate, real, noise, delay, u_max, seed)


def search_errors(scn: Scenario, highest_hz: float, flag: str = "--find-rate"
                  ) -> list[ScenarioError]:
    """The sample limit of sampled runs (:data:`MAX_SAMPLES`), for a rate search that may try
    rates up to ``highest_hz``: refused before anything runs, as ``--rate`` is."""
    samples = scn.duration * highest_hz
    if samples <= MAX_SAMPLES:
        return []
    return [ScenarioError(scn.path, flag, f"searches rates up to {highest_hz:g} Hz: over the "
                          f"{scn.duration:g} s duration that is {samples:.3g} samples, at most "
                          f"{MAX_SAMPLES:.0e} per run; shorten simulation.duration to <= "
                          f"{MAX_SAMPLES / highest_hz:g} s")]


def with_deployment(scn: Scenario, flags: dict[str, Any], continuous: bool = False,
                    api: bool = False) -> Scenario:
    """``scn`` with its ``[deployment]`` table overridden by command-line ``flags`` (keys of
    :data:`DEPLOYMENT_KEYS`, values as given; None: not given), or with no deployment at all
    when ``continuous``. Errors name the flag (``--u-max``; ``u_max=`` for the Python API)
    or the file's key."""
    r = _Reader(scn.path)
    given = {k: v for k, v in flags.items() if v is not None}

    def flag(k: str) -> str:
        return f"{k}=" if api else "--" + k.replace("_", "-")
    if continuous:
        if given:
            raise r.fail(flag(next(iter(given))), "applies to sampled runs; continuous "
                                                 "time ignores [deployment]")
        return dataclasses.replace(scn, deployment=None)
    if not given:
        return scn
    raw: dict[str, tuple[Any, str]] = {}
    if scn.deployment is not None:
        raw = {k: (v, f"deployment.{k}") for k, v in scn.deployment.as_dict().items()
               if v is not None}
        raw["noise"] = (list(scn.deployment.noise), "deployment.noise")
    raw |= {k: (v, flag(k)) for k, v in given.items()}
    return dataclasses.replace(scn, deployment=deployment_from(r, raw, scn.order, scn.duration))


def _edges(r: _Reader, raw: Any, N: int, directed: bool) -> tuple[tuple[int, int], ...]:
    if not isinstance(raw, list) or not raw:
        raise r.fail("graph.edges", "must be a non-empty list of [i, j] pairs")
    if len(raw) < N - 1:
        raise r.fail("graph.edges", f"{len(raw)} edges cannot connect {N} agents; Assumption 1 "
                                    f"needs at least N - 1 = {N - 1} edges")
    if len(raw) > MAX_EDGES:
        raise r.fail("graph.edges", f"{len(raw)} edges; at most {MAX_EDGES} (the largest "
                                    "graph analysis measured, docs/scaling.md)")
    edges: list[tuple[int, int]] = []
    seen: dict[Any, int] = {}
    for k, e in enumerate(raw, start=1):
        key = f"graph.edges[{k}]"
        if (not isinstance(e, list) or len(e) != 2
                or not all(is_integer(v) for v in e)):
            raise r.fail(key, f"must be a pair [i, j] of agent numbers, got {e!r}")
        i, j = (int(v) for v in e)
        for v in (i, j):
            if not 1 <= v <= N:
                raise r.fail(key, f"agent {v} out of range; agents are 1..{N}")
        if i == j:
            raise r.fail(key, f"self loop [{i}, {j}]; an edge joins two different agents")
        ident = (i, j) if directed else frozenset((i, j))
        if ident in seen:
            same = "" if directed else " ([i, j] and [j, i] are the same undirected edge)"
            raise r.fail(key, f"duplicate of edge {seen[ident]} {list(edges[seen[ident] - 1])}"
                              f"{same}; each edge may appear once")
        seen[ident] = k
        edges.append((i, j))
    return tuple(edges)


# ---------------------------------------------------------------- formulas of t (SPEC 1a)
_T = ca.SX.sym(reference.TIME)


def _has_text(raw: Any) -> bool:
    """A formation table's rows hold at least one formula (a string)."""
    return isinstance(raw, list) and any(isinstance(row, list) and any(isinstance(v, str)
                                                                       for v in row)
                                         for row in raw)


def _number_or_text(text: str) -> float | str:
    """A stored formula as the file writes it: a number when it does not depend on t."""
    return float(expressions.parse(text, {})) if reference.is_constant_text(text) else text


def _time_entry(r: _Reader, value: Any, key: str) -> str:
    """One entry that is a number or a formula of t, as formula text (a number, or a
    formula without t, as the exact repr of its value)."""
    if isinstance(value, str):
        try:
            parsed = expressions.parse(value, {reference.TIME: _T})
        except expressions.ExpressionError as exc:
            raise r.fail(key, str(exc)) from None
        return reference.number_text(parsed) if isinstance(parsed, float) else value
    return reference.number_text(r.real(value, key))


def _time_matrix(r: _Reader, raw: Any, key: str, rows: int, cols: int, what: str
                 ) -> tuple[tuple[str, ...], ...]:
    """``rows`` lists of ``cols`` numbers or formulas of t; keyed from 1."""
    if not isinstance(raw, list) or len(raw) != rows:
        got = len(raw) if isinstance(raw, list) else repr(raw)
        raise r.fail(key, f"must be a list of {rows} rows ({what}), got {got}")
    out = []
    for i, row in enumerate(raw, start=1):
        if not isinstance(row, list) or len(row) != cols:
            raise r.fail(f"{key}[{i}]", f"must be a list of {cols} numbers or formulas of t, "
                                        f"got {row!r}")
        out.append(tuple(_time_entry(r, v, f"{key}[{i}][{a}]") for a, v in enumerate(row, 1)))
    return tuple(out)


def _difference(a: str, b: str) -> str:
    """The formula of a - b (exactly the float difference when both are numbers)."""
    if reference.is_constant_text(a) and reference.is_constant_text(b):
        return reference.number_text(float(a) - float(b))
    return f"({a}) - ({b})"


def _negated(a: str) -> str:
    return reference.number_text(-float(a)) if reference.is_constant_text(a) else f"-({a})"


def _grid(duration: float) -> np.ndarray:
    return np.linspace(0.0, duration, TIME_GRID)


def _check_signal_rows(r: _Reader, rows: tuple[tuple[str, ...], ...], key: str, what: str,
                       order: int, duration: float, indexed: bool = True) -> None:
    """Every formula and its time derivatives up to ``order`` finite on the time grid (the
    controller differentiates them n - 1 times; the check goes one further, for beta-dot's
    and the plant's sake)."""
    times = _grid(duration)
    for i, row in enumerate(rows, start=1):
        for a, text in enumerate(row, start=1):
            if "smoothstep" not in text:
                continue
            orders: list[int] = []
            expressions.parse(text, {reference.TIME: _T}, orders)
            if orders and min(orders) < order:
                raise r.fail(f"{key}[{i}][{a}]" if indexed else key,
                             f"{what} {i}: smoothstep(x, k) with k = {min(orders)} is only "
                             f"C^{min(orders)}; the controller differentiates its formulas up "
                             f"to order n = {order}: write k >= {order}")
        sig = reference.signal(row)
        if sig.constant:
            continue
        for p in range(order + 1):
            values = sig.values(times, p)
            bad = np.argwhere(~np.isfinite(values))
            if bad.size:
                t_bad, a = bad[0]
                which = "its value" if p == 0 else f"its derivative of order {p}"
                raise r.fail(f"{key}[{i}][{a + 1}]" if indexed else key,
                             f"{what} {i}: {which} is not finite at t = {times[t_bad]:.6g} s; "
                             f"a formula of t must be smooth (derivatives up to order n = "
                             f"{order}) on [0, duration]")


def _check_closing(r: _Reader, edges: tuple[tuple[int, int], ...],
                   terms: tuple[tuple[str, ...], ...], key: str, duration: float) -> None:
    """The offsets close around every cycle (of the graph with the leader's edges) at every
    time of the grid; the message names the cycle, the edge and the time."""
    times = _grid(duration)
    values = np.stack([reference.signal(row).values(times) for row in terms], axis=1)
    constant = all(reference.signal(row).constant for row in terms)
    for idx, t in enumerate(times[:1] if constant else times):
        _check_reachable(r, edges, tuple(tuple(v) for v in values[idx]), key,
                         f" at t = {t:.6g} s")


def _timed_rows(r: _Reader, raw: Any, key: str, width: int, names: str
                ) -> list[tuple[float, tuple[float, ...]]]:
    """[[t, v_1, .., v_width], ...]: finite numbers, times >= 0 and strictly increasing."""
    if not isinstance(raw, list) or not raw:
        raise r.fail(key, f"must be a non-empty list of [t, {names}] rows, got {raw!r}")
    out: list[tuple[float, tuple[float, ...]]] = []
    for i, row in enumerate(raw, start=1):
        if not isinstance(row, list) or len(row) != 1 + width:
            raise r.fail(f"{key}[{i}]", f"must be a list of 1 + {width} numbers [t, {names}], "
                                        f"got {row!r}")
        values = tuple(r.real(v, f"{key}[{i}]") for v in row)
        if values[0] < 0:
            raise r.fail(f"{key}[{i}]", f"its time must be >= 0, got {values[0]!r}")
        if out and not values[0] > out[-1][0]:
            raise r.fail(f"{key}[{i}]", f"its time {values[0]!r} is not after the previous "
                                        f"{out[-1][0]!r}; times must increase strictly")
        out.append((values[0], values[1:]))
    return out


def _profile_text(points: list[tuple[float, float]], order: int) -> str:
    """The formula of t through (t_k, v_k): v_0 before t_0, v_last after the last time, and
    between t_k and t_k+1 the step v_k + (v_k+1 - v_k) smoothstep((t - t_k)/(t_k+1 - t_k), n),
    C^n at every join (each step's derivatives of orders 1..n vanish at its ends)."""
    text = reference.number_text(points[0][1])
    for (t0, v0), (t1, v1) in zip(points, points[1:], strict=False):
        if v1 != v0:
            text += f" + {_paren(v1 - v0)}*{_step_text(t0, t1, order)}"
    return text


def _paren(value: float) -> str:
    """A number as formula text, in parentheses when negative."""
    text = reference.number_text(value)
    return f"({text})" if value < 0 else text


def _step_text(start: float, end: float, order: int) -> str:
    """smoothstep over [start, end] as formula text: 0 before start, 1 after end, C^order."""
    shifted = reference.TIME if start == 0 else f"(t - {reference.number_text(start)})"
    return f"smoothstep({shifted}/{reference.number_text(end - start)}, {order})"


def _checked_text(r: _Reader, text: str, key: str, what: str) -> str:
    """A formula edgeform composed: within the expression language's limits, else refused
    under the key that produced it."""
    try:
        expressions.parse(text, {reference.TIME: _T})
    except expressions.ExpressionError as exc:
        raise r.fail(key, f"{what} gives a formula outside the expression language's limits "
                          f"({exc.reason}); use fewer rows or manoeuvres") from None
    return text


def _manoeuvres(r: _Reader, raw: Any, key: str, rows: tuple[tuple[str, ...], ...],
                leader_offsets: tuple[tuple[str, ...], ...] | None, n: int, duration: float
                ) -> tuple[tuple[tuple[str, ...], ...], tuple[tuple[str, ...], ...]]:
    """[[formation.manoeuvre]]: rotate, scale and blend, each with a C^n time profile
    (smoothstep of order n over [start, end]), composed in file order into the formulas of
    the positions (or offsets) and of the leader's offsets (docs/moving-formations.md)."""
    if not isinstance(raw, list) or not raw or not all(isinstance(x, dict) for x in raw):
        raise r.fail("formation.manoeuvre", "must be an array of tables "
                                            "([[formation.manoeuvre]] with kind, start, ...)")
    if len(raw) > MAX_MANOEUVRES:
        raise r.fail("formation.manoeuvre", f"at most {MAX_MANOEUVRES} manoeuvres (each "
                                            f"composes into every formula), got {len(raw)}")
    if n > expressions.MAX_SMOOTHSTEP:
        raise r.fail("formation.manoeuvre", f"the time profile must be C^n; smoothstep goes "
                                            f"to C^{expressions.MAX_SMOOTHSTEP}, the order is "
                                            f"n = {n}")
    d = len(rows[0])
    positions = key == "positions"
    out, lead = [list(row) for row in rows], ([list(row) for row in leader_offsets]
                                              if leader_offsets is not None else None)
    blends: list[tuple[float, float, str]] = []
    for idx, table in enumerate(raw, start=1):
        at = f"formation.manoeuvre[{idx}]"
        r.table(table, at + ".", allowed_keys("formation.manoeuvre"))
        kind = table["kind"]
        if kind not in MANOEUVRE_KINDS:
            raise r.fail(at + ".kind", f"must be one of {', '.join(MANOEUVRE_KINDS)}, got "
                                       f"{kind!r}")
        allowed = {"rotate": {"rate", "centre", "axes", "end"}, "scale": {"factor", "centre",
                                                                            "end", "axes"},
                   "blend": {"positions", "offsets", "leader_offsets", "end"}}[kind]
        for k in table:
            if k not in allowed | {"kind", "start"}:
                raise r.fail(f"{at}.{k}", f"does not apply to kind = {kind!r} (its keys: "
                                          f"start, {', '.join(sorted(allowed))})")
        start = r.real(table["start"], at + ".start")
        if start < 0:
            raise r.fail(at + ".start", f"must be >= 0 (seconds), got {start!r}")
        end = None
        if "end" in table:
            end = r.real(table["end"], at + ".end")
            if not end > start:
                raise r.fail(at + ".end", f"must be > start = {start!r} (the manoeuvre's "
                                          f"window), got {end!r}")
        elif kind != "rotate" or start != 0:
            raise r.fail(at + ".end", "missing required key (the window [start, end] of the "
                                      "smooth profile; only a rotation from start = 0 may go "
                                      "on at a constant rate without end)")
        step = _step_text(start, end, n) if end is not None else ""
        if "centre" in table and not positions:
            raise r.fail(at + ".centre", "applies to formation.positions only (offsets "
                                         "rotate and scale about themselves)")
        centre = (r.vector(table["centre"], at + ".centre", d, f"d = {d}")
                  if "centre" in table else (0.0,) * d)
        axes = None
        if kind in ("rotate", "scale"):
            if kind == "rotate" and d < 2:
                raise r.fail(at + ".kind", "a rotation needs dim >= 2")
            default = [1, 2] if kind == "rotate" else list(range(1, d + 1))
            axes_raw = table.get("axes", default)
            size = 2 if kind == "rotate" else None
            if (not isinstance(axes_raw, list) or not axes_raw
                    or (size and len(axes_raw) != size)
                    or not all(is_integer(a) and 1 <= a <= d for a in axes_raw)
                    or len(set(axes_raw)) != len(axes_raw)):
                raise r.fail(at + ".axes", f"must be {'two' if size else 'a list of'} "
                                           f"distinct axes 1..{d}"
                                           f"{' (the plane of the rotation)' if size else ''}, "
                                           f"got {axes_raw!r}")
            axes = [int(a) - 1 for a in axes_raw]
        if kind == "rotate":
            if "rate" not in table:
                raise r.fail(at + ".rate", "missing required key (rad/s; the mean rate over "
                                           "the window)")
            rate = r.real(table["rate"], at + ".rate")
            angle = (f"{_paren(rate)}*t" if end is None
                     else f"{_paren(rate * (end - start))}*{step}")
            a, b = axes
            ca_, cb = _paren(centre[a]), _paren(centre[b])
            for row in out:
                xa, xb = ((f"({row[a]})", f"({row[b]})") if not positions or
                          (centre[a] == 0 and centre[b] == 0)
                          else (f"(({row[a]}) - {ca_})", f"(({row[b]}) - {cb})"))
                row[a], row[b] = (f"cos({angle})*{xa} - sin({angle})*{xb}",
                                  f"sin({angle})*{xa} + cos({angle})*{xb}")
                if positions and (centre[a] != 0 or centre[b] != 0):
                    row[a], row[b] = f"{ca_} + {row[a]}", f"{cb} + {row[b]}"
            for row in lead or []:
                xa, xb = f"({row[a]})", f"({row[b]})"
                row[a], row[b] = (f"cos({angle})*{xa} - sin({angle})*{xb}",
                                  f"sin({angle})*{xa} + cos({angle})*{xb}")
        elif kind == "scale":
            if "factor" not in table:
                raise r.fail(at + ".factor", "missing required key (> 0: the size at the "
                                             "window's end relative to its start)")
            factor = r.positive(table["factor"], at + ".factor")
            size_t = f"(1 + {_paren(factor - 1.0)}*{step})"
            for rows_of, about in ((out, centre if positions else (0.0,) * d),
                                   (lead or [], (0.0,) * d)):
                for row in rows_of:
                    for a in axes:
                        c = about[a]
                        row[a] = (f"{size_t}*({row[a]})" if c == 0 else
                                  f"{_paren(c)} + {size_t}*(({row[a]}) - {_paren(c)})")
        else:
            if ("positions" in table) == ("offsets" in table) or key not in table:
                raise r.fail(at, f"a blend gives the target formation.{key} (the same key as "
                                 f"[formation]) as {key} = [...]")
            for s0, e0, where in blends:
                if start < e0 and s0 < end:
                    raise r.fail(at + ".start", f"its window [{start:g}, {end:g}] overlaps "
                                                f"the blend {where} [{s0:g}, {e0:g}]; blends "
                                                "must not overlap (let one end before the "
                                                "next starts)")
            blends.append((start, end, at))
            target = _time_matrix(r, table[key], f"{at}.{key}", len(out), d,
                                  f"{len(out)} rows as formation.{key}")
            for row, goal in zip(out, target, strict=True):
                for a in range(d):
                    row[a] = f"(1 - {step})*({row[a]}) + {step}*({goal[a]})"
            if "leader_offsets" in table:
                if lead is None:
                    raise r.fail(at + ".leader_offsets", "there is no [leader]")
                goals = _time_matrix(r, table["leader_offsets"], f"{at}.leader_offsets",
                                     len(lead), d, f"one per follower, {len(lead)}")
                for row, goal in zip(lead, goals, strict=True):
                    for a in range(d):
                        row[a] = f"(1 - {step})*({row[a]}) + {step}*({goal[a]})"
        for i, row in enumerate(out + (lead or []), start=1):
            for a in range(d):
                _checked_text(r, row[a], at, f"composing it into row {i}, axis {a + 1}")
    return (tuple(tuple(row) for row in out),
            tuple(tuple(row) for row in lead) if lead is not None else ())


def _leader(r: _Reader, table: dict, N: int, d: int, n: int, edges: tuple[tuple[int, int], ...],
            directed: bool, duration: float
            ) -> tuple[tuple[str, ...], tuple[int, ...], tuple[tuple[str, ...], ...]]:
    """[leader]: (trajectory formulas, followers, offsets formulas). The graph condition:
    every agent is reachable from the leader in the graph with the leader's edges [0, j]
    added (the leader is the root of a directed spanning tree of the augmented graph;
    docs/moving-formations.md)."""
    r.table(table, "leader.", allowed_keys("leader"))
    if ("trajectory" in table) == ("waypoints" in table):
        raise r.fail("leader", "give exactly one of trajectory (d formulas of t) or waypoints "
                               "([[t, x_1, .., x_d], ...])")
    if "waypoints" in table:
        points = _timed_rows(r, table["waypoints"], "leader.waypoints", d, "x_1, .., x_d")
        trajectory = tuple(_checked_text(r, _profile_text([(tk, row[a]) for tk, row in points],
                                                          n), "leader.waypoints",
                                         "the smooth profile between the waypoints")
                           for a in range(d))
        key = "leader.waypoints"
    else:
        raw = table["trajectory"]
        if not isinstance(raw, list) or len(raw) != d:
            raise r.fail("leader.trajectory", f"must be a list of d = {d} formulas of t (or "
                                              f"numbers), got {raw!r}")
        trajectory = tuple(_time_entry(r, v, f"leader.trajectory[{a}]")
                           for a, v in enumerate(raw, start=1))
        key = "leader.trajectory"
    _check_signal_rows(r, (trajectory,), key, "the leader", n, duration)
    followers_raw = table["followers"]
    if (not isinstance(followers_raw, list) or not followers_raw
            or not all(is_integer(v) for v in followers_raw)):
        raise r.fail("leader.followers", f"must be a non-empty list of agent numbers 1..{N}, "
                                         f"got {followers_raw!r}")
    followers = tuple(int(v) for v in followers_raw)
    for v in followers:
        if not 1 <= v <= N:
            raise r.fail("leader.followers", f"agent {v} out of range; agents are 1..{N}")
    if len(set(followers)) != len(followers):
        raise r.fail("leader.followers", f"{list(followers)} names an agent twice")
    offsets = _time_matrix(r, table["offsets"], "leader.offsets", len(followers), d,
                           f"one per follower, {len(followers)}")
    _check_signal_rows(r, offsets, "leader.offsets", "follower", n, duration)
    reached, frontier = {0}, [0]
    out: dict[int, list[int]] = {0: list(followers)}
    for i, j in edges:
        out.setdefault(i, []).append(j)
        if not directed:
            out.setdefault(j, []).append(i)
    while frontier:
        a = frontier.pop()
        for b in out.get(a, []):
            if b not in reached:
                reached.add(b)
                frontier.append(b)
    missing = [i for i in range(1, N + 1) if i not in reached]
    if missing:
        raise r.fail("leader.followers", f"agents {missing} are not reachable from the leader "
                                         "along the graph's edges; the leader must be the root "
                                         "of a spanning tree of the graph with its edges [0, j] "
                                         "added (name a follower upstream of them)")
    _check_leader_condition(r, N, edges, directed, followers)
    return trajectory, followers, offsets


def _check_leader_condition(r: _Reader, N: int, edges: tuple[tuple[int, int], ...],
                            directed: bool, followers: tuple[int, ...]) -> None:
    """The edge-Laplacian condition with the leader (docs/moving-formations.md, section 3):
    a directed graph whose augmented graph is a directed spanning tree rooted at the leader is
    the paper's Case 1 (Lemma 1 reported by --check); any other graph needs
    L^s = sym(E_f^T M) positive semidefinite of rank N (Cases 2-3 with E_f = E_t R)."""
    fed = {}
    for i, j in edges + tuple((0, f) for f in followers):
        fed.setdefault(j, []).append(i)
    if directed and all(len(fed.get(j, [])) == 1 for j in range(1, N + 1)):
        return  # the augmented graph is a directed spanning tree rooted at the leader
    cond = leader_condition(N, edges, directed, followers)
    if cond.covered:
        return
    twice = [j for j in followers if len(fed[j]) > 1]
    why = (f"agents {twice} receive both the leader and a neighbour over directed edges"
           if directed and twice else "the graph with the leader's edges")
    raise r.fail("leader.followers", f"not covered by the edge-Laplacian design: {why}, so "
                                     "sym(E_f^T E_odot,f) is "
                                     f"{'indefinite' if cond.lower < 0 else 'singular'} "
                                     f"(lambda_min = {cond.lower:.3g}, rank {cond.rank}; "
                                     f"positive semidefinite of rank N = {N} needed); with a "
                                     "directed graph let the leader "
                                     "feed only the root of a directed tree, or make the graph "
                                     "undirected (docs/moving-formations.md section 3)")


def _check_reachable(r: _Reader, edges: tuple[tuple[int, int], ...],
                     offsets: tuple[tuple[float, ...], ...], key: str = "formation.offsets",
                     when: str = "") -> None:
    """Offsets e^d_k must come from positions (e^d = E^T p), i.e. sum to zero around every
    cycle of the graph. Otherwise no formation meets them and every controller drives the
    agents apart. Positions are propagated along a spanning tree (p_i - p_j = e^d_k); an edge
    that closes a cycle and disagrees names that cycle."""
    d = len(offsets[0])
    tree = nx.Graph()
    position: dict[int, np.ndarray] = {}
    parent: dict[int, tuple[int, int]] = {}  # agent -> (previous agent, 0-based edge)
    adjacency: dict[int, list[tuple[int, int, float]]] = {}
    for k, (i, j) in enumerate(edges):
        adjacency.setdefault(i, []).append((j, k, -1.0))  # p_j = p_i - e^d_k
        adjacency.setdefault(j, []).append((i, k, 1.0))  # p_i = p_j + e^d_k
    root = edges[0][0]
    position[root] = np.zeros(d)
    queue, tree_edges = [root], set()
    while queue:
        a = queue.pop()
        for b, k, sign in adjacency[a]:
            if b not in position:
                position[b] = position[a] + sign * np.asarray(offsets[k])
                parent[b] = (a, k)
                tree_edges.add(k)
                tree.add_edge(a, b)
                queue.append(b)
    for k, (i, j) in enumerate(edges):
        if k in tree_edges:
            continue
        residual = position[i] - position[j] - np.asarray(offsets[k])
        scale = max(1.0, float(np.max(np.abs(np.asarray(offsets))) * len(edges)))
        if np.max(np.abs(residual)) > 1e-9 * scale:
            path = nx.shortest_path(tree, j, i)
            cycle = " -> ".join(map(str, [i, *path]))
            lead = "; agent 0 is the leader" if 0 in (i, j) or 0 in path else ""
            raise r.fail(key, f"the offsets do not close around the cycle {cycle}{when} "
                              f"(edge {k + 1} and the edges back{lead}): they miss by "
                              f"{[float(v) for v in residual]}; no formation has these "
                              "relative positions (give formation.positions, or offsets that "
                              "sum to zero around every cycle)")


def _performance(r: _Reader, table: dict, m: int, order: int = 2, duration: float = 1.0
                 ) -> tuple[tuple[EdgePerformance, ...], tuple[tuple[str, ...], ...]]:
    """Per-edge bounds: the defaults, then [[performance.edges]] overrides; each value is
    checked under the key it was written at (returned too, per edge). A formula ``beta``
    replaces beta0/beta_inf/decay (SPEC 1a): in one table one or the other; an override's
    choice replaces the inherited one."""
    r.table(table, "performance.", allowed_keys("performance", beta="beta" in table
                                                or "schedule" in table))
    _refuse_both(r, table, "performance.")
    keys = PERFORMANCE_KEYS + ("beta",)
    defaults = {k: (table[k], f"performance.{k}") for k in keys if k in table}
    if "schedule" in table:
        defaults["beta"] = (_schedule(r, table["schedule"], "performance.schedule", order),
                            "performance.schedule")
    _edge_performance(r, defaults, order, duration)  # valid even if every edge overrides
    per_edge = [dict(defaults) for _ in range(m)]
    overrides = table.get("edges", [])
    if not isinstance(overrides, list):
        raise r.fail("performance.edges", "must be an array of tables ([[performance.edges]])")
    overridden: set[int] = set()
    for idx, o in enumerate(overrides, start=1):
        key = f"performance.edges[{idx}]"
        if not isinstance(o, dict):
            raise r.fail(key, "must be a table with edge = k and keys to override")
        r.table(o, key + ".", allowed_keys("performance.edges"))
        _refuse_both(r, o, key + ".")
        k = o["edge"]
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= m:
            raise r.fail(key + ".edge", f"must name an existing edge 1..{m}, got {k!r}")
        if k in overridden:
            raise r.fail(key + ".edge", f"edge {k} is overridden twice; give one "
                                        "[[performance.edges]] table per edge")
        overridden.add(k)
        if "beta" in o or "schedule" in o:  # the override's formula replaces an exponential
            for kk in EXP_KEYS:
                per_edge[k - 1].pop(kk, None)
        elif any(kk in o for kk in EXP_KEYS):  # and its exponential an inherited formula
            per_edge[k - 1].pop("beta", None)
        per_edge[k - 1].update({kk: (v, f"{key}.{kk}") for kk, v in o.items()
                                if kk not in ("edge", "schedule")})
        if "schedule" in o:
            per_edge[k - 1]["beta"] = (_schedule(r, o["schedule"], f"{key}.schedule", order),
                                       f"{key}.schedule")
    return (tuple(_edge_performance(r, p, order, duration) for p in per_edge),
            tuple(tuple(p[k][1] if k in p else p["beta"][1] for k in PERFORMANCE_KEYS)
                  for p in per_edge))


def _refuse_both(r: _Reader, table: dict, prefix: str) -> None:
    """One table gives a formula beta or the exponential's parameters, not both."""
    given = [k for k in EXP_KEYS if k in table]
    if "beta" in table and given:
        raise r.fail(prefix + given[0], "a formula beta replaces beta0, beta_inf and decay; "
                                        "give one or the other in a table")
    if "schedule" in table and ("beta" in table or given):
        raise r.fail(prefix + "schedule", "a schedule replaces beta (and beta0, beta_inf, "
                                          f"decay); give one of them in a table, not "
                                          f"{'beta' if 'beta' in table else given[0]} too")


def _schedule(r: _Reader, raw: Any, key: str, order: int) -> str:
    """A piecewise funnel [[t_0, beta_0], [t_1, beta_1], ...] as a formula of t: beta_k held
    between the rows' smooth C^n joins (each value > 0; the formula's checks follow)."""
    if order > expressions.MAX_SMOOTHSTEP:
        raise r.fail(key, f"the joins must be C^n; smoothstep goes to "
                          f"C^{expressions.MAX_SMOOTHSTEP}, the order is n = {order}")
    points = _timed_rows(r, raw, key, 1, "beta")
    for i, (_, (beta,)) in enumerate(points, start=1):
        if not beta > 0:
            raise r.fail(f"{key}[{i}]", f"beta must be > 0, got {beta!r}")
    return _checked_text(r, _profile_text([(t, v[0]) for t, v in points], order), key,
                         "the smooth joins of the schedule")


def _edge_performance(r: _Reader, p: dict[str, tuple[Any, str]], order: int = 2,
                      duration: float = 1.0) -> EdgePerformance:
    """One edge's EdgePerformance from (value, key) pairs."""
    (fn, fn_key), value = p["function"], {k: v for k, (v, _) in p.items()}
    where = {k: key for k, (_, key) in p.items()}
    if not isinstance(fn, str) or fn not in FUNCTIONS:
        raise r.fail(fn_key, f"must be one of {', '.join(FUNCTIONS)}, got {fn!r}")
    iota = FUNCTIONS[fn].iota
    if "beta" in p:
        return _formula_performance(r, p, fn, iota, order, duration)
    for k in EXP_KEYS:
        if k not in p:
            raise r.fail(f"performance.{k}", "missing required key (or give a formula beta)")
    num = {k: r.real(value[k], where[k]) for k in PERFORMANCE_KEYS[1:]}
    for k in ("delta_lower", "delta_upper"):
        if not 0 < num[k] <= 1:
            raise r.fail(where[k], f"must satisfy 0 < {k} <= 1, got {num[k]}")
    if not 0 < num["beta0"] <= iota:
        raise r.fail(where["beta0"], f"must satisfy 0 < beta0 <= iota = {iota!r} for function "
                                     f"{fn!r}, got {num['beta0']}")
    if not 0 < num["beta_inf"] < num["beta0"]:
        raise r.fail(where["beta_inf"], f"must satisfy 0 < beta_inf < beta0 = {num['beta0']}, "
                                        f"got {num['beta_inf']}")
    if num["decay"] <= 0:
        raise r.fail(where["decay"], f"must be > 0, got {num['decay']}")
    return EdgePerformance(fn, num["delta_lower"], num["delta_upper"], num["beta0"],
                           num["beta_inf"], num["decay"])


def _formula_performance(r: _Reader, p: dict[str, tuple[Any, str]], fn: str, iota: float,
                         order: int, duration: float) -> EdgePerformance:
    """An edge whose beta(t) is a formula of t: beta(0) <= iota, beta > 0 and its
    derivatives up to order n finite over the time grid of [0, duration]."""
    text, key = p["beta"]
    if not isinstance(text, str):
        raise r.fail(key, f"must be a formula of t (a string), got {text!r}")
    entry = _time_entry(r, text, key)
    deltas = {}
    for k in ("delta_lower", "delta_upper"):
        deltas[k] = r.real(p[k][0], p[k][1])
        if not 0 < deltas[k] <= 1:
            raise r.fail(p[k][1], f"must satisfy 0 < {k} <= 1, got {deltas[k]}")
    _check_signal_rows(r, ((entry,),), key, "beta of edge", order, duration, indexed=False)
    times = _grid(duration)
    beta = reference.signal((entry,)).values(times)[:, 0]
    if not np.all(np.isfinite(beta)):  # a constant formula is not checked above
        raise r.fail(key, "is not a finite number")
    if not beta[0] <= iota:
        raise r.fail(key, f"beta(0) = {float(beta[0])!r} must be <= iota = {iota!r} for function "
                          f"{fn!r} (the bound at t = 0 is P(delta beta(0)))")
    high = int(np.argmax(beta))
    if not beta[high] <= iota:
        raise r.fail(key, f"beta(t) = {float(beta[high])!r} at t = {times[high]:.6g} s exceeds "
                          f"iota = {iota!r} for function {fn!r} (the bound P(delta beta(t)) "
                          "must stay defined over [0, duration])")
    low = int(np.argmin(beta))
    if not beta[low] > 0:
        raise r.fail(key, f"beta(t) = {float(beta[low])!r} at t = {times[low]:.6g} s; a "
                          "funnel must stay > 0 over [0, duration]")
    return EdgePerformance(fn, deltas["delta_lower"], deltas["delta_upper"], float(beta[0]),
                           float(beta[low]), 0.0, entry)


def _per_agent(r: _Reader, raw: Any, key: str, N: int, nu: int, size: str = "nu"
               ) -> tuple[tuple[float, ...], ...]:
    """One list of nu numbers for all agents, or N such lists (``size`` names the length in
    messages: nu, or d for per-axis values)."""
    if isinstance(raw, list) and raw and all(isinstance(row, list) for row in raw):
        return r.matrix(raw, key, N, nu, f"{N} agents, {size} = {nu} each")
    return (r.vector(raw, key, nu, f"{size} = {nu}, or {N} lists of {nu}"),) * N

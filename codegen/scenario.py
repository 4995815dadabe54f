"""The scenario file (SPEC section 1): TOML in, one frozen, validated Scenario out.

Every rule of SPEC sections 1 and 5 is checked here, once; errors name the file, the key
(or edge/axis) and what is allowed. After loading nothing re-checks.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ScenarioError
from .graph import GraphError, SensingGraph
from .performance import FUNCTIONS, NUMPY, EdgePerformance
from .regressors import REGRESSORS

NAME_PATTERN = re.compile(r"[a-z][a-z0-9_]*")
PERFORMANCE_KEYS = ("function", "delta_lower", "delta_upper", "beta0", "beta_inf", "decay")
SECTIONS = {
    "name": True, "description": False, "system": True, "graph": True, "formation": True,
    "performance": True, "control": True, "model": True, "initial": True, "simulation": True,
}


@dataclass(frozen=True)
class Violation:
    """An edge error outside its initial bound (1-based edge and axis)."""

    edge: int
    axis: int
    error: float
    lower: float
    upper: float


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

    @cached_property
    def graph(self) -> SensingGraph:
        return SensingGraph(self.agents, self.edges, self.directed)

    @property
    def nu(self) -> int:
        return REGRESSORS[self.regressor].nu(self.dim)

    @property
    def parameters(self) -> dict[str, float]:
        return dict(self.regressor_parameters)

    def initial_state(self) -> np.ndarray:
        """x(0) as an (N, n, d) array: positions, velocities, zero higher derivatives."""
        x = np.zeros((self.agents, self.order, self.dim))
        x[:, 0, :] = self.initial_positions
        x[:, 1, :] = self.initial_velocities
        return x

    def edge_errors(self, positions: np.ndarray) -> np.ndarray:
        """e~_k = x_{i,1} - x_{j,1} - e^d_k for positions (..., N, d); returns (..., m, d)."""
        tails = [i - 1 for i, _ in self.edges]
        heads = [j - 1 for _, j in self.edges]
        return positions[..., tails, :] - positions[..., heads, :] - np.asarray(self.offsets)

    def initial_violations(self) -> tuple[Violation, ...]:
        """Every edge and axis outside P(-delta_lower beta0) < e~_k(0) < P(delta_upper beta0)."""
        errors = self.edge_errors(np.asarray(self.initial_positions, dtype=float))
        found = []
        for k, perf in enumerate(self.performance):
            lower, upper = perf.bounds(0.0)
            for a in range(self.dim):
                e = float(errors[k, a])
                if not lower < e < upper:
                    found.append(Violation(k + 1, a + 1, e, float(lower), float(upper)))
        return tuple(found)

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
        if beta0 < min(p.P.iota for p in self.performance):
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
        return {k: c[k] for k in keep} | {"adaptation": c["adaptation"] if self.nu else []}

    def canonical(self) -> dict[str, Any]:
        """The scenario's content as plain data (for the manifest)."""
        return {
            "name": self.name, "description": self.description, "agents": self.agents,
            "order": self.order, "dim": self.dim,
            "directed": self.directed, "edges": [list(e) for e in self.edges],
            "offsets": [list(o) for o in self.offsets],
            "performance": [dict(zip(PERFORMANCE_KEYS, (p.function, p.delta_lower, p.delta_upper,
                                                        p.beta0, p.beta_inf, p.decay), strict=True))
                            for p in self.performance],
            "gains": list(self.gains), "adaptation": list(self.adaptation),
            "regressor": self.regressor, "regressor_parameters": dict(self.regressor_parameters),
            "theta": [list(t) for t in self.theta],
            "initial_positions": [list(p) for p in self.initial_positions],
            "initial_velocities": [list(v) for v in self.initial_velocities],
            "initial_theta_hat": [list(t) for t in self.initial_theta_hat],
            "duration": self.duration,
        }


class _Reader:
    """Type and range checks that raise ScenarioError with the file and a dotted key."""

    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, message: str) -> ScenarioError:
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
        value = data[key]
        if not isinstance(value, dict):
            raise self.fail(key, f"must be a table ([{key}]), got {type(value).__name__}")
        return value

    def integer(self, value: Any, key: str, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"must be an integer >= {minimum}, got {value!r}")
        if value < minimum:
            raise self.fail(key, f"must be >= {minimum}, got {value}")
        return value

    def real(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"must be a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:
            raise self.fail(key, "must be a finite number, got an integer too large for a "
                                 "float") from None
        if not math.isfinite(value):
            raise self.fail(key, f"must be a finite number, got {value}")
        return value

    def positive(self, value: Any, key: str) -> float:
        value = self.real(value, key)
        if value <= 0:
            raise self.fail(key, f"must be > 0, got {value}")
        return value

    def vector(self, value: Any, key: str, length: int, what: str) -> tuple[float, ...]:
        if not isinstance(value, list):
            raise self.fail(key, f"must be a list of {length} numbers ({what}), got {value!r}")
        if len(value) != length:
            raise self.fail(key, f"must have {length} entries ({what}), got {len(value)}")
        return tuple(self.real(v, f"{key}[{i}]") for i, v in enumerate(value))

    def matrix(self, value: Any, key: str, rows: int, cols: int, what: str
               ) -> tuple[tuple[float, ...], ...]:
        if not isinstance(value, list) or len(value) != rows:
            got = len(value) if isinstance(value, list) else repr(value)
            raise self.fail(key, f"must be a list of {rows} rows ({what}), got {got}")
        return tuple(self.vector(r, f"{key}[{i}]", cols, f"{cols} per row")
                     for i, r in enumerate(value))


def load(path: str | Path) -> Scenario:
    """Read and validate one scenario file; ScenarioError on any bad input."""
    path = Path(path)
    file = str(path)
    r = _Reader(file)
    try:
        raw_bytes = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(file, "file", f"cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(raw_bytes.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(file, "file", f"not valid TOML: {exc}") from None
    return parse(data, file, r)


def parse(data: dict[str, Any], file: str, r: _Reader | None = None) -> Scenario:
    """Validate an already parsed TOML document (see :func:`load`)."""
    r = r or _Reader(file)
    r.table(data, "", SECTIONS)

    name = data["name"]
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise r.fail("name", f"must match [a-z][a-z0-9_]*, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise r.fail("description", f"must be a string, got {description!r}")

    system = r.section(data, "system")
    r.table(system, "system.", {"agents": True, "order": True, "dim": True})
    N = r.integer(system["agents"], "system.agents", 2)
    n = r.integer(system["order"], "system.order", 2)
    d = r.integer(system["dim"], "system.dim", 1)

    graph_t = r.section(data, "graph")
    r.table(graph_t, "graph.", {"directed": True, "edges": True})
    directed = graph_t["directed"]
    if not isinstance(directed, bool):
        raise r.fail("graph.directed", f"must be true or false, got {directed!r}")
    edges = _edges(r, graph_t["edges"], N, directed)
    try:
        SensingGraph(N, edges, directed).kind  # noqa: B018  (classification raises)
    except GraphError as exc:
        raise r.fail("graph.edges", str(exc)) from None
    m = len(edges)

    formation = r.section(data, "formation")
    r.table(formation, "formation.", {"positions": False, "offsets": False})
    if ("positions" in formation) == ("offsets" in formation):
        raise r.fail("formation", "give exactly one of positions (N rows of d) or offsets "
                                  "(m rows of d)")
    if "positions" in formation:
        p = np.array(r.matrix(formation["positions"], "formation.positions", N, d,
                              f"{N} agents"))
        offsets = tuple(tuple(float(v) for v in p[i - 1] - p[j - 1]) for i, j in edges)
    else:
        offsets = r.matrix(formation["offsets"], "formation.offsets", m, d, f"{m} edges")

    performance = _performance(r, r.section(data, "performance"), m)

    control = r.section(data, "control")
    r.table(control, "control.", {"gains": True, "adaptation": True})
    gains_raw = control["gains"]
    if not isinstance(gains_raw, list) or len(gains_raw) != n:
        got = f"{len(gains_raw)} entries" if isinstance(gains_raw, list) else repr(gains_raw)
        raise r.fail("control.gains", f"must be a list of exactly n = {n} gains c_1..c_n > 0, "
                                      f"got {got}")
    gains = tuple(r.positive(g, f"control.gains[{i}]") for i, g in enumerate(gains_raw))

    model = r.section(data, "model")
    reg_name = model.get("regressor")
    if not isinstance(reg_name, str) or reg_name not in REGRESSORS:
        if "regressor" not in model:
            raise r.fail("model.regressor", "missing required key")
        raise r.fail("model.regressor", f"unknown regressor {reg_name!r}; known: "
                                        f"{', '.join(REGRESSORS)}")
    reg = REGRESSORS[reg_name]
    nu = reg.nu(d)
    r.table(model, "model.", {"regressor": True, "theta": nu > 0,
                              **{k: False for k in reg.parameters}})
    reg_params = tuple((k, r.positive(model.get(k, v), f"model.{k}"))
                       for k, v in reg.parameters.items())
    theta = _per_agent(r, model.get("theta", []), "model.theta", N, nu)

    adaptation_raw = control["adaptation"]
    if isinstance(adaptation_raw, list):
        adaptation = r.vector(adaptation_raw, "control.adaptation", nu, f"nu = {nu} entries")
        for i, g in enumerate(adaptation):
            if g <= 0:
                raise r.fail(f"control.adaptation[{i}]", f"must be > 0, got {g}")
    else:
        adaptation = (r.positive(adaptation_raw, "control.adaptation"),) * nu

    initial = r.section(data, "initial")
    r.table(initial, "initial.", {"positions": True, "velocities": False, "theta_hat": False})
    x0 = r.matrix(initial["positions"], "initial.positions", N, d, f"{N} agents")
    v0 = (r.matrix(initial["velocities"], "initial.velocities", N, d, f"{N} agents")
          if "velocities" in initial else ((0.0,) * d,) * N)
    theta_hat0 = _per_agent(r, initial.get("theta_hat", [0.0] * nu), "initial.theta_hat", N, nu)

    simulation = r.section(data, "simulation")
    r.table(simulation, "simulation.", {"duration": True})
    duration = r.positive(simulation["duration"], "simulation.duration")

    return Scenario(
        path=file, name=name, description=description, agents=N, order=n, dim=d,
        directed=directed, edges=edges, offsets=offsets, performance=performance, gains=gains,
        adaptation=adaptation, regressor=reg_name, regressor_parameters=reg_params, theta=theta,
        initial_positions=x0, initial_velocities=v0, initial_theta_hat=theta_hat0,
        duration=duration,
    )


def _edges(r: _Reader, raw: Any, N: int, directed: bool) -> tuple[tuple[int, int], ...]:
    if not isinstance(raw, list) or not raw:
        raise r.fail("graph.edges", "must be a non-empty list of [i, j] pairs")
    if len(raw) < N - 1:
        raise r.fail("graph.edges", f"{len(raw)} edges cannot connect {N} agents; Assumption 1 "
                                    f"needs at least N - 1 = {N - 1} edges")
    edges: list[tuple[int, int]] = []
    seen: dict[Any, int] = {}
    for k, e in enumerate(raw, start=1):
        key = f"graph.edges[{k - 1}] (edge {k})"
        if (not isinstance(e, list) or len(e) != 2
                or any(isinstance(v, bool) or not isinstance(v, int) for v in e)):
            raise r.fail(key, f"must be a pair [i, j] of agent numbers, got {e!r}")
        i, j = e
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


def _performance(r: _Reader, table: dict, m: int) -> tuple[EdgePerformance, ...]:
    """Per-edge bounds: the defaults, then [[performance.edges]] overrides; each value is
    checked under the key it was written at."""
    allowed = {k: True for k in PERFORMANCE_KEYS} | {"edges": False}
    r.table(table, "performance.", allowed)
    defaults = {k: (table[k], f"performance.{k}") for k in PERFORMANCE_KEYS}
    _edge_performance(r, defaults)  # the defaults must be valid even if every edge overrides
    per_edge = [dict(defaults) for _ in range(m)]
    overrides = table.get("edges", [])
    if not isinstance(overrides, list):
        raise r.fail("performance.edges", "must be an array of tables ([[performance.edges]])")
    overridden: set[int] = set()
    for idx, o in enumerate(overrides):
        key = f"performance.edges[{idx}]"
        if not isinstance(o, dict):
            raise r.fail(key, "must be a table with edge = k and keys to override")
        r.table(o, key + ".", {"edge": True} | {k: False for k in PERFORMANCE_KEYS})
        k = o["edge"]
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= m:
            raise r.fail(key + ".edge", f"must name an existing edge 1..{m}, got {k!r}")
        if k in overridden:
            raise r.fail(key + ".edge", f"edge {k} is overridden twice; give one "
                                        "[[performance.edges]] table per edge")
        overridden.add(k)
        per_edge[k - 1].update({kk: (v, f"{key}.{kk}") for kk, v in o.items() if kk != "edge"})
    return tuple(_edge_performance(r, p) for p in per_edge)


def _edge_performance(r: _Reader, p: dict[str, tuple[Any, str]]) -> EdgePerformance:
    """One edge's EdgePerformance from (value, key) pairs."""
    (fn, fn_key), value = p["function"], {k: v for k, (v, _) in p.items()}
    where = {k: key for k, (_, key) in p.items()}
    if not isinstance(fn, str) or fn not in FUNCTIONS:
        raise r.fail(fn_key, f"must be one of {', '.join(FUNCTIONS)}, got {fn!r}")
    iota = FUNCTIONS[fn].iota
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


def _per_agent(r: _Reader, raw: Any, key: str, N: int, nu: int) -> tuple[tuple[float, ...], ...]:
    """One list of nu numbers for all agents, or N such lists."""
    if isinstance(raw, list) and raw and all(isinstance(row, list) for row in raw):
        return r.matrix(raw, key, N, nu, f"{N} agents, nu = {nu} each")
    return (r.vector(raw, key, nu, f"nu = {nu}, or {N} lists of {nu}"),) * N

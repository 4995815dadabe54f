"""The campaign file (SPEC section 8): TOML in, one frozen, validated :class:`Campaign` out.

Checked once, with the scenario file's rules and error format (SPEC section 5: the file, the
dotted key, what is allowed): unknown and missing keys, types, ranges, the scenario path
(relative to the campaign file), ``runs >= 1``, the distributions, and every value of the
``[deployment]`` grid with section 1's rules (``codegen.scenario.deployment_from``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from codegen.scenario import (
    DEPLOYMENT_KEYS,
    MAX_NAME,
    NAME_PATTERN,
    Deployment,
    Scenario,
    _Reader,
    deployment_from,
    parse,
    read_toml,
)

AROUND = ("formation", "scenario")
DISTRIBUTIONS = ("uniform", "normal")
SECTIONS = {"name": True, "description": False, "scenario": True, "runs": True, "seed": False,
            "controller": False, "initial": False, "model": False, "deployment": False}
CONTROLLERS = ("edge", "consensus")  # the paper's controller, or the consensus-error baseline
GRID_KEYS = tuple(k for k in DEPLOYMENT_KEYS if k != "seed")  # rate, real, noise, delay, u_max
MAX_REDRAWS = 1000  # feasible_only: draws of one run's start before it counts as infeasible
MAX_ROWS = 10**6  # runs x grid points: every row is kept in memory and in runs.csv
MAX_SPREAD = 1e100  # spreads, shifts and theta bounds: draws of wider ranges overflow
MAX_SEED = 2**63 - 1  # a TOML integer (signed 64 bits)


@dataclass(frozen=True)
class PositionDraw:
    """``[initial.positions]``: around the formation (plus one common shift per run, uniform
    of half-width ``shift`` per axis) or the scenario's start; per agent and axis uniform of
    half-width ``scale`` or normal of std ``scale``; ``feasible_only`` redraws infeasible
    starts (at most :data:`MAX_REDRAWS` draws)."""

    around: str
    shift: float
    distribution: str
    scale: float
    feasible_only: bool


@dataclass(frozen=True)
class VelocityDraw:
    """``[initial.velocities]``: the scenario's velocities plus per agent and axis noise."""

    distribution: str
    scale: float


@dataclass(frozen=True)
class ThetaDraw:
    """``[model.theta]``: the true theta, uniform in [low, high] per agent and entry."""

    low: float
    high: float


@dataclass(frozen=True)
class Campaign:
    """One validated campaign: the scenario, what is drawn per run, and the grid points
    (``(None,)``: one continuous-time point)."""

    path: str
    name: str
    description: str
    scenario: Scenario
    formation: tuple[tuple[float, ...], ...]  # desired positions p_i (N rows of d)
    runs: int
    seed: int
    positions: PositionDraw | None
    velocities: VelocityDraw | None
    theta: ThetaDraw | None
    grid: tuple[Deployment | None, ...]
    controller: str = "edge"

    @property
    def sampled(self) -> bool:
        return self.grid[0] is not None

    @property
    def rows(self) -> int:
        return self.runs * len(self.grid)

    def with_runs(self, runs: int) -> Campaign:
        """The same campaign with another number of runs (``--runs``); runs keep their
        draws, since run k depends only on (seed, k)."""
        _check_rows(_Reader("command line"), "--runs", runs, len(self.grid))
        return dataclasses.replace(self, runs=runs)

    def canonical(self) -> dict[str, Any]:
        """Everything that decides the rows, as plain data (not the number of runs: a
        resumed campaign may extend or shorten it)."""
        return {
            "name": self.name, "scenario": self.scenario.canonical(), "seed": self.seed,
            "formation": [list(p) for p in self.formation],
            "positions": dataclasses.asdict(self.positions) if self.positions else None,
            "velocities": dataclasses.asdict(self.velocities) if self.velocities else None,
            "theta": dataclasses.asdict(self.theta) if self.theta else None,
            "grid": [p.as_dict() if p is not None else None for p in self.grid],
            **({"controller": self.controller} if self.controller != "edge" else {}),
        }

    @property
    def fingerprint(self) -> str:
        """SHA-256 of :meth:`canonical`: a resumed folder must hold this campaign."""
        text = json.dumps(self.canonical(), sort_keys=True, allow_nan=False)
        return hashlib.sha256(text.encode()).hexdigest()


def load(path: str | Path) -> Campaign:
    """Read and validate one campaign file; ScenarioError on any bad input (the scenario's
    own errors name the scenario file)."""
    return parse_campaign(read_toml(path, "campaign"), str(path))


def parse_campaign(data: dict[str, Any], file: str) -> Campaign:
    """Validate an already parsed campaign document (see :func:`load`)."""
    r = _Reader(file)
    r.table(data, "", SECTIONS)
    name = data["name"]
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise r.fail("name", f"must match [a-z][a-z0-9_]*, got {name!r}")
    if len(name) > MAX_NAME:
        raise r.fail("name", f"must be at most {MAX_NAME} characters (it names the results "
                             f"folder), got {len(name)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise r.fail("description", f"must be a string, got {description!r}")
    runs = r.integer(data["runs"], "runs", 1)
    seed = r.integer(data.get("seed", 0), "seed", 0, MAX_SEED)
    controller = data.get("controller", "edge")
    if controller not in CONTROLLERS:
        raise r.fail("controller", f"must be one of {', '.join(CONTROLLERS)}, got "
                                   f"{controller!r}")

    target = data["scenario"]
    if not isinstance(target, str) or not target:
        raise r.fail("scenario", f"must be the path of a scenario file (relative to this "
                                 f"file), got {target!r}")
    scenario_path = Path(file).parent / target
    if not scenario_path.is_file():
        why = "is not a regular file" if scenario_path.exists() else "does not exist"
        raise r.fail("scenario", f"{str(scenario_path)!r} {why} (the path is relative to "
                                 "the campaign file)")
    raw_scenario = read_toml(scenario_path)
    scn = parse(raw_scenario, str(scenario_path))
    formation = _formation(scn, raw_scenario)

    positions = velocities = theta = None
    if "initial" in data:
        initial = r.section(data, "initial")
        r.table(initial, "initial.", {"positions": False, "velocities": False})
        if "positions" in initial:
            positions = _positions(r, _table(r, initial, "positions", "initial."))
        if "velocities" in initial:
            table = _table(r, initial, "velocities", "initial.")
            r.table(table, "initial.velocities.", {"distribution": False, "scale": True})
            velocities = VelocityDraw(_distribution(r, table, "initial.velocities"),
                                      _nonnegative(r, table["scale"],
                                                   "initial.velocities.scale"))
    if "model" in data:
        model = r.section(data, "model")
        r.table(model, "model.", {"theta": False})
        if "theta" in model:
            table = _table(r, model, "theta", "model.")
            r.table(table, "model.theta.", {"low": True, "high": True})
            if not scn.nu:
                raise r.fail("model.theta", f"the scenario's regressor {scn.regressor!r} has "
                                            "no parameters theta to draw (nu = 0)")
            low = _bounded(r, table["low"], "model.theta.low")
            high = _bounded(r, table["high"], "model.theta.high")
            if high < low:
                raise r.fail("model.theta.high", f"must be >= low = {low}, got {high}")
            theta = ThetaDraw(low, high)

    grid: tuple[Deployment | None, ...] = (scn.deployment,)
    if "deployment" in data:
        grid = _grid(r, r.section(data, "deployment"), scn, runs)
    _check_rows(r, "runs", runs, len(grid))
    return Campaign(file, name, description, scn, formation, runs, seed, positions, velocities,
                    theta, grid, controller)


def _table(r: _Reader, parent: dict, name: str, prefix: str) -> dict:
    value = parent[name]
    if not isinstance(value, dict):
        raise r.fail(prefix + name, f"must be a table ([{prefix}{name}]), got "
                                    f"{type(value).__name__}")
    return value


def _check_rows(r: _Reader, key: str, runs: int, points: int) -> None:
    if runs * points > MAX_ROWS:
        raise r.fail(key, f"{runs} runs x {points} grid points = {runs * points} rows; at "
                          f"most {MAX_ROWS} (every row is kept in memory and in runs.csv)")


def _nonnegative(r: _Reader, value: Any, key: str) -> float:
    v = _bounded(r, value, key)
    if v < 0:
        raise r.fail(key, f"must be >= 0, got {v}")
    return v


def _bounded(r: _Reader, value: Any, key: str) -> float:
    """A finite number of magnitude <= MAX_SPREAD (wider ranges overflow the draws)."""
    v = r.real(value, key)
    if abs(v) > MAX_SPREAD:
        raise r.fail(key, f"must be within +-{MAX_SPREAD:g} (a draw of a wider range "
                          f"overflows), got {v!r}")
    return v


def _distribution(r: _Reader, table: dict, key: str) -> str:
    value = table.get("distribution", "uniform")
    if value not in DISTRIBUTIONS:
        raise r.fail(f"{key}.distribution", f"must be one of {', '.join(DISTRIBUTIONS)}, got "
                                            f"{value!r}")
    return value


def _positions(r: _Reader, table: dict) -> PositionDraw:
    key = "initial.positions"
    r.table(table, key + ".", {"around": False, "shift": False, "distribution": False,
                               "scale": True, "feasible_only": False})
    around = table.get("around", "scenario")
    if around not in AROUND:
        raise r.fail(f"{key}.around", f"must be one of {', '.join(AROUND)}, got {around!r}")
    feasible_only = table.get("feasible_only", False)
    if not isinstance(feasible_only, bool):
        raise r.fail(f"{key}.feasible_only", f"must be true or false, got {feasible_only!r}")
    return PositionDraw(around, _nonnegative(r, table.get("shift", 0.0), f"{key}.shift"),
                        _distribution(r, table, key),
                        _nonnegative(r, table["scale"], f"{key}.scale"), feasible_only)


def _values(r: _Reader, table: dict, name: str) -> list[tuple[Any, str]]:
    """The grid values of one key as (value, key) pairs: a scalar is a one-value list (a
    noise vector, a list of numbers, is one value)."""
    key = f"deployment.{name}"
    raw = table[name]
    vector = name == "noise" and isinstance(raw, list) and not any(
        isinstance(v, list) for v in raw)
    if not isinstance(raw, list) or vector:
        return [(raw, key)]
    if not raw:
        raise r.fail(key, "must be a value or a non-empty list of values (one grid point "
                          "each)")
    return [(v, f"{key}[{i}]") for i, v in enumerate(raw, start=1)]


def _grid(r: _Reader, table: dict, scn: Scenario, runs: int) -> tuple[Deployment, ...]:
    """Every combination of the listed values (in the order rate, real, noise, delay, u_max;
    the last key varies fastest), each validated with the scenario's deployment rules; keys
    not listed come from the scenario's own [deployment] table."""
    for k in table:
        if k == "seed":
            raise r.fail("deployment.seed", "is not a grid key: the noise seed of run k "
                                            "derives from the campaign's seed and k")
    r.table(table, "deployment.", {k: False for k in GRID_KEYS})
    base: dict[str, tuple[Any, str]] = {}
    if scn.deployment is not None:
        base = {k: (v, f"deployment.{k} (the scenario's)")
                for k, v in scn.deployment.as_dict().items() if v is not None and k != "seed"}
        base["noise"] = (list(scn.deployment.noise), "deployment.noise (the scenario's)")
    if "rate" not in table and "rate" not in base:
        raise r.fail("deployment.rate", "missing: the scenario has no [deployment] table to "
                                        "take the sample rate from; give rate (Hz, or a list)")
    listed = [k for k in GRID_KEYS if k in table]
    values = [_values(r, table, k) for k in listed]
    _check_rows(r, "runs", runs, math.prod(len(v) for v in values))
    points = []
    for combo in itertools.product(*values):
        raw = base | dict(zip(listed, combo, strict=True))
        points.append(deployment_from(r, raw, scn.order, scn.duration))
    return tuple(points)


def _formation(scn: Scenario, raw: dict[str, Any]) -> tuple[tuple[float, ...], ...]:
    """The desired positions p_i: the file's ``formation.positions``, else positions that
    meet its offsets (e^d_k = p_i - p_j) with the first edge's tail at the origin."""
    if scn.moving:  # formulas of t: where the agents should be at t = 0
        return tuple(tuple(float(v) for v in sig.values(0.0)) for sig in scn.desired_positions)
    given = raw.get("formation", {}).get("positions")
    if given is not None:
        return tuple(tuple(float(v) for v in row) for row in given)
    p: dict[int, tuple[float, ...]] = {scn.edges[0][0]: (0.0,) * scn.dim}
    while len(p) < scn.agents:
        for (i, j), e in zip(scn.edges, scn.offsets, strict=True):
            if i in p and j not in p:
                p[j] = tuple(a - b for a, b in zip(p[i], e, strict=True))
            elif j in p and i not in p:
                p[i] = tuple(a + b for a, b in zip(p[j], e, strict=True))
    return tuple(p[i] for i in range(1, scn.agents + 1))


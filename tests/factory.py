"""Size-parametric scenario generators: random admissible graphs, orders, dimensions and
performance settings, as plain TOML-shaped dicts (so tests can also write them to files)."""

from __future__ import annotations

import functools
import tomllib
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from bench.scenarios import ring_dict  # noqa: F401  (the directed ring, shared with bench)
from codegen.scenario import Scenario, load, parse

KINDS = ("tree", "cycle", "undirected")


def random_graph(rng: np.random.Generator, kind: str, agents: int
                 ) -> tuple[list[list[int]], bool]:
    """Edges [i, j] (1-based) of a random directed spanning tree, directed cycle or connected
    undirected graph on ``agents`` nodes, in random file order."""
    perm = [int(v) + 1 for v in rng.permutation(agents)]
    if kind == "tree":
        edges = [[perm[int(rng.integers(0, k))], perm[k]] for k in range(1, agents)]
        directed = True
    elif kind == "cycle":
        edges = [[perm[k], perm[(k + 1) % agents]] for k in range(agents)]
        directed = True
    elif kind == "undirected":
        edges = [[perm[int(rng.integers(0, k))], perm[k]] for k in range(1, agents)]
        present = {frozenset(e) for e in edges}
        for _ in range(int(rng.integers(0, agents))):
            i, j = (int(v) + 1 for v in rng.choice(agents, 2, replace=False))
            if frozenset((i, j)) not in present:
                present.add(frozenset((i, j)))
                edges.append([i, j])
        edges = [e if rng.random() < 0.5 else e[::-1] for e in edges]
        directed = False
    else:
        raise ValueError(kind)
    order = rng.permutation(len(edges))
    return [edges[int(k)] for k in order], directed


def scenario_dict(rng: np.random.Generator, *, agents: int = 4, order: int = 2, dim: int = 2,
                  kind: str = "undirected", function: str = "sqrt", regressor: str = "friction",
                  asymmetric: bool = True, spread: float = 0.5, duration: float = 5.0
                  ) -> dict[str, Any]:
    """A random feasible scenario: initial errors drawn inside the initial bounds."""
    edges, directed = random_graph(rng, kind, agents)
    iota = 1.0 if function == "sqrt" else float(np.pi / 2)
    if asymmetric:
        dl, du = (float(v) for v in rng.uniform(0.4, 1.0, 2))
        beta0 = float(rng.uniform(0.6, 0.95)) * iota
    else:
        dl = du = 1.0
        beta0 = iota
    positions = rng.normal(size=(agents, dim))
    # initial positions: the formation plus small offsets inside the initial funnel
    scale = 0.25 * min(dl, du) * beta0 / iota if asymmetric else 1.0
    x0 = positions + rng.uniform(-spread, spread, size=(agents, dim)) * scale
    raw: dict[str, Any] = {
        "name": "random_case",
        "system": {"agents": agents, "order": order, "dim": dim},
        "graph": {"directed": directed, "edges": edges},
        "formation": {"positions": positions.tolist()},
        "performance": {"function": function, "delta_lower": dl, "delta_upper": du,
                        "beta0": beta0, "beta_inf": 0.15 * beta0, "decay": 0.8},
        "control": {"gains": [float(v) for v in rng.uniform(1.0, 3.0, order)],
                    "adaptation": 1.0},
        "model": {"regressor": regressor},
        "initial": {"positions": x0.tolist(),
                    "velocities": rng.uniform(-0.1, 0.1, size=(agents, dim)).tolist()},
        "simulation": {"duration": duration},
    }
    if regressor == "friction":
        raw["model"]["theta"] = [0.25] * dim
    return raw


def make_scenario(rng: np.random.Generator, **kwargs: Any) -> Scenario:
    """A random scenario, validated; retries until the initial constraint holds."""
    for _ in range(100):
        scn = parse(scenario_dict(rng, **kwargs), "<random>")
        if not scn.initial_violations():
            return scn
    raise RuntimeError("could not draw a feasible random scenario")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def to_toml(raw: dict[str, Any]) -> str:
    """A minimal TOML writer for scenario dicts (tables, arrays of tables, scalars, lists)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in raw.items() if not isinstance(v, dict)]
    for section, table in raw.items():
        if not isinstance(table, dict):
            continue
        lines.append(f"\n[{section}]")
        subtables = {}
        for k, v in table.items():
            if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                subtables[k] = v
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, rows in subtables.items():
            for row in rows:
                lines.append(f"\n[[{section}.{k}]]")
                lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in row.items()]
    return "\n".join(lines) + "\n"


def write_scenario(raw: dict[str, Any], path: Path) -> Path:
    path.write_text(to_toml(raw))
    return path


SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"


@functools.cache
def _entry(key: str, case: tuple[tuple[str, Any], ...] | None,
           feasible: bool) -> tuple[dict[str, Any], Scenario]:
    if case is None:
        path = SCENARIO_DIR / f"{key}.toml"
        return tomllib.loads(path.read_text(encoding="utf-8")), load(path)
    spec = dict(case)
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    for _ in range(100 if feasible else 1):
        raw = scenario_dict(rng, **spec)
        raw["name"] = key
        if spec["regressor"] == "friction":  # a nonzero initial estimate
            raw["initial"]["theta_hat"] = rng.uniform(
                -0.3, 0.3, (spec["agents"], spec["dim"])).tolist()
        scn = parse(raw, f"<{key}>")
        if not feasible or not scn.initial_violations():
            return raw, scn
    raise RuntimeError(f"no feasible draw for {key}")


def entry(key: str, cases: dict[str, dict[str, Any]],
          feasible: bool = False) -> tuple[dict[str, Any], Scenario]:
    """(raw TOML-shaped dict, validated Scenario) of the shipped preset ``key``, or of the
    random case ``cases[key]`` (drawn from a seed of its name, a nonzero initial estimate
    with friction; with ``feasible`` redrawn until the start is inside the funnels), cached."""
    case = cases.get(key)
    return _entry(key, None if case is None else tuple(sorted(case.items())), feasible)


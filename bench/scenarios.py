"""Scenario dicts the benchmarks need, built here (same keys as scenarios/*.toml).

* :func:`pentagon_order` -- the paper's undirected pentagon (scenarios/paper_undirected_global:
  sqrt performance function, global behaviour, friction regressor) lifted to order n; agent 1
  has two neighbours (2 and 5), the 2-neighbour 2-D agent of table 1.
* :func:`ring` (:func:`ring_dict`, :func:`write_ring`: its file) -- a directed cycle of N
  agents on a regular polygon (unit side length), n = 2, d = 2, global performance, small
  seeded perturbation of the initial positions.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from codegen.scenario import Scenario, parse

PENTAGON = [[math.cos(2 * k * math.pi / 5), math.sin(2 * k * math.pi / 5)] for k in range(5)]
PAPER_INITIAL = [[1.6, -0.2], [1.2, -0.1], [1.75, 0.0], [1.4, 0.15], [1.5, -0.1]]
GLOBAL_SQRT = {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0, "beta0": 1.0,
               "beta_inf": 0.1, "decay": 1.0}


def gains(order: int) -> list[float]:
    """c_1 = 2, c_2 = 5 as in the paper; 5 for every further step."""
    return [2.0, 5.0] + [5.0] * (order - 2)


def pentagon_order(order: int) -> Scenario:
    raw: dict[str, Any] = {
        "name": f"bench_pentagon_n{order}",
        "description": "paper_undirected_global lifted to order n (benchmark)",
        "system": {"agents": 5, "order": order, "dim": 2},
        "graph": {"directed": False, "edges": [[2, 1], [3, 2], [4, 3], [5, 4], [1, 5]]},
        "formation": {"positions": PENTAGON},
        "performance": dict(GLOBAL_SQRT),
        "control": {"gains": gains(order), "adaptation": 1.0},
        "model": {"regressor": "friction", "k1": 10.0, "k2": 100.0, "theta": [0.25, 0.25]},
        "initial": {"positions": PAPER_INITIAL, "velocities": [[0.0, 0.0]] * 5},
        "simulation": {"duration": 10.0},
    }
    return parse(raw, f"<bench pentagon n={order}>")


#: the paper's friction (k1 = 10, k2 = 100) pushes along the motion at rest (slope
#: theta (k2 - k1) = 22.5 /s): with an estimate below theta the ring's slow formation modes are
#: unstable from about 16 agents on and the run ends on a 4.4 Hz limit cycle (docs/benchmarks.md,
#: issue21j); reversed, it opposes the motion at rest and the ring is certified at every N
REVERSED_FRICTION = {"k1": 100.0, "k2": 10.0}


def ring_dict(agents: int, duration: float = 5.0, seed: int = 1, perturbation: float = 0.1,
              *, k1: float = 10.0, k2: float = 100.0) -> dict[str, Any]:
    """The scenario file (TOML-shaped dict) of a directed cycle 2 -> 1, 3 -> 2, ..., 1 -> N
    (the paper's cycle pattern) of N agents: identical agents, one structure; the friction's
    k1, k2 (default the paper's; ``**REVERSED_FRICTION``: certified at every N)."""
    radius = 0.5 / math.sin(math.pi / agents)  # unit side length
    positions = [[radius * math.cos(2 * k * math.pi / agents),
                  radius * math.sin(2 * k * math.pi / agents)] for k in range(agents)]
    rng = np.random.default_rng(seed)
    x0 = (np.array(positions) + rng.uniform(-perturbation, perturbation, (agents, 2))).tolist()
    edges = [[k, k - 1] for k in range(2, agents + 1)] + [[1, agents]]
    return {
        "name": f"bench_ring_{agents}",
        "description": f"directed ring of {agents} agents (benchmark)",
        "system": {"agents": agents, "order": 2, "dim": 2},
        "graph": {"directed": True, "edges": edges},
        "formation": {"positions": positions},
        "performance": dict(GLOBAL_SQRT),
        "control": {"gains": [2.0, 5.0], "adaptation": 1.0},
        "model": {"regressor": "friction", "k1": k1, "k2": k2, "theta": [0.25, 0.25]},
        "initial": {"positions": x0, "velocities": [[0.0, 0.0]] * agents},
        "simulation": {"duration": duration},
    }


def ring(agents: int, duration: float = 5.0, seed: int = 1, perturbation: float = 0.1
         ) -> Scenario:
    """The validated scenario of :func:`ring_dict`."""
    raw = ring_dict(agents, duration, seed, perturbation)
    return parse(raw, f"<bench ring N={agents}>")


def write_ring(path: Path, agents: int, duration: float = 5.0, seed: int = 1,
               perturbation: float = 0.1) -> Path:
    """:func:`ring_dict` written as a scenario file (what a user runs with python -m sim)."""
    path.write_text(tomli_w.dumps(ring_dict(agents, duration, seed, perturbation)),
                    encoding="utf-8")
    return path

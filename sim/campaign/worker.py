"""What a Dask worker runs: a batch of runs on one compiled controller set.

A task carries the closed-loop library's sources (a few hundred kB at most), never a path
the worker must share: the worker compiles them once into its build cache (the client's
``build/`` on a local cluster, which the client has already filled; ``$EDGEFORM_BUILD`` or
a folder in the system's temporary directory on another machine), keyed by the SHA-256 of
the sources, and keeps the loaded library per process for every later batch.
"""

from __future__ import annotations

import math
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from codegen import export
from codegen.scenario import Scenario

from ..harness import Harness, compile_library, load_library, private_cache
from ..simulate import InfeasibleStart, Result, Settings, run
from .draw import draw, initial_normalized_margin, run_scenario
from .spec import Campaign

BUILD_ENV = "EDGEFORM_BUILD"  # a worker's own build cache (on a machine of its own)


@dataclass(frozen=True)
class Library:
    """One controller set's closed-loop library as sources: what a worker compiles."""

    key: str  # codegen.export.controller_key of the agent C
    options: export.ExportOptions
    folder: str  # options.folder(scenario): the cache's subfolder
    files: dict[str, bytes]  # every source by file name (sim.harness.library_sources)
    sources: tuple[str, ...]  # the C files, in link order


@dataclass(frozen=True)
class Batch:
    """One task: runs ``runs`` of ``campaign`` at grid point ``point``."""

    campaign: Campaign
    point: int
    runs: tuple[int, ...]
    library: Library
    build_root: str | None  # a build cache the worker shares with the client, or None
    settings: Settings = Settings()


# The loaded libraries of this process, by library folder: built once, used by every batch
# (a worker process lives for the whole campaign; ctypes cannot unload a library anyway).
_LOADED: dict[Path, Harness] = {}


def default_build_root() -> Path:
    """A worker's build cache when it shares none with the client."""
    env = os.environ.get(BUILD_ENV)
    return Path(env) if env else Path(tempfile.gettempdir()) / f"edgeform-build-{os.getuid()}"


def harness(lib: Library, scn: Scenario, build_root: str | None) -> Harness:
    """The loaded closed-loop library of ``lib`` (compiled here if this cache lacks it), from
    a private cache only, checked against the SHA-256 recorded when it was built
    (:func:`sim.harness.load_library`)."""
    flag = "build_root" if build_root is not None else (
        f"${BUILD_ENV}" if os.environ.get(BUILD_ENV) else "the worker's build cache")
    root = private_cache(Path(build_root) if build_root is not None else default_build_root(),
                         flag)
    if any(Path(name).name != name or name.startswith(".") for name in lib.files):
        raise ValueError("a library source must be a plain file name")  # stays in the cache
    path = compile_library(lib.files, list(lib.sources), root / lib.folder)
    if path not in _LOADED:
        _LOADED[path] = Harness(scn, lib.options, lib.key, load_library(path, flag), path,
                                path.parent, f"campaign library {path.parent}")
    return _LOADED[path]


def run_batch(batch: Batch) -> list[dict[str, Any]]:
    """Every run of the batch, as runs.csv rows (see :func:`row`); numpy's warnings about a
    user's extreme numbers (overflow in a draw of scale 1e300) stay in the rows' outcomes,
    not on the worker's stderr."""
    c = batch.campaign
    h = harness(batch.library, c.scenario, batch.build_root)
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        return [row(c, batch.point, k, h, batch.settings) for k in batch.runs]


def row(c: Campaign, point: int, k: int, h: Harness, settings: Settings) -> dict[str, Any]:
    """Run k at grid point ``point``: its draws, then the verified run's outcome, checks and
    margins. An infeasible start is never simulated: its outcome is ``infeasible``."""
    d = draw(c, k)
    scn = run_scenario(d, c.grid[point])
    out: dict[str, Any] = {"grid": point, "run": k, "seed": c.seed, "attempts": d.attempts,
                           "drawn_feasible": d.feasible}
    for name, values in (("x0", d.positions), ("v0", d.velocities), ("theta", d.theta)):
        if values is not None:
            out |= {f"{name}_{i}_{a}": v for i, r in enumerate(values, 1)
                    for a, v in enumerate(r, 1)}
    if scn.deployment is not None:
        dep = scn.deployment
        out |= {"rate": dep.rate, "real": dep.real, "delay": dep.delay, "u_max": dep.u_max,
                "noise_seed": dep.seed}
        out |= {f"noise_{q}": s for q, s in enumerate(dep.noise, 1)}
    out["initial_normalized_margin"] = initial_normalized_margin(scn)
    if not d.feasible:
        return out | {"outcome": "infeasible", "passed": False}
    try:
        return out | outcome(run(scn, settings, harness=h, record=False, lean=True))
    except InfeasibleStart:  # the baseline: inside every edge funnel, not its own
        return out | {"outcome": "infeasible", "passed": False}


def outcome(result: Result) -> dict[str, Any]:
    """The columns of one verified run (SPEC section 4's names)."""
    s = result.summary
    out: dict[str, Any] = {"outcome": s["outcome"], "passed": bool(s["passed"])}
    out |= {f"check_{c.name}": c.passed for c in result.checks}
    for key in ("min_margin", "min_normalized_margin"):
        out[key] = s[key]
        out |= {f"{key}_{w}": v for w, v in s[f"{key}_at"].items()}
    first = s["first_violation"] or {}
    out |= {f"first_violation_{w}": first.get(w) for w in ("t", "edge", "axis")}
    out |= {k: s[k] for k in ("max_abs_u", "final_max_abs_error", "saturated_fraction",
                              "integration_status", "steps", "rhs_evals")}
    # did the run leave an edge funnel? (the baseline goes on past one: how many pairs)
    left = s.get("edge_funnel_violations")
    out["edge_funnels_left"] = (len(left) if left is not None
                                else int(s["first_violation"] is not None))
    out["wall_time_s"] = s["wall_time_s"]
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}

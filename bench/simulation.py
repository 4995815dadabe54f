"""Table 2: closed-loop integration with the C harness vs a Python baseline, and rings.

Harness: ``sim.harness.build`` (agents + plant + DOPRI5 in one .so, built with a fresh build
folder and an empty generated root, so its time is codegen + compile) and
``sim.simulate.run(scn, Settings(), harness=h)``; the wall time is ``Result.wall_time_s``
(the integration only, no verification), median of several runs.

Python baseline: the SAME generated agent C of the harness (its ``source_dir``), compiled into a
shared library and loaded per agent with ``casadi.external``; the right-hand side is assembled
in a Python loop over agents (gather neighbour states, call agent_<i>, plant
phi_i^T theta_i through ``sim.harness.plant_function`` mapped over the agents, min of the
margins) and integrated by :mod:`bench.pydopri5`, the Python port of the C stepping, with the
same rtol = 1e-8, atol = 1e-10.

Rings (:func:`bench.scenarios.ring`): integration with ``sim.integrate.integrate`` called as
``sim.simulate.run`` calls it (``run``'s dense verification would hold N * 6 values per dense
sample in memory at N = 500), plus a bounds check on the accepted nodes.
"""

from __future__ import annotations

import ctypes
import glob
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from codegen import export
from codegen.scenario import Scenario, load
from sim.harness import Harness, build, plant_function
from sim.integrate import Status, integrate
from sim.simulate import Settings
from sim.simulate import run as sim_run

from . import pydopri5
from .common import CC, ROOT, compile_c, median, progress
from .scenarios import ring


@dataclass
class PaperRow:
    scenario: str
    status: str = "ok"
    agents: int = 0
    order: int = 0
    build_s: float | None = None  # sim.harness.build, fresh (codegen + compile)
    codegen_s: float | None = None  # export.generate alone (in memory), for the split
    harness_ms: float | None = None  # median wall of the integration
    harness_runs: tuple = ()
    harness_rhs: int | None = None
    harness_steps: int | None = None
    passed: bool | None = None
    python_ms: float | None = None
    python_runs: tuple = ()
    python_rhs: int | None = None
    python_steps: int | None = None
    python_status: str | None = None
    max_state_diff: float | None = None  # |y_python(tf) - y_harness(tf)|_inf

    @property
    def speedup(self) -> float | None:
        if self.python_ms is None or not self.harness_ms:
            return None
        return self.python_ms / self.harness_ms


@dataclass
class RingRow:
    agents: int
    status: str = "ok"
    build_s: float | None = None
    codegen_s: float | None = None
    wall_ms: float | None = None
    wall_runs: tuple = ()
    rhs: int | None = None
    steps: int | None = None
    rejected: int | None = None
    min_node_margin: float | None = None
    final_error: float | None = None
    integration: str | None = None
    python_ms: float | None = None
    python_rhs: int | None = None


class PythonBaseline:
    """The closed loop's rhs in Python around the compiled agents (casadi.external)."""

    def __init__(self, harness: Harness, folder: Path) -> None:
        scn = harness.scenario
        self.scn = scn
        import json
        manifest = json.loads((harness.source_dir / "manifest.json").read_text())
        folder.mkdir(parents=True, exist_ok=True)
        lib = folder / f"lib{scn.name}_agents.so"
        sources = [harness.source_dir / a["source"] for a in manifest["agents"]]
        compile_c(sources, lib, flags=["-std=c99", "-O2", "-fPIC", "-shared"], link=True)
        self.lib = lib
        self.agents = [ca.external(a["function"], str(lib)) for a in manifest["agents"]]
        self.neighbours = [np.asarray(a["neighbours"], dtype=int) - 1 for a in manifest["agents"]]
        self.plant = plant_function(scn).map(scn.agents)
        self.theta = np.asarray(scn.theta, dtype=float).T  # nu x N
        self.nx = scn.order * scn.dim

    def rhs(self, t: float, y: np.ndarray) -> tuple[np.ndarray, float]:
        scn, nx = self.scn, self.nx
        N, d, nu = scn.agents, scn.dim, scn.nu
        x = y[: N * nx].reshape(N, nx)
        th = y[N * nx:].reshape(N, nu)
        u = np.empty((N, d))
        thd = np.empty((N, nu))
        margin = np.inf
        for i, f in enumerate(self.agents):
            ui, thdi, mi = f(t, x[i], x[self.neighbours[i]].ravel(), th[i])
            u[i] = ui.full().ravel()
            thd[i] = thdi.full().ravel()
            m = float(mi)
            if m < margin or m != m:
                margin = m
        w = self.plant(x.T, self.theta).full().T  # N x d
        dx = np.empty((N, nx))
        dx[:, : nx - d] = x[:, d:]
        dx[:, nx - d:] = u + w
        return np.concatenate([dx.ravel(), thd.ravel()]), margin


def _fresh_build(scn: Scenario, root: Path) -> tuple[Harness, float, float]:
    """sim.harness.build with an empty generated root and a new build folder."""
    folder = root / scn.name
    if folder.exists():
        shutil.rmtree(folder)
    (folder / "generated_empty").mkdir(parents=True)
    start = time.perf_counter()
    export.generate(scn)
    codegen = time.perf_counter() - start
    start = time.perf_counter()
    h = build(scn, generated_root=folder / "generated_empty", build_root=folder / "build")
    total = time.perf_counter() - start
    return h, total, codegen


def paper_scenarios() -> list[Path]:
    return sorted(Path(p) for p in glob.glob(str(ROOT / "scenarios" / "paper_*.toml")))


def run_paper(out: Path, runs: int, python_runs: int, python_cap_s: float,
              files: list[Path] | None = None) -> list[PaperRow]:
    rows = []
    settings = Settings()
    for path in files or paper_scenarios():
        scn = load(path)
        row = PaperRow(scn.name, agents=scn.agents, order=scn.order)
        rows.append(row)
        if scn.initial_violations():
            row.status = "infeasible initial state (skipped, as python -m sim refuses it)"
            progress(f"table 2: {scn.name}: {row.status}")
            continue
        try:
            h, row.build_s, row.codegen_s = _fresh_build(scn, out / "sim")
            walls = []
            for _ in range(runs):
                res = sim_run(scn, settings, harness=h)
                walls.append(res.wall_time_s * 1e3)
            row.harness_runs = tuple(walls)
            row.harness_ms = median(walls)
            row.harness_rhs = res.summary["rhs_evals"]
            row.harness_steps = res.summary["steps"]
            row.passed = res.passed
            y_harness = res.trajectory.y[-1]
            progress(f"table 2: {scn.name}: build {row.build_s:.2f} s, harness "
                     f"{row.harness_ms:.1f} ms (median of {runs}), {row.harness_rhs} rhs, "
                     f"checks {'passed' if res.passed else 'FAILED'}")
            base = PythonBaseline(h, out / "sim" / scn.name / "python")
            pwalls = []
            for k in range(python_runs):
                start = time.perf_counter()
                try:
                    ts, ys, st = pydopri5.integrate(base.rhs, h.initial_state(), 0.0,
                                                    scn.duration, settings.rtol, settings.atol,
                                                    max_steps=settings.max_steps,
                                                    cap_s=python_cap_s)
                except pydopri5.Capped as exc:
                    row.python_status = f"cap ({python_cap_s:g} s hit at {exc})"
                    progress(f"table 2: {scn.name}: Python baseline CAP HIT: {exc}")
                    break
                pwalls.append((time.perf_counter() - start) * 1e3)
                row.python_status = st.status
                row.python_rhs, row.python_steps = st.n_rhs, st.n_accepted
                row.max_state_diff = float(np.max(np.abs(ys[-1] - y_harness)))
                if k == 0 and pwalls[0] > 0.4 * python_cap_s * 1e3:
                    break  # one long run is enough
            if pwalls:
                row.python_runs = tuple(pwalls)
                row.python_ms = median(pwalls)
                progress(f"table 2: {scn.name}: Python baseline {row.python_ms:.0f} ms "
                         f"(median of {len(pwalls)}), {row.python_rhs} rhs, speedup "
                         f"{row.speedup:.0f}x, |y_py - y_C|(tf) = {row.max_state_diff:.1e}")
        except Exception as exc:  # noqa: BLE001
            row.status = f"error: {type(exc).__name__}: {exc}"[:300]
            progress(f"table 2: {scn.name}: {row.status}")
    return rows


def _integrate(h: Harness, scn: Scenario, settings: Settings):
    """What sim.simulate.run does for the integration (same arguments), timed."""
    enforce = ctypes.c_int(1)
    start = time.perf_counter()
    traj = integrate(h.library, "edgeform_rhs", ctypes.cast(ctypes.pointer(enforce),
                                                            ctypes.c_void_p),
                     h.initial_state(), 0.0, scn.duration, settings.rtol, settings.atol,
                     max_steps=settings.max_steps, cap=4096,
                     max_cap=max(4096, settings.memory_budget // (8 * 7 * h.ny)))
    return traj, time.perf_counter() - start


def run_rings(out: Path, sizes: list[int], runs: int, build_cap_s: float, duration: float,
              python_max_agents: int, python_cap_s: float) -> list[RingRow]:
    rows = []
    settings = Settings()
    capped = False
    for N in sizes:
        row = RingRow(N)
        rows.append(row)
        if capped:
            row.status = "cap"
            progress(f"table 2: ring N={N}: cap (a smaller N exceeded the build cap)")
            continue
        try:
            scn = ring(N, duration=duration)
            h, row.build_s, row.codegen_s = _fresh_build(scn, out / "sim")
            if row.build_s > build_cap_s:
                capped = True
                progress(f"table 2: ring N={N}: CAP HIT -- codegen + compile {row.build_s:.1f} s"
                         f" > {build_cap_s:g} s; larger N not attempted")
            walls = []
            for _ in range(runs):
                traj, wall = _integrate(h, scn, settings)
                walls.append(wall * 1e3)
                if wall > 5.0:
                    break
            st = traj.stats
            row.wall_runs, row.wall_ms = tuple(walls), median(walls)
            row.rhs, row.steps, row.rejected = st.n_rhs, st.n_accepted, st.n_rejected
            row.integration = st.status.name.lower()
            errors = scn.edge_errors(h.positions(traj.y))  # (T, m, d) on the nodes
            gap = np.inf
            for k, perf in enumerate(scn.performance):
                lo, hi = perf.bounds(traj.t)
                e = errors[:, k, :]
                with np.errstate(invalid="ignore"):
                    gap = min(gap, float(np.min(np.minimum(e - lo[:, None], hi[:, None] - e))))
            row.min_node_margin = gap
            row.final_error = float(np.max(np.abs(errors[-1])))
            if st.status != Status.OK:
                row.status = f"integration {row.integration} at t = {st.t_end:.3g} s"
            progress(f"table 2: ring N={N}: build {row.build_s:.1f} s (codegen "
                     f"{row.codegen_s:.1f} s), integration {row.wall_ms:.1f} ms (median of "
                     f"{len(walls)}), {row.rhs} rhs, {row.steps} steps, {row.integration}")
            if N <= python_max_agents:
                base = PythonBaseline(h, out / "sim" / scn.name / "python")
                start = time.perf_counter()
                try:
                    _, _, pst = pydopri5.integrate(base.rhs, h.initial_state(), 0.0, scn.duration,
                                                   settings.rtol, settings.atol,
                                                   max_steps=settings.max_steps,
                                                   cap_s=python_cap_s)
                    row.python_ms = (time.perf_counter() - start) * 1e3
                    row.python_rhs = pst.n_rhs
                    progress(f"table 2: ring N={N}: Python baseline {row.python_ms:.0f} ms, "
                             f"{row.python_rhs} rhs")
                except pydopri5.Capped as exc:
                    progress(f"table 2: ring N={N}: Python baseline CAP HIT ({python_cap_s:g} s):"
                             f" {exc}")
        except Exception as exc:  # noqa: BLE001
            row.status = f"error: {type(exc).__name__}: {exc}"[:300]
            progress(f"table 2: ring N={N}: {row.status}")
    return rows


def as_dict(paper: list[PaperRow], rings: list[RingRow]) -> dict:
    return {"paper": [asdict(r) | {"speedup": r.speedup} for r in paper],
            "rings": [asdict(r) for r in rings], "cc": CC}

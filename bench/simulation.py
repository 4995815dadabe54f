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
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from codegen import export
from codegen.scenario import Scenario, load
from sim.harness import Harness, build, c_sources, plant_function
from sim.integrate import Status
from sim.simulate import Settings, integrate_scenario
from sim.simulate import run as sim_run

from . import pydopri5
from .common import CC, ROOT, compile_c, median, progress
from .scenarios import ring


@dataclass
class PyRun:
    """One Python-side integration: wall (median of runs), counters, agreement with the C."""

    label: str
    status: str = "ok"  # ok | cap | error
    ms: float | None = None
    runs: tuple = ()
    rhs: int | None = None
    steps: int | None = None
    rejected: int | None = None
    projected_ms: float | None = None  # capped: elapsed scaled to the harness's rhs count
    max_state_diff: float | None = None  # |y(tf) - y_harness(tf)|_inf


@dataclass
class PaperRow:
    scenario: str
    status: str = "ok"
    agents: int = 0
    order: int = 0
    build_s: float | None = None  # sim.harness.build, fresh (codegen + compile)
    codegen_s: float | None = None  # export.generate alone (in memory), for the split
    harness_ms: float | None = None  # median wall of the integration (Result.wall_time_s)
    harness_runs: tuple = ()
    harness_rhs: int | None = None
    harness_steps: int | None = None
    harness_rejected: int | None = None
    passed: bool | None = None
    python: dict = field(default_factory=dict)  # label -> PyRun

    def speedup(self, label: str) -> float | None:
        r = self.python.get(label)
        if r is None or not self.harness_ms:
            return None
        ms = r.ms if r.ms is not None else r.projected_ms
        return None if ms is None else ms / self.harness_ms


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
    python: PyRun | None = None  # buffer baseline (small N only)


class PythonBaseline:
    """The closed loop's rhs in Python around the compiled agents (casadi.external).

    ``mode="call"``: ``f_i(t, x_i, x_nbr, theta_hat_i)`` and ``.full()`` of the results -- the
    straightforward way. ``mode="buffer"``: the same externals evaluated through
    ``Function.buffer()`` on preallocated numpy arrays (about 0.5 us per call instead of
    about 60 us of argument conversion): the best a Python loop over agents can do with them.
    """

    def __init__(self, harness: Harness, folder: Path, mode: str = "call") -> None:
        import json
        scn = harness.scenario
        self.scn, self.mode = scn, mode
        manifest = json.loads((harness.source_dir / "manifest.json").read_text())
        folder.mkdir(parents=True, exist_ok=True)
        lib = folder / f"lib{scn.name}_agents.so"
        if not lib.exists():
            sources = [harness.source_dir / f for f in c_sources(manifest)]
            compile_c(sources, lib, flags=["-std=c99", "-O2", "-fPIC", "-shared"], link=True)
        self.lib = lib
        self.agents = [ca.external(a["function"], str(lib)) for a in manifest["agents"]]
        self.neighbours = [np.asarray(a["neighbours"], dtype=int) - 1 for a in manifest["agents"]]
        self.plant = plant_function(scn).map(scn.agents)
        self.theta = np.ascontiguousarray(np.asarray(scn.theta, dtype=float))  # N x nu
        self.nx = scn.order * scn.dim
        N, d, nu, nx = scn.agents, scn.dim, scn.nu, self.nx
        if mode == "buffer":
            self._t = np.zeros(1)
            self._u = np.zeros((N, d))
            self._thd = np.zeros((N, max(nu, 1)))
            self._m = np.zeros(N)
            self._X = np.zeros((N, nx))
            self._TH = np.zeros((N, max(nu, 1)))
            self._W = np.zeros((N, d))
            self._calls = []
            self._keep = []
            for i, f in enumerate(self.agents):
                buf, ev = f.buffer()
                xn = np.zeros((len(self.neighbours[i]), nx))
                u, thd, m = np.zeros(d), np.zeros(max(nu, 1)), np.zeros(1)
                x, th = np.zeros(nx), np.zeros(max(nu, 1))
                for k, a in enumerate((self._t, x, xn, th)):
                    buf.set_arg(k, memoryview(a))
                for k, a in enumerate((u, thd, m)):
                    buf.set_res(k, memoryview(a))
                self._calls.append((ev, x, xn, th, u, thd, m))
                self._keep.append(buf)
            pbuf, self._plant_ev = self.plant.buffer()
            # column-major (nx x N) / (nu x N) / (d x N) = row-major (N x nx) / ... in memory
            pbuf.set_arg(0, memoryview(self._X))
            pbuf.set_arg(1, memoryview(self.theta))
            pbuf.set_res(0, memoryview(self._W))
            self._keep.append(pbuf)

    def rhs(self, t: float, y: np.ndarray) -> tuple[np.ndarray, float]:
        return self._rhs_buffer(t, y) if self.mode == "buffer" else self._rhs_call(t, y)

    def _rhs_call(self, t: float, y: np.ndarray) -> tuple[np.ndarray, float]:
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
        w = self.plant(x.T, self.theta.T).full().T  # N x d
        dx = np.empty((N, nx))
        dx[:, : nx - d] = x[:, d:]
        dx[:, nx - d:] = u + w
        return np.concatenate([dx.ravel(), thd.ravel()]), margin

    def _rhs_buffer(self, t: float, y: np.ndarray) -> tuple[np.ndarray, float]:
        scn, nx = self.scn, self.nx
        N, d, nu = scn.agents, scn.dim, scn.nu
        X = self._X
        X[:] = y[: N * nx].reshape(N, nx)
        th = y[N * nx:].reshape(N, nu)
        self._t[0] = t
        u, thd, ms = self._u, self._thd, self._m
        for i, (ev, x, xn, thi, ui, thdi, mi) in enumerate(self._calls):
            x[:] = X[i]
            np.take(X, self.neighbours[i], axis=0, out=xn)
            thi[:nu] = th[i]
            ev()
            u[i] = ui
            thd[i] = thdi
            ms[i] = mi[0]
        margin = float(np.nan if np.isnan(ms).any() else ms.min())
        self._plant_ev()
        dx = np.empty((N, nx))
        dx[:, : nx - d] = X[:, d:]
        dx[:, nx - d:] = u + self._W
        return np.concatenate([dx.ravel(), thd[:, :nu].ravel()]), margin


class HarnessRhs:
    """The harness's own compiled rhs (``edgeform_rhs``) called through ctypes: drives the
    Python DOPRI5 port to check that it steps exactly like the C integrator."""

    def __init__(self, harness: Harness) -> None:
        from sim.simulate import _Context

        self.fn = harness.library.edgeform_rhs
        self.dbl = ctypes.POINTER(ctypes.c_double)
        self.fn.restype = ctypes.c_int
        self.fn.argtypes = [ctypes.c_void_p, ctypes.c_double, self.dbl, self.dbl, self.dbl]
        self.margin = ctypes.c_double(0.0)
        self.theta = harness.theta()
        self.ctx = _Context(ctypes.c_void_p(self.theta.ctypes.data), 1, None)

    def rhs(self, t: float, y: np.ndarray) -> tuple[np.ndarray, float]:
        y = np.ascontiguousarray(y)
        k = np.empty_like(y)
        if self.fn(ctypes.byref(self.ctx), t, y.ctypes.data_as(self.dbl),
                   k.ctypes.data_as(self.dbl), ctypes.byref(self.margin)):
            raise RuntimeError("edgeform_rhs failed")
        return k, self.margin.value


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


PYTHON_VARIANTS = {
    "port": "Python DOPRI5 port + the harness's C rhs (ctypes): the stepping check",
    "buffer": "Python rhs loop, casadi.external via Function.buffer()",
    "call": "Python rhs loop, casadi.external plain call f(t, x, x_nbr, theta_hat)",
}


def _python_run(label: str, rhs, h: Harness, scn: Scenario, settings: Settings, runs: int,
                cap_s: float, y_ref: np.ndarray, rhs_ref: int) -> PyRun:
    r = PyRun(label)
    walls = []
    for _ in range(runs):
        start = time.perf_counter()
        try:
            _, ys, st = pydopri5.integrate(rhs, h.initial_state(), 0.0, scn.duration,
                                           settings.rtol, settings.atol,
                                           max_steps=settings.max_steps, cap_s=cap_s)
        except pydopri5.Capped as exc:
            r.status = "cap"
            r.rhs = exc.n_rhs
            r.projected_ms = exc.seconds * 1e3 * rhs_ref / max(exc.n_rhs, 1)
            progress(f"table 2: {scn.name}: {label}: CAP HIT ({cap_s:g} s) at {exc}; "
                     f"projected {r.projected_ms / 1e3:.0f} s for {rhs_ref} rhs")
            return r
        walls.append((time.perf_counter() - start) * 1e3)
        r.status = st.status
        r.rhs, r.steps, r.rejected = st.n_rhs, st.n_accepted, st.n_rejected
        r.max_state_diff = float(np.max(np.abs(ys[-1] - y_ref)))
        if sum(walls) > 0.25 * cap_s * 1e3:
            break  # enough repetitions for a long run
    r.runs, r.ms = tuple(walls), median(walls)
    return r


def run_paper(out: Path, runs: int, python_runs: int, python_cap_s: float,
              files: list[Path] | None = None,
              variants: tuple[str, ...] = ("port", "buffer", "call")) -> list[PaperRow]:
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
            row.harness_rejected = res.summary["rejected_steps"]
            row.passed = res.passed
            y_ref = res.states[-1]  # the end point (the recorded series keeps it)
            progress(f"table 2: {scn.name}: build {row.build_s:.2f} s, harness "
                     f"{row.harness_ms:.1f} ms (median of {runs}), {row.harness_rhs} rhs, "
                     f"checks {'passed' if res.passed else 'FAILED'}")
            for label in variants:
                if label == "port":
                    rhs = HarnessRhs(h).rhs
                else:
                    rhs = PythonBaseline(h, out / "sim" / scn.name / "python", label).rhs
                pr = _python_run(label, rhs, h, scn, settings, python_runs, python_cap_s, y_ref,
                                 row.harness_rhs)
                row.python[label] = pr
                if pr.ms is not None:
                    progress(f"table 2: {scn.name}: {label}: {pr.ms:.0f} ms (median of "
                             f"{len(pr.runs)}), {pr.rhs} rhs, {row.speedup(label):.1f}x the "
                             f"harness time, |y - y_C|(tf) = {pr.max_state_diff:.1e}")
        except Exception as exc:  # noqa: BLE001
            row.status = f"error: {type(exc).__name__}: {exc}"[:300]
            progress(f"table 2: {scn.name}: {row.status}")
    return rows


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
                traj, wall = integrate_scenario(h, settings)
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
                base = PythonBaseline(h, out / "sim" / scn.name / "python", "buffer")
                pr = _python_run("buffer", base.rhs, h, scn, settings, 1, python_cap_s,
                                 traj.y[-1], row.rhs)
                row.python = pr
                if pr.ms is not None:
                    progress(f"table 2: ring N={N}: Python baseline (buffer) {pr.ms:.0f} ms, "
                             f"{pr.rhs} rhs, {pr.ms / row.wall_ms:.1f}x the harness time")
        except Exception as exc:  # noqa: BLE001
            row.status = f"error: {type(exc).__name__}: {exc}"[:300]
            progress(f"table 2: ring N={N}: {row.status}")
    return rows


def as_dict(paper: list[PaperRow], rings: list[RingRow]) -> dict:
    return {"paper": [asdict(r) | {"speedup": {k: r.speedup(k) for k in r.python}}
                      for r in paper],
            "rings": [asdict(r) for r in rings], "cc": CC}

"""Table 3: the sampled-data loop (issue 8): one run in C against the tests' Python loop, and
``--find-rate`` on every paper preset.

* C loop: ``sim.sampled.run_sampled`` (one foreign call: agents, noise, hold, plant DOPRI5,
  dense bound checks), median wall time of ``runs`` runs of paper_tree_global at 1 kHz over
  its 10 s, without recording (``record=False``: what --find-rate and campaigns do) and with;
* Python loop: ``tests.test_sampled.PythonLoop`` on the same run (each agent's C through
  ``casadi.external``, scipy's DOP853 between samples): the independent reference the tests
  compare against, timed once (it takes tens of seconds);
* --find-rate: ``sim.rate.find_rate`` per feasible paper preset (double, no noise), wall time
  of the whole search, the rate found and the number of runs.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

from codegen import export
from codegen.scenario import Deployment, load
from sim.harness import build
from sim.rate import find_rate
from sim.sampled import run_sampled
from sim.simulate import Settings

from .common import median, progress
from .simulation import paper_scenarios


@dataclass
class LoopRow:
    scenario: str
    rate_hz: float
    c_ms: float
    c_record_ms: float
    c_runs: tuple[float, ...]
    samples: int
    rhs: int
    python_s: float | None
    max_state_diff: float | None


@dataclass
class RateRow:
    scenario: str
    seconds: float
    min_rate_hz: float | None
    runs: int
    bracket: tuple = field(default_factory=tuple)


def run_loop(out: Path, runs: int, python: bool = True) -> LoopRow:
    from tests.test_sampled import PythonLoop

    scn = load(Path(__file__).resolve().parents[1] / "scenarios" / "paper_tree_global.toml")
    dep = Deployment(1000.0, noise=(0.0, 0.0))
    h = build(scn, out / "sampled" / "none", out / "sampled" / "build")
    settings = Settings()
    walls, record_walls = [], []
    for _ in range(runs):
        start = time.perf_counter()
        r = run_sampled(h, scn, dep, rtol=settings.rtol, atol=settings.atol, record=False)
        walls.append((time.perf_counter() - start) * 1e3)
        start = time.perf_counter()
        full = run_sampled(h, scn, dep, rtol=settings.rtol, atol=settings.atol)
        record_walls.append((time.perf_counter() - start) * 1e3)
    row = LoopRow(scn.name, dep.rate, median(walls), median(record_walls), tuple(walls),
                  int(r.stats["samples"]), int(r.stats["n_rhs"]), None, None)
    progress(f"table 3: {scn.name} at {dep.rate:g} Hz: C loop {row.c_ms:.1f} ms (median of "
             f"{runs}; {row.c_record_ms:.1f} ms recording every sample), {row.rhs} plant rhs")
    if python:
        folder = export.write(export.generate(scn), out / "sampled" / "python").directory
        loop = PythonLoop(scn, folder, "double", h)
        start = time.perf_counter()
        ref = loop.run(dep)
        row.python_s = time.perf_counter() - start
        x_c = h.states(full.y[:-1]).reshape(len(ref["x"]), scn.agents, -1)
        row.max_state_diff = float(abs(x_c - ref["x"]).max())
        progress(f"table 3: Python loop {row.python_s:.1f} s ({row.python_s * 1e3 / row.c_ms:.0f}x"
                 f" the C loop), max |x_C - x_Py| at the samples {row.max_state_diff:.1e}")
    return row


def run_rates(out: Path) -> list[RateRow]:
    rows = []
    settings = Settings()
    for path in paper_scenarios():
        scn = load(path)
        if scn.initial_violations():
            continue
        h = build(scn, out / "sampled" / "none", out / "sampled" / "build")
        dep = Deployment(1.0, noise=(0.0,) * scn.order)
        start = time.perf_counter()
        search = find_rate(dataclasses.replace(scn, deployment=dep), dep, settings, h)
        row = RateRow(scn.name, time.perf_counter() - start, search.min_rate_hz,
                      len(search.tried), search.bracket)
        rows.append(row)
        progress(f"table 3: --find-rate {scn.name}: {row.min_rate_hz} Hz in {row.seconds:.2f} s "
                 f"({row.runs} runs)")
    return rows

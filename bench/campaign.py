"""Table 4: Monte-Carlo campaign throughput (issue 10). The same runs of paper_tree_global
(starts spread +-0.1 around the printed one; continuous, and sampled at 1 kHz) in a plain
loop in this process and through the campaign engine (Dask local cluster of 1 and of 2
worker processes, default batches, every batch appended to runs.csv as the command line
does), round-robin, median of the rounds; then one 10,000-run campaign through
``python -m sim.campaign`` on this machine's cores, wall time of the whole command.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sim.campaign.__main__ import batch_size, batches, libraries
from sim.campaign.engine import cluster, execute
from sim.campaign.spec import load
from sim.campaign.store import Store
from sim.campaign.worker import harness, row
from sim.simulate import Settings

from .common import ROOT, median, progress
from .report import Table, Target

SCENARIO = ROOT / "scenarios" / "paper_tree_global.toml"
MODES = {"continuous": None, "sampled 1 kHz": 1000.0}
WORKERS = (1, 2)
BIG_RUNS = 10_000
TARGET_OVERHEAD = 0.10  # the engine's share of a worker's time
TARGET_RATE = 50.0  # continuous runs per second per worker
TARGET_BIG_S = 300.0  # the 10,000-run campaign on 2 cores
TARGET_PER_RUN = 1.3  # a campaign run's CPU against its bare C integration (issue 21)
SMALL_RUNS = 10  # the small campaign command
TARGET_SMALL_S = 5.0  # ... its whole command's wall time (issue 21)
PER_RUN_RUNS = 40  # runs timed one by one for the per-run ratio


@dataclass
class ThroughputRow:
    mode: str
    runs: int
    plain: list[float] = field(default_factory=list)  # runs/s per round
    campaign: dict[int, list[float]] = field(default_factory=dict)  # workers -> runs/s/worker
    client_ms: dict[int, list[float]] = field(default_factory=dict)  # client CPU ms per run
    per_run: PerRun | None = None  # a run's CPU against its bare C integration
    small: SmallCommand | None = None  # continuous: the 10-run command's wall time

    def rate(self, workers: int | None = None) -> float:
        return median(self.plain if workers is None else self.campaign[workers])

    def overhead(self, workers: int) -> float:
        return 1.0 - self.rate(workers) / self.rate()


@dataclass
class PerRun:
    """One campaign run's CPU (sim.campaign.worker.row in a worker thread: draw, run, checks,
    certificate, row) against the foreign call alone (the C integration and its checks),
    ms, each run once (a run of its own draws)."""

    mode: str
    row_ms: list[float] = field(default_factory=list)
    bare_ms: list[float] = field(default_factory=list)

    @property
    def ratio(self) -> float:
        return median(self.row_ms) / median(self.bare_ms)


@dataclass
class SmallCommand:
    """``python -m sim.campaign <file> --runs 10``, whole command, wall s per round."""

    warm: list[float] = field(default_factory=list)  # the build cache filled
    cold: list[float] = field(default_factory=list)  # an empty build cache (codegen + gcc)
    # the cold command's own "controllers ready" time (export or reuse of the C, then gcc)
    cold_controllers: list[float] = field(default_factory=list)
    load: str = ""


@dataclass
class BigRun:
    runs: int
    wall_s: float
    returncode: int
    stdout_tail: str


def _campaign_file(folder: Path, mode: str) -> Path:
    rate = MODES[mode]
    name = "bench_tree_global" + ("_1khz" if rate else "")
    text = [f'name = "{name}"', f'scenario = "{SCENARIO}"', "runs = 1", "seed = 1", "",
            "[initial.positions]", 'around = "scenario"', "scale = 0.1", ""]
    if rate:
        text += ["[deployment]", f"rate = {rate}", ""]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    path.write_text("\n".join(text))
    return path


def _plain(c, h, runs: int) -> float:
    start = time.perf_counter()
    for k in range(runs):
        row(c, 0, k, h, Settings())
    return runs / (time.perf_counter() - start)


def _through_campaign(cl, c, libs, out: Path, build: Path) -> tuple[float, float]:
    """(runs/s per worker, CPU ms per run of this process: client, scheduler, runs.csv)."""
    store = Store.create(out, c, Settings())
    try:  # the folder's lock is released for the next round
        size = batch_size(None, c.rows, 1, cl.workers)
        start, cpu = time.perf_counter(), time.process_time()
        execute(cl, batches(c, store.missing(), size, libs, str(build), Settings()),
                store.append)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    finally:
        store.close()
    return c.rows / wall / cl.workers, 1e3 * cpu / c.rows


def per_run(c, h, first: int, count: int) -> PerRun:
    """PerRun of runs first..first+count-1, in a thread of their own as on a Dask worker
    (where the C is called in the task's thread)."""
    from sim import sampled, simulate

    r = PerRun("")
    bare: list[float] = []
    saved = simulate.run_cancellable, sampled.run_cancellable

    def timed(call, cancel):
        start = time.process_time()
        try:
            return call()
        finally:
            bare.append(1e3 * (time.process_time() - start))

    def work() -> None:
        for k in range(first, first + count):
            start = time.process_time()
            row(c, 0, k, h, Settings())
            r.row_ms.append(1e3 * (time.process_time() - start))

    simulate.run_cancellable = sampled.run_cancellable = timed
    try:
        thread = threading.Thread(target=work, name="bench-worker")
        thread.start()
        thread.join()
    finally:
        simulate.run_cancellable, sampled.run_cancellable = saved
    r.bare_ms = bare
    return r


def small_command(work: Path, rounds: int) -> SmallCommand:
    """The 10-run command of the continuous campaign file, ``rounds`` times with the build
    cache warm and with it empty."""
    from .common import load_text

    file = _campaign_file(work, "continuous")
    out = SmallCommand(load=load_text())
    warm_build = work / "small-build"
    for k in range(rounds + 1):
        for label, build in (("warm", warm_build), ("cold", work / f"small-cold-{k}")):
            start = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "sim.campaign", str(file), "--runs",
                                   str(SMALL_RUNS), "--out", str(work / "small"), "--build",
                                   str(build)], capture_output=True, text=True, check=False)
            wall = time.perf_counter() - start
            if proc.returncode not in (0, 3):
                raise RuntimeError(f"the small campaign failed: {proc.stderr[-500:]}")
            if label == "cold":
                shutil.rmtree(build, ignore_errors=True)
            if k > 0 or label == "cold":  # the first warm round fills the cache
                getattr(out, label).append(wall)
            ready = re.search(r"controllers ready \([^)]*\): ([0-9.]+) s", proc.stdout)
            if label == "cold" and ready:
                out.cold_controllers.append(float(ready.group(1)))
    return out


def run(out: Path, quick: bool = False, rounds: int = 3) -> tuple[list[ThroughputRow],
                                                                  BigRun | None]:
    """Table 4's measurements; build caches and outputs under ``out/campaign``."""
    work = out / "campaign"
    build = ROOT / "build"
    runs = {"continuous": 120 if quick else 600, "sampled 1 kHz": 30 if quick else 120}
    rounds = 1 if quick else rounds
    rows = []
    with cluster(1) as one, cluster(2) as two:
        for mode in MODES:
            c = load(_campaign_file(work, mode)).with_runs(runs[mode])
            libs = libraries(c, ROOT / "generated", build, compile_here=True)
            h = harness(next(iter(libs.values())), c.scenario, str(build))
            r = ThroughputRow(mode, c.rows, campaign={1: [], 2: []}, client_ms={1: [], 2: []})
            for cl in (one, two):  # warm the workers: imports, library loads
                execute(cl, batches(c, [(0, k) for k in range(2 * cl.workers)], 1, libs,
                                    str(build), Settings()), lambda rows: None)
            _plain(c, h, min(20, c.rows))
            for k in range(rounds):
                r.plain.append(_plain(c, h, c.rows))
                for cl in (one, two):
                    rate, cpu = _through_campaign(cl, c, libs, work / "out", build)
                    r.campaign[cl.workers].append(rate)
                    r.client_ms[cl.workers].append(cpu)
                progress(f"  {mode} round {k + 1}/{rounds}: plain {r.plain[-1]:.1f} runs/s, "
                         f"campaign {r.campaign[1][-1]:.1f} (1 worker), "
                         f"{r.campaign[2][-1]:.1f} per worker (2 workers)")
            r.per_run = per_run(c, h, 10_000, 10 if quick else PER_RUN_RUNS)
            r.per_run.mode = mode
            progress(f"  {mode}: a run's CPU {median(r.per_run.row_ms):.2f} ms, its C "
                     f"{median(r.per_run.bare_ms):.2f} ms ({r.per_run.ratio:.2f}x)")
            rows.append(r)
    rows[0].small = small_command(work, 1 if quick else rounds)
    progress(f"  {SMALL_RUNS}-run command: {median(rows[0].small.warm):.2f} s warm, "
             f"{median(rows[0].small.cold):.2f} s cold (load {rows[0].small.load})")
    big = None
    if not quick:
        file = _campaign_file(work, "continuous")
        progress(f"  {BIG_RUNS} runs through python -m sim.campaign ...")
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "sim.campaign", str(file), "--runs",
                               str(BIG_RUNS), "--out", str(work / "big"), "--build",
                               str(build)], capture_output=True, text=True, check=False)
        big = BigRun(BIG_RUNS, time.perf_counter() - start, proc.returncode,
                     "\n".join(proc.stdout.splitlines()[-4:]))
        progress(f"  {BIG_RUNS} runs: {big.wall_s:.0f} s (exit {proc.returncode})")
    return rows, big


def as_dict(rows: list[ThroughputRow], big: BigRun | None) -> dict:
    return {"rows": [asdict(r) for r in rows], "big": asdict(big) if big else None}


def tables(rows: list[ThroughputRow], big: BigRun | None) -> list[Table]:
    body = []
    for r in rows:
        body.append([r.mode, str(r.runs), f"{r.rate():.1f}", f"{r.rate(1):.1f}",
                     f"{r.overhead(1):+.1%}", f"{r.rate(2):.1f}", f"{r.overhead(2):+.1%}",
                     f"{median(r.client_ms[2]):.2f}"])
    notes = ["paper_tree_global, starts uniform +-0.1 per agent and axis around the printed "
             "one (every run passes); plain: sim.campaign.worker.row in a loop in this "
             "process (draw, run, checks, row); campaign: the same runs as Dask tasks of the "
             "default batch size, every batch appended to runs.csv; median of the rounds",
             "overhead: 1 - campaign per-worker rate / plain rate. With 2 workers the 2 cores "
             "also run the client and scheduler (and whatever else the machine runs); client "
             "CPU: this process's CPU time (client, scheduler, runs.csv) per run, 2 workers"]
    per = [r.per_run for r in rows if r.per_run is not None]
    if per:
        notes.append("a run's CPU: sim.campaign.worker.row in a worker thread (draw, run, "
                     "checks, certificate, row), median over runs of their own draws; its C: "
                     "the foreign call alone (integration and in-C checks); " + "; ".join(
                         f"{p.mode}: {median(p.row_ms):.2f} ms vs {median(p.bare_ms):.2f} ms "
                         f"({p.ratio:.2f}x)" for p in per))
    small = next((r.small for r in rows if r.small is not None), None)
    if small is not None:
        each = ", ".join(f"{v:.2f}" for v in small.warm)
        notes.append(f"python -m sim.campaign <continuous file> --runs {SMALL_RUNS} (no "
                     f"--workers: in this process), whole command: {median(small.warm):.2f} s "
                     f"with the build cache warm (rounds {each}), {median(small.cold):.2f} s "
                     f"cold" + (f" (of which the controllers' export or reuse and gcc "
                                f"{median(small.cold_controllers):.2f} s)"
                                if small.cold_controllers else "") + f"; load {small.load}")
    if big is not None:
        notes.append(f"{big.runs} continuous runs through python -m sim.campaign on 2 "
                     f"workers, whole command (start-up, compile check, runs, final files): "
                     f"{big.wall_s:.0f} s, exit {big.returncode}")
    return [Table("Table 4: campaign throughput (runs/s), plain loop vs the Dask engine",
                  ["mode", "runs", "plain loop", "1 worker", "overhead", "2 workers, per "
                   "worker", "overhead", "client CPU [ms/run]"], body, notes)]


def targets(rows: list[ThroughputRow], big: BigRun | None) -> list[Target]:
    out = []
    for r in rows:
        out.append(Target(f"campaign engine overhead <= {TARGET_OVERHEAD:.0%} ({r.mode}, 1 "
                          "worker)", "PASS" if r.overhead(1) <= TARGET_OVERHEAD else "FAIL",
                          f"{r.overhead(1):+.1%} ({r.rate(1):.1f} vs {r.rate():.1f} runs/s; "
                          f"2 workers: {r.overhead(2):+.1%} per worker)"))
    cont = next(r for r in rows if r.mode == "continuous")
    slowest = min(cont.rate(1), cont.rate(2))
    out.append(Target(f">= {TARGET_RATE:g} continuous runs/s per worker",
                      "PASS" if slowest >= TARGET_RATE else "FAIL",
                      f"{cont.rate(1):.1f} (1 worker), {cont.rate(2):.1f} (each of 2)"))
    for r in rows:
        if r.per_run is not None:
            out.append(Target(f"campaign run CPU <= {TARGET_PER_RUN:g}x its C ({r.mode})",
                              "PASS" if r.per_run.ratio <= TARGET_PER_RUN else "FAIL",
                              f"{r.per_run.ratio:.2f}x ({median(r.per_run.row_ms):.2f} vs "
                              f"{median(r.per_run.bare_ms):.2f} ms)"))
    small = next((r.small for r in rows if r.small is not None), None)
    if small is not None:
        out.append(Target(f"{SMALL_RUNS}-run campaign command <= {TARGET_SMALL_S:g} s wall "
                          "(build cache warm)",
                          "PASS" if median(small.warm) <= TARGET_SMALL_S else "FAIL",
                          f"{median(small.warm):.2f} s warm, {median(small.cold):.2f} s cold"))
    if big is not None:
        out.append(Target(f"{big.runs}-run campaign on 2 cores <= {TARGET_BIG_S:.0f} s",
                          "PASS" if big.wall_s <= TARGET_BIG_S and big.returncode in (0, 3)
                          else "FAIL", f"{big.wall_s:.0f} s"))
    return out

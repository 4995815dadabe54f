"""Tables 2c and 2d (issue 21): the continuous run's integrators on every preset, and a large ring
from TOML to a verified run with the streaming checks.

* Integrators: per preset (infeasible ones forced), CPU time (``time.process_time``, the
  fastest of ``runs``) of ``sim.simulate.stream_continuous`` (DOPRI5 with the checks in C at
  8 points per step), of ``sim.stiff.stream_cvodes`` (SUNDIALS CVODES, the same checks), and
  of CVODES with the checks at the nodes only (``points_per_step = 1``: close to the bare
  integration); steps, right-hand sides, min normalized margin and final error of each.
* Ring: :func:`bench.scenarios.ring` of N agents (n = 2, d = 2), its build (codegen + gcc:
  issue 21's part A makes it cheap, here it is only measured) and then, in a fresh process,
  ``sim.simulate.run`` (integration + streaming checks + the verdicts): wall and peak RSS
  of that process.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from codegen.scenario import load
from sim import simulate, stiff
from sim.simulate import Settings

from .common import progress
from .report import Table, Target
from .simulation import _fresh_build

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
STIFF_TARGET_MS = 30.0  # issue 21: paper_undirected_asymmetric integration
RING_WALL_TARGET_S = 30.0  # issue 21: 1,000 agents from TOML to a verified run
RING_MEMORY_TARGET_MB = 2048.0


@dataclass
class IntegratorRow:
    scenario: str
    status: str = "ok"
    runs: dict = field(default_factory=dict)  # label -> {ms, steps, rhs, min_norm, final}


@dataclass
class RingStreamRow:
    agents: int
    duration: float
    status: str = "ok"
    build_s: float | None = None
    run_wall_s: float | None = None
    peak_rss_mb: float | None = None
    steps: int | None = None
    outcome: str | None = None


def _measure(fn, runs: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(runs):
        start = time.process_time()
        out = fn()
        best = min(best, time.process_time() - start)
    return best * 1e3, out


def run(out: Path, runs: int = 3) -> list[IntegratorRow]:
    rows = []
    build_root = out / "integrators"
    have_cvodes = stiff.available(build_root)
    for path in sorted(SCENARIOS.glob("*.toml")):
        scn = load(path)
        row = IntegratorRow(scn.name)
        rows.append(row)
        try:
            h, _, _ = _fresh_build(scn, build_root)
            force = bool(scn.initial_violations())
            def dopri5(s: Settings, h=h, scn=scn):  # noqa: ANN001, ANN202
                return simulate.stream_continuous(h, s, scn)

            def cvodes(s: Settings, h=h, scn=scn):  # noqa: ANN001, ANN202
                return stiff.stream_cvodes(h, s, scn, build_root)

            variants = [("dopri5", dopri5, Settings(force=force))]
            if have_cvodes:
                variants += [("cvodes", cvodes, Settings(force=force)),
                             ("cvodes, nodes only", cvodes,
                              Settings(force=force, points_per_step=1))]
            for label, fn, settings in variants:
                ms, sr = _measure(lambda f=fn, s=settings: f(s), runs)
                final = float(abs(scn.edge_errors(h.positions(sr.y[-1]))).max())
                row.runs[label] = {"ms": ms, "steps": int(sr.stats["n_accepted"]),
                                   "rhs": int(sr.stats["n_rhs"]),
                                   "min_norm": float(sr.stats["min_norm"]), "final": final,
                                   "status": sr.status.name.lower()}
            progress("table 2c: " + scn.name + ": " + ", ".join(
                f"{k} {v['ms']:.1f} ms ({v['steps']} steps)" for k, v in row.runs.items()))
        except Exception as exc:  # noqa: BLE001
            row.status = f"error: {type(exc).__name__}: {exc}"[:300]
            progress(f"table 2c: {scn.name}: {row.status}")
    return rows


RING_CHILD = """
import json, resource, sys, time
from pathlib import Path
from bench.scenarios import ring
from sim.harness import build
from sim.simulate import Settings, run
scn = ring(int(sys.argv[1]), duration=float(sys.argv[2]))
h = build(scn, Path(sys.argv[3]) / "generated_empty", Path(sys.argv[3]) / "build")
start = time.perf_counter()
r = run(scn, Settings(), harness=h, steady_rate=False)
wall = time.perf_counter() - start
print(json.dumps({"wall": wall, "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "steps": r.summary["steps"], "outcome": r.outcome}))
"""


def run_ring(out: Path, agents: int, duration: float = 10.0) -> RingStreamRow:
    """Build (this process) then run and verify in a child process (its peak RSS is the run's,
    after loading the library the build left in build/)."""
    from .scenarios import ring

    row = RingStreamRow(agents, duration)
    root = out / "ring_stream"
    try:
        _, row.build_s, _ = _fresh_build(ring(agents, duration=duration), root)
        proc = subprocess.run([sys.executable, "-c", RING_CHILD, str(agents), str(duration),
                               str(root / f"bench_ring_{agents}")], capture_output=True,
                              text=True,
                              check=False, cwd=Path(__file__).resolve().parents[1])
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr.strip().splitlines()[-1])
        got = json.loads(proc.stdout.strip().splitlines()[-1])
        row.run_wall_s, row.peak_rss_mb = got["wall"], got["rss_kb"] / 1024
        row.steps, row.outcome = got["steps"], got["outcome"]
        progress(f"table 2d: ring N={agents}: build {row.build_s:.1f} s, run + checks "
                 f"{row.run_wall_s:.1f} s, peak RSS {row.peak_rss_mb:.0f} MB, {row.steps} steps,"
                 f" {row.outcome}")
    except Exception as exc:  # noqa: BLE001
        row.status = f"error: {type(exc).__name__}: {exc}"[:300]
        progress(f"table 2d: ring N={agents}: {row.status}")
    return row


def tables(rows: list[IntegratorRow], rings: list[RingStreamRow]) -> list[Table]:
    labels = ["dopri5", "cvodes", "cvodes, nodes only"]
    body = []
    for r in rows:
        cells = [r.scenario]
        for label in labels:
            v = r.runs.get(label)
            cells.append("-" if v is None else f"{v['ms']:.1f} ms / {v['steps']}")
        a, b = r.runs.get("dopri5"), r.runs.get("cvodes")
        cells.append("-" if not (a and b) else f"{abs(a['min_norm'] - b['min_norm']):.1e}")
        cells.append("-" if not (a and b) else f"{a['final']:.3g} / {b['final']:.3g}")
        body.append(cells if r.status == "ok" else [r.scenario, r.status, "", "", "", ""])
    out = [Table("Table 2c: continuous integrators, CPU (fastest of 3) / accepted steps",
                 ["scenario", *labels, "|d min norm|", "final |e~| dopri5 / cvodes"], body,
                 ["checks in C at 8 points per step (nodes only: 1); infeasible presets forced"])]
    if rings:
        out.append(Table("Table 2d: directed ring (n = 2, d = 2, 10 s), streaming checks",
                         ["N", "T (s)", "build (s)", "run + checks (s)", "peak RSS (MB)",
                          "steps", "outcome"],
                         [[str(g.agents), f"{g.duration:g}", f"{g.build_s or 0:.1f}",
                           f"{g.run_wall_s or 0:.2f}", f"{g.peak_rss_mb or 0:.0f}",
                           str(g.steps), str(g.outcome or g.status)] for g in rings],
                         ["run + checks in a fresh process after the build; build is "
                          "codegen + gcc (issue 21 part A)"]))
    return out


def targets(rows: list[IntegratorRow], rings: list[RingStreamRow]) -> list[Target]:
    found = []
    row = next((r for r in rows if r.scenario == "paper_undirected_asymmetric"), None)
    if row is not None and row.runs:
        best = min(v["ms"] for v in row.runs.values())
        found.append(Target("paper_undirected_asymmetric integration <= 30 ms",
                            "PASS" if best <= STIFF_TARGET_MS else "FAIL",
                            f"{best:.1f} ms CPU (fastest integrator; checks at the nodes "
                            "included)"))
    for g in rings:
        if g.run_wall_s is not None and g.build_s is not None:
            total = g.build_s + g.run_wall_s
            ok = total <= RING_WALL_TARGET_S and (g.peak_rss_mb or 0) <= RING_MEMORY_TARGET_MB
            found.append(Target(f"ring N={g.agents} TOML to verified run <= 30 s, <= 2 GB",
                                "PASS" if ok else "FAIL",
                                f"{total:.1f} s ({g.build_s:.1f} s build), "
                                f"{g.peak_rss_mb:.0f} MB"))
    return found


def as_dict(rows: list[IntegratorRow], rings: list[RingStreamRow]) -> dict:
    return {"integrators": [asdict(r) for r in rows], "rings": [asdict(g) for g in rings]}

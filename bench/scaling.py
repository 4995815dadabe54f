"""Table 8: swarm scale, a directed ring of N agents from TOML to a verified run.

For each N (:func:`bench.scenarios.write_ring`: n = 2, d = 2, global bounds, 10 s, one
structure) a fresh process runs ``python -m sim FILE.toml`` (sim.__main__.main: codegen, gcc,
integration with the checks in C, the steady-state certificate, report, time series and
figures) with a cold build folder, timing the phases by wrapping sim.harness.build (codegen +
gcc) and sim.simulate.certificate; the rest of the wall time is the integration, the checks
and the outputs. CPU is the process's and its compilers'; peak RSS the process's (gcc runs in
its own processes, far smaller). The machine is shared: the load average is in every row.

``--validate N,..``: the certified rate of a ring at theta_hat = theta (dense for 6 agents, the
block-circulant certificate from 1,500 states on) against 30 s sampled runs started and held
there at 0.97x and 1.03x that rate: below, the alternating mode grows (into the friction's
limit cycle or out of the funnel), above, the errors decay.

python -m bench.scaling [--rings 10,100,1000,10000] [--validate 6,300] [--figure PNG] writes
build/bench/scaling.json and .md (``python -m bench --sections 8`` runs it in make bench).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

from .common import OUT, ROOT, load_text, progress
from .report import Table, Target
from .scenarios import ring_dict, write_ring

RING_WALL_TARGET_S = 30.0  # issue 21: N = 1,000 from TOML to a verified run on 2 cores
RING_MEMORY_TARGET_MB = 2048.0
BIG_WALL_TARGET_S = 300.0  # N = 10,000
DURATION = 10.0
FIGURE = ROOT / "docs" / "figures" / "scaling.png"

CHILD = r"""
import json, resource, sys, time
start = time.perf_counter()
import sim.harness as H, sim.simulate as S
phases = {"build": 0.0, "certificate": 0.0, "integration": 0.0, "integration_cpu": 0.0}
def timed(name, f):
    def g(*a, **k):
        t, c = time.perf_counter(), time.process_time()
        try:
            return f(*a, **k)
        finally:
            phases[name] += time.perf_counter() - t
            if name + "_cpu" in phases:
                phases[name + "_cpu"] += time.process_time() - c
    return g
H.build = timed("build", H.build)
S.certificate = timed("certificate", S.certificate)
S.stream_continuous = timed("integration", S.stream_continuous)
from sim.__main__ import main
code = main(sys.argv[1:])
wall = time.perf_counter() - start
me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
threads = next((H.set_threads(lib) for lib in getattr(H, "_LOADED", {}).values()), None)
print(json.dumps({"code": code, "wall": wall, **phases, "threads": threads,
                  "cpu": me.ru_utime + me.ru_stime, "gcc_cpu": kids.ru_utime + kids.ru_stime,
                  "rss_kb": me.ru_maxrss}))
"""


@dataclass
class ScaleRow:
    agents: int
    total_wall_s: float | None = None
    build_wall_s: float | None = None  # codegen + gcc
    certificate_wall_s: float | None = None
    integration_wall_s: float | None = None  # the C integration and its checks
    integration_cpu_s: float | None = None  # every thread's
    threads: int | None = None  # of the integration (EDGEFORM_THREADS, else every core)
    cpu_s: float | None = None  # this process
    gcc_cpu_s: float | None = None
    peak_rss_mb: float | None = None
    outcome: str = ""
    steady_state: str = ""
    series_mb: float | None = None
    load_before: str = ""
    load_after: str = ""
    status: str = "ok"

    @property
    def run_wall_s(self) -> float | None:
        """Integration, checks and outputs: the rest of the wall time."""
        if self.total_wall_s is None:
            return None
        return self.total_wall_s - (self.build_wall_s or 0) - (self.certificate_wall_s or 0)


def measure(agents: int, folder: Path, duration: float = DURATION) -> ScaleRow:
    """One cold run of python -m sim on the ring's file, in a fresh process."""
    row = ScaleRow(agents, load_before=load_text())
    work = folder / f"ring{agents}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    toml = write_ring(work / f"ring{agents}.toml", agents, duration)
    args = [str(toml), "--out", str(work / "results"), "--build", str(work / "build")]
    proc = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True,
                          check=False, cwd=ROOT, env=os.environ | {"PYTHONPATH": str(ROOT)})
    row.load_after = load_text()
    try:
        got = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        row.status = f"error: {(proc.stderr.strip().splitlines() or ['no output'])[-1]}"[:300]
        return row
    row.total_wall_s, row.build_wall_s = got["wall"], got["build"]
    row.certificate_wall_s = got["certificate"]
    row.integration_wall_s = got.get("integration")
    row.integration_cpu_s = got.get("integration_cpu")
    row.threads = got.get("threads")
    row.cpu_s, row.gcc_cpu_s, row.peak_rss_mb = got["cpu"], got["gcc_cpu"], got["rss_kb"] / 1024
    out = work / "results" / f"bench_ring_{agents}"
    try:
        report = json.loads((out / "report.json").read_text())
        row.outcome = str(report.get("outcome"))
        ss = report.get("steady_state", {})
        row.steady_state = ("not computed" if ss.get("applies") is False
                            else f"{ss.get('max_real_eigenvalue', 0):.3g} /s, "
                                 f"{len(ss.get('skipped', []))} estimate(s) not computed")
        row.series_mb = (out / "timeseries.npz").stat().st_size / 1e6
    except (OSError, ValueError) as exc:
        row.status = f"no report: {exc}"[:300]
    shutil.rmtree(work / "build", ignore_errors=True)
    return row


@dataclass
class ValidationRow:
    agents: int
    certified_hz: float | None
    runs: dict  # "0.97x" -> {rate, outcome, failed checks, final max |e~|}
    load: str


def validate(agents: int, folder: Path, duration: float = 30.0) -> ValidationRow:
    """The certified rate at theta_hat = theta (from the blocks, sim.steady) against sampled
    runs started and held there (initial estimate theta, adaptation 1e-6) at 0.97x, 1.03x."""
    import numpy as np
    import tomli_w

    from codegen.scenario import parse
    from sim import steady

    raw = ring_dict(agents, duration)
    raw["control"]["adaptation"] = 1e-6
    raw["initial"]["theta_hat"] = [[0.25, 0.25]] * agents
    scn = parse(raw, f"<ring {agents}>")
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(agents, scn.nu)
    cert = steady.certify(lin, theta, 1000.0, 0, [("true", theta)])
    row = ValidationRow(agents, cert.rate_hz, {}, load_text())
    if cert.rate_hz is None:
        return row
    work = folder / f"validate{agents}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    path = work / "ring.toml"
    path.write_text(tomli_w.dumps(raw), encoding="utf-8")
    for factor in (0.97, 1.03):
        rate = float(f"{cert.rate_hz * factor:.6g}")
        proc = subprocess.run([sys.executable, "-m", "sim", str(path), "--rate", str(rate),
                               "--out", str(work / f"r{factor}"), "--build", str(work / "b"),
                               "--no-figures"], capture_output=True, text=True, check=False,
                              cwd=ROOT)
        report = json.loads((work / f"r{factor}" / scn.name / "report.json").read_text())
        failed = [c["name"] for c in report["checks"] if not c["passed"]]
        row.runs[f"{factor}x"] = {"rate_hz": rate, "exit": proc.returncode,
                                  "outcome": report.get("outcome"), "failed": failed,
                                  "final_max_abs_error": report.get("final_max_abs_error")}
        progress(f"  validate ring N={agents} at {rate:g} Hz ({factor}x): "
                 f"{report.get('outcome')}, failed {failed}")
    shutil.rmtree(work, ignore_errors=True)
    return row


def _f(v: float | None, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def tables(rows: list[ScaleRow], checks: list[ValidationRow]) -> list[Table]:
    body = [[str(r.agents), _f(r.build_wall_s), _f(r.run_wall_s),
             f"{_f(r.integration_wall_s)} / {_f(r.integration_cpu_s)} ({r.threads or '-'})",
             _f(r.certificate_wall_s, ".2f"),
             _f(r.total_wall_s), f"{_f(r.cpu_s)} + {_f(r.gcc_cpu_s)}", _f(r.peak_rss_mb, ".0f"),
             _f(r.series_mb, ".0f"), r.outcome if r.status == "ok" else r.status,
             r.load_before.split(" (")[0]] for r in rows]
    out = [Table(f"Table 8: directed ring (n = 2, d = 2, {DURATION:g} s), python -m sim FILE.toml, "
                 "cold build",
                 ["N", "codegen + gcc [s]", "run + checks + outputs [s]",
                  "of it integration + checks, wall / CPU (threads) [s]", "certificate [s]",
                  "total wall [s]", "CPU python + gcc [s]", "peak RSS [MB]",
                  "timeseries.npz [MB]", "outcome", "load at start"], body,
                 ["wall times of one fresh process each; the machine is shared (load average "
                  "1/5/15 min at the start of each row)",
                  "certificate: sim.steady.certificate (dense up to 1,500 states; above, "
                  "block-circulant at theta_hat = theta, and the sparse ARPACK path at the "
                  "final estimate, whose blocks differ per agent: 'not computed' when ARPACK "
                  "does not converge, so steady_state is not certified; docs/scaling.md)"])]
    if checks:
        vbody = []
        for c in checks:
            for label, r in c.runs.items():
                vbody.append([str(c.agents), _f(c.certified_hz, ".2f"), label,
                              f"{r['rate_hz']:g}", str(r["outcome"]),
                              ", ".join(r["failed"]) or "-",
                              _f(r["final_max_abs_error"], ".3g")])
        out.append(Table("Table 8b: the ring's certified rate (theta_hat = theta) against "
                         "30 s sampled runs held there",
                         ["N", "certified [Hz]", "run at", "rate [Hz]", "outcome",
                          "failed checks", "final max |e~|"], vbody,
                         ["initial estimate theta, adaptation gain 1e-6 (the operating point "
                          "certified); from 1,500 states steady_state itself is not certified "
                          "in these runs (the final estimates differ per agent by a drift)"]))
    return out


def targets(rows: list[ScaleRow]) -> list[Target]:
    found = []
    for r in rows:
        if r.total_wall_s is None or r.agents not in (1000, 10000):
            continue
        if r.agents == 1000:
            ok = r.total_wall_s <= RING_WALL_TARGET_S and (r.peak_rss_mb or 0) \
                <= RING_MEMORY_TARGET_MB
            name = "ring N=1000 TOML to verified run <= 30 s, <= 2 GB (table 8)"
        else:
            ok = r.total_wall_s <= BIG_WALL_TARGET_S
            name = "ring N=10000 TOML to verified run <= 5 min (table 8)"
        found.append(Target(name, "PASS" if ok else "FAIL",
                            f"{r.total_wall_s:.1f} s wall, {r.peak_rss_mb:.0f} MB, load "
                            f"{r.load_before.split(' (')[0]}"))
    return found


def plot(rows: list[ScaleRow], path: Path) -> None:
    """Wall time of each phase and peak RSS against N (log-log), small PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r.total_wall_s is not None]
    n = [r.agents for r in done]
    fig, (a, b) = plt.subplots(1, 2, figsize=(8, 3.2), dpi=80)
    for label, values in (("codegen + gcc", [r.build_wall_s for r in done]),
                          ("run + checks + outputs", [r.run_wall_s for r in done]),
                          ("certificate", [r.certificate_wall_s for r in done]),
                          ("total", [r.total_wall_s for r in done])):
        a.loglog(n, values, "o-", label=label)
    a.set_xlabel("agents N")
    a.set_ylabel("wall [s]")
    a.legend(fontsize=7)
    a.grid(True, which="both", alpha=0.3)
    b.loglog(n, [r.peak_rss_mb for r in done], "s-", color="tab:purple")
    b.set_xlabel("agents N")
    b.set_ylabel("peak RSS [MB]")
    b.grid(True, which="both", alpha=0.3)
    fig.suptitle("directed ring, n = 2, d = 2, 10 s: python -m sim (shared 2-core machine)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(out: Path, sizes: list[int], validate_agents: list[int] = ()
        ) -> tuple[list[ScaleRow], list[ValidationRow]]:
    folder = Path(tempfile.mkdtemp(prefix="scaling-", dir=out))
    rows = []
    for n in sizes:
        row = measure(n, folder)
        progress(f"table 8: ring N={n}: total {_f(row.total_wall_s)} s (build "
                 f"{_f(row.build_wall_s)}, certificate {_f(row.certificate_wall_s, '.2f')}), "
                 f"peak RSS {_f(row.peak_rss_mb, '.0f')} MB, {row.outcome or row.status}; load "
                 f"{row.load_before}")
        rows.append(row)
    checks = [validate(n, folder) for n in validate_agents]
    shutil.rmtree(folder, ignore_errors=True)
    return rows, checks


def as_dict(rows: list[ScaleRow], checks: list[ValidationRow]) -> dict:
    return {"rings": [asdict(r) | {"run_wall_s": r.run_wall_s} for r in rows],
            "validation": [asdict(c) for c in checks]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.scaling",
                                description=__doc__.split("\n")[0])
    p.add_argument("--rings", default="10,100,1000,10000",
                   help="ring sizes (10,100,1000,10000)")
    p.add_argument("--validate", default="6,300", metavar="N,..",
                   help="ring sizes of the rate validation, empty: none (6,300)")
    p.add_argument("--figure", type=Path, default=None,
                   help=f"also write the figure here (docs: {FIGURE.relative_to(ROOT)})")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    progress(f"table 8: swarm scale; load average {load_text()}")
    rows, checks = run(args.out, [int(v) for v in args.rings.split(",") if v.strip()],
                       [int(v) for v in args.validate.split(",") if v.strip()])
    ts = tables(rows, checks)
    (args.out / "scaling.md").write_text("\n\n".join(t.markdown() for t in ts) + "\n",
                                         encoding="utf-8")
    (args.out / "scaling.json").write_text(json.dumps(as_dict(rows, checks), indent=1) + "\n",
                                           encoding="utf-8")
    plot(rows, args.out / "scaling.png")
    if args.figure:
        plot(rows, args.figure)
    print("\n\n".join(t.text() for t in ts))
    for t in targets(rows):
        print(t.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

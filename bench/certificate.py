"""Table 5: the certified rate (issue 17).

* certificate timing: :func:`sim.steady.certificate` with the rate search (Jacobian functions
  built from scratch, the final estimate of a sampled run and the true theta) on every
  feasible paper preset and on a directed ring of 100 agents (n = 2, d = 2);
* the rate table: ``sim.rate.find_rate`` on every feasible preset in double, float32 and
  double with 1 mm (and 1 mm/s ...) noise: transient, steady-state and reported rate, which
  decided, and a 30 s run at the reported rate (all checks);
* the sensor accuracy each preset needs: the linearization's spread scales with the noise, so
  at 1.5x the reported double rate the largest std s (on every measured order) that keeps
  the steady state's final margin and the transient's worst margin at 5 standard deviations
  is s_ref * margin_in_std(s_ref) / 5, from one noisy run at s_ref = 1 mm;
* the ensemble rate of a 100-start campaign of paper_cycle_global on 2 local workers, wall
  time of the whole ``--find-rate --campaign`` command.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from codegen import export
from codegen.scenario import Deployment, load
from sim import steady
from sim.harness import build
from sim.rate import find_rate
from sim.simulate import Settings, run

from .common import ROOT, progress
from .report import Table, Target
from .scenarios import ring
from .simulation import paper_scenarios

REFERENCE_NOISE = 1e-3
NOISES = (1e-3, 1e-2)  # the sensor table's noise levels (std on every measured order)
SIGMAS = 5.0
MODES = {"double": ("double", 0.0), "float32": ("float", 0.0),
         "1 mm noise": ("double", REFERENCE_NOISE)}


@dataclass
class TimingRow:
    scenario: str
    agents: int
    build_s: float
    certify_s: float
    rate_hz: float | None


@dataclass
class RateRow:
    scenario: str
    mode: str
    transient_hz: float | None
    steady_hz: float | None
    reported_hz: float | None
    decided_by: str | None
    long_run_passed: bool | None
    search_s: float


@dataclass
class SensorRow:
    scenario: str
    rate_hz: float
    noise: float
    steady_margin: float | None  # in std at this noise
    transient_margin: float | None
    first_likely_t: float | None  # predicted: first sample with exceedance >= 1%
    decided_by: str | None
    max_noise: float | None  # std keeping SIGMAS in both (linear in the noise)
    run_passed: bool  # the noisy run itself
    run_failed_at: float | None  # where it first left a funnel (or the stop cue fired)


def _deployment(scn, real: str, noise: float, rate: float = 1.0) -> Deployment:
    return Deployment(rate=rate, real=real, noise=(noise,) * scn.order)


def feasible_presets() -> list[Path]:
    return [p for p in paper_scenarios() if not load(p).initial_violations()] + [
        ROOT / "scenarios" / f"{n}.toml" for n in ("ring4_order3_tan", "line4_order4",
                                                   "octahedron_3d")]


def run_timing(out: Path) -> list[TimingRow]:
    rows = []
    cases = [(load(p), p.stem) for p in feasible_presets()] + [(ring(100), "ring N = 100")]
    for scn, label in cases:
        h = build(scn, out / "no-generated", out, export.ExportOptions())
        sampled = dataclasses.replace(scn, deployment=_deployment(scn, "double", 0.0, 1000.0))
        final = h.theta_hat(run(sampled.replace(duration=min(scn.duration, 5.0)), Settings(),
                                harness=h, record=False, steady_rate=False).states[-1])
        fresh = dataclasses.replace(h, memo={})  # the Jacobian functions built from scratch
        start = time.perf_counter()
        fresh.linearizer()
        built = time.perf_counter() - start
        cert = steady.certificate(fresh, sampled, final, find_rate=True)
        rows.append(TimingRow(label, scn.agents, built, time.perf_counter() - start - built,
                              cert.rate_hz))
        progress(f"  certificate {label}: build {built:.2f} s, certify "
                 f"{rows[-1].certify_s:.2f} s, rate {cert.rate_hz}")
    return rows


def run_rates(out: Path) -> list[RateRow]:
    rows = []
    for path in feasible_presets():
        scn = load(path)
        for mode, (real, noise) in MODES.items():
            h = build(scn, out / "no-generated", out, export.ExportOptions(real=real))
            # with noise the estimate drifts: search on the 30 s run itself
            searched = scn.replace(duration=30.0) if noise else scn
            start = time.perf_counter()
            search = find_rate(searched, _deployment(scn, real, noise), Settings(), h)
            took = time.perf_counter() - start
            passed = None
            if search.min_rate_hz is not None:
                long = scn.replace(duration=30.0)
                long = dataclasses.replace(long, deployment=_deployment(
                    scn, real, noise, search.min_rate_hz))
                passed = run(long, Settings(), harness=h, record=False).passed
            rows.append(RateRow(scn.name, mode, search.transient_rate_hz,
                                search.steady_state_rate_hz, search.min_rate_hz,
                                search.decided_by, passed, took))
            progress(f"  rate {scn.name} {mode}: {rows[-1]}")
    return rows


def run_sensors(out: Path, rates: list[RateRow]) -> list[SensorRow]:
    rows = []
    for path in feasible_presets():
        scn = load(path)
        double = next(r for r in rates if r.scenario == scn.name and r.mode == "double")
        if double.reported_hz is None:
            continue
        rate = 1.5 * double.reported_hz
        h = build(scn, out / "no-generated", out, export.ExportOptions())
        for noise in NOISES:
            noisy = dataclasses.replace(scn, deployment=_deployment(scn, "double", noise,
                                                                    rate))
            result = run(noisy, Settings(), harness=h)
            ss = result.summary["steady_state"]
            steady_m = ss.get("margin_in_std")
            transient = ss.get("transient") or {}
            trans_m = transient.get("min_margin_in_std")
            known = [v for v in (steady_m, trans_m) if v is not None]
            failed = result.summary["first_violation"] or (
                result.summary["min_measured_at"] if result.summary.get("stop_cues") else None)
            rows.append(SensorRow(scn.name, rate, noise, steady_m, trans_m,
                                  transient.get("first_likely_t"), transient.get("decided_by"),
                                  noise * min(known) / SIGMAS if known else None,
                                  result.passed, failed["t"] if failed else None))
            progress(f"  sensors {scn.name}: {rows[-1]}")
    return rows


def run_ensemble(out: Path) -> dict:
    campaign = out / "cycle_global_nearby_100.toml"
    campaign.write_text(
        'name = "cycle_global_nearby_100"\n'
        f'scenario = "{ROOT / "scenarios" / "paper_cycle_global.toml"}"\n'
        "runs = 100\nseed = 1\n\n[initial.positions]\naround = \"scenario\"\n"
        'distribution = "uniform"\nscale = 0.2\n')
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "sim",
                           str(ROOT / "scenarios" / "paper_cycle_global.toml"), "--find-rate",
                           "--campaign", str(campaign), "--workers", "2", "--out",
                           str(out / "ensemble"), "--build", str(out), "--no-figures"],
                          capture_output=True, text=True, cwd=out)
    wall = time.perf_counter() - start
    record = {}
    rate_json = out / "ensemble" / "paper_cycle_global" / "rate.json"
    if rate_json.exists():
        record = json.loads(rate_json.read_text())
    progress(f"  ensemble: exit {proc.returncode}, {wall:.1f} s")
    return {"wall_s": wall, "exit": proc.returncode, "rate": record.get("ensemble"),
            "min_rate_hz": record.get("min_rate_hz"), "decided_by": record.get("decided_by")}


def _hz(v: float | None) -> str:
    return f"{v:.4g}" if v is not None else "-"


def tables(timing: list[TimingRow], rates: list[RateRow], sensors: list[SensorRow],
           ensemble: dict) -> list[Table]:
    t1 = Table("Table 5a: steady-state certificate (Jacobians built, then the rate search over "
               "the final and the true estimate)",
               ["scenario", "N", "build [s]", "certify [s]", "steady-state rate [Hz]"],
               [[r.scenario, str(r.agents), f"{r.build_s:.2f}", f"{r.certify_s:.2f}",
                 _hz(r.rate_hz)] for r in timing], [])
    t2 = Table("Table 5b: minimum safe rate per preset (transient, steady state, reported; "
               "a 30 s run at the reported rate)",
               ["scenario", "mode", "transient [Hz]", "steady state [Hz]", "reported [Hz]",
                "decided by", "30 s run"],
               [[r.scenario, r.mode, _hz(r.transient_hz), _hz(r.steady_hz), _hz(r.reported_hz),
                 r.decided_by or "-", {True: "passed", False: "FAILED", None: "-"}[
                     r.long_run_passed]] for r in rates],
               ["1 mm noise: std 1e-3 on every measured order (positions, velocities, ...); "
                "searched on the 30 s run (the estimate drifts under noise: see the "
                "certificate's drifting estimate)"])
    t3 = Table(f"Table 5c: noise, predicted (linearization) against the run, at 1.5x the "
               f"reported double rate; max noise keeps {SIGMAS:g} std of margin in both regimes",
               ["scenario", "rate [Hz]", "noise", "steady margin [std]",
                "transient margin [std]", "likely exit from [s]", "decided by",
                "max noise std", "run", "run left at [s]"],
               [[r.scenario, f"{r.rate_hz:.4g}", f"{r.noise:g}", _hz(r.steady_margin),
                 _hz(r.transient_margin), _hz(r.first_likely_t), r.decided_by or "-",
                 f"{r.max_noise:.3g}" if r.max_noise else "-",
                 "passed" if r.run_passed else "FAILED", _hz(r.run_failed_at)]
                for r in sensors], [])
    ens = ensemble.get("rate") or {}
    t4 = Table("Table 5d: ensemble rate, 100 starts of paper_cycle_global (+-0.2 around the "
               "printed start), 2 workers",
               ["wall [s]", "ensemble rate [Hz]", "reported [Hz]", "decided by", "steps"],
               [[f"{ensemble['wall_s']:.1f}", _hz(ens.get("rate_hz")),
                 _hz(ensemble.get("min_rate_hz")), str(ensemble.get("decided_by")),
                 str(len(ens.get("tried", [])))]], [])
    return [t1, t2, t3, t4]


def targets(timing: list[TimingRow], rates: list[RateRow], ensemble: dict) -> list[Target]:
    paper = [r for r in timing if r.scenario.startswith("paper_")]
    worst = max(paper, key=lambda r: r.build_s + r.certify_s)
    ringrow = next(r for r in timing if r.agents == 100)
    ring_s = ringrow.build_s + ringrow.certify_s
    out = [Target("steady-state certificate of a paper preset <= 0.5 s",
                  "PASS" if worst.build_s + worst.certify_s <= 0.5 else "FAIL",
                  f"max {worst.build_s + worst.certify_s:.2f} s ({worst.scenario})"),
           Target("steady-state certificate of a 100-agent ring <= 10 s",
                  "PASS" if ring_s <= 10 else "FAIL", f"{ring_s:.1f} s"),
           Target("ensemble rate of a 100-start paper_cycle_global campaign <= 60 s on 2 "
                  "workers", "PASS" if ensemble["wall_s"] <= 60 and ensemble["exit"] == 0
                  else "FAIL", f"{ensemble['wall_s']:.1f} s (exit {ensemble['exit']})")]
    long = [r for r in rates if r.long_run_passed is not None]
    out.append(Target("a 30 s run at every reported rate passes",
                      "PASS" if all(r.long_run_passed for r in long) else "FAIL",
                      f"{sum(bool(r.long_run_passed) for r in long)} of {len(long)}"))
    return out


def as_dict(timing, rates, sensors, ensemble) -> dict:
    return {"timing": [dataclasses.asdict(r) for r in timing],
            "rates": [dataclasses.asdict(r) for r in rates],
            "sensors": [dataclasses.asdict(r) for r in sensors], "ensemble": ensemble}


# ----------------------------------------------------- table 5e: the periodic certificate
PERIODIC_PRESET = "pentagon_rotating_circle"
PERIODIC_FACTORS = (0.97, 0.99, 1.01, 1.03)  # around the certified rate
PERIODIC_RUN = 120.0  # s: ~2 periods of the pentagon, 15x its duration


@dataclass
class PeriodicRow:
    real: str
    certified_hz: float | None
    limited_by: str | None
    certify_s: float
    factor: float
    rate_hz: float
    growth_per_sample: float
    log_amplification: float
    passed: bool
    left_at_s: float | None


def run_periodic(out: Path) -> list[PeriodicRow]:
    """The pentagon's periodic certificate (its rate search, final and true estimate after a
    run at 200 Hz) in double and float, and PERIODIC_RUN s sampled runs at PERIODIC_FACTORS x
    the certified rate."""
    rows = []
    scn = load(ROOT / "scenarios" / f"{PERIODIC_PRESET}.toml")
    for real in ("double", "float"):
        h = build(scn, out / "no-generated", out, export.ExportOptions(real=real))
        at = dataclasses.replace(scn, deployment=_deployment(scn, real, 0.0, 200.0))
        final = h.theta_hat(run(at, Settings(), harness=h, record=False).states[-1])
        start = time.perf_counter()
        cert = steady.certificate(h, at, final, find_rate=True, periodic_search=True)
        took = time.perf_counter() - start
        theta = steady.estimates(scn, None)[0][1]
        for factor in PERIODIC_FACTORS:
            rate = factor * cert.rate_hz
            m = steady.monodromy(h.linearizer(), theta, theta, rate, scn.period)
            long = dataclasses.replace(scn.replace(duration=PERIODIC_RUN),
                                       deployment=_deployment(scn, real, 0.0, rate))
            result = run(long, Settings(), harness=h, record=False)
            left = result.summary.get("first_violation") or {}
            rows.append(PeriodicRow(real, cert.rate_hz, cert.rate_bound.limited_by, took,
                                    factor, rate, m.value, m.log_amplification,
                                    result.passed, left.get("t")))
            progress(f"  periodic {real}: {rows[-1]}")
    return rows


def periodic_table(rows: list[PeriodicRow]) -> Table:
    return Table(f"Table 5e: the periodic (monodromy) certificate of {PERIODIC_PRESET}, and "
                 f"{PERIODIC_RUN:g} s sampled runs around it",
                 ["real", "certified [Hz]", "limited by", "certify [s]", "factor",
                  "rate [Hz]", "growth / sample (theta)", "log amplification", "run",
                  "left at [s]"],
                 [[r.real, _hz(r.certified_hz), r.limited_by or "-", f"{r.certify_s:.1f}",
                   f"{r.factor:g}", f"{r.rate_hz:.5g}", f"{r.growth_per_sample:.6g}",
                   f"{r.log_amplification:.3g}", "passed" if r.passed else "FAILED",
                   _hz(r.left_at_s)] for r in rows], [])


def periodic_targets(rows: list[PeriodicRow]) -> list[Target]:
    ok = all(r.passed == (r.factor > 1.0) for r in rows if r.factor in (0.97, 1.03))
    return [Target("periodic certificate: 120 s runs fail at 0.97x and pass at 1.03x the "
                   "certified rate", "PASS" if ok else "FAIL",
                   ", ".join(f"{r.real} {r.factor:g}x {'passed' if r.passed else 'failed'}"
                             for r in rows))]


SPARSE_CHILD = """
import json, resource, sys, time
import numpy as np
from bench.scenarios import ring_dict
from codegen.scenario import parse
from sim import steady
agents, rate = int(sys.argv[1]), (None if sys.argv[2] == "none" else float(sys.argv[2]))
raw = ring_dict(agents)
raw["model"] = dict(raw["model"], k1=float(sys.argv[3]), k2=float(sys.argv[4]))
scn = parse(raw, "<sparse bench>")
theta = np.asarray(scn.theta, dtype=float).reshape(agents, scn.nu)
hat = theta * np.random.default_rng(3).uniform(0.0, 0.2, theta.shape)  # per agent: no ring
lz = steady.operating_point(steady.linearizer(scn), hat, theta)
cpu = time.process_time()
try:
    v = steady.sparse_verdict(lz, rate)
    got = {"value": v.value, "stable": v.stable, "excluded": v.excluded["count"]}
except steady.TooLarge as exc:
    got = {"not_computed": str(exc)}
got |= {"cpu_s": time.process_time() - cpu,
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "states": steady.state_count(scn)}
print(json.dumps(got))
"""


def run_sparse(sizes: tuple[int, ...] = (1000,), rates: tuple[float | None, ...] = (None, 1000.0),
               friction: tuple[float, float] = (100.0, 10.0)) -> list[dict]:
    """CPU time and peak RSS of one sparse verdict (sim.steady.sparse_verdict) of the
    benchmark's ring with a per-agent estimate (no block-circulant structure), each in a fresh
    process (its RSS includes CasADi and the Jacobians)."""
    rows = []
    for agents in sizes:
        for rate in rates:
            proc = subprocess.run([sys.executable, "-c", SPARSE_CHILD, str(agents),
                                   "none" if rate is None else str(rate), *map(str, friction)],
                                  capture_output=True, text=True, check=True, cwd=ROOT)
            row = {"agents": agents, "rate": rate} | json.loads(proc.stdout.strip()
                                                                 .splitlines()[-1])
            progress(f"  sparse certificate: {row}")
            rows.append(row)
    return rows


def sparse_table(rows: list[dict]) -> Table:
    return Table("Table 5f: the sparse certificate (ARPACK) of a ring with per-agent estimates",
                 ["N", "states", "rate", "verdict", "CPU [s]", "peak RSS [MB]"],
                 [[str(r["agents"]), str(r["states"]),
                   "continuous" if r["rate"] is None else f"{r['rate']:g} Hz",
                   r.get("not_computed", f"{r.get('value', 0):.9g}")[:60],
                   f"{r['cpu_s']:.2f}", f"{r['rss_mb']:.0f}"] for r in rows], [])


if __name__ == "__main__":
    import argparse
    parser = argparse.ArgumentParser(description="table 5f: the sparse certificate's cost")
    parser.add_argument("--sparse", default="1000", help="ring sizes, comma-separated")
    args = parser.parse_args()
    found = run_sparse(tuple(int(v) for v in args.sparse.split(",")))
    print(sparse_table(found).markdown())

"""python -m bench [--quick] [--sections 1,2] ...: every benchmark table from one run.

Prints progress lines and the tables; writes build/bench/results.md (markdown tables, targets
and the machine description), results.txt (the same as text), results.json (every number,
including the individual rounds) and alpha_dot.png (ns per call and scalar operations vs n).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict

from . import (
    alpha_dot,
    build,
    campaign,
    certificate,
    integrators,
    report,
    sampled,
    scaling,
    simulation,
    tune,
)
from .common import OUT, elapsed, load_text, machine, progress


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="smoke run: n <= 4, SymPy n <= 3, rings N = 5, 50, short caps")
    p.add_argument("--sections", default="1,2,3,4,5,6,7,8",
                   help="which tables: 1 (alpha-dot), 2 (closed loop), 3 (sampled loop), "
                        "4 (campaigns), 5 (the certified rate), 6 (build time vs N, per-agent "
                        "vs shared kernels), 7 (tuning), 8 (swarm scale: rings from TOML to a "
                        "verified run; alone: python -m bench.scaling), comma-separated "
                        "(default 1,2,3,4,5,6,7,8)")
    p.add_argument("--tune-presets", action="store_true",
                   help="table 7 also tunes every paper preset for 200 Hz and 500 Hz, in double "
                        "and in float with 1 mm noise and one sample of delay (long)")
    p.add_argument("--max-order", type=int, default=10, help="largest n of table 1 (10)")
    p.add_argument("--cap", type=float, default=120.0,
                   help="forward: cap on build + C gen + gcc of one n, s (120)")
    p.add_argument("--sympy-cap", type=float, default=120.0,
                   help="SymPy: cap on the build of one n, s (120)")
    p.add_argument("--sympy-max", type=int, default=5, help="largest n of the SymPy baseline (5)")
    p.add_argument("--no-sympy", action="store_true", help="skip the SymPy baseline")
    p.add_argument("--runs", type=int, default=7, help="harness runs per scenario (7)")
    p.add_argument("--python-cap", type=float, default=20.0,
                   help="cap per Python-baseline integration, s (20)")
    p.add_argument("--rings", default="5,50,500", help="ring sizes (5,50,500)")
    p.add_argument("--build-rings", default="10,100,1000",
                   help="table 6 ring sizes (10,100,1000)")
    p.add_argument("--ring-build-cap", type=float, default=300.0,
                   help="ring: larger N are skipped once codegen + compile exceeds this, s (300)")
    p.add_argument("--scale-rings", default="10,100,1000,10000",
                   help="table 8 ring sizes (10,100,1000,10000)")
    p.add_argument("--scale-validate", default="6,300", metavar="N,..",
                   help="table 8b: ring sizes of the certified-rate validation (6,300)")
    p.add_argument("--stream-rings", default="1000",
                   help="table 2d: ring sizes run from TOML to a verified 10 s run (1000)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    sections = {s.strip() for s in args.sections.split(",")}
    if args.quick:
        args.max_order, args.sympy_max = min(args.max_order, 4), min(args.sympy_max, 3)
        args.cap, args.sympy_cap, args.python_cap = 30.0, 30.0, 5.0
        args.runs = 3
        args.rings = "5,50"
        args.build_rings = "10,100"
        args.stream_rings = "50"
        args.scale_rings, args.scale_validate = "10,100", "6"
    OUT.mkdir(parents=True, exist_ok=True)
    start_load = load_text()
    info = machine()
    progress(f"edgeform bench -> {OUT}; load average {start_load}")
    if float(start_load.split()[0]) > 1.5:
        progress("note: the machine is busy (load > 1.5 on 2 cores); timings are inflated")
    results: dict = {"machine": info, "load_start": start_load, "args": vars(args)}
    tables: list[report.Table] = []
    targets: list[report.Target] = []

    if "1" in sections:
        progress(f"table 1: orders 2..{args.max_order}, taylor then forward (cap {args.cap:g} s)"
                 f", then SymPy n <= {args.sympy_max} (cap {args.sympy_cap:g} s per n)")
        rows, sym = alpha_dot.run(OUT, range(2, args.max_order + 1), args.cap, args.sympy_cap,
                                  args.sympy_max, rounds=3, round_seconds=0.02, passes=5,
                                  with_sympy=not args.no_sympy)
        results["table1"] = alpha_dot.as_dict(rows, sym)
        results["load_after_table1"] = load_text()
        tables += report.table1(rows, sym)
        targets += report.targets1(rows, sym, args.sympy_cap)
        try:
            report.plot(rows, sym, OUT / "alpha_dot.png")
            progress(f"plot written: {OUT / 'alpha_dot.png'}")
        except Exception as exc:  # noqa: BLE001
            progress(f"plot failed: {type(exc).__name__}: {exc}")

    if "2" in sections:
        progress("table 2: paper scenarios (harness vs Python baselines)")
        paper = simulation.run_paper(OUT, args.runs, python_runs=3,
                                     python_cap_s=args.python_cap)
        sizes = [int(v) for v in args.rings.split(",") if v.strip()]
        progress(f"table 2: rings N = {', '.join(map(str, sizes))}")
        rings = simulation.run_rings(OUT, sizes, runs=3, build_cap_s=args.ring_build_cap,
                                     duration=5.0, python_max_agents=50,
                                     python_cap_s=args.python_cap)
        results["table2"] = simulation.as_dict(paper, rings)
        tables += report.table2(paper, rings)
        targets += report.targets2(paper)
        progress("table 2c: continuous integrators on every preset; 2d: streaming rings")
        rows2b = integrators.run(OUT)
        rings2b = [integrators.run_ring(OUT, int(v)) for v in args.stream_rings.split(",")
                   if v.strip()]
        results["table2b"] = integrators.as_dict(rows2b, rings2b)
        tables += integrators.tables(rows2b, rings2b)
        targets += integrators.targets(rows2b, rings2b)

    if "3" in sections:
        progress("table 3: the sampled-data loop and --find-rate")
        loop = sampled.run_loop(OUT, args.runs, python=not args.quick)
        rates = sampled.run_rates(OUT)
        results["table3"] = {"loop": asdict(loop), "rates": [asdict(r) for r in rates]}
        tables += report.table3(loop, rates)
        targets += report.targets3(loop, rates)

    if "4" in sections:
        progress("table 4: campaign throughput, plain loop vs the Dask engine")
        rows4, big = campaign.run(OUT, quick=args.quick)
        results["table4"] = campaign.as_dict(rows4, big)
        tables += campaign.tables(rows4, big)
        targets += campaign.targets(rows4, big)

    if "5" in sections:
        progress("table 5: the certified rate (certificate timing, rates, sensors, ensemble)")
        timing = certificate.run_timing(OUT)
        rates5 = certificate.run_rates(OUT)
        sensors = certificate.run_sensors(OUT, rates5)
        ensemble = certificate.run_ensemble(OUT)
        periodic = certificate.run_periodic(OUT)
        results["table5"] = certificate.as_dict(timing, rates5, sensors, ensemble) | {
            "periodic": [asdict(r) for r in periodic]}
        tables += certificate.tables(timing, rates5, sensors, ensemble)
        tables.append(certificate.periodic_table(periodic))
        targets += certificate.targets(timing, rates5, ensemble)
        targets += certificate.periodic_targets(periodic)

    if "6" in sections:
        progress(f"table 6: build time vs N (rings {args.build_rings}), per-agent vs shared")
        rows6 = build.run(OUT, [int(v) for v in args.build_rings.split(",") if v.strip()],
                          cap_s=args.ring_build_cap)
        results["table6"] = [asdict(r) for r in rows6]
        tables.append(build.table(rows6))

    if "7" in sections:
        progress("table 7: python -m sim.tune paper_cycle_asymmetric --rate 500")
        target = tune.run_target(OUT)
        presets = tune.run_presets(OUT) if args.tune_presets else []
        results["table7"] = tune.as_dict(target, presets)
        tables += tune.tables(target, presets)
        targets += tune.targets(target)

    if "8" in sections:
        progress(f"table 8: swarm scale (rings {args.scale_rings}), python -m sim from TOML")
        rows8, checks8 = scaling.run(
            OUT, [int(v) for v in args.scale_rings.split(",") if v.strip()],
            [int(v) for v in args.scale_validate.split(",") if v.strip()])
        results["table8"] = scaling.as_dict(rows8, checks8)
        tables += scaling.tables(rows8, checks8)
        targets += scaling.targets(rows8)
        try:
            scaling.plot(rows8, OUT / "scaling.png")
        except Exception as exc:  # noqa: BLE001
            progress(f"plot failed: {type(exc).__name__}: {exc}")

    end_load = load_text()
    results["load_end"] = end_load
    results["total_s"] = elapsed()
    results["targets"] = [asdict(t) for t in targets]
    info_lines = [f"{k}: {v}" for k, v in info.items()]
    info_lines += [f"load average at start: {start_load}"]
    if "load_after_table1" in results:
        info_lines.append(f"load average after table 1: {results['load_after_table1']}")
    info_lines += [f"load average at end: {end_load}",
                   f"total bench time: {elapsed():.0f} s",
                   f"date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}"]

    text = "\n\n".join([*(t.text() for t in tables), "Targets:\n" +
                        "\n".join("  " + t.text() for t in targets),
                        "Machine:\n" + "\n".join("  " + s for s in info_lines)])
    print()
    print(text)
    md = ["# edgeform benchmarks", "",
          "Produced by `make bench` (`python -m bench`) in one run.", ""]
    for t in tables:
        md += [t.markdown(), ""]
    md += ["**Targets**", ""] + [f"- **{t.verdict}** {t.name}: {t.value}" for t in targets]
    md += ["", "**Machine**", ""] + [f"- {s}" for s in info_lines]
    if "1" in sections:
        md += ["", "![alpha-dot cost vs order](alpha_dot.png)"]
    (OUT / "results.md").write_text("\n".join(md) + "\n")
    (OUT / "results.txt").write_text(text + "\n")
    (OUT / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    progress(f"written: {OUT / 'results.md'}, results.txt, results.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())

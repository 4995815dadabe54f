"""python -m bench.outputs_scale [--agents 1000] [--duration 10]: what the outputs of one
continuous run of the directed ring (bench.scenarios.ring) cost, by part: the figures, the
time series, report.json; CPU seconds (time.process_time) and wall, the peak RSS of the
process, the points kept and the file sizes (docs/benchmarks.md, issue 21g).

Runs with whichever checkout is first on PYTHONPATH, so that a branch and main can be
measured in the same minutes. The build is cached in --build (default build/)."""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

from bench.scenarios import ring


def measure(fn):
    """(result, CPU seconds, wall seconds) of fn()."""
    c, w = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c, time.perf_counter() - w


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.outputs_scale", description=__doc__)
    p.add_argument("--agents", type=int, default=1000)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--build", type=Path, default=Path("build"))
    args = p.parse_args(argv)
    from sim import api, report
    from sim.figures import make_figures

    scn = ring(args.agents, args.duration)
    h = api.harness(scn, build_root=args.build)
    result, run_cpu, run_wall = measure(lambda: api.simulate(scn, compiled=h))
    rows = {"agents": args.agents, "load": os.getloadavg(), "run_cpu_s": run_cpu,
            "run_wall_s": run_wall, "recorded_points": len(result.times)}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        series = result.series()
        figs, rows["figures_cpu_s"], rows["figures_wall_s"] = measure(
            lambda: make_figures(series, folder))
        dumps = getattr(report, "dumps", None)
        text, rows["report_json_cpu_s"], _ = measure(
            lambda: dumps(result.summary) if dumps else json.dumps(
                report.json_safe(result.summary), indent=2))
        rows["report_json_bytes"] = len(text.encode())
        _, rows["timeseries_cpu_s"], rows["timeseries_wall_s"] = measure(
            lambda: series.save(folder / "timeseries.npz"))
        rows["timeseries_bytes"] = (folder / "timeseries.npz").stat().st_size
        import numpy as np
        with np.load(folder / "timeseries.npz") as data:
            rows["saved_points"] = len(data["t"])
        rows["figures"] = [f.name for f in figs]
    rows["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

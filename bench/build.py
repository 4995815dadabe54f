"""Table 6: build time vs N for directed rings, per-agent C vs structure-shared kernels.

For each ring size N (:func:`bench.scenarios.ring`: n = 2, d = 2, global bounds, one structure)
and each layout (codegen's ``agent``: one agent_<i>.c per agent; ``shared``: one kernel per
structure, fleet.c with the table and the wrappers, see codegen.kernels):

* codegen: ``export.generate`` plus writing the files, CPU seconds of this process and wall;
* compile: the simulator's compile of those C files (sim.integrate.build_shared_library:
  ``-O3 -fPIC -std=c99``, one object per file on every core, then the link), wall and the CPU
  seconds of the compiler processes.

python -m bench.build [--rings 10,100,1000] [--cap S] writes build/bench/build.json and .md.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from codegen import export
from sim.integrate import build_shared_library

from .common import OUT, load_text, progress
from .report import Table
from .scenarios import ring

LAYOUTS = export.LAYOUTS


@dataclass(frozen=True)
class BuildRow:
    agents: int
    layout: str
    c_files: int
    c_bytes: int
    kernels: int  # 0 for the per-agent layout
    codegen_cpu_s: float
    codegen_wall_s: float
    compile_cpu_s: float | None  # None: skipped (over the cap)
    compile_wall_s: float | None
    load: str

    @property
    def total_cpu_s(self) -> float | None:
        return None if self.compile_cpu_s is None else self.codegen_cpu_s + self.compile_cpu_s

    @property
    def total_wall_s(self) -> float | None:
        return None if self.compile_wall_s is None else (self.codegen_wall_s
                                                         + self.compile_wall_s)


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def measure(agents: int, layout: str, folder: Path, compile_it: bool = True) -> BuildRow:
    """Codegen (and compile) one ring in one layout, into folder/<layout>/."""
    scn = ring(agents)
    options = export.ExportOptions(layout=layout)
    cpu, wall = time.process_time(), time.perf_counter()
    gen = export.generate(scn, options)
    target = export.write(gen, folder / layout).directory
    codegen_cpu, codegen_wall = time.process_time() - cpu, time.perf_counter() - wall
    sources = sorted(target / f for f in gen.files
                     if f.endswith(".c") and f != "firmware_example.c")
    c_bytes = sum(len(gen.files[p.name].encode()) for p in sources)
    compile_cpu = compile_wall = None
    if compile_it:
        cpu, wall = _children_cpu(), time.perf_counter()
        build_shared_library(sources, target / "libagents.so", include_dirs=(target,))
        compile_cpu, compile_wall = _children_cpu() - cpu, time.perf_counter() - wall
    kernels = len(gen.kernels.kernels) if gen.kernels is not None else 0
    shutil.rmtree(target)
    return BuildRow(agents, layout, len(sources), c_bytes, kernels, codegen_cpu, codegen_wall,
                    compile_cpu, compile_wall, load_text())


def run(out: Path, sizes: list[int], cap_s: float = 400.0) -> list[BuildRow]:
    """Every size in both layouts; a layout's compile is skipped at a size where the linear
    extrapolation of its previous size's compile wall time exceeds ``cap_s``."""
    rows: list[BuildRow] = []
    folder = out / "build_rings"
    for layout in LAYOUTS:
        last: BuildRow | None = None
        for n in sorted(sizes):
            projected = (None if last is None or last.compile_wall_s is None
                         else last.compile_wall_s * n / last.agents)
            skip = projected is not None and projected > cap_s
            row = measure(n, layout, folder, compile_it=not skip)
            done = (f"skipped (projected {projected:.0f} s > cap)" if skip else
                    f"{row.compile_cpu_s:.2f} s CPU / {row.compile_wall_s:.2f} s wall")
            progress(f"  ring N = {n} {layout}: codegen {row.codegen_cpu_s:.2f} s CPU, "
                     f"compile {done}")
            rows.append(row)
            last = row
    shutil.rmtree(folder, ignore_errors=True)
    return rows


def table(rows: list[BuildRow]) -> Table:
    def f(v: float | None) -> str:
        return "skipped" if v is None else f"{v:.2f}"
    body = [[str(r.agents), r.layout, str(r.c_files), f"{r.c_bytes / 1e3:.0f}",
             str(r.kernels) if r.layout == "shared" else "-", f(r.codegen_cpu_s),
             f(r.codegen_wall_s), f(r.compile_cpu_s), f(r.compile_wall_s), f(r.total_wall_s)]
            for r in sorted(rows, key=lambda r: (r.agents, r.layout))]
    return Table("Table 6: build time vs N, directed rings (n = 2, d = 2, global bounds)",
                 ["N", "layout", "C files", "C [kB]", "kernels", "codegen CPU [s]",
                  "codegen wall [s]", "gcc CPU [s]", "gcc wall [s]", "total wall [s]"], body,
                 ["codegen: export.generate + write; gcc: sim's compile (-O3 -fPIC -std=c99, "
                  "one object per file on every core, then the link); one round each",
                  "agent: one agent_<i>.c per agent; shared: one kernel per structure + "
                  "fleet.c (table and wrappers), the same bits (tests/test_kernels.py)"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.build", description=__doc__.split("\n")[0])
    p.add_argument("--rings", default="10,100,1000", help="ring sizes (10,100,1000)")
    p.add_argument("--cap", type=float, default=400.0,
                   help="skip a compile projected above this many seconds (400)")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    progress(f"table 6: build time vs N; load average {load_text()}")
    rows = run(args.out, [int(v) for v in args.rings.split(",") if v.strip()], args.cap)
    t = table(rows)
    (args.out / "build.md").write_text(t.markdown() + "\n", encoding="utf-8")
    (args.out / "build.json").write_text(json.dumps([asdict(r) for r in rows], indent=1)
                                         + "\n", encoding="utf-8")
    print(t.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""python -m sim.campaign: a Monte-Carlo campaign of verified closed-loop runs on Dask.

Each run draws a start (and theta) from (seed, run index), is checked against the initial
constraint (an infeasible start is never simulated), runs on the compiled controllers and is
verified like ``python -m sim``; every run is repeated at every point of the [deployment]
grid. Exit codes: 0 every run passed; 3 the campaign completed and some run failed, was
undecided or started infeasible; 2 bad input (nothing run, nothing written); 130 interrupted
(finished batches are on disk: --resume runs the rest).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from codegen import export
from codegen.atomic import CAMPAIGN, check_output
from codegen.cli import (
    Parser,
    Terminated,
    folder_errors,
    integer,
    overlap_errors,
    run_main,
)
from codegen.errors import ScenarioError

from ..__main__ import project_folder, table
from ..simulate import INTEGRATORS, Settings
from .spec import Campaign, load
from .store import RUNS, Store
from .worker import Batch, Library

# Runs per task. A task costs the scheduler about 3 ms of this machine's CPU (measured: 1000
# empty tasks on a 2-worker LocalCluster, 2.8 ms each); a continuous paper_tree_global run
# costs 8 ms, so 32 runs per task keep the engine's share near 1%, while a batch in flight
# per worker stays small enough that an interrupt loses little and the last batches
# balance. Small campaigns use smaller batches (at least 4 per worker and grid point).
BATCH_SIZE = 32
BATCHES_PER_WORKER = 4
# Without --workers or --scheduler, a campaign of at most this many rows to run runs in the
# command's own process, without Dask: the local cluster's start (about 3 s of its processes'
# imports, measured) costs more than such a campaign's runs (a continuous paper_tree_global
# run takes 8 ms). The rows are the same (the same worker function, the same draws).
IN_PROCESS_ROWS = 16


def parser() -> Parser:
    """The command line of python -m sim.campaign."""
    p = Parser(prog="python -m sim.campaign", description=__doc__.split("\n\n")[0],
               epilog="Exit codes: 0 every run passed; 3 some run failed, was undecided or "
                      "infeasible; 2 bad input, nothing run; 130 interrupted (--resume "
                      "continues). The campaign file: "
                      "docs/campaigns.md (in the edgeform repository).")
    p.add_argument("file", type=Path, metavar="CAMPAIGN.toml")
    p.add_argument("--runs", type=integer("--runs", 1), metavar="N",
                   help="number of runs (default: the file's runs); run k keeps its draws")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=workers, metavar="K",
                       help="worker processes of the local cluster (default: one per core; "
                            f"without it, a campaign of at most {IN_PROCESS_ROWS} rows to run "
                            "runs in this process, with no cluster)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on an existing Dask cluster (e.g. tcp://host:8786); its "
                            "workers compile the shipped C into their own build cache "
                            "($EDGEFORM_BUILD, else the temporary directory)")
    p.add_argument("--batch-size", type=integer("--batch-size", 1), metavar="B",
                   help=f"runs per task (default {BATCH_SIZE}, smaller for small campaigns "
                        "so that every worker gets several)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted campaign in OUT/<name>/: run only the "
                        "missing rows")
    p.add_argument("--max-steps", type=integer("--max-steps", 1), default=Settings.max_steps,
                   metavar="S",
                   help="integrator step attempts before a run is given up as undecided "
                        f"(default {Settings.max_steps}, as python -m sim)")
    p.add_argument("--integrator", choices=INTEGRATORS, default=Settings.integrator,
                   help="continuous runs: dopri5, cvodes (SUNDIALS BDF, for stiff loops) or "
                        f"auto (default {Settings.integrator}, as python -m sim)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="parent folder; writes OUT/<name>/ (default: results/ in the working "
                        "folder)")
    p.add_argument("--generated", type=Path, default=None, metavar="DIR",
                   help="generated C to use when it is current (default: generated/ in "
                        "the working folder, else a fresh export)")
    p.add_argument("--build", type=Path, default=None, metavar="DIR",
                   help="cache of exported C and compiled libraries (default: build/ in the "
                        "working folder)")
    return p


def libraries(c: Campaign, generated: Path, build: Path, compile_here: bool
              ) -> dict[str, Library]:
    """One closed-loop library per precision in the grid, as sources (compiled into the
    shared build cache first when the workers run on this machine)."""
    from ..harness import agent_sources, compile_library, library_sources, link_order

    out = {}
    for real in sorted({p.real if p is not None else "double" for p in c.grid}):
        options = export.ExportOptions(real=real, controller=c.controller)
        folder, manifest, _note = agent_sources(c.scenario, options, generated, build)
        files = library_sources(c.scenario, manifest, folder)
        lib = Library(manifest["controller_sha256"], options, options.folder(c.scenario),
                      files, tuple(link_order(manifest, files)))
        if compile_here:
            compile_library(files, list(lib.sources), build / lib.folder)
        out[real] = lib
    return out


def batches(c: Campaign, missing: list[tuple[int, int]], size: int,
            libs: dict[str, Library], build_root: str | None, settings: Settings
            ) -> Iterator[Batch]:
    """The missing rows in order, in batches of at most ``size`` runs of one grid point."""
    by_point: dict[int, list[int]] = {}
    for g, k in missing:
        by_point.setdefault(g, []).append(k)
    for g, runs in by_point.items():
        point = c.grid[g]
        lib = libs[point.real if point is not None else "double"]
        for start in range(0, len(runs), size):
            yield Batch(c, g, tuple(runs[start:start + size]), lib, build_root, settings)


MAX_WORKERS_PER_CORE = 4  # more local worker processes than this only thrash the machine


def workers(text: str) -> int:
    """--workers: 1 .. 4 x the cores of this machine (each is a process with its own copy of
    the controllers; hundreds of them exhaust the machine before they start)."""
    value = integer("--workers", 1)(text)
    cap = MAX_WORKERS_PER_CORE * (os.cpu_count() or 1)
    if value > cap:
        raise argparse.ArgumentTypeError(f"--workers must be <= {cap} ({MAX_WORKERS_PER_CORE} "
                                         f"per core here), got {value}")
    return value


def batch_size(requested: int | None, missing: int, points: int, workers: int) -> int:
    """Runs per Dask task: the requested size, else BATCH_SIZE, fewer when a grid point's runs
    would give a worker under BATCHES_PER_WORKER batches."""
    if requested is not None:
        return requested
    per_point = math.ceil(missing / max(points, 1))
    return max(1, min(BATCH_SIZE, math.ceil(per_point / (BATCHES_PER_WORKER * workers))))


def finish(store: Store, timing: dict) -> dict:
    """The final files from every row on disk (``timing`` goes to progress.json only: the
    final files do not depend on it); the summary."""
    from .figures import pngs
    from .summary import final_files

    rows = store.sorted_rows()
    summary, files = final_files(store.campaign, rows, store.settings)
    files |= pngs(summary, rows)
    try:
        store.write_final(files)
        store.mark("complete", timing)
    except OSError as exc:  # a full disk: the record says so if it can
        with contextlib.suppress(OSError):
            store.mark("failed")
        raise CampaignOutputError(f"{exc.filename or store.folder}: {exc.strerror or exc}; "
                                  f"the {len(rows)} rows are in {store.folder / RUNS}, "
                                  "--resume writes the final files") from None
    return summary


class CampaignOutputError(ScenarioError):
    """The final files could not be written (a full disk): one line, exit 2."""

    def __init__(self, message: str) -> None:
        super().__init__("campaign", "output", message)


def print_summary(summary: dict, folder: Path) -> None:
    """The summary table of the campaign on stdout."""
    rows = []
    for p in summary["points"]:
        o = p["outcomes"]
        lo, hi = p["pass_rate_95"]
        m = p["min_normalized_margin"]["min"]
        rows.append([str(p["grid"]), p["label"], str(p["runs"]), str(o["passed"]),
                     str(o["failed"]), str(o["undecided"]), str(o["infeasible"]),
                     f"{p['pass_rate']:.3f} [{lo:.3f}, {hi:.3f}]",
                     "-" if m is None else f"{m:.4g}"])
    print(table(["grid", "setting", "runs", "passed", "failed", "undecided", "infeasible",
                 "pass rate [95% CI]", "min normalized"], rows))
    if summary["acceptance"]:
        a = summary["acceptance"]
        print(f"feasible_only: acceptance rate {a['rate']:.4g} ({a['accepted']} feasible "
              f"starts in {a['draws']} draws)")
    print(f"wrote {folder}/: runs.csv, summary.json, summary.md, figures, "
          f"{len(summary['worst'])} worst/ scenario file(s)")


def main(argv: list[str] | None = None) -> int:
    """Run (or resume) every given campaign; returns the exit code."""
    stores: list[Store] = []  # whose folder locks are released at the end
    try:
        return _main(argv, stores)
    finally:
        for store in stores:
            store.close()


def _main(argv: list[str] | None, stores: list[Store]) -> int:
    args = parser().parse_args(argv)
    out = args.out or project_folder("results")
    build = args.build or project_folder("build")
    for error in [*folder_errors(args.generated, build), *overlap_errors(out, build)]:
        raise error
    generated = args.generated or project_folder("generated")
    c = load(args.file)
    if args.runs is not None:
        c = c.with_runs(args.runs)
    settings = Settings(max_steps=args.max_steps, integrator=args.integrator)
    check_output(out, c.name, CAMPAIGN)
    resumed = Store.reopen(out, c, settings) if args.resume else None
    stores += [resumed] if resumed is not None else []
    if resumed is None:
        previous = Store.state(Path(out) / c.name)
        if previous not in (None, "complete"):
            print(f"note: {Path(out) / c.name} holds an {previous} campaign; starting over "
                  "(--resume would continue it)", flush=True)
    mode = ("continuous time" if not c.sampled else
            f"{len(c.grid)} deployment grid point(s)")
    print(f"campaign {c.name}: {c.runs} runs of {c.scenario.name}, {mode}", flush=True)
    # the figures' matplotlib (about 0.6 s of imports, needed at the end) loads in a thread of
    # its own while this one waits on gcc or the cluster's start
    threading.Thread(target=importlib.import_module, args=(f"{__package__}.figures",),
                     name="import-figures", daemon=True).start()

    from .engine import CampaignError, Progress, cluster, execute, in_process

    store = resumed
    progress = None
    if store is not None and not store.missing():  # finished: only the final files again
        summary = finish(store, store.timing)
        print_summary(summary, store.folder)
        return summary["exit_code"]
    from ..harness import private_cache

    libs: dict = {}

    def prepare() -> None:
        """The controllers, compiled while the cluster's processes start."""
        start = time.perf_counter()
        libs.update(libraries(c, generated, private_cache(build),
                              compile_here=args.scheduler is None))
        print(f"  controllers ready ({', '.join(libs)}): {time.perf_counter() - start:.2f} s",
              flush=True)

    todo = len(store.missing()) if store is not None else c.rows
    here = args.workers is None and args.scheduler is None and todo <= IN_PROCESS_ROWS
    try:
        with (in_process(prepare) if here else cluster(args.workers, args.scheduler,
                                                       prepare)) as cl:
            if store is None:
                store = Store.create(out, c, settings)
                stores.append(store)
            missing = store.missing()
            size = batch_size(args.batch_size, len(missing), len(c.grid), cl.workers)
            where = (f"in this process (at most {IN_PROCESS_ROWS} rows: no cluster)"
                     if cl.client is None else
                     f"on {cl.workers} worker(s) ({'local cluster' if cl.local else cl.address})")
            print(f"  {len(missing)} of {c.rows} rows to run {where}, {size} runs per batch",
                  flush=True)
            progress = Progress(c.name, c.rows, len(store.rows),
                                sum(bool(r["passed"]) for r in store.rows.values()),
                                sys.stderr)

            def done(rows: list[dict]) -> None:
                store.append(rows)
                progress.update(rows)

            started = time.perf_counter()
            execute(cl, batches(c, missing, size, libs, str(build) if cl.local else None,
                                settings), done)
            progress.close()
            seconds = time.perf_counter() - started
            timing = {"workers": cl.workers, "batch_size": size, "rows_run": len(missing),
                      "run_s": round(seconds, 3),
                      "rows_per_s": round(len(missing) / seconds, 3) if seconds else None}
    except (CampaignError, OSError) as exc:  # OSError: a full disk, an I/O error
        if progress is not None:
            progress.end()
        code = 1 if isinstance(exc, CampaignError) else 2
        why = exc if isinstance(exc, CampaignError) else (
            f"{exc.filename or 'output'}: {exc.strerror or exc}")
        if store is None:
            print(f"error: {why}; nothing written", file=sys.stderr)
            return code
        try:
            store.mark("failed")
        except OSError:  # the disk is still full: progress.json says running, unlocked
            pass
        print(f"error: {why}; {len(store.rows)} of {c.rows} rows are in "
              f"{store.folder / 'runs.csv'} (--resume runs the others)", file=sys.stderr)
        return code
    except (KeyboardInterrupt, Terminated) as exc:
        if store is not None:
            store.mark("interrupted")
        if isinstance(exc, Terminated):
            raise
        end = "\n" if sys.stderr.isatty() else ""  # below the bar and the terminal's ^C
        if store is None:
            print(f"{end}interrupted before the first run; nothing written", file=sys.stderr)
        else:
            print(f"{end}interrupted: {len(store.rows)} of {c.rows} rows are in "
                  f"{store.folder / 'runs.csv'}; --resume runs the other "
                  f"{c.rows - len(store.rows)}", file=sys.stderr)
        return 130
    summary = finish(store, timing)
    print_summary(summary, store.folder)
    return summary["exit_code"]


if __name__ == "__main__":
    sys.exit(run_main(main))

"""python -m sim FILE.toml... [--out DIR] [--force]: verified closed-loop simulation with the
compiled C controllers in the loop (SPEC sections 3-4).

Exit codes for one file: 0 every check passed; 2 bad input or infeasible initial state
(nothing written); 3 a verification check failed (report written). With several files a
summary table follows; an infeasible scenario is refused and listed, the exit code is 2 if
any file is invalid, else 3 if any run failed a check, else 0.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from codegen.design import fixes_text
from codegen.errors import ScenarioError
from codegen.scenario import Scenario, load

from .simulate import Settings


def infeasible_message(scn: Scenario) -> str:
    """The one error line for an infeasible initial state: every violation and the fix."""
    parts = [f"edge {v.edge} axis {v.axis}: e~(0) = {v.error:.6g} not in ({v.lower:.6g}, "
             f"{v.upper:.6g})" for v in scn.initial_violations()]
    return (f"{scn.path}: initial.positions: the initial state violates the initial constraint "
            f"P(-delta_lower beta0) < e~_k(0) < P(delta_upper beta0) on {len(parts)} edge/axis "
            f"pair(s): {'; '.join(parts)}; {fixes_text(scn)} (or run with --force)")


def _row(cells: list[str], widths: list[int]) -> str:
    return "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()


def summary_table(rows: list[list[str]]) -> str:
    head = ["scenario", "feasible", "passed", "min margin", "final error", "max |u|", "wall [ms]"]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    rule = ["-" * w for w in widths]
    return "\n".join(_row(r, widths) for r in [head, rule, *rows])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim", description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE.toml")
    parser.add_argument("--out", type=Path, default=Path("results"),
                        help="parent folder; writes OUT/<name>/ (default: results)")
    parser.add_argument("--force", action="store_true",
                        help="simulate even if the initial state violates the initial constraint")
    parser.add_argument("--rtol", type=float, default=Settings.rtol)
    parser.add_argument("--atol", type=float, default=Settings.atol)
    parser.add_argument("--generated", type=Path, default=Path("generated"),
                        help="where to look for current generated C (default: generated)")
    parser.add_argument("--build", type=Path, default=Path("build"),
                        help="folder for compiled libraries (default: build)")
    args = parser.parse_args(argv)
    if not (args.rtol > 0 and args.atol > 0):
        parser.error("--rtol and --atol must be > 0")
    try:
        scenarios = [load(f) for f in args.files]
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from . import report  # after validation: matplotlib is slow to import
    from .harness import build
    from .simulate import run

    settings = Settings(rtol=args.rtol, atol=args.atol, force=args.force)
    many = len(scenarios) > 1
    codes, rows = [], []
    for scn in scenarios:
        if scn.initial_violations() and not args.force:
            print(f"error: {infeasible_message(scn)}", file=sys.stderr)
            codes.append(2)
            rows.append([scn.name, "no", "refused", "-", "-", "-", "-"])
            continue
        start = time.perf_counter()
        print(f"sim {scn.name}: compiling {scn.agents} controllers ...", end="", flush=True)
        harness = build(scn, args.generated, args.build)
        print(f" {time.perf_counter() - start:.2f} s; integrating {scn.duration:g} s ...",
              end="", flush=True)
        result = run(scn, settings, harness=harness)
        print(f" {result.wall_time_s * 1e3:.1f} ms, {result.summary['rhs_evals']} rhs; "
              "writing figures ...", end="", flush=True)
        folder = report.write(result, args.out)
        s = result.summary
        print(f" {folder}  {'PASSED' if result.passed else 'FAILED'}")
        for c in result.checks:
            print(f"  {'ok  ' if c.passed else 'FAIL'} {c.name}: {c.detail}")
        codes.append(0 if result.passed else 3)
        rows.append([scn.name, "yes" if s["feasible"] else "no (forced)",
                     "yes" if result.passed else "NO", f"{s['min_margin']:.4g}",
                     f"{s['final_max_abs_error']:.3g}", f"{s['max_abs_u']:.4g}",
                     f"{s['wall_time_s'] * 1e3:.1f}"])
    if not many:
        return codes[0]
    print()
    print(summary_table(rows))
    return 3 if 3 in codes else 0


if __name__ == "__main__":
    sys.exit(main())

"""python -m codegen FILE.toml... [--out DIR] [--alpha-dot taylor|forward] [--real double|float]
[--check] (SPEC section 3)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import export
from .derivatives import METHODS
from .design import design_report
from .errors import ScenarioError
from .scenario import load


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m codegen",
        description="Generate one C controller per agent from edgeform scenario files.")
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE.toml")
    parser.add_argument("--out", type=Path, default=Path("generated"),
                        help="parent folder; writes OUT/<name>/ (default: generated)")
    parser.add_argument("--alpha-dot", choices=METHODS, default="taylor",
                        help="time-derivative method for the virtual controls (default: taylor)")
    parser.add_argument("--real", choices=export.REALS, default="double",
                        help="C floating-point type (default: double)")
    parser.add_argument("--prefix", default="",
                        help="prepended to every C symbol (<prefix>agent_<i>), so that two "
                             "scenarios link into one binary (default: none)")
    parser.add_argument("--controller", choices=tuple(export.CONTROLLERS), default="edge",
                        help="edge: the paper's controller (default); consensus: the "
                             "consensus-error baseline, into OUT/<name>_consensus/")
    parser.add_argument("--check", action="store_true",
                        help="print the design report only; write nothing")
    args = parser.parse_args(argv)
    try:
        options = export.ExportOptions(args.alpha_dot, args.real, args.prefix, args.controller)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        scenarios = [load(f) for f in args.files]
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        print(f"error: {args.files[names.index(dup)]}: name: {dup!r} is used by more than one "
              "of the given files; each names its own output folder", file=sys.stderr)
        return 2

    if args.check:
        for k, scn in enumerate(scenarios):
            report = design_report(scn)
            print(("\n" if k else "") + report.text)
            for w in report.warnings:
                print(f"warning: {w}", file=sys.stderr)
        return 0

    generated = []
    for scn in scenarios:  # every file first, so that a refused one leaves nothing written
        start = time.perf_counter()
        print(f"codegen {scn.name}: {scn.agents} agents, n = {scn.order}, d = {scn.dim}, "
              f"alpha-dot {args.alpha_dot}, {args.real} ...", end="", flush=True)
        try:
            generated.append((export.generate(scn, options), time.perf_counter() - start))
        except ScenarioError as exc:
            print(" refused", flush=True)
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(" generated", flush=True)
    for gen, seconds in generated:
        start = time.perf_counter()
        written = export.write(gen, args.out)
        print(f"  wrote {written.directory} ({len(written.files)} files) in "
              f"{seconds + time.perf_counter() - start:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

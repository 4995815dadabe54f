"""python -m codegen: one C controller per agent from edgeform scenario files (docs/commands.md).

Writes OUT/<name>/ for each file (OUT/<name>_consensus/ for the baseline): agent_<i>.c/.h, the
manifest, a Makefile (host and cortex-m4f libraries) and a firmware example. --check prints
the design report and writes nothing. Exit codes: 0 done; 2 bad input (every bad file of a
batch is reported, and nothing is written).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from . import export
from .atomic import GENERATED, check_output
from .cli import Parser, duplicate_names, folder, print_errors, project_folder, run_main
from .derivatives import METHODS
from .design import design_report
from .errors import ScenarioError
from .scenario import load


def parser() -> Parser:
    """The command line of python -m codegen."""
    p = Parser(prog="python -m codegen", description=__doc__.split("\n\n")[0],
               epilog="The scenario file: docs/scenario-file.md; the commands and exit "
                      "codes: docs/commands.md (in the edgeform repository).")
    p.add_argument("files", nargs="+", type=Path, metavar="FILE.toml")
    p.add_argument("--out", type=folder("--out"), default=None,
                   help="parent folder; writes OUT/<name>/ (default: generated/ in the working "
                        "folder)")
    p.add_argument("--alpha-dot", choices=METHODS, default="taylor",
                   help="time-derivative method for the virtual controls (default: taylor)")
    p.add_argument("--real", choices=export.REALS, default="double",
                   help="C floating-point type (default: double)")
    p.add_argument("--prefix", default="",
                   help="prepended to every C symbol (<prefix>agent_<i>), so that two scenarios "
                        "link into one binary (default: none)")
    p.add_argument("--controller", choices=tuple(export.CONTROLLERS), default="edge",
                   help="edge: the paper's controller (default); consensus: the "
                        "consensus-error baseline, into OUT/<name>_consensus/")
    p.add_argument("--layout", choices=export.LAYOUTS, default="agent",
                   help="agent: one self-contained agent_<i>.c per agent (default); shared: "
                        "one kernel per agent structure, a table of each agent's numbers and "
                        "thin agent_<i> wrappers in fleet.c, the same bits (docs/c-interface.md)")
    p.add_argument("--check", action="store_true",
                   help="print the design report only; write nothing")
    return p


def main(argv: list[str] | None = None) -> int:
    """Generate (or --check) every given scenario; returns the exit code."""
    p = parser()
    args = p.parse_args(argv)
    try:
        options = export.ExportOptions(args.alpha_dot, args.real, args.prefix, args.controller,
                                       args.layout)
    except ValueError as exc:
        p.error(str(exc))
    out = args.out or project_folder("generated")
    scenarios, errors = [], []
    for f in args.files:
        try:
            scenarios.append(load(f))
        except ScenarioError as exc:
            errors.append(exc)
    errors += duplicate_names(scenarios)
    if args.check:
        if errors:
            print_errors(errors)
            return 2
        for k, scn in enumerate(scenarios):
            report = design_report(scn)
            print(("\n" if k else "") + report.text)
            for w in report.warnings:
                print(f"warning: {w}", file=sys.stderr)
        return 0
    for scn in scenarios:
        try:
            check_output(out, options.folder(scn), GENERATED)
        except ScenarioError as exc:
            errors.append(exc)
    if errors:
        print_errors(errors)
        return 2

    generated = []
    for scn in scenarios:  # every file first, so that a refused one leaves nothing written
        start = time.perf_counter()
        print(f"codegen {scn.name}: {scn.agents} agents, n = {scn.order}, d = {scn.dim}, "
              f"alpha-dot {args.alpha_dot}, {args.real}, controller {args.controller} ...",
              end="", flush=True)
        try:
            generated.append((export.generate(scn, options), time.perf_counter() - start))
        except ScenarioError as exc:
            print(" refused", flush=True)
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(" generated", flush=True)
    for gen, seconds in generated:
        start = time.perf_counter()
        written = export.write(gen, out)
        print(f"  wrote {written.directory} ({len(written.files)} files) in "
              f"{seconds + time.perf_counter() - start:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))

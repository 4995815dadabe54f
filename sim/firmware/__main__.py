"""python -m sim.firmware FILE.toml... [--out DIR] [--build DIR] [--agents I,J] [--real R]:
every agent cross-compiled for an Arm Cortex-M4F, run on QEMU's mps2-an386, checked against
the host, sized (docs/firmware.md); writes DIR/<name>/firmware.json and firmware.md.

Exit codes: 0 every check passed; 2 bad input, or the toolchain is missing and cannot be
installed here (the message gives the command), or a tool failed (a link that does not fit the
board's memory, QEMU hanging or printing something else; one line says which, and nothing is
written); 3 a check failed (files written).
"""

from __future__ import annotations

import sys
from pathlib import Path

from codegen.atomic import RESULTS, check_output
from codegen.cli import (
    Parser,
    duplicate_names,
    folder,
    folder_errors,
    overlap_errors,
    print_errors,
    project_folder,
    run_main,
)
from codegen.errors import ScenarioError
from codegen.scenario import load

from . import toolchain


def main(argv: list[str] | None = None) -> int:
    """Check every given scenario on the emulated board; returns the exit code."""
    parser = Parser(prog="python -m sim.firmware", description=__doc__.split("\n\n")[0],
                    epilog="See docs/firmware.md and docs/c-interface.md (in the "
                           "edgeform repository).")
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE.toml")
    parser.add_argument("--out", type=folder("--out"), default=None,
                        help="parent folder; writes OUT/<name>/firmware.{json,md} "
                             "(default: results/ in the working folder)")
    parser.add_argument("--build", type=folder("--build"), default=None,
                        help="folder for the builds (default: build/ in the working folder)")
    parser.add_argument("--generated", type=folder("--generated"), default=None,
                        help="generated C the closed-loop run may reuse (default: "
                             "generated/ in the working folder)")
    parser.add_argument("--agents", type=str, default=None,
                        help="comma-separated agent ids (default: every agent)")
    parser.add_argument("--real", choices=("double", "float"), action="append",
                        help="precision (repeatable; default: both)")
    args = parser.parse_args(argv)
    args.out = args.out or project_folder("results")
    args.build = args.build or project_folder("build")
    scenarios, errors = [], []
    errors += folder_errors(args.generated, args.build) + overlap_errors(args.out, args.build)
    args.generated = args.generated or project_folder("generated")
    for f in args.files:
        try:
            scenarios.append(load(f))
        except ScenarioError as exc:
            errors.append(exc)
    errors += duplicate_names(scenarios)
    for scn in scenarios:  # firmware.json and firmware.md go into OUT/<name>/
        try:
            check_output(args.out, scn.name, RESULTS)
        except ScenarioError as exc:
            errors.append(exc)
    agents = None
    if args.agents is not None:
        parts = [a.strip() for a in args.agents.split(",")]
        if all(part.isascii() and part.isdigit() for part in parts):
            agents = sorted({int(a) for a in parts})
        else:
            errors.append(ScenarioError("command line", "--agents", "must be comma-separated "
                                        f"agent numbers, got {args.agents!r}"))
        for scn in scenarios:
            wrong = [a for a in agents or () if not 1 <= a <= scn.agents]
            if wrong:
                errors.append(ScenarioError(scn.path, "--agents", f"agent(s) {wrong} out of "
                                                                  f"range; agents are "
                                                                  f"1..{scn.agents}"))
    if errors:
        print_errors(errors)
        return 2
    try:
        tools = toolchain.ensure(log=lambda m: print(m, flush=True))
    except toolchain.ToolchainMissing as exc:
        print(f"error: toolchain: {exc}", file=sys.stderr)
        return 2

    try:
        return _measure(scenarios, args, tools, agents)
    except toolchain.ToolFailed as exc:  # a hang, a crash, garbage, a link failure: one line
        print(f"error: {exc}; firmware.json was not written", file=sys.stderr)
        return 2


def _measure(scenarios: list, args, tools: toolchain.Tools, agents: list[int] | None) -> int:
    from . import fleet, pil, report

    code = 0
    tables = []
    for scn in scenarios:
        print(f"firmware {scn.name}: {scn.agents} agents, n = {scn.order}, d = {scn.dim}; "
              "closed-loop run ...", flush=True)
        recording = pil.closed_loop(scn, args.generated, args.build)
        result = pil.measure(scn, tools, args.build, recording, agents,
                             tuple(dict.fromkeys(args.real or pil.REALS)),
                             log=lambda m: print(m, flush=True))
        fleets = [] if agents is not None else [
            fleet.check(scn, tools, Path(args.build) / "firmware" / "fleet", real)
            for real in tuple(dict.fromkeys(args.real or pil.REALS))]
        for f in fleets:
            print(f"  {fleet.describe(f)}", flush=True)
        written = report.write(result, tools, args.out, {"fleet": [fleet.as_dict(f)
                                                                   for f in fleets]})
        print(f"  wrote {written / 'firmware.json'} and firmware.md in {result.seconds:.1f} s: "
              f"{'PASSED' if result.passed else 'FAILED'}")
        tables.append(f"{scn.name}\n{report.table(result)}")
        code = max(code, 0 if result.passed and all(f.passed for f in fleets) else 3)
    print()
    print("\n\n".join(tables))
    return code


if __name__ == "__main__":
    sys.exit(run_main(main))

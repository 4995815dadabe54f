"""python -m bench.firmware [--orders 2-8] [--out DIR]: the two-neighbour agent of table 1
(agent 1 of the paper's undirected pentagon lifted to order n, d = 2, sqrt, friction) on the
emulated Cortex-M4F, float and double: flash, stack, instructions and time per call, and its
agreement with the host (200 seeded random inputs inside the funnel per build).

Writes DIR/firmware_orders.json and .md (default build/bench/)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sim.firmware import pil, toolchain

from .scenarios import pentagon_order

AGENT = 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.firmware")
    parser.add_argument("--orders", default="2-8", help="n range, e.g. 2-8 (default)")
    parser.add_argument("--out", type=Path, default=Path("build/bench"))
    parser.add_argument("--build", type=Path, default=Path("build"))
    args = parser.parse_args(argv)
    lo, hi = (int(v) for v in args.orders.split("-"))
    try:
        tools = toolchain.ensure()
    except toolchain.ToolchainMissing as exc:
        print(f"error: toolchain: {exc}", file=sys.stderr)
        return 2
    head = ["n", "real", "flash B", "(agent)", "RAM B", "stack B static", "stack B measured",
            "instr/call max", "mean", "us/call >= (168 MHz)", "max diff u", "of bound",
            "__aeabi_d*", "passed"]
    rows, entries = [], []
    for n in range(lo, hi + 1):
        scn = pentagon_order(n)
        result = pil.measure(scn, tools, args.build, None, agents=[AGENT])
        for a in result.agents:
            own = sum(v for k, v in a.footprint.by_part.get("agent", {}).items() if k != ".bss")
            rows.append([str(n), a.real, str(a.footprint.flash), str(own), str(a.footprint.ram),
                         str(a.stack_static.bytes), str(a.stack_measured),
                         str(a.instructions[2]), f"{a.instructions[1]:.0f}",
                         f"{a.microseconds:.2f}", f"{a.comparison.max_error['u']:.2g}",
                         f"{a.comparison.max_ratio:.2g}",
                         ("none" if not a.double_helpers else "yes") if a.real == "float"
                         else ("yes" if a.double_helpers else "no"),
                         "yes" if a.passed else "NO"])
            entries.append({"order": n, "real": a.real, "flash_bytes": a.footprint.flash,
                            "agent_flash_bytes": own, "static_ram_bytes": a.footprint.ram,
                            "stack_bytes_static": a.stack_static.bytes,
                            "stack_bytes_measured": a.stack_measured,
                            "instructions_per_call": list(a.instructions),
                            "time_per_call_us_lower_bound": a.microseconds,
                            "max_difference_u": a.comparison.max_error["u"],
                            "bound_ratio": a.comparison.max_ratio, "passed": a.passed})
            print(" | ".join(rows[-1]), flush=True)
    table = "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
                       *("| " + " | ".join(r) + " |" for r in rows)])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "firmware_orders.md").write_text(table + "\n", encoding="utf-8")
    (args.out / "firmware_orders.json").write_text(json.dumps(entries, indent=2) + "\n",
                                                   encoding="utf-8")
    print(table)
    return 0 if all(e["passed"] for e in entries) else 3


if __name__ == "__main__":
    sys.exit(main())

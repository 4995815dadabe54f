"""results/<name>/firmware.json and firmware.md (SPEC section 7). Only these two files are
written into the folder (shared with the simulation report), each through a temporary file
in the same folder and an atomic rename; nothing else there is touched."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import casadi as ca
import unicorn

from codegen import __version__, export
from codegen.atomic import write_file
from codegen.export import ARM_CFLAGS

from .accuracy import DOUBLE_RTOL, FLOAT_FACTOR
from .pil import CLOCK_HZ, AgentFirmware, ScenarioFirmware
from .program import BOARD, STACK_BYTES
from .toolchain import Tools

METHOD = {
    "flash_bytes": "text + rodata + data initialisers of the agent's object and of every "
                   "library member (libm, libc, libgcc) it pulls in, from the linker map",
    "static_ram_bytes": "data + bss of the same (the agent's own is 0; newlib's libm sets "
                        "errno in libc's reent structure)",
    "stack_bytes_static": "deepest sum of frames from the agent's entry through the call "
                          "graph: GCC -fstack-usage frames for the agent's functions, "
                          "disassembled pushes and sp subtractions for library code",
    "stack_bytes_measured": "the stack below the agent's entry sp painted with 0xDEADBEEF "
                            "before each call, the lowest overwritten word after it; max "
                            "over the calls",
    "instructions_per_call": "the same ELF in the unicorn emulator (Cortex-M4 with FPU), "
                             "Thumb instructions issued from the agent's first instruction "
                             "to its return, including callees and instructions skipped by "
                             "an IT condition; checked on calibration loops of exactly "
                             "2 n + 1 and 5 n + 1 instructions; min / mean / max over the "
                             "inputs",
    "time_per_call_us_lower_bound": f"max instructions / {CLOCK_HZ / 1e6:g} MHz: a lower "
                                    "bound (at least one cycle per instruction; soft-float "
                                    "double, divisions and flash wait states take more)",
    "max_difference": f"to the host's CasADi evaluation at the same inputs, per output: "
                      f"normwise ||c - py||_inf / max(1, ||py||_inf) and absolute; allowed: "
                      f"double max({DOUBLE_RTOL:g}, {FLOAT_FACTOR:g} max(1, kappa) 2^-53), "
                      f"float {FLOAT_FACTOR:g} max(1, kappa) 2^-24, kappa the componentwise "
                      "condition number at that input (bound_ratio: the largest error / "
                      "allowed; growth: the largest error / (max(1, kappa) u))",
    "double_helpers": "__aeabi_d* and __aeabi_*2d symbols the agent's object references "
                      "(arm-none-eabi-nm -u); a float agent must have none",
}


def _version(cmd: list[str]) -> str:
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30).stdout
    except OSError:
        return "unknown"
    return out.splitlines()[0].strip() if out else "unknown"


def agent_entry(a: AgentFirmware) -> dict:
    """One agent's entry of firmware.json."""
    c = a.comparison
    return {
        "agent": a.agent, "function": a.function, "real": a.real,
        "neighbours": list(a.neighbours), "inputs": a.rows,
        "flash_bytes": a.footprint.flash, "flash_by_part": a.footprint.by_part,
        "library_members": list(a.footprint.members),
        "static_ram_bytes": a.footprint.ram,
        "stack_bytes_static": a.stack_static.bytes,
        "stack_static_path": list(a.stack_static.path),
        "stack_static_bounded": a.stack_static.bounded,
        "stack_static_note": a.stack_static.why,
        "stack_bytes_measured": a.stack_measured,
        "instructions_per_call": {"min": a.instructions[0], "mean": round(a.instructions[1], 1),
                                  "max": a.instructions[2]},
        "time_per_call_us_lower_bound": round(a.microseconds, 3),
        "max_difference": {k: {"normwise": c.max_error[k], "absolute": c.max_abs_error[k]}
                           for k in c.max_error},
        "bound_ratio": c.max_ratio, "worst": c.worst,
        "growth": c.max_growth, "max_condition": c.max_kappa,
        "double_helpers": list(a.double_helpers), "calls_double_helper": bool(a.double_helpers),
        "checks": a.checks, "passed": a.passed,
    }


def document(result: ScenarioFirmware, tools: Tools) -> dict:
    """firmware.json: the target, the tools, and every agent's measurements."""
    keys = {real: export.controller_key(result.scenario, export.ExportOptions(real=real))
            for real in dict.fromkeys(a.real for a in result.agents)}
    return {
        "scenario": result.scenario.name, "generator": f"edgeform {__version__}",
        # the controllers measured: a new simulation report keeps this file only beside the
        # same controller (codegen.atomic.RESULTS)
        "controller_sha256": keys.get("double", next(iter(keys.values()), None)),
        "controller_sha256_by_real": keys,
        "passed": result.passed,
        "target": {"board": f"QEMU {BOARD} (Cortex-M4 with FPU)", "flags": ARM_CFLAGS,
                   "clock_hz": CLOCK_HZ, "test_program_stack_bytes": STACK_BYTES},
        "tools": {"gcc": _version([tools.gcc, "--version"]),
                  "qemu": _version([tools.qemu, "--version"]),
                  "unicorn": unicorn.__version__, "casadi": ca.__version__,
                  "libm": str(tools.libm)},
        "inputs": {"random_inside_funnel": 200, "closed_loop": result.recording},
        "method": METHOD, "seconds": round(result.seconds, 2),
        "agents": [agent_entry(a) for a in result.agents],
    }


def table(result: ScenarioFirmware) -> str:
    """The per-agent table the command prints and firmware.md holds."""
    head = ["agent", "real", "nbrs", "flash B", "(agent)", "RAM B", "stack B static",
            "stack B measured", "instr/call min", "mean", "max", "us/call >=",
            "max diff to host (u)", "of bound", "__aeabi_d*", "passed"]
    rows = []
    for a in result.agents:
        agent_bytes = sum(v for k, v in a.footprint.by_part.get("agent", {}).items()
                          if k != ".bss")
        rows.append([str(a.agent), a.real, str(len(a.neighbours)), str(a.footprint.flash),
                     str(agent_bytes), str(a.footprint.ram), str(a.stack_static.bytes),
                     str(a.stack_measured), str(a.instructions[0]), f"{a.instructions[1]:.0f}",
                     str(a.instructions[2]), f"{a.microseconds:.2f}",
                     f"{a.comparison.max_error['u']:.2g}", f"{a.comparison.max_ratio:.2g}",
                     (", ".join(a.double_helpers) or "none") if a.real == "float" else
                     ("yes" if a.double_helpers else "no"), "yes" if a.passed else "NO"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def markdown(result: ScenarioFirmware, doc: dict) -> str:
    """firmware.md: how it was measured and the table."""
    out = [f"# {result.scenario.name} on an Arm Cortex-M4F", "",
           f"{'PASSED' if result.passed else 'FAILED'}: every agent in float and double, "
           f"built with `{ARM_CFLAGS}`, run on {doc['target']['board']} and compared with the "
           "host's CasADi evaluation.", "",
           "Inputs per agent: 200 seeded random points inside the funnel"
           + (f", and samples of the {result.recording} (evenly spaced, plus the smallest "
              "margins)." if result.recording else " (no closed-loop run: infeasible initial "
                                                   "state)."), "",
           table(result), "",
           "For double, `__aeabi_d*` says whether the agent calls the soft-float double "
           "helpers (it must, the FPU is single precision); for float it lists them (there "
           "must be none).", "", "## How each column is measured", ""]
    out += [f"- **{k}**: {v}" for k, v in METHOD.items()]
    failed = [(a, k) for a in result.agents for k, v in a.checks.items() if not v]
    if failed:
        out += ["", "## Failed checks", ""]
        out += [f"- agent {a.agent} ({a.real}): {k}; {a.comparison.worst}" for a, k in failed]
    return "\n".join(out) + "\n"


def write(result: ScenarioFirmware, tools: Tools, out: Path, extra: dict | None = None
          ) -> Path:
    """results/<name>/firmware.json and firmware.md; returns the folder. ``extra``: more
    keys of firmware.json (the fleet image's check, sim.firmware.fleet)."""
    folder = Path(out) / result.scenario.name
    folder.mkdir(parents=True, exist_ok=True)
    doc = document(result, tools) | (extra or {})
    write_file(folder / "firmware.json",
               (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode("utf-8"))
    write_file(folder / "firmware.md", markdown(result, doc).encode("utf-8"))
    return folder

"""The processor-in-the-loop program: the generated Makefile's ``cortex-m4f`` library, a
bare-metal test program around one agent (templates/), and its run on QEMU's mps2-an386.

Inputs travel compiled in, as const arrays of hexadecimal floating constants (exact in both
precisions); outputs come back over semihosting as the hexadecimal bit patterns of each
casadi_real (exact). Nothing is rounded on the way in either direction.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from codegen.export import ARM_CFLAGS, ARM_TARGET_FLAGS
from codegen.templating import render

from .inputs import Inputs
from .toolchain import ToolFailed, Tools, failure_line, run

TEMPLATES = Path(__file__).resolve().parent / "templates"
BOARD = "mps2-an386"
STACK_BYTES = 64 * 1024  # the test program's stack: far above any agent's need (measured)
#: the test program's own code: the project's strict flags, and no library calls of its own
#: (GCC would otherwise turn its copy loops into memcpy), so that every library member in
#: the link map was pulled in by the agent.
HARNESS_FLAGS = [*ARM_CFLAGS.split(), "-fno-tree-loop-distribute-patterns", "-fno-builtin"]
LIBRARIES = ["-Wl,--start-group", "-lm", "-lc", "-lgcc", "-Wl,--end-group"]
MAKE_TIMEOUT_S = 900  # the Arm library of every agent
QEMU_TIMEOUT_S = 120  # one agent's test program (about a second normally); a hang ends the run


@dataclass(frozen=True)
class Program:
    """One agent's linked test program."""

    function: str
    real: str
    directory: Path
    elf: Path
    map: Path
    library: Path  # lib<name>_cortex-m4f.a that it links
    rows: int


@dataclass(frozen=True)
class Emulated:
    """What the program printed: per row, status, stack bytes and the three outputs."""

    status: np.ndarray  # (K,)
    stack: np.ndarray  # (K,) bytes below the callee's entry sp, from the painted stack
    outputs: list[np.ndarray]  # u (K, d), theta_hat_dot (K, nu), margin (K, 1)
    stdout: str


def _clean_env() -> dict[str, str]:
    """The environment without make and compiler variables that would override the Makefile."""
    drop = ("CC", "CFLAGS", "AR", "ARM_CC", "ARM_AR", "ARM_CFLAGS", "ARM_EXTRA", "MAKEFLAGS",
            "MFLAGS", "MAKELEVEL")
    return {k: v for k, v in os.environ.items() if k not in drop}


def build_library(generated: Path, lib_name: str, tools: Tools) -> Path:
    """``make cortex-m4f`` of a generated folder (with -fstack-usage added through ARM_EXTRA,
    which changes no code): lib<lib_name>_cortex-m4f.a and one .su file per agent."""
    cmd = ["make", "-C", str(generated), f"-j{max(os.cpu_count() or 1, 2)}", "cortex-m4f",
           f"ARM_CC={tools.gcc}", f"ARM_AR={tools.ar}", "ARM_EXTRA=-fstack-usage"]
    # make and its compilers in a process group of their own: on a signal or a timeout the
    # whole group stops (killing make alone left gcc and ar writing into the folder)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_clean_env(), start_new_session=True)
    try:
        out, err = proc.communicate(timeout=MAKE_TIMEOUT_S)
    except BaseException as exc:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        if isinstance(exc, subprocess.TimeoutExpired):
            raise ToolFailed(f"make cortex-m4f in {generated} did not finish within "
                             f"{MAKE_TIMEOUT_S:g} s (it hung)") from None
        raise
    if proc.returncode != 0:
        raise ToolFailed(failure_line(cmd, proc.returncode, f"{out[-2000:]}{err[-4000:]}"),
                         f"`{' '.join(cmd)}` failed:\n{out[-2000:]}{err[-4000:]}")
    return generated / library_file(lib_name)


def library_file(lib_name: str) -> str:
    """The file name of the generated Makefile's cortex-m4f library."""
    return f"lib{lib_name}_cortex-m4f.a"


def c_constant(value: float, real: str) -> str:
    """An exact C constant of a value that the precision holds."""
    if not np.isfinite(value):
        raise ValueError(f"input {value!r} is not finite: the test program takes finite inputs")
    return float(value).hex() + ("f" if real == "float" else "")


def _rows(matrix: np.ndarray, real: str) -> str:
    """One initializer row per input row; "{0}"-like rows for an input of size 0."""
    lines = []
    for row in np.atleast_2d(matrix):
        body = ", ".join(c_constant(v, real) for v in row) or c_constant(0.0, real)
        lines.append(f"  {{{body}}},")
    return "\n".join(lines)


def program_source(banner: str, function: str, real: str, inputs: Inputs) -> str:
    """pil_main.c for one agent and its inputs (already held exactly by ``real``)."""
    d_out = 64  # per value: a space and up to 16 hexadecimal digits, with room to spare
    return render(TEMPLATES / "pil_main.c.in", {
        "banner": banner, "fn": function, "real": real, "rows": len(inputs),
        "real_bytes": 8 if real == "double" else 4,
        "t_rows": "\n".join(f"  {c_constant(v, real)}," for v in inputs.t),
        "x_rows": _rows(inputs.x, real), "x_nbr_rows": _rows(inputs.x_nbr, real),
        "theta_hat_rows": _rows(inputs.theta_hat, real),
        "line_bytes": 64 + d_out * (inputs.x.shape[1] + inputs.theta_hat.shape[1] + 2)})


def build_program(directory: Path, generated: Path, library: Path, banner: str, function: str,
                  real: str, inputs: Inputs, tools: Tools) -> Program:
    """Write, compile and link the test program of one agent into ``directory``."""
    directory, generated, library = (Path(p).resolve() for p in (directory, generated, library))
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    (directory / "pil_main.c").write_text(program_source(banner, function, real, inputs),
                                          encoding="utf-8")
    shutil.copyfile(TEMPLATES / "startup.S", directory / "startup.S")
    (directory / "link.ld").write_text(render(TEMPLATES / "link.ld.in", {
        "banner": banner, "stack_bytes": STACK_BYTES}), encoding="utf-8")
    run([tools.gcc, *HARNESS_FLAGS, "-fstack-usage", "-I", generated, "-c", "pil_main.c", "-o",
         "pil_main.o"], cwd=directory)
    run([tools.gcc, *ARM_TARGET_FLAGS.split(), "-c", "startup.S", "-o", "startup.o"],
        cwd=directory)
    run([tools.gcc, *ARM_TARGET_FLAGS.split(), "-nostartfiles", "-T", "link.ld",
         "-Wl,--gc-sections", "-Wl,-Map=pil.map", "-Wl,--no-warn-rwx-segments", "-o", "pil.elf",
         "startup.o", "pil_main.o", library, *LIBRARIES], cwd=directory)
    return Program(function, real, directory, directory / "pil.elf", directory / "pil.map",
                   library, len(inputs))


def qemu_command(tools: Tools, elf: Path, args: tuple[str, ...] = ()) -> list[str]:
    """QEMU with no display, monitor or serial port; semihosting output on stdout; ``args``:
    the program's semihosting command line (the fleet image reads its agent id there)."""
    extra = "".join(f",arg={a}" for a in args)
    return [tools.qemu, "-M", BOARD, "-display", "none", "-monitor", "none", "-serial", "none",
            "-chardev", "stdio,id=pil", "-semihosting-config",
            f"enable=on,target=native,chardev=pil{extra}", "-kernel", str(elf)]


def _decode(token: str, real: str) -> float:
    bits = int(token, 16)
    if real == "double":
        return struct.unpack("<d", struct.pack("<Q", bits))[0]
    return struct.unpack("<f", struct.pack("<I", bits))[0]


def emulate(program: Program, tools: Tools, sizes: tuple[int, int],
            args: tuple[str, ...] = ()) -> Emulated:
    """Run the program on the emulated board and decode what it printed; ``sizes``: the
    entries of u and theta_hat_dot; ``args``: its command line (see :func:`qemu_command`)."""
    what = f"QEMU running {program.function} ({program.real}, {program.elf})"
    try:
        proc = run(qemu_command(tools, program.elf, args), timeout=QEMU_TIMEOUT_S)
    except ToolFailed as exc:
        raise ToolFailed(f"{what}: {exc}", exc.detail) from None
    lines = proc.stdout.splitlines()
    if not lines or lines[0] != f"PIL BEGIN {program.function} {program.real}" or (
            lines[-1] != "PIL END"):
        raise ToolFailed(f"{what}: not the test program's output (begins "
                         f"{proc.stdout[:80]!r}, ends {proc.stdout[-80:]!r})", proc.stdout)
    n_u, n_th = sizes
    status, stack, values = [], [], []
    for k, line in enumerate(lines[1:-1]):
        m = re.fullmatch(r"R (\d+) (\d+) (\d+)((?: [0-9a-f]{1,16})*)", line)
        if not m or int(m.group(1)) != k:
            raise ToolFailed(f"{what}: unexpected line {k + 2} of its output "
                             f"{line[:120]!r}", proc.stdout)
        status.append(int(m.group(2)))
        stack.append(int(m.group(3)))
        values.append([_decode(v, program.real) for v in m.group(4).split()])
    if len(values) != program.rows or any(len(v) != n_u + n_th + 1 for v in values):
        raise ToolFailed(f"{what}: {len(values)} rows of output for {program.rows} inputs "
                         f"(or rows of the wrong length)", proc.stdout)
    v = np.array(values, dtype=float).reshape(program.rows, n_u + n_th + 1)
    return Emulated(np.array(status), np.array(stack),
                    [v[:, :n_u], v[:, n_u:n_u + n_th], v[:, n_u + n_th:]], proc.stdout)

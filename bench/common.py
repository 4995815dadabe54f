"""Shared helpers: output folder, machine description, progress lines, timing, subprocesses."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import casadi as ca

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "build" / "bench"
CC = os.environ.get("CC") or shutil.which("gcc") or "cc"

_START = time.perf_counter()


def progress(message: str) -> None:
    """One progress line on stderr-free stdout, stamped with the elapsed time of the run."""
    print(f"[{time.perf_counter() - _START:7.1f} s] {message}", flush=True)


def elapsed() -> float:
    return time.perf_counter() - _START


def load_average() -> tuple[float, float, float]:
    return os.getloadavg()


def load_text() -> str:
    a, b, c = load_average()
    return f"{a:.2f} {b:.2f} {c:.2f} (1/5/15 min; {os.cpu_count()} cores)"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _gcc_version() -> str:
    try:
        out = subprocess.run([CC, "--version"], capture_output=True, text=True, check=False)
        return out.stdout.splitlines()[0].strip()
    except (OSError, IndexError):
        return "unknown"


def code_version() -> str:
    """HEAD and the files of codegen/ and sim/ that differ from it (what was measured)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True, check=False).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "codegen", "sim"],
                               cwd=ROOT, capture_output=True, text=True,
                               check=False).stdout.split("\n")
    except OSError:
        return "unknown (no git)"
    changed = [line[3:] for line in dirty if line.strip()]
    return f"git {head or '?'}" + (f" + uncommitted changes in {', '.join(changed)}"
                                   if changed else " (clean codegen/ and sim/)")


def machine() -> dict[str, str]:
    """uname -a, CPU model, core count, gcc, casadi, python, load average (now)."""
    try:
        uname = subprocess.run(["uname", "-a"], capture_output=True, text=True,
                               check=False).stdout.strip()
    except OSError:
        uname = " ".join(platform.uname())
    import numpy
    import scipy
    import sympy
    return {
        "code measured": code_version(),
        "uname -a": uname,
        "CPU": f"{_cpu_model()} ({os.cpu_count()} logical cores)",
        "gcc": _gcc_version(),
        "casadi": ca.__version__,
        "python": sys.version.split()[0],
        "numpy / scipy / sympy": f"{numpy.__version__} / {scipy.__version__} / "
                                 f"{sympy.__version__}",
    }


def median(values: list[float]) -> float:
    v = sorted(values)
    n = len(v)
    if not n:
        return float("nan")
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def compile_c(sources: list[Path], out: Path, *, flags: list[str], link: bool,
              include: list[Path] = (), timeout: float | None = None) -> float:
    """Run the C compiler; returns wall seconds. subprocess.TimeoutExpired on timeout."""
    cmd = [CC, *flags, *[f"-I{d}" for d in include]]
    cmd += [] if link else ["-c"]
    cmd += [str(s) for s in sources] + ["-o", str(out)]
    if link:
        cmd.append("-lm")
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=timeout)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    return seconds

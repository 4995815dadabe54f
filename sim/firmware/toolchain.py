"""The GNU Arm embedded toolchain and QEMU (SPEC section 7): find them, or install the
Debian packages when this process can (root with apt-get), or say the one command that does."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from codegen.export import ARM_TARGET_FLAGS

PACKAGES = ("gcc-arm-none-eabi", "libnewlib-arm-none-eabi", "qemu-system-arm")
INSTALL_COMMAND = f"apt-get update && apt-get install -y {' '.join(PACKAGES)}"
PROGRAMS = ("arm-none-eabi-gcc", "arm-none-eabi-ar", "arm-none-eabi-nm", "arm-none-eabi-objdump",
            "qemu-system-arm")


class ToolchainMissing(RuntimeError):
    """The Arm toolchain, newlib or QEMU is not installed; the message says what to run."""


@dataclass(frozen=True)
class Tools:
    """Paths of the programs and libraries the firmware target uses."""

    gcc: str
    ar: str
    nm: str
    objdump: str
    qemu: str
    libm: Path  # newlib's libm.a for the Cortex-M4F hard-float multilib


def missing() -> list[str]:
    """What is not installed: program names, or "newlib" for the C and math libraries."""
    absent = [p for p in PROGRAMS if shutil.which(p) is None]
    if "arm-none-eabi-gcc" not in absent and _libm() is None:
        absent.append("newlib (libm.a for the Cortex-M4F multilib)")
    return absent


def _libm() -> Path | None:
    gcc = shutil.which("arm-none-eabi-gcc")
    if gcc is None:
        return None
    out = subprocess.run([gcc, *ARM_TARGET_FLAGS.split(), "-print-file-name=libm.a"],
                         capture_output=True, text=True).stdout.strip()
    path = Path(out)
    return path if path.is_absolute() and path.is_file() else None


def find() -> Tools:
    """The installed tools; ToolchainMissing naming what is absent and the install command."""
    absent = missing()
    if absent:
        raise ToolchainMissing(f"not installed: {', '.join(absent)}; install with: "
                               f"{INSTALL_COMMAND}")
    libm = _libm()
    assert libm is not None
    return Tools(*(shutil.which(p) or p for p in PROGRAMS), libm)  # type: ignore[arg-type]


def can_install() -> bool:
    """Whether this process can install Debian packages (root with apt-get)."""
    return hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("apt-get") is not None


def ensure(log=print) -> Tools:
    """:func:`find`, installing the Debian packages first when they are missing and this
    process is root with apt-get (saying so); else ToolchainMissing with the command."""
    absent = missing()
    if absent and can_install():
        log(f"firmware: installing {', '.join(PACKAGES)} (missing: {', '.join(absent)}): "
            f"{INSTALL_COMMAND}")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", *PACKAGES]):
            proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
            if proc.returncode != 0:
                raise ToolchainMissing(f"`{' '.join(cmd)}` failed ({proc.stderr.strip()[-300:]})"
                                       f"; install with: {INSTALL_COMMAND}")
    return find()


class ToolFailed(RuntimeError):
    """A tool of the firmware target failed, hung or printed what it must not: one line that
    says which tool, on what, and why (``detail`` keeps the tool's own output)."""

    def __init__(self, message: str, detail: str = "") -> None:
        super().__init__(message)
        self.detail = detail


_OVERFLOW = re.compile(r"region [`']?(\w+)'? overflowed by (\d+) bytes")
_REGION = re.compile(r"^\s*(\w+)\s*\([rwx]+\)\s*:\s*ORIGIN\s*=\s*\w+,\s*LENGTH\s*=\s*(\w+)",
                     re.M)


def region_sizes() -> dict[str, str]:
    """The memory regions of the test program's linker script (name -> LENGTH as written)."""
    text = (Path(__file__).parent / "templates" / "link.ld.in").read_text(encoding="utf-8")
    return dict(_REGION.findall(text))


def failure_line(cmd: list, returncode: int, output: str) -> str:
    """One line for a tool that failed: a memory region overflow with its sizes, else the
    tool's first error line, else its last line."""
    name = Path(str(cmd[0])).name
    overflow = _OVERFLOW.findall(output)
    if overflow:
        sizes = region_sizes()
        parts = [f"region {region} overflowed by {count} bytes"
                 + (f" ({region} is {sizes[region]} bytes)" if region in sizes else "")
                 for region, count in dict(overflow).items()]
        return (f"{name}: the program does not fit the board's memory: {'; '.join(parts)} "
                "(sim/firmware/templates/link.ld.in)")
    lines = [line.strip() for line in output.splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    what = (errors or lines or [f"exit status {returncode}"])[0]
    return f"{name} failed (exit {returncode}): {what[:300]}"


def run(cmd: list, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run a tool; :class:`ToolFailed` (one line, the output kept as its detail) when it fails
    or does not finish within ``timeout`` seconds."""
    words = [str(c) for c in cmd]
    try:
        proc = subprocess.run(words, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise ToolFailed(f"{Path(words[0]).name} did not finish within {timeout:g} s (it hung): "
                         f"{' '.join(words[1:])[:300]}") from None
    if proc.returncode != 0:
        output = f"{proc.stdout[-2000:]}{proc.stderr[-4000:]}"
        raise ToolFailed(failure_line(words, proc.returncode, output),
                         f"`{' '.join(words)}` failed with status {proc.returncode}:\n{output}")
    return proc


if __name__ == "__main__":  # python -m sim.firmware.toolchain: install or explain
    try:
        print(ensure())
    except ToolchainMissing as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)

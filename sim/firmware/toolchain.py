"""The GNU Arm embedded toolchain and QEMU (SPEC section 7): find them, or install the
Debian packages when this process can (root with apt-get), or say the one command that does."""

from __future__ import annotations

import os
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


def run(cmd: list, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run a tool; RuntimeError with its output when it fails."""
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        raise RuntimeError(f"`{' '.join(str(c) for c in cmd)}` failed with status "
                           f"{proc.returncode}:\n{proc.stdout[-2000:]}{proc.stderr[-4000:]}")
    return proc


if __name__ == "__main__":  # python -m sim.firmware.toolchain: install or explain
    try:
        print(ensure())
    except ToolchainMissing as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)

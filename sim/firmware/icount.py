"""Instructions per call, counted exactly: the same ELF as the emulated board runs, loaded
into the unicorn emulator (a Cortex-M4 with FPU, QEMU's CPU model as a library), one call of
the function from its first instruction up to and including its return.

Counting: a hook on every translated basic block adds the number of Thumb instructions in
the block (16- or 32-bit, decoded from the first halfword). Instructions skipped by an IT
block's condition are counted, as the processor issues them. Checked against a per-
instruction hook and against ``pil_calibrate(n)``, whose length is exactly 2 n + 1.
"""

from __future__ import annotations

import signal
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import unicorn
from unicorn import arm_const

from .toolchain import Tools, run

FLASH = (0x00000000, 4 << 20)
RAM = (0x20000000, 4 << 20)
RETURN = FLASH[0] + FLASH[1] - 16  # an address no code occupies: the calls return here
CPACR_FULL_FPU = 0xF << 20  # CP10 and CP11 full access
MAX_INSTRUCTIONS = 50_000_000  # per call: a runaway call fails instead of hanging


def symbols(tools: Tools, elf: Path) -> dict[str, int]:
    """Symbol name -> address of the ELF's defined symbols (arm-none-eabi-nm)."""
    out = run([tools.nm, elf]).stdout
    table = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3:
            table[parts[2]] = int(parts[0], 16)
    return table


def _segments(elf: Path) -> list[tuple[int, bytes, int]]:
    """(virtual address, file bytes, memory size) of every PT_LOAD segment of an ELF32."""
    data = elf.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 1 or data[5] != 1:
        raise ValueError(f"{elf}: not a little-endian ELF32 file")
    phoff, = struct.unpack_from("<I", data, 28)
    phentsize, phnum = struct.unpack_from("<HH", data, 42)
    out = []
    for k in range(phnum):
        p_type, p_offset, p_vaddr, _, p_filesz, p_memsz, _, _ = struct.unpack_from(
            "<8I", data, phoff + k * phentsize)
        if p_type == 1:  # PT_LOAD
            out.append((p_vaddr, data[p_offset:p_offset + p_filesz], p_memsz))
    return out


def thumb_instructions(code: bytes) -> int:
    """How many Thumb instructions a run of code holds (a halfword whose top five bits are
    0b11101, 0b11110 or 0b11111 starts a 32-bit instruction)."""
    count = pos = 0
    while pos + 1 < len(code):
        first = code[pos] | code[pos + 1] << 8
        pos += 4 if first >> 11 in (0b11101, 0b11110, 0b11111) else 2
        count += 1
    return count


@dataclass
class Call:
    """One emulated call: instructions executed (and the per-instruction hook's count)."""
    instructions: int
    per_instruction_hook: int | None  # the slow cross-check, when asked for


@contextmanager
def _signals_deferred(uc: unicorn.Uc) -> Iterator[None]:
    """SIGINT and SIGTERM during an emulation stop it and are delivered after it.

    The hooks are ctypes callbacks: a signal handler's exception raised on entry to one (a
    KeyboardInterrupt, the command line's SIGTERM exception) escapes unicorn's guard, is
    printed as "Exception ignored" and lost, and the run went on to write its results. Here
    the signal only stops the emulation; the previous handler gets it once it has returned.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def defer(signum: int, _frame: object) -> None:
        caught.append(signum)
        uc.emu_stop()

    previous = {s: signal.signal(s, defer) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for s in dict.fromkeys(caught):
            signal.raise_signal(s)  # the previous handler runs here, outside the hooks


class Counter:
    """One ELF loaded into unicorn with the FPU enabled, ready for counted calls."""

    def __init__(self, elf: Path, tools: Tools) -> None:
        self.symbols = symbols(tools, elf)
        uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
        uc.ctl_set_cpu_model(arm_const.UC_CPU_ARM_CORTEX_M4)
        for base, size in (FLASH, RAM):
            uc.mem_map(base, size)
        for address, content, _ in _segments(elf):  # .data at its run address, initialised
            uc.mem_write(address, content)
        uc.reg_write(arm_const.UC_ARM_REG_C1_C0_2, CPACR_FULL_FPU)
        self.uc = uc
        self._sizes: dict[tuple[int, int], int] = {}
        self._count = 0
        self._single = 0
        uc.hook_add(unicorn.UC_HOOK_BLOCK, self._block)
        self._code_hook = None

    def _block(self, uc: unicorn.Uc, address: int, size: int, _: object) -> None:
        key = (address, size)
        n = self._sizes.get(key)
        if n is None:
            n = self._sizes[key] = thumb_instructions(bytes(uc.mem_read(address, size)))
        self._count += n

    def _instruction(self, uc: unicorn.Uc, address: int, size: int, _: object) -> None:
        self._single += 1

    def call(self, name: str, args: tuple[int, ...] = (), stacked: tuple[int, ...] = (),
             cross_check: bool = False) -> Call:
        """Run ``name`` with r0..r3 = args and ``stacked`` words at [sp] (AAPCS), counting
        its instructions; the stack pointer starts just below the image's __stack_top."""
        uc = self.uc
        sp = (self.symbols["__stack_top"] - 64) & ~7
        for k, word in enumerate(stacked):
            uc.mem_write(sp + 4 * k, struct.pack("<I", word & 0xFFFFFFFF))
        regs = (arm_const.UC_ARM_REG_R0, arm_const.UC_ARM_REG_R1, arm_const.UC_ARM_REG_R2,
                arm_const.UC_ARM_REG_R3)
        for reg, value in zip(regs, args, strict=False):
            uc.reg_write(reg, value & 0xFFFFFFFF)
        uc.reg_write(arm_const.UC_ARM_REG_SP, sp)
        uc.reg_write(arm_const.UC_ARM_REG_LR, RETURN | 1)
        self._count = self._single = 0
        hook = uc.hook_add(unicorn.UC_HOOK_CODE, self._instruction) if cross_check else None
        try:
            with _signals_deferred(uc):
                uc.emu_start(self.symbols[name] | 1, RETURN, count=MAX_INSTRUCTIONS)
        finally:
            if hook is not None:
                uc.hook_del(hook)
        if uc.reg_read(arm_const.UC_ARM_REG_PC) != RETURN:
            raise RuntimeError(f"{name} did not return within {MAX_INSTRUCTIONS} instructions")
        return Call(self._count, self._single if cross_check else None)

    def read(self, name: str, size: int) -> bytes:
        """``size`` bytes of the emulated memory at symbol ``name``."""
        return bytes(self.uc.mem_read(self.symbols[name], size))

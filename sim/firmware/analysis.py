"""What a linked test program says about its agent, without running it: flash and static RAM
from the linker map, the worst stack through the call graph, the double-precision helpers.

Attribution: the agent's object, plus every library member (libm, libc, libgcc) that the map's
"Archive member included to satisfy reference by file" list shows pulled in by the agent's
object or, transitively, by such a member. The test program itself pulls in none.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from .toolchain import Tools, run

#: soft-float double helpers of the Arm EABI: any __aeabi_d* (arithmetic, comparison,
#: conversion from double) and the conversions to double (__aeabi_f2d, __aeabi_i2d, ...).
DOUBLE_HELPER = re.compile(r"__aeabi_(?:d\w+|\w+2d)")
FLASH_SECTIONS = (".text", ".rodata", ".data")  # .data: its initial values live in flash
RAM_SECTIONS = (".data", ".bss")


@dataclass(frozen=True)
class Footprint:
    """Bytes of one agent's code and data in a linked image, and where they come from."""

    flash: int  # text + rodata + data initialisers: the agent's object and its library code
    ram: int  # static RAM: data + bss of the same
    by_part: dict[str, dict[str, int]]  # "agent" / "libm" / "libc" / "libgcc" -> kind -> bytes
    members: tuple[str, ...]  # library members the agent pulled in, e.g. "libm.a(lib_a-w_exp.o)"


def _short(path: str) -> str:
    """libm.a(lib_a-w_exp.o) from a full archive-member path."""
    m = re.search(r"([^/]+\.a)\(([^)]+)\)$", path)
    return f"{m.group(1)}({m.group(2)})" if m else Path(path).name


def _part(short: str, agent_object: str) -> str | None:
    if short == agent_object or short.endswith(f"({agent_object})"):
        return "agent"
    for lib in ("libm", "libc", "libgcc"):
        if short.startswith(f"{lib}.a("):
            return lib
    return None


def pulled_members(map_text: str, agent_object: str) -> set[str]:
    """Library members pulled in by the agent's object, transitively (short names)."""
    head = map_text.split("Discarded input sections")[0]
    referrers: dict[str, str] = {}
    lines = head.splitlines()
    for k, line in enumerate(lines):
        if line and not line.startswith(" ") and k + 1 < len(lines):
            m = re.match(r"\s+(\S.*?) \((\S+)\)$", lines[k + 1])
            if m:
                referrers[_short(line.strip())] = _short(m.group(1))
    pulled: set[str] = set()
    changed = True
    while changed:
        changed = False
        for member, ref in referrers.items():
            if member not in pulled and (ref in pulled or _part(ref, agent_object) == "agent"):
                pulled.add(member)
                changed = True
    return pulled


def input_sections(map_text: str) -> Iterable[tuple[str, str, int, str]]:
    """(output section, input section, size, short file name) of the memory map."""
    body = map_text.split("Linker script and memory map", 1)[-1]
    output = ""
    pending: str | None = None
    for line in body.splitlines():
        m = re.match(r"^(\.\S+)(?:\s+0x[0-9a-f]+\s+0x[0-9a-f]+)?", line)
        if m and not line.startswith(" "):
            output, pending = m.group(1), None
            continue
        m = re.match(r"^ (\.\S+|COMMON)(?:\s+0x([0-9a-f]+)\s+0x([0-9a-f]+)\s+(\S.*))?$", line)
        if m and m.group(2) is None:
            pending = m.group(1)
            continue
        if m:
            yield output, m.group(1), int(m.group(3), 16), _short(m.group(4))
            pending = None
            continue
        m = re.match(r"^\s+0x([0-9a-f]+)\s+0x([0-9a-f]+)\s+(\S.*)$", line)
        if pending and m:
            yield output, pending, int(m.group(2), 16), _short(m.group(3))
        pending = None


def footprint(map_path: Path, agent_object: str) -> Footprint:
    """Flash and static RAM of the agent (its object, e.g. "agent_1.cortex-m4f.o", and the
    library code it pulls in), from the linker map."""
    text = map_path.read_text(encoding="utf-8", errors="replace")
    members = pulled_members(text, agent_object)
    by_part: dict[str, dict[str, int]] = {}
    for output, _, size, short in input_sections(text):
        part = _part(short, agent_object)
        if part is None or (part != "agent" and short not in members):
            continue
        kind = next((s for s in (*FLASH_SECTIONS, ".bss") if output == s), None)
        if kind is None or size == 0:
            continue
        entry = by_part.setdefault(part, {})
        entry[kind] = entry.get(kind, 0) + size
    flash = sum(v.get(k, 0) for v in by_part.values() for k in FLASH_SECTIONS)
    ram = sum(v.get(k, 0) for v in by_part.values() for k in RAM_SECTIONS)
    return Footprint(flash, ram, by_part, tuple(sorted(members)))


def undefined_symbols(tools: Tools, obj: Path) -> set[str]:
    """What an object (or every member of an archive) references but does not define."""
    out = run([tools.nm, "-u", obj]).stdout
    return {line.split()[-1] for line in out.splitlines() if line.strip() and ":" not in line}


def double_helpers(symbols: Iterable[str]) -> list[str]:
    """The soft-float double helpers among symbol names."""
    return sorted(s for s in symbols if DOUBLE_HELPER.fullmatch(s))


# ---------------------------------------------------------------------- stack through calls
@dataclass
class Function:
    """One symbol's code in the image, from its disassembly."""

    name: str
    frame: int = 0  # bytes pushed or subtracted from sp, all of them summed (an upper bound)
    dynamic: bool = False  # an sp adjustment by a register (alloca, VLA)
    indirect: bool = False  # a call or jump through a register
    calls: set[str] = field(default_factory=set)  # bl / blx targets
    jumps: set[str] = field(default_factory=set)  # branches into other symbols, fall-through
    falls_through: bool = True  # its last instruction continues into the next symbol


_INSN = re.compile(r"^\s+[0-9a-f]+:\s+(\S+)\s*(.*)$")
_FUNC = re.compile(r"^[0-9a-f]+ <(\S+)>:$")
_TARGET = re.compile(r"[0-9a-f]+ <([^>+]+)(?:\+0x[0-9a-f]+)?>")
_COND = "eq|ne|cs|hs|cc|lo|mi|pl|vs|vc|hi|ls|ge|lt|gt|le|al"
_JUMP = re.compile(rf"^b(?:{_COND})?(?:\.[nw])?$|^cbn?z$")
_CALL = re.compile(rf"^blx?(?:{_COND})?$")


def _registers(operands: str) -> tuple[int, int]:
    """(core registers, single-precision registers) in a {..} register list."""
    m = re.search(r"\{([^}]*)\}", operands)
    core = single = 0
    for item in (m.group(1).split(",") if m else []):
        r = re.fullmatch(r"([rsd])(\d+)(?:-[rsd](\d+))?", item.strip())
        count = 1 if not r or r.group(3) is None else int(r.group(3)) - int(r.group(2)) + 1
        if r and r.group(1) == "d":
            single += 2 * count
        elif r and r.group(1) == "s":
            single += count
        else:
            core += count
    return core, single


def _frame_bytes(op: str, operands: str) -> int | None:
    """Bytes an instruction moves sp down by (None: by a register amount)."""
    core, single = _registers(operands)
    if op in ("push", "push.w") or (op in ("stmdb", "stmdb.w", "stmfd")
                                    and operands.startswith("sp!")):
        return 4 * core
    if op == "vpush" or (op == "vstmdb" and operands.startswith("sp!")):
        return 4 * single
    if re.fullmatch(r"sub(?:w|\.w|s)?", op) and operands.startswith("sp,"):
        m = re.match(r"sp,\s*(?:sp,\s*)?#(\d+)", operands)
        return int(m.group(1)) if m else None
    m = re.search(r"\[sp, #-(\d+)\]!", operands)
    if re.fullmatch(r"str[dh]?(?:\.w)?|vstr", op) and m:
        return int(m.group(1))
    return 0


def disassembly_frames(tools: Tools, elf: Path) -> dict[str, Function]:
    """Every function symbol of the image with its frame and whom it calls or jumps to."""
    text = run([tools.objdump, "-d", "--no-show-raw-insn", elf]).stdout
    functions: dict[str, Function] = {}
    order: list[str] = []
    current: Function | None = None
    for line in text.splitlines():
        m = _FUNC.match(line)
        if m:
            current = functions.setdefault(m.group(1), Function(m.group(1)))
            order.append(current.name)
            continue
        m = _INSN.match(line)
        if not m or current is None:
            continue
        op, operands = m.group(1), m.group(2).split("@")[0].strip()
        if op.startswith(".") or op == "..." or op.startswith("nop"):
            continue  # data and alignment padding: not where the code ends
        moved = _frame_bytes(op, operands)
        if moved is None:
            current.dynamic = True
        else:
            current.frame += moved
        target = _TARGET.search(operands)
        ends = False
        if _CALL.match(op) and target:
            if target.group(1) != current.name:  # a local subroutine's pushes are counted
                current.calls.add(target.group(1))
        elif _JUMP.match(op) and target:
            if target.group(1) != current.name:
                current.jumps.add(target.group(1))
            ends = op in ("b", "b.n", "b.w")
        elif op.startswith("ldr") and re.match(r"pc, \[sp\], #\d+", operands):
            ends = True  # pop pc
        elif op.startswith(("bx", "blx", "tbb", "tbh")) or (
                op.startswith(("mov", "ldr")) and operands.startswith("pc")):
            if not operands.startswith("lr"):
                current.indirect = True
            ends = op == "bx"
        elif op.startswith(("pop", "ldm")) and "pc" in operands:
            ends = True
        current.falls_through = not ends
    for a, b in zip(order, order[1:], strict=False):  # code that runs on into the next symbol
        if functions[a].falls_through:
            functions[a].jumps.add(b)
    return functions


def su_frames(paths: Iterable[Path]) -> dict[str, tuple[int, str]]:
    """function -> (bytes, qualifier) from GCC's -fstack-usage files."""
    frames = {}
    for path in paths:
        for line in path.read_text(encoding="utf-8").splitlines():
            parts = line.split("\t")
            if len(parts) == 3:
                frames[parts[0].rsplit(":", 1)[-1]] = (int(parts[1]), parts[2])
    return frames


@dataclass(frozen=True)
class StackBound:
    """The worst stack of one call, through the static call graph."""

    bytes: int
    path: tuple[str, ...]  # the deepest chain (groups of symbols that share code: a+b)
    bounded: bool  # False: recursion, an indirect call or a dynamic frame on some path
    why: str


def _components(nodes: list[str], edges: dict[str, set[str]]) -> dict[str, int]:
    """Strongly connected components (Tarjan, iterative): node -> component id."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    comp: dict[str, int] = {}
    stack: list[str] = []
    counter = 0
    for root in nodes:
        if root in index:
            continue
        work = [(root, iter(sorted(edges.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                    break
                if child not in comp:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    cid = len(set(comp.values()))
                    while True:
                        member = stack.pop()
                        comp[member] = cid
                        if member == node:
                            break
    return comp


def worst_stack(entry: str, functions: dict[str, Function],
                su: dict[str, tuple[int, str]]) -> StackBound:
    """Deepest sum of frames from ``entry``: GCC's -fstack-usage frame where there is one
    (the agent's own functions), the disassembly's elsewhere (library code).

    Hand-written library routines share code (several entry points, branches into each
    other's middle): symbols joined by such jumps into a cycle count as one routine whose
    frame is the sum of theirs (an upper bound). Only a cycle through a call is recursion."""
    problems: list[str] = []
    reach, todo = set(), [entry]
    while todo:
        name = todo.pop()
        if name in reach:
            continue
        reach.add(name)
        f = functions.get(name)
        if f is None:
            problems.append(f"{name}: not in the image")
            continue
        todo += sorted(f.calls | f.jumps)
    nodes = sorted(n for n in reach if n in functions)
    edges = {n: (functions[n].calls | functions[n].jumps) & reach for n in nodes}
    comp = _components(nodes, edges)
    groups: dict[int, list[str]] = {}
    for n in nodes:
        groups.setdefault(comp[n], []).append(n)
    frame: dict[int, int] = {}
    for cid, members in groups.items():
        total = 0
        for n in members:
            f = functions[n]
            if n in su:
                total += su[n][0]
                if su[n][1] != "static":
                    problems.append(f"{n}: {su[n][1]} frame")
            else:
                total += f.frame
                if f.dynamic:
                    problems.append(f"{n}: sp moved by a register amount")
            if f.indirect:
                problems.append(f"{n}: indirect call or jump")
            if any(comp.get(c) == cid for c in f.calls):
                problems.append(f"recursion through {n}")
        frame[cid] = total
    memo: dict[int, tuple[int, tuple[str, ...]]] = {}

    def deepest(cid: int) -> tuple[int, tuple[str, ...]]:
        if cid not in memo:
            succ = {comp[c] for n in groups[cid] for c in edges[n] if comp[c] != cid}
            best = max((deepest(s) for s in sorted(succ)), default=(0, ()))
            memo[cid] = (frame[cid] + best[0], ("+".join(groups[cid]), *best[1]))
        return memo[cid]

    if entry not in comp:
        return StackBound(0, (), False, f"{entry}: not in the image")
    total, path = deepest(comp[entry])
    return StackBound(total, path, not problems, "; ".join(sorted(set(problems))))

"""One firmware image for the fleet (layout "shared", docs/firmware.md): the kernels of every
agent structure, fleet.c's table of every agent's numbers and the by-id function table, in one
Cortex-M4F image that selects its agent at start-up; checked on QEMU against the per-agent
test programs, bit for bit, agent by agent."""

from __future__ import annotations

import dataclasses
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from codegen import export
from codegen.scenario import Scenario
from codegen.templating import render

from . import analysis
from .inputs import Inputs, random_inside, seed
from .program import (
    ARM_TARGET_FLAGS,
    HARNESS_FLAGS,
    LIBRARIES,
    STACK_BYTES,
    TEMPLATES,
    Emulated,
    Program,
    _rows,
    build_library,
    build_program,
    c_constant,
    emulate,
    library_file,
)
from .toolchain import Tools, run

ROWS = 40  # test inputs per agent, inside the funnels (the fleet image holds every agent's)


@dataclass(frozen=True)
class FleetCheck:
    """The fleet image against the per-agent programs, in one precision."""

    real: str
    agents: tuple[int, ...]
    equal: dict[int, bool]  # agent id -> status and every output bit-identical
    fleet_flash: int  # controller bytes (text, rodata, data) of the fleet image
    agent_flash: dict[int, int]  # the same of each per-agent test program
    image: Path
    kernels: int

    @property
    def passed(self) -> bool:
        return all(self.equal.values())


def _controller_flash(map_path: Path, objects: set[str]) -> int:
    """Flash bytes of the generated controller objects linked into an image."""
    text = map_path.read_text(encoding="utf-8", errors="replace")
    total = 0
    for output, _, size, short in analysis.input_sections(text):
        name = short.rsplit("(", 1)[-1].rstrip(")")
        if name in objects and output in analysis.FLASH_SECTIONS:
            total += size
    return total


def _pad(matrix: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((matrix.shape[0], max(width, 1)))
    out[:, :matrix.shape[1]] = matrix
    return out


def fleet_source(scn: Scenario, gen: export.GeneratedSet, inputs: dict[int, Inputs]) -> str:
    """fleet_main.c: every agent's inputs and the start-up selection by id."""
    real = gen.options.real
    manifest = json.loads(gen.files["manifest.json"])
    work = {k: max(max(a["work"][k] for a in manifest["agents"]), 1)
            for k in ("sz_arg", "sz_res", "sz_iw", "sz_w")}
    nx, nu = scn.order * scn.dim, scn.nu
    nbr = max(max(inp.x_nbr.shape[1] for inp in inputs.values()), 1)
    ids = range(1, scn.agents + 1)

    def block(rows: str) -> str:
        return "  {\n" + rows + "\n  },"
    return render(TEMPLATES / "fleet_main.c.in", {
        "banner": export.banner(scn), "fleet": export.fleet_name(gen.options), "real": real,
        "rows": ROWS, "real_bytes": 8 if real == "double" else 4, "agents": scn.agents,
        "nx": nx, "nbr": nbr, "nu_buf": max(nu, 1), "nu": nu, "d": scn.dim,
        "t_rows": "\n".join("  {" + ", ".join(c_constant(v, real) for v in inputs[i].t)
                            + "}," for i in ids),
        "x_rows": "\n".join(block(_rows(inputs[i].x, real)) for i in ids),
        "x_nbr_rows": "\n".join(block(_rows(_pad(inputs[i].x_nbr, nbr), real)) for i in ids),
        "theta_hat_rows": "\n".join(block(_rows(_pad(inputs[i].theta_hat, nu), real))
                                    for i in ids),
        "sz_arg": work["sz_arg"], "sz_res": work["sz_res"], "sz_iw": work["sz_iw"],
        "sz_w": work["sz_w"], "line_bytes": 64 + 64 * (scn.dim + nu + 2)})


def build_fleet(directory: Path, generated: Path, library: Path, source: str, real: str,
                tools: Tools) -> Program:
    """Compile and link the fleet image (the per-agent program's start-up code and link
    script, the shared layout's Arm library)."""
    directory, generated, library = (Path(p).resolve() for p in (directory, generated, library))
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    (directory / "fleet_main.c").write_text(source, encoding="utf-8")
    shutil.copyfile(TEMPLATES / "startup.S", directory / "startup.S")
    (directory / "link.ld").write_text(render(TEMPLATES / "link.ld.in", {
        "banner": "fleet image", "stack_bytes": STACK_BYTES}), encoding="utf-8")
    run([tools.gcc, *HARNESS_FLAGS, "-I", generated, "-c", "fleet_main.c", "-o",
         "fleet_main.o"], cwd=directory)
    run([tools.gcc, *ARM_TARGET_FLAGS.split(), "-c", "startup.S", "-o", "startup.o"],
        cwd=directory)
    run([tools.gcc, *ARM_TARGET_FLAGS.split(), "-nostartfiles", "-T", "link.ld",
         "-Wl,--gc-sections", "-Wl,-Map=fleet.map", "-Wl,--no-warn-rwx-segments", "-o",
         "fleet.elf", "startup.o", "fleet_main.o", library, *LIBRARIES], cwd=directory)
    return Program("fleet", real, directory, directory / "fleet.elf", directory / "fleet.map",
                   library, ROWS)


def _same(a: Emulated, b: Emulated) -> bool:
    """Status and every output equal, bit for bit (NaN payloads included)."""
    if not np.array_equal(a.status, b.status):
        return False
    return all(np.array_equal(x.view(np.uint64), y.view(np.uint64))
               for x, y in zip(a.outputs, b.outputs, strict=True))


def check(scn: Scenario, tools: Tools, root: Path, real: str = "float") -> FleetCheck:
    """Build both layouts for the Cortex-M4F, run every agent's per-agent program and the
    fleet image selected as that agent on QEMU, and compare."""
    root = Path(root).resolve() / scn.name / real
    built = {}
    for layout in export.LAYOUTS:
        gen = export.generate(scn, export.ExportOptions(real=real, layout=layout))
        name = export.library_name(scn, gen.options)
        folder = export.write(gen, root / layout,
                              then=lambda tmp, name=name: build_library(tmp, name, tools)
                              ).directory
        built[layout] = (gen, folder, folder / library_file(name))
    gen_a, folder_a, lib_a = built["agent"]
    gen_s, folder_s, lib_s = built["shared"]
    inputs = {c.agent: random_inside(scn, c, np.random.default_rng(seed(scn.name, c.agent)),
                                     count=ROWS).rounded(real) for c in gen_a.controllers}
    sizes = (scn.dim, scn.nu)
    image = build_fleet(root / "fleet", folder_s, lib_s, fleet_source(scn, gen_s, inputs),
                        real, tools)
    shared_objects = {f"{Path(f).stem}.cortex-m4f.o" for f in gen_s.files if f.endswith(".c")}
    equal, agent_flash = {}, {}
    for c in gen_a.controllers:
        fn = c.function.name()
        program = build_program(root / f"pil_{fn}", folder_a, lib_a, export.banner(scn), fn,
                                real, inputs[c.agent], tools)
        want = emulate(program, tools, sizes)
        got = emulate(dataclasses.replace(image, function=f"fleet {c.agent}"), tools, sizes,
                      ("fleet", str(c.agent)))
        equal[c.agent] = _same(got, want)
        agent_flash[c.agent] = _controller_flash(program.map, {f"{fn}.cortex-m4f.o"})
    return FleetCheck(real, tuple(sorted(equal)), equal,
                      _controller_flash(image.map, shared_objects), agent_flash, image.elf,
                      len(gen_s.kernels.kernels))


def as_dict(result: FleetCheck) -> dict:
    """firmware.json's ``fleet`` entry of one precision."""
    return {"real": result.real, "kernels": result.kernels, "agents": list(result.agents),
            "equal_to_per_agent": {str(i): v for i, v in result.equal.items()},
            "passed": result.passed, "controller_flash_bytes": result.fleet_flash,
            "per_agent_controller_flash_bytes": {str(i): v
                                                 for i, v in result.agent_flash.items()}}


def describe(result: FleetCheck) -> str:
    """One line for logs and the report."""
    same = "equal" if result.passed else "DIFFERENT for agents " + ", ".join(
        str(i) for i, ok in result.equal.items() if not ok)
    return (f"fleet image ({result.real}, {result.kernels} kernel(s) for {len(result.agents)} "
            f"agents): {same} to the per-agent programs on QEMU; controller flash "
            f"{result.fleet_flash} B for the fleet vs {max(result.agent_flash.values())} B for "
            f"the largest single agent, {sum(result.agent_flash.values())} B for all of them")


"""One scenario on the Cortex-M4F, in float and in double, agent by agent: build, run on the
emulated board against the host, size, stack and instruction counts (SPEC section 7)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen import export
from codegen.backstepping import AgentController
from codegen.scenario import Scenario

from . import analysis, icount
from .accuracy import Comparison, compare
from .inputs import Inputs, evaluate, random_inside, recorded, seed
from .program import Emulated, Program, build_library, build_program, emulate, library_file
from .toolchain import Tools

CLOCK_HZ = 168e6  # an STM32F4-class Cortex-M4F; time per call is at least instructions / clock
REALS = ("double", "float")


@dataclass(frozen=True)
class Recording:
    """A closed-loop run's samples (see :func:`sim.firmware.inputs.recorded`)."""

    times: np.ndarray  # (T,)
    x: np.ndarray  # (T, N, n, d)
    theta_hat: np.ndarray  # (T, N, nu)
    margins: np.ndarray  # (T, N)
    what: str  # how it was made, for the report


RECORDING_RATE_HZ = 1000.0  # the sampled run the inputs are recorded from, unless the
#                            scenario has a [deployment] of its own


def closed_loop(scn: Scenario, generated_root: Path, build_root: Path) -> Recording | None:
    """The samples of a sampled closed-loop run: the scenario's own [deployment], else
    RECORDING_RATE_HZ in double without noise, so that each agent's inputs at a sample are
    the states it would read (None for an infeasible initial state, which sim refuses to
    run). A run that leaves a funnel stops there: its last samples are the closest to a
    bound, which is where the firmware's arithmetic matters most."""
    if scn.initial_violations():
        return None
    import dataclasses

    from codegen.scenario import Deployment
    from sim.simulate import Settings, run

    if scn.deployment is None:
        scn = dataclasses.replace(scn, deployment=Deployment(RECORDING_RATE_HZ,
                                                             noise=(0.0,) * scn.order))
    dep = scn.deployment
    result = run(scn, Settings(), generated_root=generated_root, build_root=build_root)
    h = result.harness
    stopped = "" if result.summary["integration_status"] == "ok" else (
        f", stopped at t = {result.summary['t_end']:.4g} s where a bound was left")
    return Recording(result.times, h.states(result.states), h.theta_hat(result.states),
                     result.agent_margin, f"sampled closed-loop run at {dep.rate:g} Hz "
                     f"({dep.real}, noise {list(dep.noise)}, delay {dep.delay}): "
                     f"{len(result.times)} samples over {result.summary['t_end']:g} s{stopped}")


@dataclass(frozen=True)
class AgentFirmware:
    """Everything measured for one agent in one precision."""

    agent: int
    function: str
    real: str
    neighbours: tuple[int, ...]
    rows: dict[str, int]  # inputs by source
    footprint: analysis.Footprint
    stack_static: analysis.StackBound
    stack_measured: int  # max over the calls, bytes below the entry sp (painted stack)
    instructions: tuple[int, float, int]  # min, mean, max per call over the inputs
    comparison: Comparison
    double_helpers: tuple[str, ...]  # __aeabi_d*-like symbols the agent's object references
    counter_agrees: bool  # unicorn's outputs equal the board's, bit for bit, on every row
    status_ok: bool  # every call returned 0
    program: Path
    checks: dict[str, bool] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(self.checks.values())

    @property
    def microseconds(self) -> float:
        """Lower bound of the worst call's time at CLOCK_HZ: one cycle per instruction."""
        return self.instructions[2] / CLOCK_HZ * 1e6


def test_inputs(scn: Scenario, ctrl: AgentController, recording: Recording | None) -> Inputs:
    """200 seeded random inputs inside the funnel, then the closed loop's samples."""
    inp = random_inside(scn, ctrl, np.random.default_rng(seed(scn.name, ctrl.agent)))
    if recording is not None:
        inp = inp + recorded(recording.times, recording.x, recording.theta_hat,
                             recording.margins, ctrl)
    return inp


def _count(program: Program, tools: Tools, emulated: Emulated, real: str,
           sizes: tuple[int, int]) -> tuple[list[int], bool]:
    """Instructions of every call (unicorn), and whether its outputs equal the board's."""
    counter = icount.Counter(program.elf, tools)
    s = counter.symbols
    width = 8 if real == "double" else 4
    dtype = "<f8" if real == "double" else "<f4"
    counts, agrees = [], True
    names = ("pil_u", "pil_theta_hat_dot", "pil_margin")
    for row in range(program.rows):
        counter.call("pil_setup", (row,))
        counts.append(counter.call(program.function, (s["pil_arg"], s["pil_res"], s["pil_iw"],
                                                      s["pil_w"]), (0,)).instructions)
        for o, (name, size) in enumerate(zip(names, (*sizes, 1), strict=True)):
            got = np.frombuffer(counter.read(name, width * size), dtype=dtype).astype(float)
            want = emulated.outputs[o][row]
            agrees &= bool(np.array_equal(got, want, equal_nan=True))
    return counts, agrees


def measure_agent(scn: Scenario, gen: export.GeneratedSet, ctrl: AgentController,
                  library: Path, tools: Tools, recording: Recording | None,
                  directory: Path) -> AgentFirmware:
    """Build, run, count, size and compare one agent in one precision."""
    real = gen.options.real
    fn = ctrl.function.name()
    generated = library.parent
    inp = test_inputs(scn, ctrl, recording).rounded(real)
    program = build_program(directory, generated, library, export.banner(scn), fn, real, inp,
                            tools)
    sizes = (scn.dim, scn.nu)
    emulated = emulate(program, tools, sizes)
    host = evaluate(ctrl.function, inp)
    comparison = compare(ctrl.function, inp, real, emulated.outputs, host)
    obj = f"{fn}.cortex-m4f.o"
    fp = analysis.footprint(program.map, obj)
    bound = analysis.worst_stack(fn, analysis.disassembly_frames(tools, program.elf),
                                 analysis.su_frames([generated / f"{fn}.cortex-m4f.su"]))
    helpers = tuple(analysis.double_helpers(analysis.undefined_symbols(tools,
                                                                       generated / obj)))
    counts, agrees = _count(program, tools, emulated, real, sizes)
    rows: dict[str, int] = {}
    for src in inp.source:
        rows[src] = rows.get(src, 0) + 1
    measured = int(emulated.stack.max())
    result = AgentFirmware(
        ctrl.agent, fn, real, ctrl.neighbours, rows, fp, bound, measured,
        (min(counts), float(np.mean(counts)), max(counts)), comparison, helpers, agrees,
        bool(np.all(emulated.status == 0)), program.elf)
    result.checks.update({
        "matches host": comparison.passed,
        "returns 0": result.status_ok,
        "stack within static bound": bound.bounded and measured <= bound.bytes,
        "counter agrees with board": agrees,
    })
    if real == "float":
        result.checks["no double helper"] = not helpers
    return result


@dataclass(frozen=True)
class ScenarioFirmware:
    """Every agent of one scenario, measured in both precisions."""
    scenario: Scenario
    agents: tuple[AgentFirmware, ...]
    recording: str | None
    seconds: float

    @property
    def passed(self) -> bool:
        return all(a.passed for a in self.agents)


def measure(scn: Scenario, tools: Tools, build_root: Path, recording: Recording | None,
            agents: Sequence[int] | None = None, reals: Sequence[str] = REALS,
            log: Callable[[str], None] = lambda _: None) -> ScenarioFirmware:
    """Every agent (or the given ones) of a scenario, in each precision."""
    start = time.perf_counter()
    root = (Path(build_root) / "firmware" / scn.name).resolve()
    results = []
    for real in reals:
        gen = export.generate(scn, export.ExportOptions(real=real))
        name = export.library_name(scn, gen.options)
        generated = export.write(gen, root / real,
                                 then=lambda tmp, name=name: build_library(tmp, name, tools)
                                 ).directory
        library = generated / library_file(name)
        for ctrl in gen.controllers:
            if agents is not None and ctrl.agent not in agents:
                continue
            r = measure_agent(scn, gen, ctrl, library, tools, recording,
                              root / real / f"pil_{ctrl.function.name()}")
            log(f"  agent {r.agent} {real:6s}: flash {r.footprint.flash} B, stack "
                f"{r.stack_measured}/{r.stack_static.bytes} B, {r.instructions[2]} instr "
                f"(>= {r.microseconds:.2f} us), max err {max(r.comparison.max_error.values()):.2g}"
                f" ({r.comparison.max_ratio:.2g} of bound){'' if r.passed else '  FAILED: '}"
                + ", ".join(k for k, v in r.checks.items() if not v))
            results.append(r)
    return ScenarioFirmware(scn, tuple(results), recording.what if recording else None,
                            time.perf_counter() - start)

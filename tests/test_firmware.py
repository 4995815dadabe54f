"""The firmware target (issue 9, SPEC section 7): every agent cross-compiled for an Arm
Cortex-M4F, run on QEMU's mps2-an386 against the host's CasADi evaluation, sized, its stack
and instructions measured.

Needs the GNU Arm toolchain, newlib and qemu-system-arm (and unicorn from PyPI): without them
these tests are skipped with the install command, except under CI=true, where a missing
tool is a failure.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from factory import scenario_dict

from codegen import export
from codegen.scenario import Scenario, load, parse
from sim.firmware import analysis, toolchain
from sim.firmware.inputs import Inputs

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
GOLDEN = Path(__file__).resolve().parent / "golden" / "firmware"
UPDATE_GOLDEN = os.environ.get("EDGEFORM_UPDATE_GOLDEN") == "1"

pytestmark = pytest.mark.firmware


@pytest.fixture(scope="session")
def arm() -> toolchain.Tools:
    """The installed tools; a skip naming the install command (a failure under CI=true)."""
    reason = None
    try:
        import unicorn  # noqa: F401
    except ImportError:
        reason = "the unicorn emulator is not installed: pip install -e '.[firmware]'"
    absent = toolchain.missing()
    if absent:
        reason = (f"firmware tests not run: {', '.join(absent)} missing; install with: "
                  f"{toolchain.INSTALL_COMMAND}")
    if reason:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true: {reason}", pytrace=False)
        pytest.skip(reason)
    return toolchain.find()


# ---------------------------------------------------------------------- the cases
def random_case(name: str, seed: int, **spec: object) -> Scenario:
    rng = np.random.default_rng(seed)
    for _ in range(100):
        raw = scenario_dict(rng, duration=2.0, **spec)
        raw["name"] = name
        scn = parse(raw, f"<{name}>")
        if not scn.initial_violations():
            return scn
    raise RuntimeError(name)


CASES: dict[str, Callable[[], Scenario]] = {
    # a directed tree with a root (no neighbours), n = 2, d = 1, nu = 0
    "tree_n2_d1_none": lambda: random_case("tree_n2_d1_none", 11, agents=3, order=2, dim=1,
                                           kind="tree", regressor="none"),
    # a directed cycle, n = 4, d = 3, friction (nu = 3)
    "cycle_n4_d3": lambda: random_case("cycle_n4_d3", 12, agents=3, order=4, dim=3,
                                       kind="cycle", regressor="friction"),
    # the paper's undirected graph (agents with 1 to 3 neighbours), n = 2, d = 2
    "paper_undirected_global": lambda: load(SCENARIOS / "paper_undirected_global.toml"),
}
_MEASURED: dict[str, object] = {}


@pytest.fixture(scope="session")
def measured(arm: toolchain.Tools, tmp_path_factory: pytest.TempPathFactory):
    """measured(case) -> ScenarioFirmware: every agent, float and double, with the closed
    loop's recorded inputs; once per session."""
    from sim.firmware import pil

    root = tmp_path_factory.mktemp("firmware")

    def get(case: str):
        if case not in _MEASURED:
            scn = CASES[case]()
            recording = pil.closed_loop(scn, root / "none", root / "build")
            _MEASURED[case] = pil.measure(scn, arm, root / "build", recording)
        return _MEASURED[case]
    return get


def test_cases_cover_the_issue() -> None:
    scns = [make() for make in CASES.values()]
    kinds = {s.graph.kind for s in scns}
    assert kinds == {"directed spanning tree", "directed cycle", "connected undirected graph"}
    assert {2, 4} <= {s.order for s in scns} and {1, 3} <= {s.dim for s in scns}
    assert any(s.nu == 0 for s in scns)
    assert any(not s.graph.neighbours(i) for s in scns for i in range(1, s.agents + 1)), (
        "a tree's root, with no neighbours")


@pytest.mark.parametrize("case", list(CASES))
def test_emulated_outputs_equal_the_host(measured, case: str) -> None:
    """Every agent, float and double, at 200 random inputs inside the funnel and along the
    closed loop (with its smallest margins): the board's outputs equal CasADi's within the
    precision's bound (double max(1e-12, 64 max(1, kappa) 2^-53); float 64 max(1, kappa)
    2^-24), every call
    returns 0, and unicorn, which counts the instructions, computes the same bits."""
    result = measured(case)
    scn = result.scenario
    assert len(result.agents) == 2 * scn.agents
    for a in result.agents:
        where = f"{case} agent {a.agent} ({a.real})"
        assert a.rows["random"] == 200 and a.rows.get("closed loop, min margin", 0) >= 1, where
        assert a.checks["matches host"], f"{where}: {a.comparison.worst}"
        assert a.checks["returns 0"] and a.checks["counter agrees with board"], where
        if a.real == "float":  # the growth constant the bound allows, measured
            assert a.comparison.max_growth <= 64, where
    assert result.passed, [(a.agent, a.real, a.checks) for a in result.agents if not a.passed]


@pytest.mark.parametrize("case", list(CASES))
def test_float_objects_call_no_double_helper(measured, case: str) -> None:
    for a in measured(case).agents:
        if a.real == "float":
            assert a.double_helpers == (), f"{case} agent {a.agent}: {a.double_helpers}"
        else:  # the single-precision FPU does double in software: the check can see them
            assert a.double_helpers, f"{case} agent {a.agent} double uses no soft double?"


@pytest.mark.parametrize("case", list(CASES))
def test_stack_measured_within_the_static_bound(measured, case: str) -> None:
    """The painted stack never exceeds the call-graph bound, and the bound is not loose
    (within 25% + 64 bytes of what a call used)."""
    for a in measured(case).agents:
        where = f"{case} agent {a.agent} ({a.real}): path {a.stack_static.path}"
        assert a.stack_static.bounded, f"{where}: {a.stack_static.why}"
        assert 0 <= a.stack_measured <= a.stack_static.bytes, where  # a leaf may use 0
        assert a.stack_static.bytes <= 1.25 * a.stack_measured + 64, where


def test_sizes_and_counts_are_consistent(measured) -> None:
    """The root (no edge, no neighbours) is the smallest agent; float is smaller and faster
    than soft-float double; flash holds the agent's object and its libm."""
    result = measured("tree_n2_d1_none")
    for real in ("float", "double"):
        agents = [a for a in result.agents if a.real == real]
        root = next(a for a in agents if not a.neighbours)
        others = [a for a in agents if a.neighbours]
        assert all(root.footprint.flash < a.footprint.flash for a in others)
        assert all(root.instructions[2] < a.instructions[0] for a in others)
        for a in agents:
            assert a.footprint.by_part["agent"][".text"] > 0
            assert any(m.startswith("libm.a(") for m in a.footprint.members) or not (
                a.neighbours)
            assert a.instructions[0] <= a.instructions[1] <= a.instructions[2]
    by = {(a.agent, a.real): a for a in result.agents}
    for agent in range(1, result.scenario.agents + 1):
        f, d = by[agent, "float"], by[agent, "double"]
        assert f.footprint.flash < d.footprint.flash and f.instructions[2] < d.instructions[2]


# ---------------------------------------------------------------------- the instruction counter
def test_instruction_counter_is_exact_on_known_loops(measured, arm: toolchain.Tools) -> None:
    """pil_calibrate(n) is 2 n + 1 instructions, pil_calibrate_it(n) 5 n + 1 issued of which
    n are skipped by their IT condition: the block counter gives exactly these; unicorn's
    per-instruction hook sees the skipped ones not, so it gives 4 n + 1."""
    from sim.firmware import icount

    elf = measured("tree_n2_d1_none").agents[0].program
    counter = icount.Counter(elf, arm)
    for n in (1, 2, 17, 1000):
        call = counter.call("pil_calibrate", (n,), cross_check=True)
        assert call.instructions == call.per_instruction_hook == 2 * n + 1
        call = counter.call("pil_calibrate_it", (n,), cross_check=True)
        assert call.instructions == 5 * n + 1 and call.per_instruction_hook == 4 * n + 1


def test_ctrl_c_during_a_counted_call_is_not_lost(measured, arm: toolchain.Tools) -> None:
    """SIGINT while unicorn runs a counted call stops it and raises KeyboardInterrupt from
    call() (its hooks are ctypes callbacks that printed and dropped the exception, and
    make firmware went on to write its results)."""
    import signal
    import threading

    from sim.firmware import icount

    counter = icount.Counter(measured("tree_n2_d1_none").agents[0].program, arm)
    for _ in range(3):
        timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT))
        timer.start()
        start = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            counter.call("pil_calibrate", (icount.MAX_INSTRUCTIONS // 2 - 1,))
        timer.join()
        assert time.monotonic() - start < 5.0
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert counter.call("pil_calibrate", (17,)).instructions == 35  # usable afterwards


def test_thumb_instruction_lengths() -> None:
    from sim.firmware.icount import thumb_instructions

    # movs r0, #0 (16); bl (32); vadd.f32 (32); bx lr (16)
    code = bytes.fromhex("0020" "00f000f8" "30ee200a" "7047")
    assert thumb_instructions(code) == 4


# ---------------------------------------------------------------------- no hidden double
def test_planted_double_literal_is_caught(arm: toolchain.Tools, tmp_path: Path) -> None:
    """The float check bites: one double literal planted into an expression of a float
    agent's C (a promotion, as an unsuffixed constant would make) makes its object reference
    __aeabi_d* helpers; the clean object references none."""
    scn = CASES["tree_n2_d1_none"]()
    gen = export.generate(scn, export.ExportOptions(real="float"))
    folder = export.write(gen, tmp_path).directory
    fn = next(c.function.name() for c in gen.controllers if c.neighbours)
    clean = (folder / f"{fn}.c").read_text(encoding="utf-8")
    expression = re.search(r"^(\s*a\w+)=\((.+)\);$", clean, re.M)
    assert expression, "an arithmetic line to plant the literal in"
    planted = (clean[:expression.start()] + f"{expression.group(1)}=(({expression.group(2)})"
               "*1.0000000000000001e-01);" + clean[expression.end():])
    (folder / "planted.c").write_text(planted, encoding="utf-8")
    for name in (f"{fn}.c", "planted.c"):
        toolchain.run([arm.gcc, *export.ARM_CFLAGS.split(), "-c", folder / name, "-o",
                       folder / f"{name}.o"])
    assert analysis.double_helpers(analysis.undefined_symbols(arm, folder / f"{fn}.c.o")) == []
    found = analysis.double_helpers(analysis.undefined_symbols(arm, folder / "planted.c.o"))
    assert found and all(s.startswith("__aeabi_") for s in found), found


def test_double_helper_pattern() -> None:
    names = ["__aeabi_dadd", "__aeabi_dcmplt", "__aeabi_d2f", "__aeabi_f2d", "__aeabi_i2d",
             "__aeabi_fadd", "__aeabi_f2iz", "__aeabi_idiv", "sqrtf", "__aeabi_uldivmod"]
    assert analysis.double_helpers(names) == sorted(
        ["__aeabi_dadd", "__aeabi_dcmplt", "__aeabi_d2f", "__aeabi_f2d", "__aeabi_i2d"])


# ---------------------------------------------------------------------- the generated Makefile
def test_committed_makefile_builds_the_library_the_test_program_links(
        arm: toolchain.Tools, tmp_path: Path) -> None:
    """generated/<preset>/ as committed: `make cortex-m4f` builds lib<name>_cortex-m4f.a
    (every agent, Cortex-M4F objects) with SPEC section 7's flags; a test program links it
    and runs on the emulated board."""
    from sim.firmware import pil, program

    preset = "paper_cycle_global"
    folder = tmp_path / preset
    shutil.copytree(ROOT / "generated" / preset, folder,
                    ignore=shutil.ignore_patterns("*.o", "*.a", "*.so", "*.su", "example"))
    makefile = (folder / "Makefile").read_text(encoding="utf-8")
    assert f"ARM_CFLAGS ?= {export.ARM_CFLAGS}" in makefile
    library = program.build_library(folder, preset, arm)
    assert library == folder / f"lib{preset}_cortex-m4f.a" and library.is_file()
    members = toolchain.run([arm.ar, "t", library]).stdout.split()
    assert members == [f"agent_{i}.cortex-m4f.o" for i in range(1, 6)]
    attributes = toolchain.run([arm.gcc.replace("gcc", "readelf"), "-A",
                                folder / "agent_1.cortex-m4f.o"]).stdout
    for tag in ("Tag_CPU_arch: v7E-M", "Tag_CPU_arch_profile: Microcontroller",
                "Tag_FP_arch: VFPv4-D16", "Tag_ABI_HardFP_use: SP only",
                "Tag_ABI_VFP_args: VFP registers"):  # Cortex-M4F, hard-float ABI
        assert tag in attributes, tag
    scn = load(SCENARIOS / f"{preset}.toml")
    gen = export.generate(scn)
    ctrl = gen.controllers[0]
    result = pil.measure_agent(scn, gen, ctrl, library, arm, None, tmp_path / "pil")
    assert result.passed, result.checks


# ---------------------------------------------------------------------- results files
def test_results_written_atomically_next_to_the_users_files(measured, arm: toolchain.Tools,
                                                             tmp_path: Path) -> None:
    import json

    from sim.firmware import report

    result = measured("tree_n2_d1_none")
    folder = tmp_path / result.scenario.name
    folder.mkdir()
    (folder / "report.json").write_text("{}", encoding="utf-8")
    (folder / "mine.txt").write_text("keep", encoding="utf-8")
    (folder / "firmware.md").write_text("old", encoding="utf-8")
    assert report.write(result, arm, tmp_path) == folder
    assert sorted(p.name for p in folder.iterdir()) == [
        "firmware.json", "firmware.md", "mine.txt", "report.json"]
    assert (folder / "mine.txt").read_text(encoding="utf-8") == "keep"
    doc = json.loads((folder / "firmware.json").read_text(encoding="utf-8"))
    assert doc["scenario"] == result.scenario.name and doc["passed"] is True
    entry = doc["agents"][0]
    for key in ("flash_bytes", "static_ram_bytes", "stack_bytes_static", "stack_bytes_measured",
                "instructions_per_call", "time_per_call_us_lower_bound", "max_difference",
                "calls_double_helper"):
        assert key in entry, key
    assert "| agent | real |" in (folder / "firmware.md").read_text(encoding="utf-8")


# ---------------------------------------------------------------------- templates (golden)
def golden(name: str, text: str) -> None:
    path = GOLDEN / name
    if UPDATE_GOLDEN:
        path.write_text(text, encoding="utf-8")
    assert path.is_file(), f"{path} missing: run with EDGEFORM_UPDATE_GOLDEN=1"
    want = path.read_text(encoding="utf-8")
    if text != want:
        import difflib

        diff = "".join(difflib.unified_diff(want.splitlines(True), text.splitlines(True),
                                            f"{name} (committed)", f"{name} (rendered)"))
        pytest.fail(f"{name} drifted from its golden file; if intended, run "
                    f"EDGEFORM_UPDATE_GOLDEN=1 pytest {__file__}:\n{diff[:4000]}",
                    pytrace=False)


@pytest.mark.parametrize("real", ["double", "float"])
def test_test_program_templates_golden(real: str) -> None:
    from codegen.templating import render
    from sim.firmware import program

    inputs = Inputs(np.array([0.0, 0.5]), np.array([[1.0, -0.25], [0.1, 3.0]]),
                    np.zeros((2, 0)), np.array([[0.75], [-1e-3]]), ("random", "closed loop"))
    golden(f"pil_main_{real}.c", program.program_source("golden banner", "agent_1", real,
                                                        inputs.rounded(real)))
    golden("link.ld", render(program.TEMPLATES / "link.ld.in", {
        "banner": "golden banner", "stack_bytes": program.STACK_BYTES}))


def test_constants_are_exact() -> None:
    from sim.firmware.program import c_constant

    for v in (0.1, -1e-300, 5e-324, 1.7976931348623157e308, -0.0):
        assert float.fromhex(c_constant(v, "double")) == v
    f = float(np.float32(0.1))
    assert c_constant(f, "float").endswith("f") and float.fromhex(c_constant(f, "float")[:-1]) == f
    with pytest.raises(ValueError):
        c_constant(float("nan"), "double")


# ---------------------------------------------------------------------- a missing toolchain
def test_missing_toolchain_names_the_install_command(monkeypatch: pytest.MonkeyPatch,
                                                     tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    """Not root (or no apt-get): make firmware stops with one line giving the command."""
    from sim.firmware.__main__ import main

    monkeypatch.setattr(toolchain.shutil, "which", lambda name: None)
    monkeypatch.setattr(toolchain, "can_install", lambda: False)
    with pytest.raises(toolchain.ToolchainMissing, match=re.escape(toolchain.INSTALL_COMMAND)):
        toolchain.ensure()
    assert main([str(SCENARIOS / "paper_tree_global.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: toolchain: not installed: ")
    assert err[0].endswith(toolchain.INSTALL_COMMAND)
    assert not any(tmp_path.iterdir())


def test_missing_toolchain_is_installed_when_root(monkeypatch: pytest.MonkeyPatch) -> None:
    """Root with apt-get: ensure() says so and runs apt-get update and install."""
    calls, said = [], []
    state = {"installed": False}
    monkeypatch.setattr(toolchain, "missing",
                        lambda: [] if state["installed"] else ["qemu-system-arm"])
    monkeypatch.setattr(toolchain, "can_install", lambda: True)

    def fake_run(cmd, **kwargs):
        calls.append(cmd)
        state["installed"] = cmd[:2] == ["apt-get", "install"]
        return subprocess.CompletedProcess(cmd, 0, "", "")
    monkeypatch.setattr(toolchain.subprocess, "run", fake_run)
    monkeypatch.setattr(toolchain, "find", lambda: "tools")
    assert toolchain.ensure(log=said.append) == "tools"
    assert calls == [["apt-get", "update"], ["apt-get", "install", "-y", *toolchain.PACKAGES]]
    assert said and "installing" in said[0] and toolchain.INSTALL_COMMAND in said[0]


# ---------------------------------------------------------------------- the fleet image
@pytest.mark.parametrize(("case", "real"), [("paper_tree_global", "float"),
                                            ("paper_tree_global", "double"),
                                            ("paper_undirected_asymmetric", "float")])
def test_fleet_image_equals_the_per_agent_firmware(arm: toolchain.Tools, tmp_path: Path,
                                                    case: str, real: str) -> None:
    """One image (shared kernels, fleet.c's table) selected as each agent at start-up gives
    that agent's per-agent test program's status and outputs, bit for bit, on QEMU; an id
    outside the fleet selects nothing (the image stops before any call)."""
    from sim.firmware import fleet
    from sim.firmware.program import emulate
    from sim.firmware.toolchain import ToolFailed

    scn = load(Path(__file__).resolve().parents[1] / "scenarios" / f"{case}.toml")
    result = fleet.check(scn, arm, tmp_path, real)
    assert result.agents == tuple(range(1, scn.agents + 1))
    assert result.passed, fleet.describe(result)
    assert result.kernels < scn.agents
    import dataclasses

    image = fleet.Program("fleet", real, result.image.parent, result.image,
                          result.image.parent / "fleet.map", result.image, fleet.ROWS)
    with pytest.raises(ToolFailed):
        emulate(dataclasses.replace(image, function=f"fleet {scn.agents + 1}"), arm,
                (scn.dim, scn.nu), ("fleet", str(scn.agents + 1)))

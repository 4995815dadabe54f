"""The closed loop at scale (issue 21): a shared set's kernels called directly with each
agent's table row (no fleet.c wrappers, no agent headers in the library) give the bits of the
per-agent C and of the wrappers; the continuous run's OpenMP threads (loop.c) give the bits of
one thread, on a ring above the threshold and on a random heterogeneous graph."""

from __future__ import annotations

import ctypes
import json
import os
from pathlib import Path

import numpy as np
import pytest
from test_kernels import RANDOM, heterogeneous

from bench.scenarios import ring
from codegen import export
from sim import harness
from sim.simulate import Settings, StreamedRun, stream_continuous

SEED = 21
POINTS = 30  # random points per comparison of controls and edge margins
#: the random graphs' runs are cut to this: thousands of right-hand sides and checked points
#: already compare every kernel call's bits (their full duration only cost suite time)
HETERO_DURATION = 1.0
ABOVE = 300  # ring agents: above loop.c's EF_PARALLEL_AGENTS (256)
THRESHOLD = 256  # loop.c EF_PARALLEL_AGENTS


def bits(run: StreamedRun) -> list[bytes]:
    """Every number of a streamed run (recorded series and statistics) as bytes."""
    stats = [np.asarray(list(v) if isinstance(v, ctypes.Array) else v, dtype=float)
             for k, v in sorted(run.stats.items()) if k != "integrator"]
    return [a.tobytes() for a in (run.t, run.y, *stats)] + [str(run.status).encode()]


def point_bits(h: harness.Harness, rng: np.random.Generator) -> list[bytes]:
    y0 = h.initial_state()
    y = y0 + rng.normal(scale=0.05, size=(POINTS, y0.size))
    t = rng.uniform(0, h.scenario.duration, POINTS)
    return [a.tobytes() for a in (*h.controls(t, y), *h.edge_margins(t, y))]


def short(scn, duration: float):
    import dataclasses
    return dataclasses.replace(scn, duration=duration)


@pytest.mark.parametrize("real", ["double", "float"])
@pytest.mark.parametrize("case", ["hetero_undirected", "ring"])
def test_direct_kernels_give_the_per_agent_and_the_wrappers_bits(
        case: str, real: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scn = short(heterogeneous(*RANDOM[case]), HETERO_DURATION) if case in RANDOM else ring(7, 2.0)
    options = export.ExportOptions(real=real)
    export.write(export.generate(scn, options), tmp_path / "agent")
    export.write(export.generate(scn, export.ExportOptions(real=real, layout="shared")),
                 tmp_path / "shared")
    per_agent = harness.build(scn, tmp_path / "agent", tmp_path / "b1", options)
    direct = harness.build(scn, tmp_path / "shared", tmp_path / "b2", options)
    monkeypatch.setattr(harness, "DIRECT_KERNELS", False)
    wrappers = harness.build(scn, tmp_path / "shared", tmp_path / "b3", options)
    # the direct library compiles the kernels, not fleet.c nor any agent header
    assert not {p.name for p in direct.path.parent.iterdir()} & {"fleet.c", "agent_1.h"}
    assert (wrappers.path.parent / "fleet.c").exists()
    assert (per_agent.source_dir / "agent_1.c").exists()
    runs = [bits(stream_continuous(h, Settings())) for h in (per_agent, wrappers, direct)]
    assert runs[0] == runs[1] == runs[2]
    points = [point_bits(h, np.random.default_rng(SEED)) for h in (per_agent, wrappers, direct)]
    assert points[0] == points[1] == points[2]


def test_threads_give_one_threads_bits_on_a_ring_above_the_threshold(tmp_path: Path) -> None:
    scn = short(ring(ABOVE, 10.0), 0.3)
    h = harness.build(scn, tmp_path / "none", tmp_path / "build")
    try:
        assert harness.set_threads(h.library, 1) == 1
        one = bits(stream_continuous(h, Settings()))
        one_points = point_bits(h, np.random.default_rng(SEED))
        assert harness.set_threads(h.library, 2, THRESHOLD) == 2
        assert bits(stream_continuous(h, Settings())) == one
        assert point_bits(h, np.random.default_rng(SEED)) == one_points
    finally:
        harness.set_threads(h.library)


@pytest.mark.parametrize("real", ["double", "float"])
def test_threads_give_one_threads_bits_on_a_heterogeneous_graph(real: str,
                                                                 tmp_path: Path) -> None:
    """Forced on (from 1 agent), 2 and 3 threads on 9 agents of different structures."""
    scn = short(heterogeneous(*RANDOM["hetero_undirected"]), HETERO_DURATION)
    h = harness.build(scn, tmp_path / "none", tmp_path / "build",
                      export.ExportOptions(real=real))
    assert len(json.loads((h.source_dir / "manifest.json").read_text())["kernels"]) > 1
    try:
        harness.set_threads(h.library, 1)
        one = bits(stream_continuous(h, Settings()))
        one_points = point_bits(h, np.random.default_rng(SEED))
        for threads in (2, 3):
            assert harness.set_threads(h.library, threads, 1) == threads
            assert bits(stream_continuous(h, Settings())) == one
            assert point_bits(h, np.random.default_rng(SEED)) == one_points
    finally:
        harness.set_threads(h.library)


def test_thread_count_from_the_environment(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    h = harness.build(ring(5, 1.0), tmp_path / "none", tmp_path / "build")
    try:
        monkeypatch.setenv("EDGEFORM_THREADS", "3")
        assert harness.set_threads(h.library) == 3
        monkeypatch.setenv("EDGEFORM_THREADS", "many")  # not an integer >= 1: the default
        default = harness.set_threads(h.library)
        monkeypatch.delenv("EDGEFORM_THREADS")
        assert harness.set_threads(h.library) == default >= 1
        assert default == len(os.sched_getaffinity(0)) or "OMP_NUM_THREADS" in os.environ
    finally:
        harness.set_threads(h.library)


def test_a_forked_child_runs_on_one_thread(tmp_path: Path) -> None:
    """OpenMP's pool does not survive a fork: harness sets a child's libraries to 1 thread."""
    h = harness.build(ring(5, 1.0), tmp_path / "none", tmp_path / "build")
    threads = h.library.edgeform_threads
    threads.restype = ctypes.c_int
    harness.set_threads(h.library, 2)
    try:
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: report its thread count, leave at once
            os.write(write, bytes([threads()]))
            os._exit(0)
        os.close(write)
        got = os.read(read, 1)
        os.waitpid(pid, 0)
        assert got == bytes([1])
        assert threads() == 2
    finally:
        harness.set_threads(h.library)


def test_a_large_shared_manifest_is_one_line_per_agent(monkeypatch: pytest.MonkeyPatch) -> None:
    """From export.MANIFEST_LINES agents on: the same JSON data, each agent on one line."""
    scn = ring(12, 1.0)
    indented = export.generate(scn, export.ExportOptions(layout="shared")).files["manifest.json"]
    monkeypatch.setattr(export, "MANIFEST_LINES", 10)
    text = export.generate(scn, export.ExportOptions(layout="shared")).files["manifest.json"]
    assert json.loads(text) == json.loads(indented)
    assert text.endswith("}\n")
    agent_lines = [line for line in text.splitlines() if line.lstrip().startswith('{"id": ')]
    assert len(agent_lines) == scn.agents
    assert len(text.splitlines()) < len(indented.splitlines()) / 4


@pytest.mark.parametrize("value", ["many", "0", "-2", "2.5", "5000", " 2"])
def test_a_thread_count_loop_c_would_ignore_is_an_error(value: str, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """loop.c falls back to every core for such a value; the library's loader says so first,
    naming the variable (a command prints it as its one error line)."""
    from codegen.errors import ScenarioError
    h = harness.build(ring(5, 1.0), tmp_path / "none", tmp_path / "build")
    monkeypatch.setenv("EDGEFORM_THREADS", value)
    with pytest.raises(ScenarioError, match="EDGEFORM_THREADS"):
        harness.load_library(h.path)
    monkeypatch.setenv("EDGEFORM_THREADS", "2")
    harness.load_library(h.path)

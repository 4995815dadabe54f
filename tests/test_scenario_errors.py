"""Bad scenario files through the command line (SPEC sections 1, 3 and 5).

One case per validation rule of the scenario file: each starts from one valid scenario dict,
breaks exactly one thing, is written as TOML and run through ``python -m codegen`` and
``python -m sim`` in a subprocess. Every run must exit with status 2, print exactly one line
``error: <file>: <key>: <what is wrong and what is allowed>`` on stderr (no traceback) and
write nothing.

The runs are started by one module-scoped fixture, forked from one interpreter that imported
the command-line tools once (tests/cli_zygote.py), one per CPU at a time; each test only checks
its own run. A few tests at the end start plain ``python -m`` subprocesses.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from codegen.errors import ScenarioError
from codegen.scenario import load
from tests.cli_zygote import Job, run_all
from tests.factory import scenario_dict, to_toml, write_scenario

COMMANDS = ("codegen", "sim")
TIMEOUT_S = 120.0

# The valid starting point: N = 4 agents, order n = 2, dim d = 2, a directed path of m = 3
# edges (a spanning tree rooted at agent 1), sqrt performance function, friction regressor
# (nu = d = 2). Every case below changes one thing of it.
N, ORDER, DIM = 4, 2, 2
CHAIN = [[1, 2], [2, 3], [3, 4]]
M = len(CHAIN)


def base_scenario() -> dict[str, Any]:
    raw = scenario_dict(np.random.default_rng(20240611), agents=N, order=ORDER, dim=DIM,
                        kind="tree", function="sqrt", regressor="friction")
    raw["name"] = "bad_input_case"
    raw["graph"] = {"directed": True, "edges": copy.deepcopy(CHAIN)}
    return raw


BASE = base_scenario()
Edit = Callable[[dict[str, Any]], None]


def _parent(raw: dict[str, Any], path: str) -> tuple[Any, Any]:
    """The container and final index of a dotted path such as ``initial.positions.2.1``."""
    *parents, last = (int(p) if p.isdigit() else p for p in path.split("."))
    node: Any = raw
    for p in parents:
        node = node[p]
    return node, last


def setting(path: str, value: Any) -> Edit:
    def edit(raw: dict[str, Any]) -> None:
        node, last = _parent(raw, path)
        node[last] = value
    return edit


def removing(path: str) -> Edit:
    def edit(raw: dict[str, Any]) -> None:
        node, last = _parent(raw, path)
        del node[last]
    return edit


def combined(*edits: Edit) -> Edit:
    def edit(raw: dict[str, Any]) -> None:
        for e in edits:
            e(raw)
    return edit


def graph(edges: list[list[int]], directed: bool = True) -> Edit:
    return setting("graph", {"directed": directed, "edges": edges})


def overrides(*tables: dict[str, Any]) -> Edit:
    return setting("performance.edges", list(tables))


@dataclass(frozen=True)
class Case:
    """One broken input: the key the error must name and a fragment of its message."""

    id: str
    key: str
    fragment: str
    edit: Edit | None = None  # applied to a copy of BASE
    text: Callable[[str], str] | None = None  # applied to the TOML text
    absent: bool = False  # pass a path that does not exist

    def prepare(self, folder: Path) -> Path:
        path = folder / f"{self.id}.toml"
        if self.absent:
            return path
        raw = copy.deepcopy(BASE)
        if self.edit is not None:
            self.edit(raw)
        text = to_toml(raw)
        if self.text is not None:
            text = self.text(text)
        path.write_text(text)
        return path


P = BASE["performance"]
X0 = BASE["initial"]["positions"]
OFFSET = [1.0, 0.0]
IN_0_1 = "0 < delta_lower <= 1"

CASES = [
    # unknown keys
    Case("unknown_top_level_key", "colour", "unknown key; allowed here: name, description, "
         "system", setting("colour", "red")),
    Case("unknown_system_key", "system.speed", "unknown key; allowed here: agents, order, dim",
         setting("system.speed", 1.0)),
    # missing required keys
    Case("missing_duration", "simulation.duration", "missing required key",
         removing("simulation.duration")),
    Case("missing_section", "control", "missing required key", removing("control")),
    # wrong types
    Case("agents_string", "system.agents", "must be an integer >= 2",
         setting("system.agents", "4")),
    Case("order_float", "system.order", "must be an integer >= 2",
         setting("system.order", 2.0)),
    Case("decay_bool", "performance.decay", "must be a number",
         setting("performance.decay", True)),
    # wrong lengths
    Case("gains_n_minus_1", "control.gains", f"must be a list of exactly n = {ORDER} gains",
         setting("control.gains", [2.0] * (ORDER - 1))),
    Case("initial_positions_n_minus_1_rows", "initial.positions",
         f"must be a list of {N} rows ({N} agents)", setting("initial.positions", X0[:-1])),
    Case("initial_position_row_d_plus_1", "initial.positions[2]", f"must have {DIM} entries",
         setting("initial.positions.1", [*X0[1], 0.0])),
    Case("offsets_m_minus_1_rows", "formation.offsets",
         f"must be a list of {M} rows ({M} edges)",
         setting("formation", {"offsets": [OFFSET] * (M - 1)})),
    # out of range
    Case("delta_lower_zero", "performance.delta_lower", IN_0_1,
         setting("performance.delta_lower", 0.0)),
    Case("delta_upper_above_1", "performance.delta_upper", "0 < delta_upper <= 1",
         setting("performance.delta_upper", 1.5)),
    Case("beta_inf_equals_beta0", "performance.beta_inf", "0 < beta_inf < beta0",
         setting("performance.beta_inf", P["beta0"])),
    Case("beta0_above_iota_sqrt", "performance.beta0", "beta0 <= iota = 1.0",
         setting("performance.beta0", 1.2)),
    Case("beta0_above_iota_tan", "performance.beta0", "beta0 <= iota = 1.5707963",
         combined(setting("performance.function", "tan"), setting("performance.beta0", 1.6))),
    Case("beta_inf_zero", "performance.beta_inf", "0 < beta_inf",
         setting("performance.beta_inf", 0.0)),
    Case("decay_zero", "performance.decay", "must be > 0", setting("performance.decay", 0.0)),
    Case("gain_zero", "control.gains[2]", "must be > 0", setting("control.gains.1", 0.0)),
    Case("adaptation_zero", "control.adaptation", "must be > 0",
         setting("control.adaptation", 0.0)),
    Case("adaptation_entry_negative", "control.adaptation[2]", "must be > 0",
         setting("control.adaptation", [1.0, -0.5])),
    Case("order_one", "system.order", "must be >= 2", setting("system.order", 1)),
    Case("dim_zero", "system.dim", "must be >= 1", setting("system.dim", 0)),
    Case("agents_one", "system.agents", "must be >= 2", setting("system.agents", 1)),
    # non-finite numbers (the TOML writer spells them nan and inf)
    Case("beta0_nan", "performance.beta0", "must be a finite number",
         setting("performance.beta0", float("nan"))),
    Case("position_inf", "initial.positions[3][2]", "must be a finite number",
         setting("initial.positions.2", [X0[2][0], float("inf")])),
    # names
    Case("name_uppercase", "name", "must match [a-z][a-z0-9_]*", setting("name", "Formation")),
    Case("name_leading_digit", "name", "must match [a-z][a-z0-9_]*", setting("name", "5robots")),
    # edges
    Case("edge_agent_above_n", "graph.edges[3]", f"agents are 1..{N}",
         graph([[1, 2], [2, 3], [3, N + 1]])),
    Case("edge_agent_zero", "graph.edges[2]", f"agents are 1..{N}",
         graph([[1, 2], [0, 3], [3, 4]])),
    Case("edge_self_loop", "graph.edges[2]", "an edge joins two different agents",
         graph([[1, 2], [3, 3], [3, 4]])),
    Case("edge_duplicate_directed", "graph.edges[3]", "duplicate of edge 1 [1, 2]",
         graph([[1, 2], [2, 3], [1, 2]])),
    Case("edge_duplicate_undirected_reversed", "graph.edges[4]",
         "duplicate of edge 1 [1, 2]", graph([[1, 2], [2, 3], [3, 4], [2, 1]], directed=False)),
    # per-edge performance overrides
    Case("override_missing_edge", "performance.edges[1].edge",
         f"must name an existing edge 1..{M}", overrides({"edge": M + 1, "delta_lower": 0.5})),
    Case("override_unknown_key", "performance.edges[1].delta_low",
         "unknown key; allowed here: edge, function, delta_lower",
         overrides({"edge": 1, "delta_low": 0.5})),
    Case("override_twice", "performance.edges[2].edge", "edge 2 is overridden twice",
         overrides({"edge": 2, "delta_lower": 0.5}, {"edge": 2, "decay": 2.0})),
    # formation
    Case("formation_positions_and_offsets", "formation", "give exactly one of positions",
         setting("formation.offsets", [OFFSET] * M)),
    Case("formation_neither", "formation", "give exactly one of positions",
         setting("formation", {})),
    # model
    Case("unknown_regressor", "model.regressor", "known: none, friction",
         setting("model.regressor", "quadratic_drag")),
    Case("theta_wrong_length", "model.theta", f"must have {DIM} entries",
         setting("model.theta", [0.25] * (DIM + 1))),
    # the file itself
    Case("invalid_toml", "file", "not valid TOML",
         text=lambda s: s.replace("[system]", "[system", 1)),
    Case("nonexistent_file", "file", "cannot read", absent=True),
    # graphs outside Assumption 1 (the message says which property fails)
    Case("directed_two_incoming", "graph.edges", "agent 2 has 2 incoming edges",
         graph([[1, 2], [3, 2], [3, 4]])),
    Case("directed_root_cannot_reach", "graph.edges", "cannot be reached from agent 3",
         graph([[1, 2], [2, 1], [3, 4]])),
    Case("directed_m_n_plus_1", "graph.edges",
         f"neither a directed spanning tree ({N - 1} edges) nor a directed cycle ({N} edges)",
         graph([[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]])),
    Case("directed_n_edges_not_a_cycle", "graph.edges",
         "a directed cycle needs exactly one of each at every agent",
         graph([[1, 2], [1, 3], [3, 4], [4, 2]])),
    Case("directed_disjoint_cycles", "graph.edges", "disjoint",
         graph([[1, 2], [2, 1], [3, 4], [4, 3]])),
    Case("undirected_disconnected", "graph.edges", "not connected",
         graph([[1, 2], [2, 3], [3, 1]], directed=False)),
    Case("undirected_too_few_edges", "graph.edges", "at least N - 1",
         graph([[1, 2], [3, 4]], directed=False)),
    # sizes edgeform cannot build (issue 12): refused with the reason, before any allocation
    Case("name_too_long", "name", "at most 64 characters", setting("name", "a" * 300)),
    Case("order_too_high", "system.order", "must be <= 35", setting("system.order", 172)),
    Case("agents_too_many", "system.agents", "must be <= 10000",
         combined(setting("system.agents", 100_000),
                  graph([[k, k + 1] for k in range(1, 100_000)]))),
    Case("duration_too_long", "simulation.duration", "must be <= 1e+06",
         setting("simulation.duration", 1e300)),
    Case("formation_overflow", "formation.positions", "overflows",
         setting("formation.positions", [[1e308, 0.0], [-1e308, 0.0], [0.0, 0.0],
                                         [1.0, 0.0]])),
    Case("initial_error_overflow", "initial.positions", "overflows",
         setting("initial.positions", [[1e308, 0.0], [-1e308, 0.0], [0.0, 0.0], [1.0, 0.0]])),
    Case("offsets_not_closing_a_cycle", "formation.offsets", "do not close around the cycle",
         combined(graph([[1, 2], [2, 3], [3, 4], [4, 1]]),
                  setting("formation", {"offsets": [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0],
                                                    [0.0, -0.5]]}))),
    Case("file_too_large", "file", "is at most 4194304 bytes",
         text=lambda s: s + "# " + "x" * (4 << 20) + "\n"),
    Case("toml_nested_too_deep", "file", "nested too deeply",
         text=lambda s: s + "\ndeep = " + "[" * 1000 + "]" * 1000 + "\n"),
    # adaptation is required only when the regressor has parameters
    Case("adaptation_missing_with_friction", "control.adaptation", "missing required key",
         removing("control.adaptation")),
    # the [deployment] table (issue 8)
    Case("deployment_rate_missing", "deployment.rate", "missing required key",
         setting("deployment", {"real": "float"})),
    Case("deployment_rate_zero", "deployment.rate", "must be > 0",
         setting("deployment", {"rate": 0.0})),
    Case("deployment_rate_too_high", "deployment.rate", "must be <= 1e+06",
         setting("deployment", {"rate": 1e7})),
    Case("deployment_real_unknown", "deployment.real", "must be one of double, float",
         setting("deployment", {"rate": 100.0, "real": "half"})),
    Case("deployment_noise_length", "deployment.noise", f"must have {ORDER} entries",
         setting("deployment", {"rate": 100.0, "noise": [0.01]})),
    Case("deployment_noise_negative", "deployment.noise[2]", "must be >= 0",
         setting("deployment", {"rate": 100.0, "noise": [0.01, -0.01]})),
    Case("deployment_delay_negative", "deployment.delay", "must be >= 0",
         setting("deployment", {"rate": 100.0, "delay": -1})),
    Case("deployment_delay_float", "deployment.delay", "must be an integer",
         setting("deployment", {"rate": 100.0, "delay": 1.5})),
    Case("deployment_u_max_zero", "deployment.u_max", "must be > 0",
         setting("deployment", {"rate": 100.0, "u_max": 0.0})),
    Case("deployment_seed_negative", "deployment.seed", "must be >= 0",
         setting("deployment", {"rate": 100.0, "seed": -3})),
    Case("deployment_unknown_key", "deployment.jitter", "unknown key; allowed here: rate",
         setting("deployment", {"rate": 100.0, "jitter": 0.1})),
]
BY_ID = {c.id: c for c in CASES}
assert len(BY_ID) == len(CASES), "case ids must be unique"


@dataclass(frozen=True)
class Run:
    folder: Path
    file: Path
    returncode: int | None  # None: timed out
    stdout: str
    stderr: str


def run_cli(command: str, files: list[Path], folder: Path, *extra: str) -> Run:
    argv = [sys.executable, "-m", command, *map(str, files), "--out", str(folder / "out"),
            *extra]
    try:
        proc = subprocess.run(argv, cwd=folder, capture_output=True, text=True,
                              timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        return Run(folder, files[0], None, str(exc.stdout), f"timed out: {exc}")
    return Run(folder, files[0], proc.returncode, proc.stdout, proc.stderr)


def assert_nothing_written(folder: Path, inputs: set[str]) -> None:
    out = folder / "out"
    assert not out.exists() or not any(out.iterdir()), \
        f"bad input left files behind: {sorted(p.name for p in out.rglob('*'))}"
    stray = set(os.listdir(folder)) - inputs - {"out"}
    assert not stray, f"bad input wrote {sorted(stray)} into the working folder"


def assert_one_error_line(run: Run, key: str, fragment: str) -> None:
    assert "Traceback" not in run.stderr, run.stderr
    assert run.returncode == 2, (run.returncode, run.stderr)
    lines = run.stderr.splitlines()
    assert len(lines) == 1, f"expected exactly one stderr line, got {len(lines)}:\n{run.stderr}"
    prefix = f"error: {run.file}: {key}: "
    assert lines[0].startswith(prefix), f"expected prefix {prefix!r}, got {lines[0]!r}"
    assert fragment in lines[0][len(prefix):], f"{fragment!r} not in {lines[0]!r}"


@pytest.fixture(scope="module")
def cli_runs(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
             ) -> dict[tuple[str, str], Run]:
    """Every selected (command, case) run, started concurrently."""
    wanted = []
    for item in request.session.items:
        spec = getattr(item, "callspec", None)
        if getattr(item, "originalname", None) == "test_bad_input" and spec is not None:
            wanted.append((spec.params["command"], spec.params["case"].id))
    jobs = []
    for command, case_id in dict.fromkeys(wanted):
        folder = tmp_path_factory.mktemp(f"{command}-{case_id}", numbered=True)
        jobs.append((command, case_id, folder, BY_ID[case_id].prepare(folder)))
    # forked from one interpreter that imported the commands once (tests/cli_zygote.py);
    # the plain subprocesses of run_cli below cover the interpreter's own start
    results = run_all([Job(command, (str(file), "--out", str(folder / "out")), folder)
                       for command, _, folder, file in jobs],
                      tmp_path_factory.mktemp("zygote"), TIMEOUT_S * len(jobs))
    return {(command, case_id): Run(folder, file, r.returncode, r.stdout, r.stderr)
            for (command, case_id, folder, file), r in zip(jobs, results, strict=True)}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
@pytest.mark.parametrize("command", COMMANDS)
def test_bad_input(cli_runs: dict[tuple[str, str], Run], command: str, case: Case) -> None:
    run = cli_runs[(command, case.id)]
    assert_one_error_line(run, case.key, case.fragment)
    assert_nothing_written(run.folder, {run.file.name})


def test_base_scenario_is_valid(tmp_path: Path) -> None:
    """Each case breaks one thing of BASE, so BASE itself must load."""
    scn = load(write_scenario(BASE, tmp_path / "base.toml"))
    assert (scn.agents, scn.order, scn.dim, scn.edges) == (N, ORDER, DIM, tuple(map(tuple, CHAIN)))
    assert scn.nu == DIM


def test_valid_file_check_passes(tmp_path: Path) -> None:
    file = write_scenario(BASE, tmp_path / "good.toml")
    run = run_cli("codegen", [file], tmp_path, "--check")
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr and "error:" not in run.stderr, run.stderr
    assert BASE["name"] in run.stdout
    assert_nothing_written(tmp_path, {file.name})


def test_one_bad_file_among_several_writes_nothing(tmp_path: Path) -> None:
    """The good file comes first: nothing may be generated for it either."""
    good = write_scenario(BASE | {"name": "good_case"}, tmp_path / "good.toml")
    bad = BY_ID["delta_lower_zero"].prepare(tmp_path)
    run = run_cli("codegen", [good, bad], tmp_path)
    assert "Traceback" not in run.stderr, run.stderr
    assert run.returncode == 2, (run.returncode, run.stderr)
    lines = run.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"error: {bad}: performance.delta_lower: "), run.stderr
    assert_nothing_written(tmp_path, {good.name, bad.name})


@pytest.mark.parametrize("case_id", ["order_one", "delta_lower_zero", "edge_agent_above_n",
                                     "directed_disjoint_cycles"])
def test_load_raises_scenario_error_with_key(tmp_path: Path, case_id: str) -> None:
    case = BY_ID[case_id]
    path = case.prepare(tmp_path)
    with pytest.raises(ScenarioError) as info:
        load(path)
    assert info.value.key == case.key
    assert info.value.file == str(path)
    assert case.fragment in info.value.message
    assert str(info.value) == f"{path}: {case.key}: {info.value.message}"

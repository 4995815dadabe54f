"""Issue 12: nothing lost, nothing wrong. Each test reproduces one failure of the hostile
trial (data loss, a report that is not true, a traceback) and shows it fixed."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import casadi as ca
import pytest

from codegen import export
from codegen.scenario import load

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def empty_folder(tmp_path: Path) -> Path:
    """An existing folder with no generated C: every run exports fresh C into its build."""
    folder = tmp_path / "no-generated"
    folder.mkdir(exist_ok=True)
    return folder


# ---------------------------------------------------------------------- 4. margin
@pytest.fixture(scope="module")
def tree_library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """paper_tree_global's agents compiled from a fresh export into one shared library."""
    folder = export.write(export.generate(load(SCENARIOS / "paper_tree_global.toml")),
                          tmp_path_factory.mktemp("tree")).directory
    lib = folder / "libtree.so"
    subprocess.run(["cc", *export.CFLAGS.split(), "-fPIC", "-shared", "-o", str(lib),
                    *map(str, sorted(folder.glob("agent_*.c"))), "-lm"], check=True)
    return lib


NAN, INF = math.nan, math.inf
#: (agent, t, x, x_nbr, theta_hat) that the hostile trial found reported as "fine"
NOT_FINE = [
    (2, 1.0, [1.2, -0.1, NAN, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # NaN velocity
    (2, 1.0, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [NAN, 0.0]),  # NaN theta_hat
    (2, -INF, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # t = -inf
    (2, -0.5, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # t < 0
    (2, NAN, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # t NaN
    (5, 1.0, [1.5, -0.1, INF, 0.0], [], [0.0, 0.0]),  # the root (no edge) with an inf input
]


@pytest.mark.parametrize(("agent", "t", "x", "x_nbr", "theta_hat"), NOT_FINE)
def test_margin_never_says_fine_with_a_non_finite_output(tree_library: Path, agent: int,
                                                         t: float, x: list, x_nbr: list,
                                                         theta_hat: list) -> None:
    f = ca.external(f"agent_{agent}", str(tree_library))
    u, theta_hat_dot, margin = (float(v) if v.numel() == 1 else v.full().ravel()
                                for v in f(t, x, x_nbr, theta_hat))
    assert not margin > 0, (u, theta_hat_dot, margin)


def test_margin_is_unchanged_for_finite_inputs(tree_library: Path) -> None:
    """The guard changes nothing inside the domain: a finite input inside the funnel keeps its
    positive margin, and the root keeps +inf."""
    inside = ca.external("agent_2", str(tree_library))(0.0, [1.2, -0.1, 0.1, 0.0],
                                                        [1.75, 0.0, 0.0, 0.0], [0.1, 0.0])
    assert 0 < float(inside[2]) < 2
    root = ca.external("agent_5", str(tree_library))(0.0, [1.5, -0.1, 0.0, 0.0], [], [0.0, 0.0])
    assert float(root[2]) == math.inf


# ---------------------------------------------------------------------- helpers
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tomllib  # noqa: E402

import tomli_w  # noqa: E402

from codegen.scenario import parse  # noqa: E402

#: bounded counts and times of the process tests (they run real processes)
RACE_ROUNDS = 6
STRESS_CALLS = 40
SIGINT_LATENCY_S = 1.0  # the issue: "takes effect within a second"


def cli(command: str, *args: str, cwd: Path, timeout: float = 120, **kwargs
        ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", command, *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, check=False, **kwargs)


def one_error_line(proc: subprocess.CompletedProcess, *fragments: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def scenario_file(folder: Path, name: str, base: str = "paper_tree_global", **changes) -> Path:
    """folder/<name>.toml: a preset with its name and some "table.key" values changed."""
    folder.mkdir(parents=True, exist_ok=True)
    raw = tomllib.loads((SCENARIOS / f"{base}.toml").read_text())
    raw["name"] = name
    for key, value in changes.items():
        table, field = key.split(".")
        raw[table][field] = value
    path = folder / f"{name}.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


# ---------------------------------------------------------------------- 1. no data loss
@pytest.mark.parametrize("command", ["codegen", "sim"])
def test_a_users_file_in_the_output_folder_is_never_deleted(tmp_path: Path, command: str) -> None:
    """`python -m codegen /tmp/x/paper_tree_global/my.toml --out /tmp/x` used to replace
    /tmp/x/paper_tree_global/ and my.toml with it."""
    folder = tmp_path / "x" / "paper_tree_global"
    folder.mkdir(parents=True)
    mine = folder / "my.toml"
    shutil.copy(SCENARIOS / "paper_tree_global.toml", mine)
    proc = cli(command, mine, "--out", tmp_path / "x", "--build", tmp_path / "b", cwd=tmp_path) \
        if command == "sim" else cli(command, mine, "--out", tmp_path / "x", cwd=tmp_path)
    one_error_line(proc, str(folder), "'my.toml'", "left alone")
    assert sorted(p.name for p in folder.iterdir()) == ["my.toml"]
    assert mine.read_text() == (SCENARIOS / "paper_tree_global.toml").read_text()
    assert not (tmp_path / "b").exists(), "refused before any work"


@pytest.mark.parametrize(("command", "name", "kind"), [
    ("sim", "report.md", "results"), ("codegen", "Makefile", "generated C"),
    ("codegen", "agent_1.c", "generated C")])
def test_a_users_file_named_like_edgeforms_is_not_replaced(tmp_path: Path, command: str,
                                                           name: str, kind: str) -> None:
    """A folder without edgeform's marker (a report.json or manifest.json edgeform wrote) is
    not edgeform's, even if its files have the names edgeform uses."""
    folder = tmp_path / "x" / "paper_tree_global"
    folder.mkdir(parents=True)
    (folder / name).write_text("my notes\n")
    extra = ["--build", tmp_path / "b", "--no-figures"] if command == "sim" else []
    proc = cli(command, SCENARIOS / "paper_tree_global.toml", "--out", tmp_path / "x", *extra,
               cwd=tmp_path)
    one_error_line(proc, str(folder), f"'{name}'", kind)
    assert (folder / name).read_text() == "my notes\n"


@pytest.mark.parametrize("name", ["codegen", "scenarios"])
def test_a_scenario_named_like_a_project_folder_cannot_replace_it(tmp_path: Path,
                                                                  name: str) -> None:
    """A scenario named `codegen` or `scenarios` with `--out .` used to replace the project's
    own package or folder; here on a copy of those folders' shape."""
    project = tmp_path / "project"
    (project / name).mkdir(parents=True)
    marker = project / name / ("__init__.py" if name == "codegen" else "preset.toml")
    marker.write_text("# the project's own file\n")
    path = scenario_file(tmp_path, name)
    for command in ("codegen", "sim"):  # --out the project (run from elsewhere: a fake
        #                                   codegen/ in the working folder would be imported)
        proc = cli(command, path, "--out", project, *(["--build", tmp_path / "b"]
                                                      if command == "sim" else []), cwd=tmp_path)
        one_error_line(proc, marker.name)
        assert marker.read_text() == "# the project's own file\n"


def test_an_earlier_output_is_replaced_and_other_commands_files_kept(tmp_path: Path) -> None:
    """A results folder holding only edgeform's files is replaced; firmware.json and rate.json
    (other commands' outputs) survive a new simulation report."""
    out = tmp_path / "r"
    file = SCENARIOS / "paper_cycle_global.toml"
    args = (file, "--out", out, "--build", tmp_path / "b", "--no-figures")
    assert cli("sim", *args, cwd=tmp_path).returncode == 0
    folder = out / "paper_cycle_global"
    record = {"scenario": "paper_cycle_global", "kept": True,  # of the same controller
              "controller_sha256": json.loads((folder / "report.json").read_text())[
                  "controller_sha256"]}
    (folder / "firmware.json").write_text(json.dumps(record))
    assert cli("sim", *args, cwd=tmp_path).returncode == 0
    assert json.loads((folder / "firmware.json").read_text()) == record
    assert (folder / "report.json").exists()


# ---------------------------------------------------------------------- 2. the right report
def test_concurrent_runs_of_same_named_scenarios_never_mix_their_controllers(
        tmp_path: Path) -> None:
    """Two processes, same scenario name, different gains, one build folder: every report
    names the controller of its own scenario, and a later sequential run of each gives the
    same numbers (the cache was not poisoned)."""
    files = {g: scenario_file(tmp_path / g, "race_case", **{"control.gains": gains,
                                                             "simulation.duration": 2.0})
             for g, gains in (("soft", [2.0, 5.0]), ("stiff", [4.0, 9.0]))}
    keys = {g: export.controller_key(load(f), export.ExportOptions()) for g, f in files.items()}
    assert keys["soft"] != keys["stiff"]
    build_root = tmp_path / "build"
    seen = {g: set() for g in files}
    for round_ in range(RACE_ROUNDS):
        procs = {g: subprocess.Popen(
            [sys.executable, "-m", "sim", str(f), "--out", str(tmp_path / f"out{round_}{g}"),
             "--build", str(build_root), "--generated", str(empty_folder(tmp_path)),
             "--no-figures"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for g, f in files.items()}
        for g, p in procs.items():
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
            report = json.loads((tmp_path / f"out{round_}{g}" / "race_case" / "report.json")
                                .read_text())
            assert report["controller_sha256"] == keys[g], (round_, g)
            seen[g].add(report["min_margin"])
    for g, f in files.items():
        assert len(seen[g]) == 1, seen  # every round ran the same controller
        proc = cli("sim", f, "--out", tmp_path / f"again{g}", "--build", build_root,
                   "--generated", empty_folder(tmp_path), "--no-figures", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        report = json.loads((tmp_path / f"again{g}" / "race_case" / "report.json").read_text())
        assert report["min_margin"] in seen[g] and report["controller_sha256"] == keys[g]
    assert seen["soft"] != seen["stiff"]


STRESS = r"""
import sys
from pathlib import Path
from codegen.atomic import replace_directory
parent, tag, calls = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
for k in range(calls):
    with replace_directory(parent, "shared") as tmp:
        (tmp / "manifest.json").write_text(f'{{"generator": "edgeform {tag} {k}", "agents": '
                                           '[{"source": "agent_1.c", "header": "agent_1.h"}]}\n')
        for f in ("agent_1.c", "agent_1.h"):
            (tmp / f).write_text(f"{tag} {k}\n")
print("ok")
"""


def test_replace_directory_from_two_processes_never_fails(tmp_path: Path) -> None:
    procs = [subprocess.Popen([sys.executable, "-c", STRESS, str(tmp_path), tag,
                               str(STRESS_CALLS)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for tag in ("a", "b")]
    results = [(p, *p.communicate(timeout=120)) for p in procs]  # both, before asserting
    for p, out, err in results:
        assert p.returncode == 0 and out.strip() == "ok", err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared"]  # no temporaries left
    contents = {(tmp_path / "shared" / f).read_text() for f in ("agent_1.c", "agent_1.h")}
    assert len(contents) == 1  # one writer's folder, whole
    assert contents.pop().strip() in (tmp_path / "shared" / "manifest.json").read_text()


# ---------------------------------------------------------------------- 5. one line, exit 2
def test_out_is_checked_before_simulating(tmp_path: Path) -> None:
    file = SCENARIOS / "paper_tree_global.toml"
    regular = tmp_path / "a_file"
    regular.write_text("x")
    for out, fragment in ((regular, "is a file"), (regular / "sub", "lies under")):
        proc = cli("sim", file, "--out", out, "--build", tmp_path / "b", cwd=tmp_path)
        one_error_line(proc, fragment)
        assert not (tmp_path / "b").exists(), "nothing built before the output was checked"


@pytest.fixture
def read_only_folder(tmp_path: Path):
    """A folder nobody can write into: mode 555, or for root (who writes anywhere) the
    immutable attribute, or /sys where that is not available."""
    locked = tmp_path / "locked"
    locked.mkdir()
    if os.geteuid() != 0:
        os.chmod(locked, 0o555)
        yield locked
        os.chmod(locked, 0o755)
    elif subprocess.run(["chattr", "+i", str(locked)], capture_output=True,
                        check=False).returncode == 0:
        yield locked
        subprocess.run(["chattr", "-i", str(locked)], check=True)
    else:
        yield Path("/sys")


def test_a_read_only_output_folder_is_refused_before_work(tmp_path: Path,
                                                         read_only_folder: Path) -> None:
    proc = cli("sim", SCENARIOS / "paper_tree_global.toml", "--out", read_only_folder,
               "--build", tmp_path / "b", cwd=tmp_path)
    one_error_line(proc, "cannot write into", str(read_only_folder))
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_special_files_are_refused_unread(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "s.toml"
    if kind == "fifo":
        os.mkfifo(path)
    else:
        path = Path("/dev/zero")  # reading it would never end
    for command in ("codegen", "sim"):
        proc = cli(command, path, "--out", tmp_path / "o", cwd=tmp_path, timeout=30)
        one_error_line(proc, f"{path}: file: is a", "not a regular file")


@pytest.mark.parametrize("damage", ["corrupt manifest", "missing source", "edited source"])
def test_a_damaged_generated_folder_names_the_file_and_make_regen(tmp_path: Path,
                                                                 damage: str) -> None:
    gen = tmp_path / "gen"
    shutil.copytree(ROOT / "generated" / "paper_tree_global", gen / "paper_tree_global")
    folder = gen / "paper_tree_global"
    if damage == "corrupt manifest":
        (folder / "manifest.json").write_text('{"agents": [')
        culprit = folder / "manifest.json"
    elif damage == "missing source":
        (folder / "agent_2.c").unlink()
        culprit = folder / "agent_2.c"
    else:
        (folder / "agent_3.c").write_text((folder / "agent_3.c").read_text() + "\n/* x */\n")
        culprit = folder / "agent_3.c"
    proc = cli("sim", SCENARIOS / "paper_tree_global.toml", "--generated", gen, "--out",
               tmp_path / "r", "--build", tmp_path / "b", cwd=tmp_path)
    one_error_line(proc, str(culprit), "make regen")
    assert not (tmp_path / "r").exists()


def test_same_named_files_in_one_batch_are_refused(tmp_path: Path) -> None:
    a = scenario_file(tmp_path / "a", "twin")
    b = scenario_file(tmp_path / "b", "twin", **{"control.gains": [3.0, 6.0]})
    proc = cli("sim", a, b, "--out", tmp_path / "r", "--build", tmp_path / "bb", cwd=tmp_path)
    one_error_line(proc, f"'twin' is also the name of {b}")
    assert not (tmp_path / "r").exists()


def test_a_batch_reports_every_bad_file(tmp_path: Path) -> None:
    bad = [scenario_file(tmp_path, f"bad_{k}", **{"control.gains": [1.0]}) for k in range(3)]
    good = scenario_file(tmp_path, "good")
    for command in ("codegen", "sim"):
        proc = cli(command, good, *bad, "--out", tmp_path / "r", cwd=tmp_path)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert [line.split(": ")[1] for line in lines] == [str(p) for p in bad]
        assert all("control.gains" in line for line in lines)
        assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------- 7. signals
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path: Path) -> None:
    out = tmp_path / "r"
    out.mkdir()
    killed = ("import os, sys; from codegen.atomic import temporary\n"  # a SIGKILL, in effect
              "with temporary(sys.argv[1], '.paper_cycle_global.tmp-') as t:\n"
              "    (t / 'report.json').write_text('{}'); os._exit(0)")
    subprocess.run([sys.executable, "-c", killed, str(out)], check=True)
    assert len(list(out.iterdir())) == 2  # the temporary and its marker
    mine = out / "mine.txt"  # not a temporary: left alone
    mine.write_text("keep")
    proc = cli("sim", SCENARIOS / "paper_cycle_global.toml", "--out", out, "--build",
               tmp_path / "b", "--no-figures", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt", "paper_cycle_global"]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_while_writing_leaves_nothing_half_done(tmp_path: Path, signum: int) -> None:
    """The signal arrives while the figures are being written into the temporary folder:
    exit 128 + signal with one line, no temporary folder left, the previous results whole."""
    out = tmp_path / "r"
    args = [sys.executable, "-m", "sim", str(SCENARIOS / "paper_undirected_global.toml"),
            "--out", str(out), "--build", str(tmp_path / "b")]
    assert subprocess.run([*args, "--no-figures"], capture_output=True, check=False
                          ).returncode == 0
    before = (out / "paper_undirected_global" / "report.json").read_bytes()
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = ""
    while "writing the report" not in seen:
        chunk = p.stdout.read(1)
        assert chunk, p.stderr.read()
        seen += chunk
    time.sleep(0.3)  # inside the figures
    p.send_signal(signum)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + signum, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert sorted(q.name for q in out.iterdir()) == ["paper_undirected_global"]
    assert (out / "paper_undirected_global" / "report.json").read_bytes() == before


def test_a_signal_during_symbolic_generation_is_never_lost(tmp_path: Path) -> None:
    """SIGINT, SIGTERM and SIGHUP at several moments of a 300-agent export: exit 130 / 128 +
    signal with one line and nothing written. Raised inside CasADi's SWIG code, the
    exception was dropped (the export finished and exited 0) or became a SystemError
    traceback; now it waits for the agent being built."""
    import numpy as np
    from factory import scenario_dict, write_scenario

    raw = scenario_dict(np.random.default_rng(3), agents=300, kind="tree", asymmetric=False)
    path = write_scenario(raw | {"name": "big_tree"}, tmp_path / "big_tree.toml")
    for k, (signum, delay) in enumerate([(signal.SIGTERM, 0.05), (signal.SIGINT, 0.2),
                                         (signal.SIGHUP, 0.35), (signal.SIGTERM, 0.5),
                                         (signal.SIGINT, 0.65)]):
        out = tmp_path / f"out{k}"
        p = subprocess.Popen([sys.executable, "-m", "codegen", str(path), "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        seen = ""
        while "controller edge ..." not in seen:  # the handlers are installed, work begun
            chunk = p.stdout.read(1)
            assert chunk, p.stderr.read()
            seen += chunk
        time.sleep(delay)
        p.send_signal(signum)
        rest, err = p.communicate(timeout=60)
        assert "wrote" not in rest, (signum, delay, rest)  # the export did not go on
        expected = 130 if signum == signal.SIGINT else 128 + signum
        assert p.returncode == expected, (signum, delay, p.returncode, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())


def test_sigint_during_a_long_c_integration_exits_130_within_a_second(tmp_path: Path) -> None:
    path = scenario_file(tmp_path, "long_run", **{"simulation.duration": 1000.0})
    p = subprocess.Popen([sys.executable, "-m", "sim", str(path), "--rate", "100000", "--out",
                          str(tmp_path / "r"), "--build", str(tmp_path / "b")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = ""
    while "integrating" not in seen:
        chunk = p.stdout.read(1)
        assert chunk, p.stderr.read()
        seen += chunk
    time.sleep(0.5)  # well inside the C loop (1e8 samples)
    start = time.perf_counter()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    latency = time.perf_counter() - start
    assert p.returncode == 130, err
    assert err.strip().splitlines() == [err.strip()] and "Traceback" not in err, err
    assert latency < SIGINT_LATENCY_S + 1.0, latency  # + interpreter shutdown
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------- 9. confused users
def test_too_tight_tolerances_are_reported_as_such(tmp_path: Path) -> None:
    proc = cli("sim", SCENARIOS / "paper_tree_global.toml", "--rtol", "1e-14", "--atol",
               "1e-300", "--out", tmp_path / "r", "--build", tmp_path / "b", "--no-figures",
               cwd=tmp_path)
    assert proc.returncode == 3, proc.stderr
    report = json.loads((tmp_path / "r" / "paper_tree_global" / "report.json").read_text())
    integration = next(c for c in report["checks"] if c["name"] == "integration")
    assert "more accuracy than double precision" in integration["detail"]
    assert "stiff" not in integration["detail"]
    assert report["outcome"] == "undecided"


def test_unreachable_offsets_name_the_cycle() -> None:
    raw = tomllib.loads((SCENARIOS / "paper_cycle_global.toml").read_text())
    raw["formation"] = {"offsets": [[1.0, 0.0]] * 5}  # sums to (5, 0) around the cycle
    with pytest.raises(Exception) as info:
        parse(raw, "<cycle>")
    assert "do not close around the cycle" in str(info.value)
    assert "->" in str(info.value)


# ---------------------------------------------------------------------- the new-user trial
def two_robots(folder: Path, **changes) -> Path:
    """Two robots on a line, no regressor, one moving: the trial's smallest case."""
    raw = {"name": "two", "system": {"agents": 2, "order": 2, "dim": 1},
           "graph": {"directed": True, "edges": [[1, 2]]},
           "formation": {"positions": [[0.0], [1.0]]},
           "performance": {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                           "beta0": 1.0, "beta_inf": 0.1, "decay": 1.0},
           "control": {"gains": [2.0, 5.0]}, "model": {"regressor": "none"},
           "initial": {"positions": [[0.2], [1.0]], "velocities": [[0.0], [0.3]]},
           "simulation": {"duration": 10.0}}
    for key, value in changes.items():
        table, field = key.split(".")
        raw[table][field] = value
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "two.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


def test_a_rate_below_one_sample_per_run_still_samples_once(tmp_path: Path) -> None:
    """rate x duration <= 1e-9 used to take no sample at all and report PASSED: the loop
    samples at t = 0 and holds that u; here the funnel is then left."""
    path = two_robots(tmp_path)
    proc = cli("sim", path, "--rate", "1e-11", "--no-figures", "--out", tmp_path / "r",
               "--build", tmp_path / "b", cwd=tmp_path)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    report = json.loads((tmp_path / "r" / "two" / "report.json").read_text())
    assert report["samples"] == 1 and report["first_violation"] is not None


def test_a_barrier_stop_fails_the_bounds_check_too(tmp_path: Path) -> None:
    """A funnel collapsing at once (decay 1e300) stops the integration at the barrier; the
    bounds check must agree that a bound was left, not report min margin inf as held."""
    path = two_robots(tmp_path, **{"performance.decay": 1e300})
    proc = cli("sim", path, "--no-figures", "--out", tmp_path / "r", "--build", tmp_path / "b",
               cwd=tmp_path)
    assert proc.returncode == 3
    report = json.loads((tmp_path / "r" / "two" / "report.json").read_text())
    checks = {c["name"]: c["passed"] for c in report["checks"]}
    assert not checks["integration"] and not checks["bounds"]
    assert report["first_violation"]["edge"] == 1


def line4_results(tmp_path: Path) -> tuple:
    """The arguments of a `python -m sim` of line4_order4 into tmp_path/r (build cache
    tmp_path/b, no figures), after one such run has written its results folder."""
    args = (SCENARIOS / "line4_order4.toml", "--out", tmp_path / "r", "--build",
            tmp_path / "b", "--no-figures")
    assert cli("sim", *args, cwd=tmp_path).returncode == 0
    return args


@pytest.fixture
def immutable(tmp_path: Path):
    """make(path): chattr +i, undone afterwards; skips where the attribute cannot be set."""
    made = []

    def make(path: Path) -> Path:
        if subprocess.run(["chattr", "+i", str(path)], capture_output=True,
                          check=False).returncode:
            pytest.skip("chattr +i is not available here")
        made.append(path)
        return path
    yield make
    for path in made:
        subprocess.run(["chattr", "-i", str(path)], check=False)


def test_an_output_folder_that_cannot_be_replaced_is_one_error_line(tmp_path: Path,
                                                                    immutable) -> None:
    args = line4_results(tmp_path)
    folder = immutable(tmp_path / "r" / "line4_order4")
    before = sorted(p.name for p in folder.iterdir())
    one_error_line(cli("sim", *args, cwd=tmp_path), str(folder), "cannot be replaced")
    assert sorted(p.name for p in folder.iterdir()) == before
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["line4_order4"]


def test_find_rate_into_a_folder_it_cannot_write_is_refused_before_the_search(
        tmp_path: Path, immutable) -> None:
    """--find-rate and make firmware write into an existing results folder; one that cannot
    be written is exit 2 and one line before any work, never a traceback after it."""
    args = line4_results(tmp_path)
    folder = immutable(tmp_path / "r" / "line4_order4")
    before = sorted(p.name for p in folder.iterdir())
    p = cli("sim", *args, "--find-rate", cwd=tmp_path)
    one_error_line(p, str(folder), "cannot be replaced or written into")
    assert "searching" not in p.stdout
    p = cli("sim.firmware", SCENARIOS / "line4_order4.toml", "--out", tmp_path / "r",
            "--build", tmp_path / "b", cwd=tmp_path)
    one_error_line(p, str(folder), "cannot be replaced or written into")
    assert p.stdout == ""  # neither the toolchain nor the closed-loop run was started
    assert sorted(p.name for p in folder.iterdir()) == before
    (tmp_path / "file").write_text("")
    one_error_line(cli("sim.firmware", SCENARIOS / "line4_order4.toml", "--out",
                       tmp_path / "file", cwd=tmp_path), "is a file")


@pytest.mark.parametrize("command", ["sim", "sim.firmware", "sim.campaign"])
def test_a_build_folder_that_cannot_be_written_is_one_error_line(tmp_path: Path,
                                                                  command: str) -> None:
    """--build a file, or under one: exit 2 and one line before any work (a traceback from
    the compile step before), in every command that compiles; the API says the same."""
    from codegen.errors import ScenarioError
    from sim import api

    (tmp_path / "file").write_text("")
    source = (ROOT / "campaigns" / "tree_global_anywhere.toml" if command == "sim.campaign"
              else SCENARIOS / "line4_order4.toml")
    for build in (tmp_path / "file", tmp_path / "file" / "below"):
        p = cli(command, source, "--out", tmp_path / "r", "--build", build, cwd=tmp_path)
        one_error_line(p, f"{build}: --build:", "file")
        assert not (tmp_path / "r").exists()
    if command == "sim":
        with pytest.raises(ScenarioError, match="build_root=: is a file"):
            api.harness(api.load(source), build_root=tmp_path / "file")
        # --compare checks two results folders under one --out: one line, not two
        one_error_line(cli(command, source, "--compare", "--out", tmp_path / "file",
                           cwd=tmp_path), "--out: is a file")


def test_sim_plot_redraws_only_edgeforms_own_folders(tmp_path: Path, immutable) -> None:
    """python -m sim.plot replaces figures and report.md: it draws a run's folder, refuses
    one that holds a user's report.md beside a copied timeseries.npz (it overwrote it), and
    a damaged npz or a folder it cannot write is one error line (tracebacks before)."""
    line4_results(tmp_path)
    run = tmp_path / "r" / "line4_order4"
    p = cli("sim.plot", run, "--no-gif", cwd=tmp_path)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert (run / "edge_errors.png").stat().st_size > 0 and "edge_errors.png" in p.stdout
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(run / "timeseries.npz", mine)
    (mine / "report.md").write_text("my notes")
    one_error_line(cli("sim.plot", mine, cwd=tmp_path), str(mine), "folder: holds")
    assert (mine / "report.md").read_text() == "my notes"
    damaged = tmp_path / "damaged"
    shutil.copytree(run, damaged)
    data = (damaged / "timeseries.npz").read_bytes()
    (damaged / "timeseries.npz").write_bytes(data[:1000])
    one_error_line(cli("sim.plot", damaged, cwd=tmp_path), "timeseries.npz: file: not a "
                                                           "timeseries.npz")
    before = sorted(q.name for q in run.iterdir())
    figure = immutable(run / "margins.png")  # one figure the user froze
    one_error_line(cli("sim.plot", run, "--no-gif", cwd=tmp_path), str(figure),
                   "cannot be replaced")
    assert sorted(q.name for q in run.iterdir()) == before  # no temporary left
    immutable(run)
    one_error_line(cli("sim.plot", run, cwd=tmp_path), str(run), "cannot be replaced")
    assert sorted(q.name for q in run.iterdir()) == before


def test_an_unwritable_folder_inside_build_is_one_error_line(tmp_path: Path,
                                                             immutable) -> None:
    """--build itself writable, the scenario's cache folder in it not: a run that needs a
    new library is exit 2 and one line (a PermissionError traceback before)."""
    args = line4_results(tmp_path)
    immutable(tmp_path / "b" / "line4_order4")
    p = cli("sim", *args, "--rate", "100", "--real", "float", cwd=tmp_path)
    one_error_line(p, f"{tmp_path / 'b' / 'line4_order4'}: --build: cannot write into it")
    assert p.stdout.endswith("compiling 4 controllers ...\n")  # the line cut short is ended
    assert cli("sim", *args, cwd=tmp_path).returncode == 0  # what is built still runs


def test_a_previous_folder_that_cannot_be_removed_is_said(tmp_path: Path, immutable) -> None:
    """An immutable file in the previous results: the new folder goes in, and what could not
    be removed of the old one is named on stderr (it was left as a hidden folder silently)."""
    args = line4_results(tmp_path)
    immutable(tmp_path / "r" / "line4_order4" / "report.md")
    p = cli("sim", *args, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    left = [q for q in (tmp_path / "r").iterdir()  # and its marker, beside it
            if q.name != "line4_order4" and not q.name.endswith(".edgeform-temporary")]
    assert len(left) == 1 and (left[0] / "report.md").exists()
    assert p.stderr.strip() == (f"warning: {left[0]} (the previous line4_order4, or an "
                                "unfinished one) could not be removed entirely; what is left "
                                "of it is there")
    immutable(left[0] / "report.md")  # undone with the others afterwards


def test_a_closed_stdout_does_not_lose_the_run(tmp_path: Path) -> None:
    """`python -m sim ... | head -1`: the progress text goes, the report is written."""
    p = subprocess.Popen([sys.executable, "-m", "sim", str(SCENARIOS / "line4_order4.toml"),
                          "--out", str(tmp_path / "r"), "--build", str(tmp_path / "b"),
                          "--no-figures"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         cwd=tmp_path)
    p.stdout.readline()
    p.stdout.close()  # the reader is gone
    err = p.stderr.read().decode()
    p.stderr.close()
    assert p.wait(timeout=120) == 0 and "Traceback" not in err, err
    assert (tmp_path / "r" / "line4_order4" / "report.json").exists()


def test_outputs_follow_the_umask(tmp_path: Path) -> None:
    proc = subprocess.run(["sh", "-c", f"umask 022 && {sys.executable} -m sim "
                           f"{SCENARIOS / 'line4_order4.toml'} --out {tmp_path / 'r'} --build "
                           f"{tmp_path / 'b'} --no-figures"], capture_output=True, text=True,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    folder = tmp_path / "r" / "line4_order4"
    assert folder.stat().st_mode & 0o777 == 0o755
    assert (folder / "report.json").stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize(("command", "args", "fragment"), [
    ("sim", ["--generated", "no/such/folder"], "--generated: is not a folder"),
    ("sim", ["--out", ""], "--out must name a folder"),
    ("sim.firmware", ["--agents", "0,9"], "--agents: agent(s) [0, 9] out of range"),
    ("sim.firmware", ["--agents", ""], "--agents: must be comma-separated agent numbers"),
    ("sim.firmware", ["--agents", "\uff11"], "--agents: must be comma-separated"),
    ("sim.firmware", ["--generated", "no/such/folder"], "--generated: is not a folder"),
    ("sim.campaign", ["--generated", "no/such/folder"], "--generated: is not a folder"),
])
def test_more_command_line_rules(tmp_path: Path, command: str, args: list[str],
                                 fragment: str) -> None:
    source = (ROOT / "campaigns" / "tree_global_anywhere.toml" if command == "sim.campaign"
              else SCENARIOS / "paper_tree_global.toml")
    proc = cli(command, source, *args, "--out", tmp_path / "r", cwd=tmp_path)
    one_error_line(proc, fragment)
    assert not (tmp_path / "r").exists()


def test_campaign_workers_are_bounded(tmp_path: Path) -> None:
    proc = cli("sim.campaign", ROOT / "campaigns" / "tree_global_anywhere.toml", "--workers",
               "500", "--out", tmp_path / "r", cwd=tmp_path, timeout=60)
    one_error_line(proc, "--workers must be <=")

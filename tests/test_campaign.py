"""Monte-Carlo campaigns on Dask (issue 10, SPEC section 8), through ``python -m sim.campaign``
in real processes: outcomes and summary, determinism whatever the workers and batches, a
worker killed mid-campaign, an interrupted and resumed campaign, worst/ files that
``python -m sim`` reproduces, and one bad-input case per campaign-file rule.

Campaigns here are small (12 to 160 runs of the paper's five robots) and every process has a
timeout. Rows are compared on every column but ``wall_time_s``: the one number that differs
between two executions of the same campaign.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from sim.campaign.draw import draw
from sim.campaign.engine import Progress
from sim.campaign.spec import parse_campaign
from sim.campaign.summary import Z95, wilson
from tests.cli_zygote import Job, Result, run_all

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
TIMEOUT_S = 180.0
POLL_S = 0.01
# A run that needs more integrator step attempts than this ends as undecided: keeps the few
# stiff draws near a bound cheap (the default budget, 2e6, is minutes for such a run).
MAX_STEPS = "50000"
# min_margin of a worst/ file run by python -m sim against its row (the same compiled maths,
# exported under another name): the 1e-9 relative.
REPRODUCE_RTOL = 1e-9
OUTCOMES = ("passed", "failed", "undecided", "infeasible")

# 40 starts spread +-0.2 around the asymmetric tree's (feasible) printed start: with seed 1
# about half are infeasible, and the rest pass, fail (no convergence) or give up (stiff).
MIXED = {"name": "mixed", "scenario": "../scenario.toml", "runs": 40, "seed": 1,
         "initial": {"positions": {"around": "scenario", "scale": 0.2}}}
# 160 starts near the global tree's (8 ms a run): long enough to interrupt, kill a worker.
LONG = {"name": "long", "scenario": "../scenario.toml", "runs": 160, "seed": 2,
        "initial": {"positions": {"around": "scenario", "scale": 0.1}}}
LONG_SCENARIO = "paper_tree_global"
# feasible starts only, in the asymmetric tree's neighbourhood (some draws are redrawn)
FEASIBLE = {"name": "feasible", "scenario": "../scenario.toml", "runs": 6, "seed": 2,
            "initial": {"positions": {"around": "scenario", "scale": 0.2,
                                      "feasible_only": True}}}


def write_campaign(folder: Path, data: dict[str, Any],
                   scenario: str = "paper_tree_asymmetric_feasible", name: str = "") -> Path:
    """folder/scenario.toml (a copy of a preset) and folder/campaigns/<name>.toml, whose
    scenario path is relative to the campaign file, not to any working folder."""
    (folder / "campaigns").mkdir(parents=True, exist_ok=True)
    shutil.copy(SCENARIOS / f"{scenario}.toml", folder / "scenario.toml")
    path = folder / "campaigns" / f"{name or data['name']}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


@contextmanager
def interruptible_children() -> Iterator[None]:
    """Children started in this block get SIGINT's default action, even when this process
    ignores SIGINT (as a shell's background job does, and exec keeps an ignored signal
    ignored): a handled signal is reset to the default in the child."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def cli(args: list[Any], cwd: Path, env: dict[str, str] | None = None,
        module: str = "sim.campaign") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=TIMEOUT_S,
                          env=None if env is None else os.environ | env)


def campaign_args(file: Path, out: Path, build: Path, *extra: Any) -> list[Any]:
    return [file, "--out", out, "--build", build, "--max-steps", MAX_STEPS, *extra]


def read_rows(folder: Path) -> list[dict[str, str]]:
    with open(folder / "runs.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def comparable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


def data_lines(folder: Path) -> int:
    try:
        return max(0, (folder / "runs.csv").read_text().count("\n") - 1)
    except OSError:
        return 0


def wait_for_rows(folder: Path, count: int, proc: subprocess.Popen, limit_s: float) -> int:
    """Poll runs.csv until it holds count rows (or the process ended); the rows seen."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and proc.poll() is None:
        n = data_lines(folder)
        if n >= count:
            return n
        time.sleep(POLL_S)
    return data_lines(folder)


@dataclass(frozen=True)
class Done:
    """A finished campaign: its process and results folder."""

    proc: subprocess.CompletedProcess
    folder: Path
    file: Path  # the campaign file

    @property
    def summary(self) -> dict[str, Any]:
        return json.loads((self.folder / "summary.json").read_text())


@pytest.fixture(scope="module")
def build(shared_build: Path) -> Path:
    """The session's build cache: each library is compiled once."""
    return shared_build


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory, build: Path) -> Done:
    """The 40-run campaign on a 2-worker local cluster, run from another working folder."""
    tmp = tmp_path_factory.mktemp("mixed")
    file = write_campaign(tmp / "input", MIXED)
    proc = cli(campaign_args(file, tmp / "out", build, "--workers", 2), cwd=tmp)
    return Done(proc, tmp / "out" / "mixed", file)


@pytest.fixture(scope="module")
def long_reference(tmp_path_factory: pytest.TempPathFactory, build: Path) -> Done:
    """The 160-run campaign, uninterrupted, on a 2-worker local cluster."""
    tmp = tmp_path_factory.mktemp("long")
    file = write_campaign(tmp / "input", LONG, LONG_SCENARIO)
    proc = cli(campaign_args(file, tmp / "out", build, "--workers", 2), cwd=tmp)
    assert proc.returncode in (0, 3), proc.stderr
    return Done(proc, tmp / "out" / "long", file)


# ---------------------------------------------------------------------- the 40-run campaign
def test_forty_runs_on_two_workers(mixed: Done) -> None:
    proc, s = mixed.proc, mixed.summary
    assert "Traceback" not in proc.stderr, proc.stderr
    rows = read_rows(mixed.folder)
    assert len(rows) == 40
    assert [(r["grid"], r["run"]) for r in rows] == [("0", str(k)) for k in range(40)]
    counts = {o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES}
    assert all(counts[o] > 0 for o in OUTCOMES), counts  # the case exercises every outcome
    assert proc.returncode == 3  # complete, and not every run passed
    assert "40 of 40 rows to run on 2 worker(s) (local cluster)" in proc.stdout
    point = s["points"][0]
    assert s["outcomes"] == point["outcomes"] == counts
    assert s["rows"] == point["runs"] == sum(counts.values()) == 40
    assert point["pass_rate"] == counts["passed"] / 40
    assert point["pass_rate_95"] == pytest.approx(list(wilson(counts["passed"], 40)))
    simulated = 40 - counts["infeasible"]
    assert point["feasible_pass_rate"] == counts["passed"] / simulated
    assert point["bounds_held"] == sum(r["check_bounds"] == "true" for r in rows)
    for r in rows:
        assert (r["passed"] == "true") == (r["outcome"] == "passed")
        checks = [r[k] for k in r if k.startswith("check_")]
        if r["outcome"] == "infeasible":  # never simulated
            assert float(r["initial_normalized_margin"]) <= 0
            assert checks == [""] * len(checks) and r["min_margin"] == ""
        else:
            assert float(r["initial_normalized_margin"]) > 0
            assert ("false" in checks) == (r["outcome"] != "passed")
    margins = [float(r["min_normalized_margin"]) for r in rows if r["outcome"] != "infeasible"]
    assert point["min_normalized_margin"]["min"] == min(margins)
    # worst/: every simulated run that did not pass, then the closest calls, at most 20
    not_passed = {(0, int(r["run"])) for r in rows if r["outcome"] in ("failed", "undecided")}
    worst = {(w["grid"], w["run"]) for w in s["worst"]}
    assert not_passed <= worst and len(worst) == min(20, simulated)
    assert sorted(p.name for p in (mixed.folder / "worst").iterdir()) == sorted(
        Path(w["file"]).name for w in s["worst"])
    for name in ("summary.md", "margin_histogram.png", "start_vs_min_margin.png",
                 "campaign.toml"):
        assert (mixed.folder / name).is_file(), name
    assert not (mixed.folder / "pass_rate_vs_rate.png").exists()  # no rates in this grid
    assert json.loads((mixed.folder / "progress.json").read_text())["state"] == "complete"


def test_same_rows_whatever_the_workers_and_batches(mixed: Done, build: Path,
                                                    tmp_path: Path) -> None:
    file = mixed.file  # the same file: its path is part of summary.json
    variants = {"one worker, batches of 3": ["--workers", 1, "--batch-size", 3],
                "two workers, one batch": ["--workers", 2, "--batch-size", 40]}
    outs = {name: tmp_path / f"out{k}" for k, name in enumerate(variants)}
    with ThreadPoolExecutor(len(variants)) as pool:
        procs = dict(zip(variants, pool.map(
            lambda name: cli(campaign_args(file, outs[name], build, *variants[name]),
                             tmp_path), variants), strict=True))
    reference = comparable(read_rows(mixed.folder))
    for name, proc in procs.items():
        assert proc.returncode == 3, (name, proc.stderr)
        folder = outs[name] / "mixed"
        assert comparable(read_rows(folder)) == reference, name
        assert (folder / "summary.json").read_bytes() == (
            mixed.folder / "summary.json").read_bytes(), name


def test_worst_file_reproduces_its_row(mixed: Done, build: Path, tmp_path: Path) -> None:
    rows = {(int(r["grid"]), int(r["run"])): r for r in read_rows(mixed.folder)}
    w = next(w for w in mixed.summary["worst"] if w["outcome"] == "failed")
    row = rows[(w["grid"], w["run"])]
    proc = cli([mixed.folder / w["file"], "--out", tmp_path, "--build", build, "--max-steps",
                MAX_STEPS], tmp_path, module="sim")
    assert proc.returncode == 3, proc.stderr  # a verification check failed, as in its row
    report = json.loads((tmp_path / Path(w["file"]).stem / "report.json").read_text())
    assert report["outcome"] == row["outcome"]
    assert [c["passed"] for c in report["checks"]] == [
        row[f"check_{c['name']}"] == "true" for c in report["checks"]]
    assert report["min_margin"] == pytest.approx(float(row["min_margin"]), rel=REPRODUCE_RTOL)


# ---------------------------------------------------------------------- sampled grid
def test_deployment_grid_and_a_float_worst_file(build: Path, tmp_path: Path) -> None:
    """Every run at every grid point with the same draws; sampled worst/ files carry their
    deployment and noise seed and reproduce (float controllers included)."""
    data = {"name": "rates", "scenario": "../scenario.toml", "runs": 3, "seed": 5,
            "initial": {"positions": {"around": "scenario", "scale": 0.05}},
            "deployment": {"rate": [200.0, 1000.0], "real": ["double", "float"],
                           "noise": [0.01, 0.01]}}
    file = write_campaign(tmp_path / "input", data, "paper_cycle_global")
    proc = cli(campaign_args(file, tmp_path / "out", build), tmp_path)
    assert proc.returncode in (0, 3), proc.stderr
    folder = tmp_path / "out" / "rates"
    rows = read_rows(folder)
    assert [(r["rate"], r["real"]) for r in rows[::3]] == [
        ("200.0", "double"), ("200.0", "float"), ("1000.0", "double"), ("1000.0", "float")]
    by_run: dict[str, set] = {}
    for r in rows:
        by_run.setdefault(r["run"], set()).add((r["noise_seed"], r["x0_1_1"]))
    assert all(len(v) == 1 for v in by_run.values())  # the same draws at every grid point
    assert len({next(iter(v)) for v in by_run.values()}) == 3  # and other draws per run
    assert (folder / "pass_rate_vs_rate.png").is_file()
    row = next(r for r in rows if r["real"] == "float" and r["rate"] == "200.0")
    worst = folder / "worst" / f"rates_g{row['grid']}_run{row['run']}.toml"
    assert worst.is_file()
    proc = cli([worst, "--out", tmp_path / "sim", "--build", build], tmp_path, module="sim")
    report = json.loads((tmp_path / "sim" / worst.stem / "report.json").read_text())
    assert report["deployment"]["real"] == "float"
    assert report["deployment"]["seed"] == int(row["noise_seed"])
    assert report["min_margin"] == pytest.approx(float(row["min_margin"]), rel=REPRODUCE_RTOL)


# ---------------------------------------------------------------------- faults
def test_a_killed_worker_loses_no_run(long_reference: Done, build: Path,
                                      tmp_path: Path) -> None:
    """Two `dask worker` processes (no nanny, each with its own build cache, as on other
    machines) on a `dask scheduler`; one is killed once rows arrive. Its batches run on the
    other, every run appears once, and the rows equal the local cluster's."""
    file = long_reference.file
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    started: list[subprocess.Popen] = []
    try:
        started.append(subprocess.Popen(
            [*dask, "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", tmp_path / "scheduler.json"], cwd=tmp_path,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 60
        while not (tmp_path / "scheduler.json").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        address = json.loads((tmp_path / "scheduler.json").read_text())["address"]
        workers = []
        for k in range(2):
            env = os.environ | {"EDGEFORM_BUILD": str(tmp_path / f"worker{k}-build")}
            workers.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads",
                 "1", "--no-nanny", "--no-dashboard", "--name", f"w{k}"], cwd=tmp_path,
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        started += workers
        client_build = tmp_path / "client-build"
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim.campaign",
             *map(str, campaign_args(file, tmp_path / "out", client_build, "--scheduler",
                                     address, "--batch-size", 2))],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        seen = wait_for_rows(tmp_path / "out" / "long", 4, proc, 160)
        workers[0].kill()
        out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        for p in reversed(started):
            p.kill()
            p.wait(timeout=30)
    assert 4 <= seen < 160, f"the kill came too late to test anything ({seen} rows)"
    assert proc.returncode in (0, 3), err
    assert "Traceback" not in err, err
    rows = read_rows(tmp_path / "out" / "long")
    assert sorted(int(r["run"]) for r in rows) == list(range(160))
    assert comparable(rows) == comparable(read_rows(long_reference.folder))
    # the workers compiled the shipped C into their own caches; the client compiled nothing
    assert list((tmp_path / "worker1-build").glob("*/lib-*/libclosed_loop.so"))
    assert not list(client_build.glob("**/libclosed_loop.so"))


def test_interrupted_then_resumed_equals_uninterrupted(long_reference: Done, build: Path,
                                                       tmp_path: Path) -> None:
    folder = tmp_path / "out" / "long"
    args = campaign_args(long_reference.file, tmp_path / "out", build, "--workers", 2,
                         "--batch-size", 2)
    with interruptible_children():
        proc = subprocess.Popen([sys.executable, "-m", "sim.campaign", *map(str, args)],
                                cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    seen = wait_for_rows(folder, 6, proc, 160)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 130, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted: "), err
    on_disk = data_lines(folder)
    assert 6 <= seen <= on_disk < 160, (seen, on_disk)  # interrupted mid-campaign
    assert json.loads((folder / "progress.json").read_text())["state"] == "interrupted"
    first = comparable(read_rows(folder))

    proc = cli([*args, "--resume"], tmp_path)
    assert proc.returncode == long_reference.proc.returncode, proc.stderr
    assert f"{160 - on_disk} of 160 rows to run" in proc.stdout
    resumed = comparable(read_rows(folder))
    assert {tuple(r.items()) for r in first} <= {tuple(r.items()) for r in resumed}
    assert resumed == comparable(read_rows(long_reference.folder))
    for name in ["summary.json", "summary.md",
                 *(f"worst/{p.name}" for p in (long_reference.folder / "worst").iterdir())]:
        assert (folder / name).read_bytes() == (long_reference.folder / name).read_bytes(), \
            name
    assert sorted(p.name for p in (folder / "worst").iterdir()) == sorted(
        p.name for p in (long_reference.folder / "worst").iterdir())


def test_ctrl_c_while_the_cluster_starts_is_not_lost(build: Path, tmp_path: Path) -> None:
    """The moment a terminal's Ctrl-C is most likely (just after pressing Enter) is while the
    workers start; it interrupts the command at once, which stops them."""
    path = write_campaign(tmp_path, FEASIBLE)
    # the controllers compiled first: with a cold cache gcc (which runs while the cluster
    # starts) can outlast the start, and the signal below then lands after the first rows
    warm = cli(campaign_args(path, tmp_path / "warm", build, "--runs", 1), tmp_path)
    assert warm.returncode == 0, warm.stderr
    with interruptible_children():
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim.campaign",
             *map(str, campaign_args(path, tmp_path / "out", build, "--workers", 2))],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = ""
    while "controllers ready" not in seen:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        seen += line
    time.sleep(0.3)  # the cluster takes over a second to start
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert err.strip() == "interrupted before the first run; nothing written", err
    assert not (tmp_path / "out").exists()


def test_the_local_cluster_runs_in_a_session_of_its_own() -> None:
    """A terminal's Ctrl-C (sent to the foreground process group) never reaches a worker;
    the workers are gone when the block ends, even when it ends in an error."""
    from sim.campaign.engine import cluster

    with pytest.raises(RuntimeError, match="the block failed"), cluster(2) as c:
        pids = list(c.client.run(os.getpid).values())
        assert len(pids) == 2 and c.local
        assert all(os.getsid(pid) != os.getsid(0) for pid in pids)
        raise RuntimeError("the block failed")
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{pid}").exists() for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(Path(f"/proc/{pid}").exists() for pid in pids)


SPAWN_VISIBLE_S = 5.0  # a spawned process must show in /proc within this (it takes ms)


def _my_local_clusters() -> set[int]:
    """The ``sim.campaign.localcluster`` processes this process started and has not reaped."""
    found = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(FileNotFoundError, ProcessLookupError, PermissionError):
                status = (entry / "status").read_text()
                parent = int(status.split("PPid:")[1].split()[0])
                if parent == os.getpid() and \
                        b"sim.campaign.localcluster" in (entry / "cmdline").read_bytes():
                    found.add(int(entry.name))
    return found


def test_the_controllers_compile_while_the_cluster_starts_and_a_failure_stops_it() -> None:
    """``while_starting`` runs once, after the cluster's process is spawned and before the
    block; when it fails, the cluster's process is gone before the error reaches the caller."""
    from sim.campaign.engine import cluster

    seen: list[set[int]] = []

    def failing() -> None:
        # the spawned process, looked for until it shows in /proc (once, on a loaded CI
        # machine, a scan at once did not see it)
        deadline = time.monotonic() + SPAWN_VISIBLE_S
        found = _my_local_clusters()
        while not found and time.monotonic() < deadline:
            time.sleep(0.01)
            found = _my_local_clusters()
        seen.append(found)
        raise RuntimeError("the compiler failed")

    with pytest.raises(RuntimeError, match="the compiler failed"), cluster(1, None, failing):
        pytest.fail("the block ran after while_starting failed")
    assert len(seen) == 1 and len(seen[0]) == 1, seen  # the cluster's process was starting
    assert not _my_local_clusters()


def test_after_a_normal_block_the_cluster_closes_in_the_background() -> None:
    """The block returns before the workers have closed; they close within the timeout."""
    from sim.campaign.engine import CLOSE_TIMEOUT_S, cluster

    calls = []
    with cluster(1, None, lambda: calls.append(1)) as c:
        assert calls == [1]
        pids = list(c.client.run(os.getpid).values())
    deadline = time.monotonic() + CLOSE_TIMEOUT_S
    while any(Path(f"/proc/{pid}").exists() for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(Path(f"/proc/{pid}").exists() for pid in pids)


# ---------------------------------------------------------------------- draws, statistics
def test_run_k_draws_depend_on_seed_and_k_only(tmp_path: Path) -> None:
    write_campaign(tmp_path, FEASIBLE)
    c = parse_campaign(copy.deepcopy(FEASIBLE), str(tmp_path / "campaigns" / "feasible.toml"))
    forward = [draw(c, k) for k in range(6)]
    backward = [draw(c, k) for k in reversed(range(6))][::-1]
    assert [d.positions for d in forward] == [d.positions for d in backward]
    assert len({d.noise_seed for d in forward}) == 6
    assert all(d.feasible for d in forward)  # feasible_only
    assert max(d.attempts for d in forward) > 1  # some starts were redrawn


def test_the_interrupted_sync_traceback_is_dropped_and_only_it() -> None:
    """Ctrl-C inside distributed's ``sync`` makes its ``cancel`` callback raise NameError on
    the event loop; that record is filtered from tornado's log, any other error is kept."""
    import logging

    from sim.campaign.engine import _InterruptedSyncFilter

    def record_of(source: str, filename: str) -> logging.LogRecord:
        scope: dict[str, Any] = {}
        exec(compile(source, filename, "exec"), scope)
        try:
            scope["cancel"]()
        except Exception:
            info = sys.exc_info()
        return logging.LogRecord("tornado.application", logging.ERROR, filename, 1,
                                 "Exception in callback", None, info)

    unbound = "def cancel():\n    if future is not None:\n        pass\n    future = 1\n"
    dask = os.path.join("site-packages", "distributed", "utils.py")
    keep = _InterruptedSyncFilter()
    assert not keep.filter(record_of(unbound, dask))
    assert keep.filter(record_of(unbound, os.path.join("project", "utils.py")))
    assert keep.filter(record_of("def cancel():\n    raise ValueError\n", dask))
    assert keep.filter(logging.LogRecord("tornado.application", logging.ERROR, dask, 1,
                                         "no traceback", None, None))


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_an_error_below_the_progress_bar_starts_on_its_own_line() -> None:
    """A terminal's bar is one line rewritten in place; a message after it (a worker lost,
    the cluster gone) must not be written onto it."""
    term = _Terminal()
    bar = Progress("c", total=10, done=0, passed=0, stream=term)
    for rows in ([{"passed": True}] * 3, [{"passed": False}]):
        bar.last = 0.0  # redraw whatever the clock says
        bar.update(rows)
    assert term.getvalue().count("\r") == 2 and "4/10 runs" in term.getvalue()
    assert "\n" not in term.getvalue()
    bar.end()
    bar.end()  # once
    assert term.getvalue().count("\n") == 1 and term.getvalue().endswith("\n")
    bar.close()  # nothing new to draw, the line is ended: no blank line
    assert term.getvalue().count("\n") == 1
    plain = io.StringIO()  # not a terminal: whole lines, nothing to end
    Progress("c", total=2, done=0, passed=0, stream=plain).update([{"passed": True}] * 2)
    before = plain.getvalue()
    assert before.count("\n") == 1
    quiet = Progress("c", total=2, done=0, passed=0, stream=plain)
    quiet.end()
    assert plain.getvalue() == before


def test_wilson_interval() -> None:
    """Textbook properties: zero successes give [0, z^2 / (n + z^2)], the interval is
    symmetric under k -> n - k, contains the estimate and shrinks like 1/sqrt(n)."""
    n = 200
    assert wilson(0, n) == (0.0, pytest.approx(Z95**2 / (n + Z95**2)))
    for k in (0, 1, 37, 100):
        lo, hi = wilson(k, n)
        lo2, hi2 = wilson(n - k, n)
        assert (lo, hi) == (pytest.approx(1 - hi2), pytest.approx(1 - lo2))
        assert lo <= k / n <= hi
    w1, w4 = (np.diff(wilson(n // 2 * m, n * m))[0] for m in (1, 4))
    assert w4 == pytest.approx(w1 / 2, rel=0.01)
    assert wilson(0, 0) == (0.0, 1.0)


# ---------------------------------------------------------------------- bad input
Edit = Callable[[dict[str, Any]], None]


def setting(path: str, value: Any) -> Edit:
    def edit(raw: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = raw
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return edit


def removing(key: str) -> Edit:
    return lambda raw: raw.pop(key)


@dataclass(frozen=True)
class Case:
    """One broken campaign (an edit of GOOD): the key the error must name and a fragment."""

    id: str
    key: str
    fragment: str
    edit: Edit | None = None
    text: str | None = None  # the whole file instead
    args: tuple[str, ...] = ()
    scenario: str = "paper_tree_asymmetric_feasible"
    file: str = "campaign"  # whose file the error names: the campaign's or the scenario's


GOOD = {"name": "good", "scenario": "../scenario.toml", "runs": 3, "seed": 1,
        "initial": {"positions": {"around": "scenario", "scale": 0.1},
                    "velocities": {"distribution": "normal", "scale": 0.1}},
        "model": {"theta": {"low": 0.1, "high": 0.4}},
        "deployment": {"rate": [100.0, 200.0], "real": "double", "noise": [0.0, 0.0]}}
ASYM = "initial.positions"

CASES = [
    Case("unknown_top_level_key", "colour", "unknown key; allowed here: name",
         setting("colour", "red")),
    Case("missing_name", "name", "missing required key", removing("name")),
    Case("missing_runs", "runs", "missing required key", removing("runs")),
    Case("missing_scenario", "scenario", "missing required key", removing("scenario")),
    Case("name_pattern", "name", "must match [a-z][a-z0-9_]*", setting("name", "Big")),
    Case("name_too_long", "name", "at most 64 characters", setting("name", "a" * 65)),
    Case("runs_zero", "runs", "must be >= 1", setting("runs", 0)),
    Case("runs_string", "runs", "must be an integer", setting("runs", "40")),
    Case("runs_times_grid_too_many", "runs", "at most 1000000", setting("runs", 600_000)),
    Case("controller_unknown", "controller", "must be one of edge, consensus",
         setting("controller", "pid")),
    Case("seed_negative", "seed", "must be >= 0", setting("seed", -1)),
    Case("seed_float", "seed", "must be an integer", setting("seed", 1.5)),
    Case("description_not_string", "description", "must be a string",
         setting("description", 3)),
    Case("scenario_not_string", "scenario", "must be the path of a scenario file",
         setting("scenario", 7)),
    Case("scenario_missing_file", "scenario", "does not exist (the path is relative to the "
         "campaign file)", setting("scenario", "scenario.toml")),
    Case("scenario_is_a_folder", "scenario", "is not a regular file", setting("scenario", "..")),
    Case("scenario_itself_invalid", "performance.delta_lower", "0 < delta_lower <= 1",
         file="scenario"),
    Case("initial_not_a_table", "initial", "must be a table", setting("initial", 3)),
    Case("initial_unknown_key", "initial.theta_hat", "unknown key; allowed here: positions",
         setting("initial.theta_hat", {})),
    Case("positions_not_a_table", ASYM, "must be a table", setting(ASYM, [1.0])),
    Case("positions_unknown_key", f"{ASYM}.spread", "unknown key; allowed here: around",
         setting(f"{ASYM}.spread", 1.0)),
    Case("positions_missing_scale", f"{ASYM}.scale", "missing required key",
         lambda raw: raw["initial"]["positions"].pop("scale")),
    Case("positions_around_unknown", f"{ASYM}.around", "must be one of formation, scenario",
         setting(f"{ASYM}.around", "origin")),
    Case("positions_distribution_unknown", f"{ASYM}.distribution",
         "must be one of uniform, normal", setting(f"{ASYM}.distribution", "cauchy")),
    Case("positions_scale_negative", f"{ASYM}.scale", "must be >= 0",
         setting(f"{ASYM}.scale", -0.1)),
    Case("positions_scale_nan", f"{ASYM}.scale", "must be a finite number",
         setting(f"{ASYM}.scale", math.nan)),
    Case("positions_shift_negative", f"{ASYM}.shift", "must be >= 0",
         setting(f"{ASYM}.shift", -1.0)),
    Case("positions_shift_overflows_the_draw", f"{ASYM}.shift", "must be within +-1e+100",
         setting(f"{ASYM}.shift", 1e308)),
    Case("positions_scale_overflows_the_draw", f"{ASYM}.scale", "must be within +-1e+100",
         setting(f"{ASYM}.scale", 9e307)),
    Case("velocities_scale_overflows_the_draw", "initial.velocities.scale",
         "must be within +-1e+100", setting("initial.velocities.scale", 1e308)),
    Case("theta_range_overflows_the_draw", "model.theta.low", "must be within +-1e+100",
         setting("model.theta.low", -1e308)),
    Case("positions_feasible_only_not_bool", f"{ASYM}.feasible_only", "must be true or false",
         setting(f"{ASYM}.feasible_only", 1)),
    Case("velocities_missing_scale", "initial.velocities.scale", "missing required key",
         setting("initial.velocities", {"distribution": "normal"})),
    Case("velocities_distribution_unknown", "initial.velocities.distribution",
         "must be one of uniform, normal", setting("initial.velocities.distribution", "flat")),
    Case("model_unknown_key", "model.gains", "unknown key; allowed here: theta",
         setting("model.gains", {})),
    Case("theta_high_below_low", "model.theta.high", "must be >= low = 0.1",
         setting("model.theta.high", 0.0)),
    Case("theta_missing_low", "model.theta.low", "missing required key",
         setting("model.theta", {"high": 0.4})),
    Case("theta_without_parameters", "model.theta", "has no parameters theta to draw",
         lambda raw: raw.pop("deployment"), scenario="line4_order4"),
    Case("deployment_unknown_key", "deployment.jitter", "unknown key; allowed here: rate",
         setting("deployment.jitter", [0.1])),
    Case("deployment_seed_is_not_a_grid_key", "deployment.seed", "derives from the campaign's"
         " seed", setting("deployment.seed", [1, 2])),
    Case("deployment_rate_missing", "deployment.rate", "the scenario has no [deployment] "
         "table", setting("deployment", {"real": ["float"]})),
    Case("deployment_rate_empty_list", "deployment.rate", "a non-empty list",
         setting("deployment.rate", [])),
    Case("deployment_rate_negative_in_list", "deployment.rate[2]", "must be > 0",
         setting("deployment.rate", [100.0, -5.0])),
    Case("deployment_rate_too_high", "deployment.rate[1]", "must be <= 1e+06",
         setting("deployment.rate", [2e6])),
    Case("deployment_real_unknown", "deployment.real[2]", "must be one of double, float",
         setting("deployment.real", ["double", "half"])),
    Case("deployment_noise_length", "deployment.noise[2]", "must have 2 entries",
         setting("deployment.noise", [[0.0, 0.0], [0.01]])),
    Case("deployment_noise_negative", "deployment.noise[1][2]", "must be >= 0",
         setting("deployment.noise", [[0.0, -0.01]])),
    Case("deployment_delay_negative", "deployment.delay", "must be >= 0",
         setting("deployment.delay", -1)),
    Case("deployment_u_max_zero", "deployment.u_max[1]", "must be > 0",
         setting("deployment.u_max", [0.0])),
    Case("not_toml", "file", "not valid TOML", text="name = [\n"),
    Case("runs_flag_zero", "--runs", "must be >= 1", args=("--runs", "0")),
    Case("workers_and_scheduler", "--scheduler", "not allowed with argument --workers",
         args=("--workers", "2", "--scheduler", "tcp://127.0.0.1:9")),
    Case("resume_without_campaign", "--resume", "no campaign to resume here",
         args=("--resume",)),
]
BY_ID = {c.id: c for c in CASES}


@dataclass(frozen=True)
class BadRun:
    folder: Path
    campaign: Path
    scenario: Path
    proc: Result  # returncode, stdout, stderr


def prepare_case(case: Case, folder: Path) -> tuple[Path, Job]:
    """The case's campaign file (and scenario) in ``folder`` and the command that runs it."""
    raw = copy.deepcopy(GOOD)
    if case.edit is not None:
        case.edit(raw)
    file = write_campaign(folder / "input", raw, case.scenario, name="good")
    if case.text is not None:
        file.write_text(case.text)
    if case.file == "scenario":
        scenario = folder / "input" / "scenario.toml"
        scenario.write_text(scenario.read_text().replace("delta_lower = 0.7",
                                                         "delta_lower = 0.0"))
    args = [file, "--out", folder / "out", "--build", folder / "build", *case.args]
    return file, Job("sim.campaign", tuple(map(str, args)), folder)


@pytest.fixture(scope="module")
def bad_runs(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
             ) -> dict[str, BadRun]:
    """Every selected case's run, forked from one interpreter that imported the command once
    (tests/cli_zygote.py: the imports dominated); the other tests here start plain
    subprocesses."""
    wanted = [item.callspec.params["case"].id for item in request.session.items
              if getattr(item, "originalname", None) == "test_bad_campaign"
              and getattr(item, "callspec", None) is not None]
    prepared = [prepare_case(BY_ID[cid], tmp_path_factory.mktemp(cid)) for cid in wanted]
    results = run_all([job for _, job in prepared], tmp_path_factory.mktemp("zygote"),
                      TIMEOUT_S * max(1, len(prepared)))
    return {cid: BadRun(job.cwd, file, file.parent / GOOD["scenario"], result)
            for cid, (file, job), result in zip(wanted, prepared, results, strict=True)}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_campaign(bad_runs: dict[str, BadRun], case: Case) -> None:
    run = bad_runs[case.id]
    proc = run.proc
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    if case.args and case.args[0] != "--resume":  # argparse names the program and the flag
        assert lines[0].startswith("error: python -m sim.campaign: "), lines[0]
        assert case.key in lines[0] and case.fragment in lines[0], lines[0]
    else:
        where = run.scenario if case.file == "scenario" else run.campaign
        if case.id == "resume_without_campaign":
            where = run.folder / "out" / "good"
        prefix = f"error: {where}: {case.key}: "
        assert lines[0].startswith(prefix), (prefix, lines[0])
        assert case.fragment in lines[0][len(prefix):], lines[0]
    assert not (run.folder / "out").exists() or not any((run.folder / "out").iterdir())
    assert not (run.folder / "build").exists()
    assert sorted(os.listdir(run.folder)) == ["input"]


def test_good_campaign_file_is_valid(tmp_path: Path) -> None:
    """Every bad case breaks one thing of GOOD, so GOOD itself must load."""
    file = write_campaign(tmp_path, GOOD)
    c = parse_campaign(copy.deepcopy(GOOD), str(file))
    assert (c.runs, len(c.grid), c.sampled) == (3, 2, True)
    assert [p.rate for p in c.grid] == [100.0, 200.0]


def test_a_foreign_file_in_the_results_folder_is_refused(tmp_path: Path) -> None:
    file = write_campaign(tmp_path / "input", GOOD)
    (tmp_path / "out" / "good").mkdir(parents=True)
    (tmp_path / "out" / "good" / "notes.txt").write_text("mine")
    proc = cli([file, "--out", tmp_path / "out", "--build", tmp_path / "build"], tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"error: {tmp_path / 'out' / 'good'}: --out: holds "
                                  "'notes.txt'"), proc.stderr
    assert (tmp_path / "out" / "good" / "notes.txt").read_text() == "mine"
    assert sorted(os.listdir(tmp_path / "out" / "good")) == ["notes.txt"]


def test_a_users_file_in_worst_is_never_deleted(mixed: Done, build: Path,
                                                tmp_path: Path) -> None:
    """worst/ holds the campaign's scenario files; a user's .toml there (any name, even one
    shaped like a worst file) makes a fresh run and --resume refuse the folder (both
    replaced every worst/*.toml before)."""
    out = tmp_path / "out"
    shutil.copytree(mixed.folder, out / "mixed")
    worst = out / "mixed" / "worst"
    kept = sorted(p.name for p in worst.iterdir())
    assert kept and all(p.endswith(".toml") for p in kept)
    (worst / "my_notes.toml").write_text("mine")
    args = campaign_args(mixed.file, out, build, "--workers", 1)
    proc = cli(args, cwd=tmp_path)
    assert proc.returncode == 2 and "worst/my_notes.toml" in proc.stderr, proc.stderr
    (worst / "my_notes.toml").unlink()
    (worst / "mixed_run999.toml").write_text('name = "mine"\n')  # a worst file's name
    proc = cli(args, cwd=tmp_path)
    assert proc.returncode == 2 and "worst/mixed_run999.toml" in proc.stderr, proc.stderr
    proc = cli([*args, "--resume"], cwd=tmp_path)  # finished: would write the final files
    assert proc.returncode == 2 and "worst/mixed_run999.toml" in proc.stderr, proc.stderr
    assert (worst / "mixed_run999.toml").read_text() == 'name = "mine"\n'
    assert sorted(p.name for p in worst.iterdir()) == sorted([*kept, "mixed_run999.toml"])


def test_resume_on_a_damaged_runs_csv_or_a_bad_scheduler_is_one_error_line(
        mixed: Done, build: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(mixed.folder, out / "mixed")
    runs = out / "mixed" / "runs.csv"
    good = runs.read_text()
    cells = list(csv.reader(io.StringIO(good)))
    outcome = cells[0].index("outcome")

    def edited(**changes: str) -> list[str]:
        row = list(cells[1])
        for k, v in changes.items():
            row[cells[0].index(k)] = v
        return row

    def text_of(rows: list[list[str]]) -> str:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(rows)
        return buf.getvalue()

    other = "failed" if cells[1][outcome] != "failed" else "passed"
    damaged = {"extra line": good + "garbage,line\n",
               "bad cell": text_of([cells[0], edited(grid="abc"), *cells[2:]]),
               "negative run": text_of([cells[0], edited(run="-1"), *cells[2:]]),
               "unknown outcome": text_of([cells[0], edited(outcome="bogus"), *cells[2:]]),
               "a run again, other results": text_of([*cells, edited(outcome=other)])}
    assert text_of(cells) == good  # the rewriting itself changes nothing
    for what, text in damaged.items():
        runs.write_text(text)
        proc = cli(campaign_args(mixed.file, out, build, "--resume"), tmp_path)
        assert proc.returncode == 2, (what, proc.stderr)
        assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
        assert f"{runs}: --resume: line " in proc.stderr, proc.stderr
        assert runs.read_text() == text  # left as it was
    for address in ("notaurl:::", "tls://127.0.0.1:8786"):
        proc = cli([mixed.file, "--out", tmp_path / "o2", "--scheduler", address], tmp_path)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.startswith("error: command line: --scheduler: cannot connect"), \
            proc.stderr


# ---------------------------------------------------------------------- the baseline
def test_the_same_starts_under_both_controllers(tmp_path: Path, build: Path) -> None:
    """controller = "consensus": the baseline on the very starts of the edge controller's
    campaign (same seed, same draws), its own funnels as an extra check, edge funnels left
    counted per run, and starts outside its consensus funnels counted infeasible (never
    simulated) while the acceptance rate still counts the scenario's feasible draws."""
    data = {"name": "pair", "scenario": "../scenario.toml", "runs": 12, "seed": 3,
            "initial": {"positions": {"around": "scenario", "scale": 0.2,
                                      "feasible_only": True}}}
    edge = write_campaign(tmp_path / "edge", data, "paper_cycle_asymmetric")
    base = write_campaign(tmp_path / "base", data | {"controller": "consensus"},
                          "paper_cycle_asymmetric")
    runs = {}
    for label, file in (("edge", edge), ("base", base)):
        proc = cli(campaign_args(file, tmp_path / label / "out", build, "--workers", 1),
                   cwd=tmp_path)
        assert proc.returncode in (0, 3), proc.stderr
        runs[label] = read_rows(tmp_path / label / "out" / "pair")
    starts = [{k: v for k, v in r.items() if k.startswith("x0_")} for r in runs["edge"]]
    assert starts == [{k: v for k, v in r.items() if k.startswith("x0_")}
                      for r in runs["base"]]
    assert all(r["drawn_feasible"] == "true" for r in runs["edge"] + runs["base"])
    assert "check_consensus_bounds" in runs["base"][0]
    assert "check_consensus_bounds" not in runs["edge"][0]
    for r in runs["base"]:
        if r["outcome"] == "infeasible":  # outside the baseline's own funnels at t = 0
            assert r["edge_funnels_left"] == ""
        else:
            assert (int(r["edge_funnels_left"]) > 0) == (r["check_bounds"] == "false")
    summary = json.loads((tmp_path / "base" / "out" / "pair" / "summary.json").read_text())
    assert summary["controller"] == "consensus"
    assert summary["acceptance"]["accepted"] == 12

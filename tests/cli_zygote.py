"""Many short command-line runs for the price of one interpreter start.

The bad-input batteries (tests/test_scenario_errors.py, tests/test_campaign.py) run about 200
``python -m <command>`` processes that each spend 0.5 to 1 s importing casadi, numpy, scipy and
networkx before they read a single key. Here one interpreter imports the command modules once,
then forks a child per run: the child changes into the run's folder, points its stdout and
stderr at files, sets ``sys.argv`` and runs the command's ``__main__`` as ``python -m`` would
(``runpy``), then ends through the interpreter's own exit (SystemExit: exit code, flushed
streams, non-daemon threads joined, atexit). Each run is still its own process with its own
exit status, working folder and output streams; what it skips is only the import.

What this cannot see, and the batteries' few plain-subprocess tests still cover: an error at
import time, and anything the interpreter's start-up does (``-m`` resolution, site).

Run as ``python -m tests.cli_zygote K < jobs.json``: jobs is a JSON list of
``{"module", "argv", "cwd", "stdout", "stderr"}``; at most K children run at once; the exit
codes come back as a JSON list on stdout, in the jobs' order.
"""

from __future__ import annotations

import importlib
import json
import os
import runpy
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

#: the command modules imported once, before the first fork (their own imports come along)
PRELOAD = ("codegen.__main__", "sim.__main__", "sim.campaign.__main__")


@dataclass(frozen=True)
class Job:
    module: str  # as after ``python -m``
    argv: tuple[str, ...]
    cwd: Path


@dataclass(frozen=True)
class Result:
    returncode: int | None  # None: the batch timed out
    stdout: str
    stderr: str


def run_all(jobs: Sequence[Job], scratch: Path, timeout_s: float,
            parallel: int | None = None) -> list[Result]:
    """Run every job (each in its own forked process) and return their results in order."""
    scratch.mkdir(parents=True, exist_ok=True)
    specs = [{"module": j.module, "argv": list(j.argv), "cwd": str(j.cwd),
              "stdout": str(scratch / f"{k}.out"), "stderr": str(scratch / f"{k}.err")}
             for k, j in enumerate(jobs)]
    root = Path(__file__).resolve().parents[1]
    env = os.environ | {"PYTHONPATH": os.pathsep.join(
        filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "tests.cli_zygote", str(parallel or os.cpu_count() or 2)],
            input=json.dumps(specs), capture_output=True, text=True, timeout=timeout_s,
            cwd=root, env=env)
    except subprocess.TimeoutExpired as exc:
        return [Result(None, "", f"timed out: {exc}")] * len(jobs)
    if proc.returncode != 0:
        raise RuntimeError(f"the zygote failed ({proc.returncode}):\n{proc.stderr}")
    codes = json.loads(proc.stdout)
    return [Result(code, Path(s["stdout"]).read_text(), Path(s["stderr"]).read_text())
            for code, s in zip(codes, specs, strict=True)]


def _child(spec: dict) -> None:
    """In the forked process: become ``python -m <module> <argv>``; never returns."""
    os.chdir(spec["cwd"])
    for fd, name in ((1, "stdout"), (2, "stderr")):
        target = os.open(spec[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.dup2(target, fd)
        os.close(target)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    sys.argv = [spec["module"], *spec["argv"]]
    # the preloaded copy of this command's __main__ was for its imports: python -m runs the
    # file afresh as __main__ (and warns when a copy is already there)
    sys.modules.pop(f"{spec['module']}.__main__", None)
    # runpy as python -m does it; a SystemExit (every CLI's exit) or an uncaught exception
    # (printed with its traceback, status 1) then ends this process like any interpreter
    runpy.run_module(spec["module"], run_name="__main__", alter_sys=True)
    sys.exit(0)


def _status(status: int) -> int:
    return os.waitstatus_to_exitcode(status)


def main(parallel: int) -> None:
    specs = json.loads(sys.stdin.read())
    for name in PRELOAD:
        importlib.import_module(name)
    sys.stdout.flush()
    sys.stderr.flush()
    codes: list[int | None] = [None] * len(specs)
    running: dict[int, int] = {}
    for k, spec in enumerate(specs):
        while len(running) >= parallel:
            pid, status = os.wait()
            codes[running.pop(pid)] = _status(status)
        pid = os.fork()
        if pid == 0:
            _child(spec)  # SystemExit unwinds from here to the interpreter's exit
        running[pid] = k
    while running:
        pid, status = os.wait()
        codes[running.pop(pid)] = _status(status)
    print(json.dumps(codes))


if __name__ == "__main__":
    main(int(sys.argv[1]))

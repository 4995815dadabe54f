"""The Dask side: a local cluster of single-threaded worker processes (or an existing
scheduler), batches submitted as tasks with a bounded number in flight, results handed to
the caller as each batch finishes.

Faults: a worker process that dies takes its running and queued batches with it; the
scheduler runs them again elsewhere (a batch that kills
``distributed.scheduler.allowed-failures`` + 1 workers is reported as an error). Results are
only ever written by the client, once per (grid point, run), so every run appears exactly
once whatever happened to the workers.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from codegen.errors import ScenarioError

from .worker import Batch, run_batch

CONNECT_TIMEOUT_S = 20.0  # --scheduler: connecting to it
CONNECT_GRACE_S = 5.0  # beyond it: distributed's own timeout had its chance
WORKER_WAIT_S = 60.0  # --scheduler: waiting for its first worker
CLOSE_TIMEOUT_S = 30.0  # the local cluster's process closing its workers
IN_FLIGHT_PER_WORKER = 2  # batches submitted ahead per worker: one running, one queued
QUIET = ("distributed", "dask", "tornado", "bokeh")
# Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in its workers: glibc then hands freed memory
# back at once and stops adapting its mmap threshold, so the arrays every run allocates are
# faulted in afresh each time: measured 28% slower runs (paper_tree_global, continuous). The
# local cluster's workers keep malloc's defaults.
CONFIG = {"distributed.logging.distributed": "error",
          "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


class CampaignError(RuntimeError):
    """The cluster could not run a batch: every worker it was given to died."""


@dataclass
class Cluster:
    """A connected client; ``local`` when this process started the workers (they share this
    machine's build cache)."""

    client: Any
    workers: int
    local: bool
    address: str


class _InterruptedSyncFilter(logging.Filter):
    """Drops the traceback distributed (2026.11) logs when Ctrl-C lands in ``sync`` before
    its coroutine started: the ``cancel`` callback it schedules reads a variable not yet
    bound and raises NameError on the event loop, which tornado logs. Nothing was lost (the
    interrupt still propagates); the user should see one "interrupted" line, not that."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info is None or not isinstance(record.exc_info[1], NameError):
            return True
        tb = record.exc_info[2]
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        code = tb.tb_frame.f_code if tb is not None else None
        return not (code is not None and code.co_name == "cancel"
                    and code.co_filename.endswith(os.path.join("distributed", "utils.py")))


def quiet() -> None:
    """No Dask log lines below errors and no Dask warnings on stderr (the progress bar is
    the only output)."""
    for name in QUIET:
        logging.getLogger(name).setLevel(logging.ERROR)
        warnings.filterwarnings("ignore", module=rf"{name}(\.|$)")
    tornado = logging.getLogger("tornado.application")
    if not any(isinstance(f, _InterruptedSyncFilter) for f in tornado.filters):
        tornado.addFilter(_InterruptedSyncFilter())


def _connect(client_type: Any, scheduler: str) -> Any:
    """A client of the scheduler, or a ScenarioError within CONNECT_TIMEOUT_S (+ a grace):
    distributed's own timeout does not cover a server that accepts the connection and never
    answers the handshake (an HTTP server on that port waits for ever), so the connection is
    made in a thread and given up on at the deadline."""
    box: dict[str, Any] = {}

    def connect() -> None:
        try:
            box["client"] = client_type(scheduler, timeout=CONNECT_TIMEOUT_S)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            box["error"] = exc

    thread = threading.Thread(target=connect, name="edgeform-connect", daemon=True)
    thread.start()
    thread.join(CONNECT_TIMEOUT_S + CONNECT_GRACE_S)
    if thread.is_alive():
        raise ScenarioError("command line", "--scheduler",
                            f"no Dask scheduler answered at {scheduler} within "
                            f"{CONNECT_TIMEOUT_S + CONNECT_GRACE_S:g} s (something listens "
                            "there, but not a Dask scheduler?)")
    error = box.get("error")
    if isinstance(error, OSError | TimeoutError | ValueError | TypeError):  # a bad address,
        # or a scheme that needs more than an address (tls://, ucx://)
        raise ScenarioError("command line", "--scheduler",
                            f"cannot connect to {scheduler}: {error}") from None
    if error is not None:
        raise error
    return box["client"]


@contextmanager
def cluster(workers: int | None = None, scheduler: str | None = None,
            while_starting: Callable[[], None] | None = None) -> Iterator[Cluster]:
    """A local cluster of ``workers`` (default: one per core) single-threaded worker
    processes, or a client of the scheduler at ``scheduler``; closed on exit.
    ``while_starting`` runs while the local cluster's processes start (a few seconds of
    imports: the controllers compile meanwhile), before connecting to a scheduler."""
    import dask
    from distributed import Client

    quiet()
    with dask.config.set(CONFIG):
        if scheduler is not None:
            if while_starting is not None:
                while_starting()
            client = _connect(Client, scheduler)
            try:
                try:
                    client.wait_for_workers(1, timeout=WORKER_WAIT_S)
                except TimeoutError:
                    raise ScenarioError("command line", "--scheduler",
                                        f"no worker joined {scheduler} within "
                                        f"{WORKER_WAIT_S:g} s") from None
                count = len(client.scheduler_info(n_workers=-1)["workers"])
                yield Cluster(client, count, False, scheduler)
            finally:
                client.close()
            return
        count = workers or os.cpu_count() or 1
        with local_cluster(count, while_starting) as address:
            client = Client(address)
            try:
                yield Cluster(client, count, True, address)
            finally:
                client.close()


@contextmanager
def in_process(while_starting: Callable[[], None] | None = None) -> Iterator[Cluster]:
    """No cluster: the batches run one after another in this process (a campaign too small
    for a local cluster's start, see ``sim.campaign.__main__.IN_PROCESS_ROWS``), on the same
    worker function, so the rows are those any cluster computes."""
    if while_starting is not None:
        while_starting()
    yield Cluster(None, 1, True, "this process")


@contextmanager
def local_cluster(count: int, while_starting: Callable[[], None] | None = None
                  ) -> Iterator[str]:
    """The address of a local cluster of ``count`` workers run by ``sim.campaign.localcluster``
    in a session of its own (a terminal's Ctrl-C reaches this process only, and it closes
    the cluster); the cluster closes when this block ends or this process dies.
    ``while_starting`` runs after the cluster's process is spawned, before its address is
    read."""
    root = str(Path(__file__).resolve().parents[2])
    env = os.environ | {"PYTHONPATH": os.pathsep.join(
        [root, *filter(None, [os.environ.get("PYTHONPATH")])])}
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen([sys.executable, "-m", "sim.campaign.localcluster", str(count)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                                env=env, text=True, start_new_session=True)
        try:
            if while_starting is not None:
                while_starting()
            address = proc.stdout.readline().strip()
            if not address:
                proc.wait()
                log.seek(0)
                lines = log.read().strip().splitlines()
                raise CampaignError(f"the local cluster did not start (exit {proc.returncode})"
                                    + (f": {lines[-1]}" if lines else ""))
            yield address
        except BaseException:
            # an interrupt or an error: the workers' results are not needed, and a graceful
            # close waits for the batches they are running (4 s measured)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            proc.stdin.close()
            _reap(proc)
            raise
        proc.stdin.close()
        # every result is in: the workers close (about 2 s) while the caller writes its final
        # files; the interpreter waits for this (non-daemon) thread before it exits
        threading.Thread(target=_reap, args=(proc,), name="edgeform-cluster-close").start()


def _reap(proc: subprocess.Popen) -> None:
    """Wait for the local cluster's process to close its workers (kill it if it hangs)."""
    try:
        proc.wait(timeout=CLOSE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    proc.stdout.close()


def _batch_failed(exc: Exception, what: str) -> CampaignError:
    """``what``, the exception's type and the first line of its message, as one line."""
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return CampaignError(f"{what}: {type(exc).__name__}" + (f": {first}" if first else ""))


def execute(c: Cluster, batches: Iterator[Batch], done: Callable[[list[dict]], None],
            in_flight: int | None = None) -> None:
    """Run every batch on the cluster, at most ``in_flight`` submitted at a time (the tasks
    carry their sources: the bound keeps the scheduler's memory small), calling ``done``
    with each batch's rows in the order they finish."""
    if c.client is None:  # in_process
        for batch in batches:
            try:
                rows = run_batch(batch)
            except Exception as exc:  # noqa: BLE001 - a run's own error, said in one line
                raise _batch_failed(exc, "a batch failed") from None
            done(rows)
        return
    from distributed import KilledWorker, as_completed

    limit = in_flight or IN_FLIGHT_PER_WORKER * c.workers + 1
    pending = iter(batches)
    futures = as_completed(loop=c.client.loop)  # not the default client's: the last made
    submitted = 0
    for batch in pending:
        futures.add(c.client.submit(run_batch, batch, pure=False))
        submitted += 1
        if submitted >= limit:
            break
    try:
        for future in futures:
            try:
                rows = future.result()
            except KilledWorker as exc:
                raise CampaignError(f"{exc} (out of memory, or a crash in the compiled "
                                    "closed loop for some start)") from None
            except Exception as exc:  # noqa: BLE001 - a task's own error, said in one line
                raise _batch_failed(exc, "a batch failed on a worker") from None
            future.release()
            done(rows)
            nxt = next(pending, None)
            if nxt is not None:
                futures.add(c.client.submit(run_batch, nxt, pure=False))
    except BaseException:
        futures.clear()
        raise


class Progress:
    """Runs done, runs/s, pass rate so far and ETA on stderr: one line rewritten in place
    on a terminal (at most 5 times a second), a plain line every ``plain_every_s`` seconds
    otherwise."""

    def __init__(self, name: str, total: int, done: int, passed: int, stream: Any,
                 plain_every_s: float = 10.0) -> None:
        self.name, self.total, self.done, self.passed = name, total, done, passed
        self.start_done = done
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.every = 0.2 if self.tty else plain_every_s
        self.started = self.last = time.perf_counter()
        self.shown = done  # runs done when the last line was written
        self.open = False  # a terminal's bar is on the line, not yet ended

    def update(self, rows: list[dict]) -> None:
        """Count finished rows, and redraw (on a terminal) or print a line (every few seconds)."""
        self.done += len(rows)
        self.passed += sum(bool(r["passed"]) for r in rows)
        now = time.perf_counter()
        if now - self.last >= self.every or self.done == self.total:
            self.last = now
            self._show(now)

    def line(self, now: float | None = None) -> str:
        """Runs done, runs/s, pass rate so far and the ETA, as one line."""
        elapsed = (now or time.perf_counter()) - self.started
        fresh = self.done - self.start_done
        rate = fresh / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        share = self.passed / self.done if self.done else float("nan")
        width = 24
        filled = int(width * self.done / max(self.total, 1))
        bar = "#" * filled + "." * (width - filled)
        return (f"{self.name} [{bar}] {self.done}/{self.total} runs  {rate:.1f} runs/s  "
                f"pass {share:.1%}  ETA {_duration(eta)}")

    def _show(self, now: float) -> None:
        self.shown = self.done
        if self.tty:
            self.stream.write("\r\x1b[K" + self.line(now))
            self.open = True
        else:
            self.stream.write(self.line(now) + "\n")
        self.stream.flush()

    def close(self) -> None:
        """The final line (a terminal's bar ends with a newline)."""
        if self.shown != self.done:
            self._show(time.perf_counter())
        self.end()

    def end(self) -> None:
        """End a terminal's bar line, so that a message printed next starts on its own line."""
        if self.open:
            self.stream.write("\n")
            self.stream.flush()
            self.open = False


def _duration(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):  # NaN: nothing measured yet
        return "-"
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else (
        f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")

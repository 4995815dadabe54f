"""ctypes front end for the C Dormand-Prince 5(4) barrier integrator in ``sim/csrc/dopri5.c``.

The caller builds one shared library that contains ``dopri5.c`` and its own right-hand side
(``int rhs(void *ctx, double t, const double *y, double *dydt, double *margin)``), then calls
:func:`integrate` with the name of the rhs symbol.  Dense output follows scipy's RK45.
"""

from __future__ import annotations

import ctypes
import enum
import functools
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from codegen.errors import ScenarioError

__all__ = [
    "CSRC_DIR",
    "DOPRI5_HEADER",
    "DOPRI5_SOURCE",
    "IntegrationStats",
    "Status",
    "Trajectory",
    "build_shared_library",
    "integrate",
]

CSRC_DIR = Path(__file__).resolve().parent / "csrc"
DOPRI5_SOURCE = CSRC_DIR / "dopri5.c"
DOPRI5_HEADER = CSRC_DIR / "dopri5.h"

N_DENSE = 5  # coefficients per state component and step (quartic in theta)


class Status(enum.IntEnum):
    """Termination codes of ``ef_integrate`` (``EF_STATUS_*`` in dopri5.h)."""

    INVALID = -1
    OK = 0
    BARRIER = 1
    MAX_STEPS = 2
    NONFINITE = 3
    RHS_ERROR = 4
    BUFFER_FULL = 5
    STEP_UNDERFLOW = 6
    CANCELLED = 7


class _Options(ctypes.Structure):
    _fields_ = [
        ("rtol", ctypes.c_double),
        ("atol", ctypes.c_double),
        ("h0", ctypes.c_double),
        ("hmax", ctypes.c_double),
        ("hmin", ctypes.c_double),
        ("max_steps", ctypes.c_long),
        ("cancel", ctypes.c_void_p),
        ("dense_components", ctypes.c_int),
        ("on_step", ctypes.c_void_p),  # streaming callback (sim.simulate's C loop sets it)
        ("user", ctypes.c_void_p),
        ("k0", ctypes.c_void_p),  # NULL: f(t0, y0) is evaluated
    ]


class _Stats(ctypes.Structure):
    _fields_ = [
        ("n_steps", ctypes.c_long),
        ("n_accepted", ctypes.c_long),
        ("n_rejected", ctypes.c_long),
        ("n_rejected_barrier", ctypes.c_long),
        ("n_rhs", ctypes.c_long),
        ("t_end", ctypes.c_double),
        ("t_fail", ctypes.c_double),
        ("status", ctypes.c_int),
    ]


_DoublePtr = ctypes.POINTER(ctypes.c_double)
_INTEGRATE_PROTO = ctypes.CFUNCTYPE(
    ctypes.c_int,
    ctypes.c_void_p,  # rhs function pointer
    ctypes.c_void_p,  # ctx
    ctypes.c_int,  # ny
    ctypes.c_double,  # t0
    ctypes.c_double,  # tf
    _DoublePtr,  # y0
    ctypes.POINTER(_Options),
    ctypes.c_long,  # cap
    _DoublePtr,  # t_out
    _DoublePtr,  # y_out
    _DoublePtr,  # dense_out
    _DoublePtr,  # work
    ctypes.POINTER(_Stats),
)
_WORK_SIZE_PROTO = ctypes.CFUNCTYPE(ctypes.c_long, ctypes.c_int)


@dataclass(frozen=True)
class IntegrationStats:
    """Counters and termination information reported by ``ef_integrate``."""

    status: Status
    n_steps: int
    n_accepted: int
    n_rejected: int
    n_rejected_barrier: int
    n_rhs: int
    t_end: float
    t_fail: float
    cap: int

    @property
    def success(self) -> bool:
        """True if the integration reached ``tf``."""
        return self.status == Status.OK


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Accepted nodes plus per-step quartic dense output of one integration.

    ``dense[s, k]`` holds ``c_k`` for the step ``t[s] -> t[s+1]``; with
    ``theta = (t - t[s]) / (t[s+1] - t[s])`` the state is ``sum_k c_k theta**k``.
    """

    t: NDArray[np.float64]
    y: NDArray[np.float64]
    dense: NDArray[np.float64]
    stats: IntegrationStats

    @property
    def ny(self) -> int:
        """State dimension."""
        return int(self.y.shape[1])

    @property
    def n_steps(self) -> int:
        """Number of accepted steps (``len(t) - 1``)."""
        return int(self.t.shape[0] - 1)

    def __call__(self, times: ArrayLike) -> NDArray[np.float64]:
        """Evaluate the continuous extension at ``times``; returns shape ``(len(times), ny)``.

        Raises ``ValueError`` for times outside ``[t[0], t[-1]]``.
        """
        tq = np.atleast_1d(np.asarray(times, dtype=np.float64))
        if tq.ndim != 1:
            raise ValueError("times must be a scalar or a 1-D array")
        lo, hi = sorted((float(self.t[0]), float(self.t[-1])))
        if tq.size and (np.any(~np.isfinite(tq)) or tq.min() < lo or tq.max() > hi):
            raise ValueError(f"times must lie in [{lo}, {hi}]")
        if self.n_steps == 0:
            return np.repeat(self.y[:1], tq.size, axis=0)
        forward = self.t[-1] >= self.t[0]
        key, nodes = (tq, self.t) if forward else (-tq, -self.t)
        idx = np.clip(np.searchsorted(nodes, key, side="right") - 1, 0, self.n_steps - 1)
        h = self.t[idx + 1] - self.t[idx]
        theta = ((tq - self.t[idx]) / h)[:, None]
        c = self.dense[idx]  # (m, 5, ny)
        out = c[:, N_DENSE - 1]
        for k in range(N_DENSE - 2, -1, -1):
            out = c[:, k] + theta * out
        return out

    def sample(self, points_per_step: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return ``(times, states)`` with ``points_per_step`` points per step plus the last node.

        Every node is included exactly (``times[::points_per_step] == t``).
        """
        if points_per_step < 1:
            raise ValueError("points_per_step must be >= 1")
        if self.n_steps == 0:
            return self.t.copy(), self.y.copy()
        theta = np.arange(points_per_step, dtype=np.float64) / points_per_step
        h = np.diff(self.t)
        times = (self.t[:-1, None] + h[:, None] * theta[None, :]).ravel()
        powers = theta[None, :] ** np.arange(N_DENSE)[:, None]  # (5, p)
        states = np.einsum("skn,kp->spn", self.dense, powers).reshape(-1, self.ny)
        states[::points_per_step] = self.y[:-1]
        return np.append(times, self.t[-1]), np.vstack([states, self.y[-1:]])


# -O3 over -O2: the sampled loop of paper_tree_global at 1 kHz takes 22.4 ms instead of
# 25.2 ms (median of 15, this machine), bitwise the same results (-std=c99 keeps
# floating-point contraction off); -fno-semantic-interposition: calls between a library's
# own exported functions may be inlined (nothing interposes them)
FLAGS = ("-O3", "-fPIC", "-std=c99", "-fno-semantic-interposition")
#: the sources build_shared_library is given as ``lto`` are compiled for link-time
#: optimization (GCC only: the closed loop's loop.c, dopri5.c and generated model, so that
#: the model's sizes and calls are constants inside the loops: 0.93x the sampled run, the
#: same bits); contraction stays off at the link-time compile too
LTO_FLAGS = ("-flto", "-ffp-contract=off")
#: libraries every shared library links: libm, and on x86-64 glibc libmvec, whose SSE2 exp
#: (every x86-64 has SSE2) the sampled plant calls (sim/csrc/loop.c, EF_MVEC: the same test)
LIBS = ("-lmvec", "-lm") if (platform.machine() in ("x86_64", "AMD64")
                             and platform.libc_ver()[0] == "glibc") else ("-lm",)


@functools.cache
def toolchain(compiler: str | None = None) -> str:
    """What a compiled library depends on besides its sources: the compiler (``compiler``,
    else ``$CC``, else ``cc``/``gcc``), its version line and the flags; part of a library's
    cache key, so a new compiler or new flags never load a library built with the old."""
    cc = _compiler(compiler)
    proc = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False)
    version = proc.stdout.splitlines()[0] if proc.stdout else ""
    return "\0".join([cc, version, *FLAGS, *LIBS, *_lto_flags(cc)])


@functools.cache
def _lto_flags(cc: str) -> tuple[str, ...]:
    """LTO_FLAGS for GCC (its --version names the Free Software Foundation), else none:
    clang's -flto needs a linker plugin the system linker may lack."""
    proc = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False)
    return LTO_FLAGS if "Free Software Foundation" in proc.stdout else ()


def _compiler(compiler: str | None) -> str:
    candidates = [compiler] if compiler else [os.environ.get("CC", ""), "cc", "gcc"]
    for cand in candidates:
        if cand and shutil.which(cand):
            return cand
    raise ScenarioError("C compiler", "$CC", f"no C compiler found (tried "
                                             f"{', '.join(c for c in candidates if c)}); "
                                             "install one (e.g. apt-get install gcc) or set "
                                             "CC to its path")


def build_shared_library(
    sources: Sequence[Path],
    out: Path,
    include_dirs: Iterable[Path] = (),
    extra_flags: Iterable[str] = (),
    compiler: str | None = None,
    lto: Iterable[Path] = (),
) -> Path:
    """Compile ``sources`` into the shared library ``out`` (``FLAGS``), one object per source
    on every core, then link them (``-shared``). The sources also named in ``lto`` are
    compiled with ``LTO_FLAGS`` (with GCC; optimized together at the link).

    The compiler is ``compiler``, else ``$CC``, else ``cc``/``gcc``; failures raise
    ``RuntimeError`` carrying the compiler's stderr.  ``out`` is replaced atomically.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cc = _compiler(compiler)
    flags = [*FLAGS, *(f"-I{Path(d)}" for d in include_dirs),
             *extra_flags]
    lto_flags = list(_lto_flags(cc))
    together = {Path(src).resolve() for src in lto} if lto_flags else set()

    def run(cmd: list[str]) -> None:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(
                f"compilation failed (exit {proc.returncode}): {' '.join(cmd)}\n{proc.stderr}"
            )

    with tempfile.TemporaryDirectory(prefix=f".{out.name}.", dir=out.parent) as tmp:
        objects = [Path(tmp) / f"{k}_{Path(src).stem}.o" for k, src in enumerate(sources)]
        jobs = [[cc, *flags, *(lto_flags if Path(src).resolve() in together else []),
                 "-c", str(src), "-o", str(obj)]
                for src, obj in zip(sources, objects, strict=True)]
        # the largest sources first (linked in the given order): on 2 cores the closed loop's
        # loop.c (most of its -O3 time) no longer waits for the agents' files
        first = sorted(range(len(jobs)), key=lambda k: -os.path.getsize(sources[k]))
        with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            list(pool.map(run, [jobs[k] for k in first]))
        linked = Path(tmp) / out.name
        run([cc, "-shared", *flags, *(lto_flags if together else []), *map(str, objects),
             "-o", str(linked), *LIBS])
        os.replace(linked, out)
    return out


def _as_ptr(arr: NDArray[np.float64]) -> Any:
    return arr.ctypes.data_as(_DoublePtr)


def integrate(
    lib: ctypes.CDLL,
    rhs_symbol: str,
    ctx: ctypes.c_void_p | int | None,
    y0: ArrayLike,
    t0: float,
    tf: float,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    *,
    h0: float = 0.0,
    hmax: float = 0.0,
    hmin: float = 0.0,
    max_steps: int = 0,
    cap: int = 1024,
    max_cap: int = 1 << 22,
    cancel: ctypes.c_int | None = None,
) -> Trajectory:
    """Integrate with ``ef_integrate`` from ``lib`` using the C rhs exported as ``rhs_symbol``.

    ``ctx`` goes verbatim to the rhs.  A full buffer reruns from ``t0`` with ``cap`` x4 up to
    ``max_cap`` points, then returns the truncated run (``Status.BUFFER_FULL``). ``cancel``:
    a ctypes int polled before every step attempt; set nonzero (from another thread) it ends
    the run with ``Status.CANCELLED``.
    """
    y0_arr = np.ascontiguousarray(np.asarray(y0, dtype=np.float64).ravel())
    ny = int(y0_arr.size)
    if ny < 1:
        raise ValueError("y0 must have at least one component")
    if cap < 1 or max_cap < 1:
        raise ValueError("cap and max_cap must be >= 1")
    run = _INTEGRATE_PROTO(("ef_integrate", lib))
    work_size = int(_WORK_SIZE_PROTO(("ef_work_size", lib))(ny))
    rhs_ptr = ctypes.cast(lib[rhs_symbol], ctypes.c_void_p)
    ctx_ptr = ctx if isinstance(ctx, ctypes.c_void_p) else ctypes.c_void_p(ctx)
    opts = _Options(float(rtol), float(atol), float(h0), float(hmax), float(hmin), int(max_steps),
                    ctypes.cast(ctypes.pointer(cancel), ctypes.c_void_p) if cancel is not None
                    else None, 0, None, None)
    work = np.empty(work_size, dtype=np.float64)
    size = min(int(cap), int(max_cap))
    while True:
        t_out = np.empty(size, dtype=np.float64)
        y_out = np.empty((size, ny), dtype=np.float64)
        dense = np.empty((size, N_DENSE, ny), dtype=np.float64)
        st = _Stats()
        status = run(
            rhs_ptr,
            ctx_ptr,
            ny,
            float(t0),
            float(tf),
            _as_ptr(y0_arr),
            ctypes.byref(opts),
            size,
            _as_ptr(t_out),
            _as_ptr(y_out),
            _as_ptr(dense),
            _as_ptr(work),
            ctypes.byref(st),
        )
        if status == Status.INVALID:
            raise ValueError("ef_integrate rejected its arguments (check tolerances and y0)")
        if status != Status.BUFFER_FULL or size >= max_cap:
            break
        size = min(4 * size, int(max_cap))
    n_out = st.n_accepted + 1
    stats = IntegrationStats(
        status=Status(status),
        n_steps=st.n_steps,
        n_accepted=st.n_accepted,
        n_rejected=st.n_rejected,
        n_rejected_barrier=st.n_rejected_barrier,
        n_rhs=st.n_rhs,
        t_end=st.t_end,
        t_fail=st.t_fail,
        cap=size,
    )
    return Trajectory(
        t=t_out[:n_out].copy(),
        y=y_out[:n_out].copy(),
        dense=dense[: n_out - 1].copy(),
        stats=stats,
    )


#: the worker thread of run_cancellable, kept between calls (its start cost 0.2-0.3 ms of a
#: 15 ms sampled run): the process it was started in, and its queue of calls
_WORKER: dict[str, Any] = {}


def _worker_queue() -> Any:
    """The queue of this process's integration thread (started on first use, and again in a
    forked child, which has the queue but not the thread)."""
    import queue
    import threading

    if _WORKER.get("pid") != os.getpid():
        calls: Any = queue.SimpleQueue()

        def serve() -> None:
            while True:
                calls.get()()

        threading.Thread(target=serve, name="edgeform-integration", daemon=True).start()
        _WORKER.update(pid=os.getpid(), queue=calls)
    return _WORKER["queue"]


def run_cancellable(call: Any, cancel: ctypes.c_int, poll_s: float = 0.05) -> Any:
    """Run ``call()`` (a long foreign call that polls ``cancel``) in a worker thread, so
    that a signal reaches the main thread within ``poll_s``: any exception raised there
    (KeyboardInterrupt from SIGINT, or a handler's exception for SIGTERM) sets ``cancel``,
    waits for the C code to stop at its next step, and propagates. The worker thread is
    kept for the next call."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        # signals reach the main thread only: a thread of our own would add nothing but its
        # start (a campaign worker's runs, each a fraction of a millisecond)
        return call()
    box: dict[str, Any] = {}
    done = threading.Event()

    def work() -> None:
        try:
            box["value"] = call()
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc
        finally:
            done.set()

    _worker_queue().put(work)
    try:
        while not done.wait(poll_s):
            pass
    except BaseException:
        cancel.value = 1
        done.wait()
        raise
    if "error" in box:
        raise box["error"]
    return box["value"]

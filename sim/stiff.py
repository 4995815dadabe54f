"""The stiff integrator: SUNDIALS CVODES (BDF, Newton, dense linear solver, difference-quotient
Jacobian) on the compiled closed loop, with the same barrier and the same streaming checks as
the DOPRI5 path (``sim/csrc/cvodes.c``).

Why the C library and not CasADi's cvodes plugin: the closed loop is already one compiled C
right-hand side (``edgeform_rhs``) and the checks are C (``edgeform_stream_point``); CVODES
called from C steps one step at a time, so every step's interpolant is checked at the same 8
points as DOPRI5's and a stage outside a funnel is a recoverable failure CVODES retries
smaller. CasADi's plugin returns states only at a given output grid, so it could neither
check inside every step nor reject a stage. SUNDIALS comes from Debian's ``libsundials-dev``
(6.x); without it ``--integrator cvodes`` says so and ``auto`` keeps DOPRI5.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from codegen.errors import ScenarioError
from codegen.scenario import Scenario

from . import plant
from .harness import Harness
from .integrate import CSRC_DIR, FLAGS, Status, _compiler, run_cancellable, toolchain

SOURCE = CSRC_DIR / "cvodes.c"
LIBS = ("-lsundials_cvodes", "-lsundials_nvecserial", "-lsundials_sunlinsoldense",
        "-lsundials_sunmatrixdense", "-lm")


class _Options(ctypes.Structure):
    """ef_cvodes_options of cvodes.c."""

    _fields_ = [("duration", ctypes.c_double), ("rtol", ctypes.c_double),
                ("atol", ctypes.c_double), ("max_steps", ctypes.c_long),
                ("points_per_step", ctypes.c_int), ("cancel", ctypes.c_void_p)]


class _Stats(ctypes.Structure):
    """ef_stats of dopri5.h."""

    _fields_ = [("n_steps", ctypes.c_long), ("n_accepted", ctypes.c_long),
                ("n_rejected", ctypes.c_long), ("n_rejected_barrier", ctypes.c_long),
                ("n_rhs", ctypes.c_long), ("t_end", ctypes.c_double),
                ("t_fail", ctypes.c_double), ("status", ctypes.c_int)]


def _key() -> str:
    return hashlib.sha256(SOURCE.read_bytes() + (CSRC_DIR / "dopri5.h").read_bytes()
                          + toolchain().encode() + " ".join(LIBS).encode()).hexdigest()[:16]


@functools.cache
def library(build_root: Path = Path("build")) -> ctypes.CDLL | str:
    """The compiled CVODES driver (cached in build_root/cvodes/<key>/), or why there is none
    (SUNDIALS missing: the compiler's message)."""
    out = Path(build_root) / "cvodes" / _key() / "libef_cvodes.so"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        cc = _compiler(None)
        with tempfile.TemporaryDirectory(prefix=".cvodes.", dir=out.parent) as tmp:
            linked = Path(tmp) / out.name
            proc = subprocess.run([cc, *FLAGS, "-shared", f"-I{CSRC_DIR}", str(SOURCE), "-o",
                                   str(linked), *LIBS], capture_output=True, text=True,
                                  check=False)
            if proc.returncode != 0:
                return (proc.stderr.strip().splitlines() or ["compilation failed"])[0]
            os.replace(linked, out)
    return ctypes.CDLL(str(out))


def available(build_root: Path = Path("build")) -> bool:
    """True when SUNDIALS CVODES is installed (the driver compiles and links)."""
    return not isinstance(library(build_root), str)


def require(build_root: Path = Path("build")) -> ctypes.CDLL:
    """The driver, or a ScenarioError saying how to install SUNDIALS."""
    lib = library(build_root)
    if isinstance(lib, str):
        raise ScenarioError("--integrator", "cvodes",
                            f"SUNDIALS CVODES is not installed ({lib}); install it with "
                            "apt-get install libsundials-dev, or use --integrator dopri5")
    return lib


def stream_cvodes(h: Harness, settings, scn: Scenario | None = None,
                  build_root: Path = Path("build"), points: int | None = None):
    """As :func:`sim.simulate.stream_continuous`, integrated by CVODES."""
    from .simulate import (
        EXTREMES,
        _Context,
        _StreamOptions,
        _StreamStats,
        record_points,
        streamed_run,
    )

    scn = scn or h.scenario
    drv = require(build_root)
    theta = h.theta(scn)
    plant.check_continuous(scn)
    extra = plant.disturbance(scn)
    ctx = _Context(ctypes.c_void_p(theta.ctypes.data), 0 if settings.force else 1, None,
                   extra.pointer() if extra is not None else None, 0.0, None, 0.0)
    points = points or record_points(h, settings)
    cap = points + 3
    cancel = ctypes.c_int(0)
    cancel_ptr = ctypes.cast(ctypes.pointer(cancel), ctypes.c_void_p)
    sopt = _StreamOptions(float(scn.duration), settings.rtol, settings.atol,
                          int(settings.max_steps), int(settings.points_per_step),
                          0 if settings.force else 1, float(scn.duration) / points, cap,
                          cancel_ptr, extra.pointer() if extra is not None else None)
    copt = _Options(float(scn.duration), settings.rtol, settings.atol, int(settings.max_steps),
                    int(settings.points_per_step), cancel_ptr)
    lib = h.library
    size = lib.edgeform_stream_size
    size.restype = ctypes.c_long
    state = ctypes.create_string_buffer(int(size()))
    md = len(scn.all_edges) * scn.dim  # a leader's edges too
    work = np.empty(h.ny + 2 * md)
    rec_t = np.empty(cap)
    rec_y = np.empty((cap, h.ny))
    ext_y = np.empty((EXTREMES, h.ny))
    y0 = np.ascontiguousarray(h.initial_state(scn), dtype=float)
    st = _StreamStats()
    ist = _Stats()
    vp = ctypes.c_void_p
    begin = lib.edgeform_stream_begin
    begin.restype = ctypes.c_int
    begin.argtypes = [vp, ctypes.POINTER(_StreamOptions), vp, vp, vp, vp, vp, ctypes.c_long,
                      ctypes.POINTER(_StreamStats)]
    end = lib.edgeform_stream_end
    end.restype = ctypes.c_int
    end.argtypes = [vp, ctypes.c_int, ctypes.POINTER(_Stats)]
    fn = drv.ef_cvodes_run
    fn.restype = ctypes.c_int
    fn.argtypes = [vp, vp, ctypes.c_int, vp, ctypes.POINTER(_Options), vp, vp,
                   ctypes.POINTER(_Stats)]

    def ptr(a: np.ndarray) -> ctypes.c_void_p:
        return ctypes.c_void_p(a.ctypes.data)

    def call() -> int:
        rc = begin(ctypes.addressof(state), ctypes.byref(sopt), ptr(y0), ptr(rec_t), ptr(rec_y),
                   ptr(ext_y), ptr(work), work.size, ctypes.byref(st))
        if rc != Status.OK:
            return rc
        rc = fn(ctypes.cast(lib.edgeform_rhs, vp), ctypes.addressof(ctx), h.ny, ptr(y0),
                ctypes.byref(copt), ctypes.cast(lib.edgeform_stream_point, vp),
                ctypes.addressof(state), ctypes.byref(ist))
        return end(ctypes.addressof(state), rc, ctypes.byref(ist))

    start = time.perf_counter()
    status = run_cancellable(call, cancel)
    wall = time.perf_counter() - start
    return streamed_run(status, st, rec_t, rec_y, ext_y, wall, "cvodes")

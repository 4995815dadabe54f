"""ctypes front end of the sampled-data loop in ``sim/csrc/loop.c`` (one foreign call per run).

At each sample t_k = k / rate every agent measures its own state and its neighbours' (plus
seeded Gaussian noise; neighbours ``delay`` samples late), calls its compiled C function, the
result is saturated and held until t_{k+1}; theta_hat is integrated by forward Euler; the
plant (double precision, true theta) is integrated over [t_k, t_{k+1}] by the DOPRI5 of
``sim/csrc/dopri5.c``, and every edge's bound is checked on its dense output inside every
step. See ``sim/csrc/loop.h`` for the exact contract.
"""

from __future__ import annotations

import ctypes
import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from codegen.scenario import Deployment, Scenario

from . import plant
from .harness import Harness
from .integrate import run_cancellable

MAX_RECORDS = 200_000  # recorded samples of one run (every k-th sample beyond this)
GROWTH_WINDOWS = 8  # EF_GROWTH_WINDOWS of loop.h


class RunStatus(enum.IntEnum):
    """``EF_RUN_*`` of loop.h."""

    OK = 0
    LEFT_FUNNEL = 1
    NONFINITE = 2
    MAX_STEPS = 3
    UNDERFLOW = 4
    CANCELLED = 5
    ERROR = 6
    BUFFER = 7


class _Options(ctypes.Structure):
    _fields_ = [
        ("rate", ctypes.c_double), ("duration", ctypes.c_double), ("rtol", ctypes.c_double),
        ("atol", ctypes.c_double), ("noise", ctypes.c_void_p), ("delay", ctypes.c_long),
        ("u_max", ctypes.c_double), ("seed", ctypes.c_uint64), ("enforce", ctypes.c_int),
        ("max_steps", ctypes.c_long), ("points_per_step", ctypes.c_int),
        ("record_stride", ctypes.c_long), ("record_cap", ctypes.c_long),
        ("cancel", ctypes.c_void_p), ("anti_windup", ctypes.c_int),
        ("disturbance", ctypes.c_void_p), ("actuator_lag", ctypes.c_double),
        ("prove_inside", ctypes.c_int),
    ]


#: the run of fields ef_sampled_stats and ef_continuous_stats (loop.h) both hold, in this
#: order: the smallest gap and normalized margin (when, where) and the first violation
EXTREMA_FIELDS = [
    ("min_gap", ctypes.c_double), ("min_gap_t", ctypes.c_double),
    ("min_gap_edge", ctypes.c_int), ("min_gap_axis", ctypes.c_int),
    ("min_norm", ctypes.c_double), ("min_norm_t", ctypes.c_double),
    ("min_norm_edge", ctypes.c_int), ("min_norm_axis", ctypes.c_int),
    ("violation_t", ctypes.c_double), ("violation_edge", ctypes.c_int),
    ("violation_axis", ctypes.c_int),
]


class _Stats(ctypes.Structure):
    _fields_ = [
        ("status", ctypes.c_int), ("samples", ctypes.c_long), ("agent_samples", ctypes.c_long),
        ("saturated", ctypes.c_long), ("stop_cues", ctypes.c_long),
        ("min_measured_margin", ctypes.c_double), ("min_measured_t", ctypes.c_double),
        ("min_measured_agent", ctypes.c_int),
        *EXTREMA_FIELDS,
        ("max_abs_u", ctypes.c_double), ("max_abs_x", ctypes.c_double),
        ("max_abs_theta_hat", ctypes.c_double), ("head_rms", ctypes.c_double),
        ("tail_rms", ctypes.c_double), ("final_max_abs_error", ctypes.c_double),
        ("final_edge", ctypes.c_int), ("final_axis", ctypes.c_int), ("t_end", ctypes.c_double),
        ("n_rhs", ctypes.c_long), ("n_steps", ctypes.c_long), ("n_rejected", ctypes.c_long),
        ("checked_points", ctypes.c_long), ("recorded", ctypes.c_long),
        ("tail_error", ctypes.c_double * GROWTH_WINDOWS),
    ]


@dataclass(frozen=True, eq=False)
class SampledRun:
    """What one sampled run recorded: samples (every ``stride``-th, plus the end) and the
    statistics the C gathered over every sample and every checked dense-output point."""

    t: NDArray[np.float64]  # (R,)
    y: NDArray[np.float64]  # (R, ny): true x and theta_hat at t
    u: NDArray[np.float64]  # (R, N, d): u applied from t (held until the next sample)
    margin: NDArray[np.float64]  # (R, N): each agent's own margin from its measurements
    stride: int
    status: RunStatus
    stats: dict

    @property
    def intervals(self) -> int:
        return int(self.stats["samples"])


def _ptr(a: NDArray[np.float64]) -> ctypes.c_void_p:
    return ctypes.c_void_p(a.ctypes.data)


def run_sampled(h: Harness, scn: Scenario, deployment: Deployment, *, rtol: float,
                atol: float, enforce: bool = True, max_steps: int = 0,
                points_per_step: int = 8, record: bool = True,
                max_records: int = MAX_RECORDS, prove_inside: bool = True) -> SampledRun:
    """One sampled run of scn (its run-time data: initial state, theta, theta_hat(0),
    duration) on the controllers compiled in h; ``record=False`` keeps only the first sample
    and the end point. ``prove_inside``: the interior points of a step are checked only when
    the step cannot be proven to stay inside every bound (loop.h); off, every point."""
    if scn is not h.scenario and not h.accepts(scn):  # its own: accepted (no key hashing)
        raise ValueError("the harness holds other controllers than this scenario's")
    lib = h.library
    samples = max(1, int(np.ceil(scn.duration * deployment.rate - 1e-9)))  # as loop.c
    stride = max(1, -(-samples // max_records)) if record else max(samples, 1)
    cap = samples // stride + 2
    N, d = scn.agents, scn.dim
    noise = np.ascontiguousarray(deployment.noise, dtype=float)
    cancel = ctypes.c_int(0)
    extra = plant.disturbance(scn)  # kept alive over the run (opt points into it)
    opt = _Options(float(deployment.rate), float(scn.duration), float(rtol), float(atol),
                   _ptr(noise), int(deployment.delay),
                   float(deployment.u_max) if deployment.u_max is not None else 0.0,
                   int(deployment.seed), int(enforce), int(max_steps), int(points_per_step),
                   int(stride), int(cap), ctypes.cast(ctypes.pointer(cancel), ctypes.c_void_p),
                   int(scn.anti_windup), extra.pointer() if extra is not None else None,
                   plant.actuator_lag(scn), int(prove_inside))
    size_fn = lib.edgeform_sampled_work_size
    size_fn.restype = ctypes.c_long
    size_fn.argtypes = [ctypes.POINTER(_Options)]
    work = np.empty(int(size_fn(ctypes.byref(opt))))
    rec_t = np.empty(cap)
    rec_y = np.empty((cap, h.ny))
    rec_u = np.empty((cap, N, d))
    rec_m = np.empty((cap, N))
    y0 = np.ascontiguousarray(h.initial_state(scn))
    theta = h.theta(scn)
    st = _Stats()
    fn = lib.edgeform_sampled
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.POINTER(_Options)] + [ctypes.c_void_p] * 7 + [ctypes.c_long,
                                                                         ctypes.POINTER(_Stats)]
    status = run_cancellable(lambda: fn(ctypes.byref(opt), _ptr(y0), _ptr(theta), _ptr(rec_t),
                                        _ptr(rec_y), _ptr(rec_u), _ptr(rec_m), _ptr(work),
                                        work.size, ctypes.byref(st)), cancel)
    if status == RunStatus.CANCELLED:
        raise KeyboardInterrupt
    if status in (RunStatus.ERROR, RunStatus.BUFFER):
        raise RuntimeError(f"edgeform_sampled failed: {RunStatus(status).name}")
    r = int(st.recorded)
    stats = {name: getattr(st, name) for name, _ in _Stats._fields_}
    stats["tail_error"] = list(st.tail_error)
    return SampledRun(rec_t[:r].copy(), rec_y[:r].copy(), rec_u[:r].copy(), rec_m[:r].copy(),
                      stride, RunStatus(status), stats)


def normals(h: Harness, seed: int, start: int, count: int) -> NDArray[np.float64]:
    """The noise generator's standard normals number start..start+count-1 of stream seed."""
    out = np.empty(count)
    fn = h.library.edgeform_normals
    fn.restype = None
    fn.argtypes = [ctypes.c_uint64, ctypes.c_uint64, ctypes.c_long, ctypes.c_void_p]
    fn(seed, start, count, _ptr(out))
    return out

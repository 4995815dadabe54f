"""One verified closed-loop run with the compiled controllers, continuous or sampled.

:func:`run` composes: the closed-loop library (:mod:`sim.harness`), the integration
(continuous: :mod:`sim.integrate`; sampled: :mod:`sim.sampled`), and the checks below on the
result. All must hold for ``passed``:

* ``integration``: the run reached its duration (a stop names the time, edge and axis);
* ``bounds``: every edge and axis strictly inside P(-delta_lower beta(t)) < e~ <
  P(delta_upper beta(t)) at every checked dense-output point (8 per integrator step; in a
  sampled run inside every sample interval, on the true state);
* ``measured_margin`` (sampled runs): every agent's own margin, computed by its C from its
  noisy, late measurements, stayed > 0 at every sample -- the firmware's stop cue never fired;
* ``convergence``: max |e~| at the end below ``convergence_fraction`` of the tightest final
  bound P(min(delta) beta_inf), plus, with measurement noise, the floor that noise sets (four
  standard deviations of a measured relative position, 4 sqrt(2) noise[0]);
* ``boundedness``: states, u and theta_hat finite, and the states not growing: the RMS of the
  velocities (and higher orders) and theta_hat over the last quarter of the run is at most
  ``growth_factor`` times their RMS over the first three quarters (an RMS, not a peak, so that
  one noise-driven spike is not "growth"). u is reported, not judged (with measurement noise
  it follows the noise through a gain that grows as the funnel narrows); an absolute limit on
  |x|, |u| and |theta_hat| applies only when one is given (``bound_limit``); and the edge
  errors not growing exponentially: the envelope max |e~| over each of eight equal windows of
  the last quarter, fitted by a line in log scale, must not rise by ``GROWTH_RATIO`` or more
  with a correlation of at least ``GROWTH_FIT`` (growth at the 1e-12 level, which an RMS
  comparison cannot see, is the sign of a loop that is locally unstable at its rate);
* ``steady_state``: the loop linearized at the converged formation (:mod:`sim.steady`) is
  stable at the run's rate (spectral radius < 1; continuous: every seen eigenvalue in the
  left half-plane), over the run's final estimate and the true theta: a run
  that is still inside its funnels at ``duration`` but would leave them later is not passed.

A run's ``outcome`` is ``passed``, ``failed`` (a funnel left, divergence, no convergence) or
``undecided`` (the integrator gave up: step budget, step-size collapse; nothing failed
before).
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen import consensus
from codegen.errors import ScenarioError
from codegen.export import ExportOptions
from codegen.performance import NUMPY
from codegen.scenario import Scenario, is_integer, is_number

from . import plant
from .harness import Harness, build
from .integrate import Status, Trajectory, integrate, run_cancellable
from .sampled import EXTREMA_FIELDS, RunStatus, SampledRun, run_sampled
from .steady import certificate, quick_certificate
from .timeseries import CHUNK_BYTES, SAVED_POINTS, TimeSeries

DENSE_POINTS_PER_STEP = 8  # dense-output samples per accepted step for the bound checks
MAX_DENSE_SAMPLES = 400_000  # post-processed runs (the baseline): fewer points per step beyond
# a continuous run's time series: the first checked point at or after each of this many
# equal divisions of the duration, plus the end and the states at the run's extremes (4x
# the SAVED_POINTS of timeseries.npz; fewer when the memory budget asks for it)
RECORD_POINTS = 8000
# a budget that ran out with a mean step below this fraction of the time reached is called
# stiffness in the message (the 1,000-agent ring's 1.6 ms over 6.6 s is not)
STIFF_MEAN_STEP = 1e-4
# --integrator auto: DOPRI5 first, for at most this many step attempts; a run that needs more
# is stiff enough for CVODES to win (paper_undirected_asymmetric: 14,863 DOPRI5 steps, 1,602
# BDF steps, docs/benchmarks.md) and is run again by CVODES, when its dense Jacobian is small
AUTO_PROBE_STEPS = 2000
AUTO_MAX_NY = 500  # CVODES's dense LU costs ny^3 / 3 per Jacobian: above this DOPRI5 stays
INTEGRATORS = ("dopri5", "cvodes", "auto")
EXTREMES = 5  # EF_EXTREMES of loop.h: the states kept at the run's extremes
HEAD_FRACTION = 0.75  # boundedness: the last quarter is compared with the first three
GROWTH_WINDOWS = 8  # windows of the last quarter whose edge-error envelopes are fitted
GROWTH_RATIO = 10.0  # the fitted envelope rising by this much over the last quarter: growth
GROWTH_FIT = 0.9  # ... with at least this correlation of log envelope and time
GROWTH_SHORTCUT = 0.999  # exponential_growth skips the fit below this share of the rise


class InfeasibleStart(ScenarioError):
    """The initial state violates the initial constraint (the paper's Lemma precondition)."""


RTOL_RANGE = (1e-14, 0.1)  # below: under a few ulp of the states; above: no accuracy left
ATOL_MIN = 1e-300


@dataclass(frozen=True)
class Settings:
    """Integration and verification settings (the defaults pass the tolerance-halving test)."""

    rtol: float = 1e-8
    atol: float = 1e-10
    convergence_fraction: float = 0.1
    bound_limit: float | None = None  # absolute limit on |x|, |u|, |theta_hat|; None: none
    growth_factor: float = 2.0
    force: bool = False
    max_steps: int = 2_000_000  # step attempts before giving up (a stiff run ends, not hangs)
    memory_budget: int = 1 << 30  # bytes for the recorded series (the baseline: stored steps)
    points_per_step: int = DENSE_POINTS_PER_STEP
    integrator: str = "dopri5"  # continuous runs: "dopri5", "cvodes" (stiff) or "auto"

    def __post_init__(self) -> None:
        """The command line's rules, for settings made in code (ScenarioError names the field)."""
        def number(name: str, low: float, high: float = math.inf, none: bool = False) -> None:
            v = getattr(self, name)
            if none and v is None:
                return
            if not is_number(v) or not math.isfinite(v) or not low <= v <= high:
                within = f"in [{low:g}, {high:g}]" if high < math.inf else f">= {low:g}"
                raise ScenarioError("<api>", f"Settings.{name}", f"must be a finite number "
                                    f"{within}, got {v!r}")
            if type(v) not in (int, float):  # numpy's scalars as plain floats
                object.__setattr__(self, name, float(v))

        def integer(name: str) -> None:
            v = getattr(self, name)
            if not is_integer(v) or v < 1:
                raise ScenarioError("<api>", f"Settings.{name}", f"must be an integer >= 1, "
                                    f"got {v!r}")
            if type(v) is not int:
                object.__setattr__(self, name, int(v))

        number("rtol", *RTOL_RANGE)
        number("atol", ATOL_MIN)
        number("convergence_fraction", 1e-300)
        number("growth_factor", 1e-300)
        number("bound_limit", 1e-300, none=True)
        for name in ("max_steps", "memory_budget", "points_per_step"):
            integer(name)
        if self.integrator not in INTEGRATORS:
            raise ScenarioError("<api>", "Settings.integrator", f"must be one of "
                                f"{', '.join(INTEGRATORS)}, got {self.integrator!r}")
        if not isinstance(self.force, bool):
            raise ScenarioError("<api>", "Settings.force", f"must be true or false, got "
                                f"{self.force!r}")


@dataclass(frozen=True)
class Check:
    """One verification check: its name, verdict and what was measured."""
    name: str
    passed: bool
    detail: str


@dataclass(frozen=True, eq=False)
class Result:
    """Everything the report and the figures need: the time series (a dense grid for a
    continuous run, the recorded samples of a sampled one), the checks and the summary."""

    scenario: Scenario
    harness: Harness
    settings: Settings
    times: np.ndarray  # (T,)
    states: np.ndarray  # (T, ny)
    errors: np.ndarray  # e~ (T, m, d)
    lower: np.ndarray  # (T, m)
    upper: np.ndarray  # (T, m)
    u: np.ndarray  # (T, N, d); sampled: the value held from times[k]
    agent_margin: np.ndarray  # (T, N) the C's margins (sampled: from the measurements)
    normalized: np.ndarray  # (T, m, d) min(zeta + dl, du - zeta) / (dl + du)
    checks: tuple[Check, ...]
    wall_time_s: float
    summary: dict = field(default_factory=dict)
    trajectory: Trajectory | None = None
    sampled: SampledRun | None = None
    # a large continuous run (record_plan): errors, lower, upper, u, agent_margin and
    # normalized are None, and derive(t, y, names) computes them for rows of times, states
    derive: Callable[[np.ndarray, np.ndarray, tuple[str, ...]], dict] | None = None

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def outcome(self) -> str:
        return self.summary["outcome"]

    def check(self, name: str) -> Check:
        """The check called ``name``."""
        return next(c for c in self.checks if c.name == name)

    def series(self) -> TimeSeries:
        """The time series as the figures and timeseries.npz take it."""
        h = self.harness
        lazy = self.derive is not None  # its record is the saved resolution: all kept
        return TimeSeries(self.scenario, self.summary, self.times, h.states(self.states),
                          h.theta_hat(self.states), self.u, self.errors, self.lower, self.upper,
                          self.agent_margin, self.normalized, derive=self.derive,
                          y=self.states if lazy else None,
                          keep=np.arange(len(self.times)) if lazy else None)


def infeasible_message(scn: Scenario, controller: str = "edge") -> str:
    """Every initial violation and the smallest single fix, in one line ("" when feasible).
    The baseline must also start inside its own consensus funnels."""
    from codegen.design import fixes_text
    parts = [f"edge {v.edge} axis {v.axis}: e~(0) = {v.error:.6g} not in ({v.lower:.6g}, "
             f"{v.upper:.6g})" for v in scn.initial_violations()]
    text = (f"the initial state violates the initial constraint P(-delta_lower beta0) < e~_k(0) "
            f"< P(delta_upper beta0) on {len(parts)} edge/axis pair(s): {'; '.join(parts)}; "
            f"{fixes_text(scn)} (or run with --force)" if parts else "")
    if controller == "consensus":
        agents = [f"agent {v.agent} axis {v.axis}: eps(0) = {v.error:.6g} not in "
                  f"({v.lower:.6g}, {v.upper:.6g})" for v in consensus.initial_violations(scn)]
        if agents:
            text = (text + "; " if text else "") + (
                f"the consensus-error baseline's initial constraint fails on {len(agents)} "
                f"agent/axis pair(s): {'; '.join(agents)} (or run with --force)")
    return text


def _where(values: np.ndarray, times: np.ndarray) -> tuple[float, dict]:
    """min over (time, edge, axis) of values (T, m, d), NaN as -inf, and where."""
    v = np.where(np.isnan(values), -np.inf, values)
    k = int(np.argmin(v))
    ti, edge, axis = np.unravel_index(k, v.shape)
    return float(v.flat[k]), {"t": float(times[ti]), "edge": int(edge) + 1,
                              "axis": int(axis) + 1}


def final_bound(scn: Scenario) -> float:
    """The tightest prescribed bound at t -> infinity, P(min(delta) beta_inf)."""
    return min(float(min(p.P.P(NUMPY, p.delta_lower * p.beta_inf),
                         p.P.P(NUMPY, p.delta_upper * p.beta_inf))) for p in scn.performance)


def convergence_tolerance(scn: Scenario, settings: Settings) -> float:
    """The convergence check's tolerance on max |e~| at the end (module docstring)."""
    noise = scn.deployment.noise[0] if scn.deployment is not None else 0.0
    return settings.convergence_fraction * final_bound(scn) + 4 * math.sqrt(2) * noise


class _Context(ctypes.Structure):
    """ef_context of loop.h."""

    _fields_ = [("theta", ctypes.c_void_p), ("enforce", ctypes.c_int),
                ("u_held", ctypes.c_void_p), ("disturbance", ctypes.c_void_p),
                ("lag", ctypes.c_double), ("u_start", ctypes.c_void_p),
                ("t_start", ctypes.c_double)]


def integrate_scenario(h: Harness, settings: Settings, scn: Scenario | None = None
                       ) -> tuple[Trajectory, float]:
    """Integrate the continuous closed loop of scn (default: the harness's own) over its
    duration; (trajectory, wall seconds). The barrier test is off only for a forced run."""
    scn = scn or h.scenario
    theta = h.theta(scn)
    plant.check_continuous(scn)
    extra = plant.disturbance(scn)  # kept alive over the integration (ctx points into it)
    ctx = _Context(ctypes.c_void_p(theta.ctypes.data), 0 if settings.force else 1, None,
                   extra.pointer() if extra is not None else None, 0.0, None, 0.0)
    cancel = ctypes.c_int(0)
    start = time.perf_counter()
    traj = run_cancellable(lambda: integrate(
        h.library, "edgeform_rhs", ctypes.cast(ctypes.pointer(ctx), ctypes.c_void_p),
        h.initial_state(scn), 0.0, scn.duration, settings.rtol, settings.atol,
        max_steps=settings.max_steps, cap=4096,
        max_cap=max(4096, settings.memory_budget // (8 * 7 * h.ny)), cancel=cancel), cancel)
    if traj.stats.status == Status.CANCELLED:
        raise KeyboardInterrupt
    return traj, time.perf_counter() - start


class _StreamOptions(ctypes.Structure):
    """ef_continuous_options of loop.h."""

    _fields_ = [("duration", ctypes.c_double), ("rtol", ctypes.c_double),
                ("atol", ctypes.c_double), ("max_steps", ctypes.c_long),
                ("points_per_step", ctypes.c_int), ("enforce", ctypes.c_int),
                ("record_dt", ctypes.c_double), ("record_cap", ctypes.c_long),
                ("cancel", ctypes.c_void_p), ("disturbance", ctypes.c_void_p)]


class _StreamStats(ctypes.Structure):
    """ef_continuous_stats of loop.h."""

    _fields_ = [
        ("status", ctypes.c_int), ("n_steps", ctypes.c_long), ("n_accepted", ctypes.c_long),
        ("n_rejected", ctypes.c_long), ("n_rejected_barrier", ctypes.c_long),
        ("n_rhs", ctypes.c_long), ("t_end", ctypes.c_double), ("t_fail", ctypes.c_double),
        ("checked_points", ctypes.c_long), ("recorded", ctypes.c_long),
        *EXTREMA_FIELDS,
        ("min_agent_margin", ctypes.c_double), ("min_agent_t", ctypes.c_double),
        ("min_agent", ctypes.c_int),
        ("max_abs_u", ctypes.c_double), ("max_abs_u_t", ctypes.c_double),
        ("max_abs_x", ctypes.c_double), ("max_abs_theta_hat", ctypes.c_double),
        ("head_rms", ctypes.c_double), ("tail_rms", ctypes.c_double),
        ("tail_error", ctypes.c_double * GROWTH_WINDOWS),
        ("extreme_t", ctypes.c_double * EXTREMES),
    ]


@dataclass(frozen=True, eq=False)
class StreamedRun:
    """A continuous run checked in C as it was integrated (``edgeform_continuous``): the
    recorded series (the grid, the end and the extremes' states, in time order) and the
    statistics over every checked point."""

    t: np.ndarray  # (R,)
    y: np.ndarray  # (R, ny)
    stats: dict
    status: Status
    wall_s: float


def derived_row_bytes(scn: Scenario) -> int:
    """Bytes per recorded point of what is derived from the state (u, the C's margins, e~,
    the gap and normalized margins, the bounds; in double, with a temporary each)."""
    m = len(scn.all_edges)
    return 16 * (scn.agents * (scn.dim + 1) + 3 * m * scn.dim + 2 * m)


def record_plan(h: Harness, settings: Settings) -> tuple[int, bool]:
    """(grid points a continuous run records, lazy): RECORD_POINTS with everything derived
    from them in memory when that fits Settings.memory_budget; else (lazy) the run records
    the resolution timeseries.npz keeps, SAVED_POINTS, or as many as fit, at least 16, and
    the budget holds the recorded states (in double), one chunk of derived rows (CHUNK_BYTES,
    or a quarter of a smaller budget) and the C margins of the saved rows (float32, kept
    while u is written); the derived arrays are computed a chunk at a time when needed
    (docs/outputs.md: below SAVED_POINTS, report.json and the printed output say that fewer
    were kept)."""
    state = 8 * h.ny
    if RECORD_POINTS * (state + derived_row_bytes(h.scenario)) <= settings.memory_budget:
        return RECORD_POINTS, False
    per_point = state + 4 * h.scenario.agents
    chunk = min(CHUNK_BYTES, settings.memory_budget // 4)  # a small budget: a small chunk
    fit = (settings.memory_budget - chunk) // per_point - 3 - EXTREMES
    return int(np.clip(fit, 16, SAVED_POINTS)), True


def record_points(h: Harness, settings: Settings) -> int:
    """How many grid points a continuous run records (:func:`record_plan`)."""
    return record_plan(h, settings)[0]


def stream_continuous(h: Harness, settings: Settings, scn: Scenario | None = None,
                      points: int | None = None) -> StreamedRun:
    """Integrate and check the continuous closed loop of scn in one foreign call: memory is
    the recorded series plus O(ny), whatever the number of steps (loop.h). points: the
    recorded grid's divisions (default :func:`record_points`)."""
    scn = scn or h.scenario
    theta = h.theta(scn)
    plant.check_continuous(scn)
    extra = plant.disturbance(scn)  # kept alive over the run (opt points into it)
    points = points or record_points(h, settings)
    cap = points + 3
    cancel = ctypes.c_int(0)
    opt = _StreamOptions(float(scn.duration), settings.rtol, settings.atol,
                         int(settings.max_steps), int(settings.points_per_step),
                         0 if settings.force else 1, float(scn.duration) / points, cap,
                         ctypes.cast(ctypes.pointer(cancel), ctypes.c_void_p),
                         extra.pointer() if extra is not None else None)
    lib = h.library
    size_fn = lib.edgeform_continuous_work_size
    size_fn.restype = ctypes.c_long
    size_fn.argtypes = []
    work = np.empty(int(size_fn()))
    rec_t = np.empty(cap)
    rec_y = np.empty((cap + EXTREMES, h.ny))  # room to merge the extremes in place
    ext_y = np.empty((EXTREMES, h.ny))
    y0 = np.ascontiguousarray(h.initial_state(scn), dtype=float)
    st = _StreamStats()
    fn = lib.edgeform_continuous
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.POINTER(_StreamOptions)] + [ctypes.c_void_p] * 6 + [
        ctypes.c_long, ctypes.POINTER(_StreamStats)]

    def ptr(a: np.ndarray) -> ctypes.c_void_p:
        return ctypes.c_void_p(a.ctypes.data)

    start = time.perf_counter()
    status = run_cancellable(lambda: fn(ctypes.byref(opt), ptr(y0), ptr(theta), ptr(rec_t),
                                        ptr(rec_y), ptr(ext_y), ptr(work), work.size,
                                        ctypes.byref(st)), cancel)
    wall = time.perf_counter() - start
    return streamed_run(status, st, rec_t, rec_y, ext_y, wall, "dopri5")


def streamed_run(status: int, st: _StreamStats, rec_t: np.ndarray, rec_y: np.ndarray,
                 ext_y: np.ndarray, wall: float, integrator: str) -> StreamedRun:
    """The run a streaming integration (``edgeform_continuous`` or CVODES through the
    stream functions) left in its buffers: the recorded grid and the extremes' states in
    time order, each time once, and the statistics."""
    if status == Status.CANCELLED:
        raise KeyboardInterrupt
    if status in (Status.INVALID, Status.BUFFER_FULL):
        raise RuntimeError(f"the {integrator} run failed: {Status(status).name}")
    stats = {name: getattr(st, name) for name, _ in _StreamStats._fields_}
    stats["tail_error"] = list(st.tail_error)
    stats["integrator"] = integrator
    r = int(st.recorded)
    ext_t = np.array(st.extreme_t)
    keep = ~np.isnan(ext_t)
    times = np.concatenate([rec_t[:r], ext_t[keep]])
    times, first = np.unique(times, return_index=True)
    if len(rec_y) < len(times):
        states = np.concatenate([rec_y[:r], ext_y[keep]])[first]
    else:  # without a copy of the (large) recorded series
        states = merge_rows(rec_y, r, ext_y[keep], first)
    return StreamedRun(times, states, stats, Status(status), wall)


def merge_rows(rows: np.ndarray, r: int, extra: np.ndarray, order: np.ndarray) -> np.ndarray:
    """concatenate([rows[:r], extra])[order] in place in rows (which has room for the extra
    rows after r): order is np.unique's first indices of the recorded times merged with a
    few extremes, so a recorded row only moves down (else: the copy)."""
    n = len(order)
    recorded = order < r
    if np.any(np.flatnonzero(recorded) < order[recorded]) or len(rows) < n:
        return np.concatenate([rows[:r], extra])[order]
    for p in range(n - 1, -1, -1):  # from the end: every source row is read before written
        j = int(order[p])
        if j >= r:
            rows[p] = extra[j - r]
        elif j == p and not np.any(order[:p] >= r):
            break  # the rows before the first extreme stay where they are
        else:
            rows[p] = rows[j]
    return rows[:n]


def run(scn: Scenario, settings: Settings = Settings(), generated_root: Path = Path("generated"),
        build_root: Path = Path("build"), harness: Harness | None = None, record: bool = True,
        controller: str = "edge", steady_rate: bool | None = None, lean: bool = False
        ) -> Result:
    """Compile (if needed), run and verify one scenario: sampled when it has a deployment,
    else continuous; with the paper's controller, or the consensus-error baseline
    (``controller="consensus"``, or a harness built for it). Refuses an infeasible initial
    state (:class:`InfeasibleStart`) unless ``settings.force``, as the command line does.
    ``record=False`` keeps only the first and last sample (continuous: the start, the end and
    the extremes' states) in the time series; the checks still see every point.
    ``steady_rate`` (default: ``record``): the report's steady-state section also gives the
    smallest stable rate and, with noise, the prediction along the run (a noise-free twin
    run); without it only the verdict at the run's rate. ``lean`` (a campaign row, with
    record=False): what the row keeps, the same values, cheaper (see :func:`_finish`)."""
    steady_rate = record if steady_rate is None else steady_rate
    controller = harness.options.controller if harness is not None else controller
    message = infeasible_message(scn, controller)
    if message and not settings.force:
        raise InfeasibleStart(scn.path, "initial.positions", message)
    h = harness or build(scn, generated_root, build_root,
                         dataclasses.replace(ExportOptions(), controller=controller,
                                             real=scn.real))
    if not h.accepts(scn):
        raise ValueError(f"the harness was built for other controllers than {scn.name}'s")
    if h.options.real != scn.real:  # the report would state a precision that did not run
        raise ValueError(f"the harness holds {h.options.real} C, but this run is {scn.real} "
                         f"({'its deployment' if scn.deployment else 'continuous time'}); "
                         f"build one with real={scn.real!r}")
    if scn.deployment is not None:
        return _run_sampled(scn, settings, h, record, steady_rate, lean)
    if controller == "consensus":  # its own funnels are judged on the whole series
        return _run_continuous_post(scn, settings, h, steady_rate, lean)
    return _run_continuous(scn, settings, h, steady_rate, build_root, record, lean)


def consensus_funnels(scn: Scenario, times: np.ndarray, positions: np.ndarray) -> dict:
    """The baseline's own guarantee on a run: every agent's consensus error eps_i against
    the consensus funnel (agents without an edge have none): min margin in position units,
    min normalized margin, and where (t, agent, axis)."""
    perf = consensus.consensus_performance(scn)
    eps = consensus.consensus_errors(scn, positions)  # (T, N, d)
    with_edges = [i - 1 for i in range(1, scn.agents + 1) if scn.graph.used_edges(i)]
    eps = eps[:, with_edges, :]
    lower, upper = (b[:, None, None] for b in perf.bounds(times))
    with np.errstate(invalid="ignore", over="ignore"):
        gap = np.minimum(eps - lower, upper - eps)
        zeta = perf.P.P_inv(NUMPY, eps) / perf.beta(NUMPY, times)[:, None, None]
        norm = np.minimum(zeta + perf.delta_lower, perf.delta_upper - zeta) / (
            perf.delta_lower + perf.delta_upper)
    gap = np.where(np.isnan(gap), -np.inf, gap)
    k = int(np.argmin(gap))
    ti, agent, axis = np.unravel_index(k, gap.shape)
    return {"min_margin": float(gap.flat[k]),
            "min_margin_at": {"t": float(times[ti]), "agent": with_edges[agent] + 1,
                              "axis": int(axis) + 1},
            "min_normalized_margin": float(np.nanmin(norm))}


def edge_funnel_violations(gap: np.ndarray, norm: np.ndarray, times: np.ndarray) -> list[dict]:
    """Every edge and axis whose e~ left the scenario's edge funnel on the checked points
    (T, m, d): when first, for how long (the indicator integrated by the trapezoid rule on
    those points) and by how much at worst (position units; inf when the error was NaN)."""
    outside = ~((gap > 0) & (norm > 0))
    found = []
    for edge, axis in zip(*np.nonzero(outside.any(axis=0)), strict=True):
        mask = outside[:, edge, axis].astype(float)
        first = int(np.argmax(mask))
        duration = float(np.sum(0.5 * (mask[1:] + mask[:-1]) * np.diff(times)))
        excess = float(np.max(-gap[:, edge, axis]))
        found.append({"edge": int(edge) + 1, "axis": int(axis) + 1,
                      "first_t": float(times[first]), "time_outside_s": duration,
                      "worst_excess": excess if np.isfinite(excess) else math.inf})
    return found


def _bounds(scn: Scenario, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lower = np.empty((len(times), len(scn.performance)))
    upper = np.empty_like(lower)
    for k, perf in enumerate(scn.performance):
        lower[:, k], upper[:, k] = perf.bounds(times)
    return lower, upper


def _growth(values: list[np.ndarray], times: np.ndarray, duration: float) -> tuple[float, float]:
    """(RMS over the first three quarters, RMS over the last quarter) of values (T, ...),
    time-weighted (trapezoid weights on the points), all components pooled."""
    squares = np.concatenate([v.reshape(len(times), -1) ** 2 for v in values if v.size],
                             axis=1) if any(v.size for v in values) else np.zeros((len(times),
                                                                                    1))
    mean = squares.mean(axis=1)
    weights = np.zeros(len(times))
    if len(times) > 1:
        dt = np.diff(times)
        weights[:-1] += 0.5 * dt
        weights[1:] += 0.5 * dt
    head = times < HEAD_FRACTION * duration
    out = []
    for window in (head, ~head):
        w = weights[window]
        out.append(float(np.sqrt(np.sum(w * mean[window]) / np.sum(w))) if np.sum(w) > 0
                   else 0.0)
    return out[0], out[1]


def tail_envelope(times: np.ndarray, errors: np.ndarray, duration: float) -> list[float]:
    """max |e~| over edges and axes in each of GROWTH_WINDOWS equal windows of [0.75 T, T)
    (-1 where a window has no point), as the sampled loop's C gathers it."""
    start = HEAD_FRACTION * duration
    out = [-1.0] * GROWTH_WINDOWS
    tail = times >= start
    if not np.any(tail) or errors.size == 0:
        return out
    window = np.clip(((times[tail] - start) / (duration - start) * GROWTH_WINDOWS).astype(int),
                     0, GROWTH_WINDOWS - 1)
    peak = np.max(np.abs(errors[tail]).reshape(int(np.sum(tail)), -1), axis=1)
    for w, v in zip(window, peak, strict=True):
        out[w] = max(out[w], float(v)) if np.isfinite(v) else math.inf
    return out


def exponential_growth(envelope: list[float]) -> float | None:
    """The factor by which the fitted log-linear envelope rises over the last quarter when it
    rises like an exponential (correlation >= GROWTH_FIT), else None; not judged when a window
    is empty, zero or not finite."""
    n = len(envelope)
    if n >= 3 and all(0.0 < v < math.inf for v in envelope):
        # no fit when even the steepest line the envelope allows rises by less than
        # GROWTH_RATIO: |slope| <= ptp(y) / 2 * sum |k - mean k| / sum (k - mean k)^2 (the
        # fit's None, with a margin of GROWTH_SHORTCUT far above its rounding: 0.25 ms of
        # numpy per campaign run)
        y = [math.log(v) for v in envelope]
        centred = [k - (n - 1) / 2 for k in range(n)]
        steepest = ((max(y) - min(y)) / 2 * sum(abs(c) for c in centred)
                    / sum(c * c for c in centred))
        if steepest * (n - 1) < math.log(GROWTH_RATIO) * GROWTH_SHORTCUT:
            return None
    return fitted_growth(envelope)


def fitted_growth(envelope: list[float]) -> float | None:
    """:func:`exponential_growth` by the log-linear fit alone (no shortcut)."""
    env = np.asarray(envelope, dtype=float)
    if len(env) < 3 or not np.all(np.isfinite(env)) or np.any(env <= 0):
        return None
    k = np.arange(len(env), dtype=float)
    y = np.log(env)
    if np.ptp(y) == 0:
        return None
    slope = float(np.polyfit(k, y, 1)[0])
    fit = float(np.corrcoef(k, y)[0, 1])
    ratio = math.exp(slope * (len(env) - 1))
    return ratio if fit >= GROWTH_FIT and ratio >= GROWTH_RATIO else None


def _stop_detail(status: Status, settings: Settings, n_accepted: int, t_end: float) -> str:
    """Why a continuous run stopped early ({where}: the edge and axis the report names)."""
    if status == Status.BARRIER:
        return "{where} leaves its prescribed bound (every smaller step left the funnel)"
    if status == Status.MAX_STEPS:
        mean = t_end / max(n_accepted, 1)
        stiff = (": the closed loop is stiff here" if mean < STIFF_MEAN_STEP * t_end or
                 n_accepted == 0 else "")
        return (f"the step budget of {settings.max_steps} attempts ran out after {n_accepted} "
                f"accepted steps (mean step {mean:.2g} s{stiff}), {{where}} being closest to "
                "its bound; raise --max-steps")
    if status == Status.BUFFER_FULL:
        return (f"the stored-step buffer filled after {n_accepted} steps "
                "(Settings.memory_budget); {where} was closest to its bound")
    if status == Status.STEP_UNDERFLOW:
        return _underflow_detail(settings)
    if status == Status.NONFINITE:
        return "a state became non-finite: the closed loop diverged"
    return ""


def _integrate_streaming(h: Harness, settings: Settings, scn: Scenario, build_root: Path,
                         record: bool = True) -> StreamedRun:
    """The streaming run by the integrator settings.integrator names (auto: module top);
    record=False: the series is the start, the end and the extremes only."""
    from . import stiff

    # the CVODES driver is compiled once next to the harness's library (its build folder),
    # so that every caller (the CLI, the API, campaign workers) finds and reuses it
    build_root = h.path.parent.parent if h.path is not None else build_root
    points = None if record else 1
    if settings.integrator == "cvodes":
        return stiff.stream_cvodes(h, settings, scn, build_root, points)
    if settings.integrator == "auto" and h.ny <= AUTO_MAX_NY and settings.max_steps > \
            AUTO_PROBE_STEPS and stiff.available(build_root):
        probe = stream_continuous(h, dataclasses.replace(settings,
                                                         max_steps=AUTO_PROBE_STEPS), scn,
                                  points)
        if probe.status != Status.MAX_STEPS:
            return probe
        run = stiff.stream_cvodes(h, settings, scn, build_root, points)
        return dataclasses.replace(run, wall_s=run.wall_s + probe.wall_s)
    return stream_continuous(h, settings, scn, points)


def _run_continuous(scn: Scenario, settings: Settings, h: Harness, steady_rate: bool,
                    build_root: Path = Path("build"), record: bool = True, lean: bool = False
                    ) -> Result:
    """The continuous run checked in C while it is integrated (stream_continuous): every
    number of the checks comes from all checked points, the time series is the recorded
    grid (record=False: the start, the end and the extremes)."""
    sr = _integrate_streaming(h, settings, scn, build_root, record)
    s = sr.stats
    times, states = sr.t, sr.y
    derive = None
    if record and record_plan(h, settings)[1]:  # the derived arrays do not fit: on demand
        derive = deriver(h, scn)
        rows = check_rows(h, times, states)
        times, states = times[rows], states[rows]
    with np.errstate(all="ignore"):
        u, agent_margin = h.controls(times, states)
    gap, norm = h.edge_margins(times, states)
    st = sr.status
    facts = {
        "status": {Status.OK: "ok", Status.BARRIER: "left_funnel",
                   Status.NONFINITE: "nonfinite"}.get(st, st.name.lower()),
        "gave_up": st in (Status.MAX_STEPS, Status.BUFFER_FULL, Status.STEP_UNDERFLOW),
        "t_end": float(s["t_end"]), "t_fail": float(s["t_fail"]),
        "max_abs_u": float(s["max_abs_u"]), "max_abs_x": float(s["max_abs_x"]),
        "max_abs_theta_hat": float(s["max_abs_theta_hat"]),
        "head_rms": float(s["head_rms"]), "tail_rms": float(s["tail_rms"]),
        "rhs_evals": int(s["n_rhs"]), "steps": int(s["n_accepted"]),
        "rejected_steps": int(s["n_rejected"]),
        "barrier_rejections": int(s["n_rejected_barrier"]),
        "saturated_fraction": 0.0, "points": int(s["checked_points"]),
        "tail_error": s["tail_error"], "steady_rate": steady_rate,
        "min_agent_margin": float(s["min_agent_margin"]),
        "run_min": (float(s["min_gap"]), {"t": s["min_gap_t"], "edge": s["min_gap_edge"],
                                          "axis": s["min_gap_axis"]},
                    float(s["min_norm"]), {"t": s["min_norm_t"], "edge": s["min_norm_edge"],
                                           "axis": s["min_norm_axis"]}),
        "integration_detail": (f"reached t = {s['t_end']:g} s in {s['n_accepted']} "
                               f"{'BDF (CVODES) ' if s['integrator'] == 'cvodes' else ''}steps "
                               f"({s['n_rejected']} rejected, {s['n_rejected_barrier']} at the "
                               "barrier)"),
        "integrator": s["integrator"],
    }
    if not math.isnan(s["violation_t"]):
        facts["violation"] = {"t": float(s["violation_t"]), "edge": s["violation_edge"],
                              "axis": s["violation_axis"]}
    if st == Status.BARRIER and "violation" not in facts:
        _, last = _where(norm[-1:], times[-1:])  # left inside the rejected steps
        facts["violation"] = last | {"t": float(s["t_fail"])}
    if st != Status.OK:
        facts["stop_detail"] = _stop_detail(st, settings, int(s["n_accepted"]),
                                            float(s["t_end"]))
    result = _finish(scn, settings, h, times, states, u, agent_margin, gap, norm, sr.wall_s,
                     facts, lean=lean)
    if derive is None:
        return result
    points = record_plan(h, settings)[0]
    if points < SAVED_POINTS:  # the memory budget held fewer: report.json's timeseries
        result.summary["record_limit"] = points
    return dataclasses.replace(result, times=sr.t, states=sr.y, errors=None, lower=None,
                               upper=None, u=None, agent_margin=None, normalized=None,
                               derive=derive)


def deriver(h: Harness, scn: Scenario) -> Callable[[np.ndarray, np.ndarray, tuple[str, ...]],
                                                    dict]:
    """derive(t, y, names): the arrays ``names`` of :data:`sim.timeseries.DERIVED` at the
    points (t, y), computed as _run_continuous and _finish compute them for a whole series
    (each row on its own: the same numbers for any chunking)."""
    def derive(t: np.ndarray, y: np.ndarray, names: tuple[str, ...]) -> dict:
        out: dict = {}
        if {"u", "agent_margin"} & set(names):
            with np.errstate(all="ignore"):
                out["u"], out["agent_margin"] = h.controls(t, y)
        if "normalized" in names:
            out["normalized"] = h.edge_margins(t, y)[1]
        if "errors" in names:
            out["errors"] = scn.edge_errors(h.positions(y), t)
        if {"lower", "upper"} & set(names):
            out["lower"], out["upper"] = shared_bounds(scn, t)
        return {k: out[k] for k in names}
    return derive


def shared_bounds(scn: Scenario, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """_bounds, each distinct edge performance evaluated once (a ring's 10,000 edges share
    one: 10,000 evaluations per chunk took most of a chunked pass); the same numbers."""
    lower = np.empty((len(times), len(scn.performance)))
    upper = np.empty_like(lower)
    groups: dict = {}
    for k, perf in enumerate(scn.performance):
        groups.setdefault(perf, []).append(k)
    for perf, cols in groups.items():
        lo, hi = perf.bounds(times)
        lower[:, cols] = np.asarray(lo)[:, None]
        upper[:, cols] = np.asarray(hi)[:, None]
    return lower, upper


def check_rows(h: Harness, times: np.ndarray, states: np.ndarray) -> np.ndarray:
    """The recorded points whose checks decide _finish's verdict on the whole series, found
    in one chunked pass: the first and last, the first point of the smallest gap and of the
    smallest normalized margin (as _where finds them) and the first point with a C margin
    not > 0. _finish on these rows gives the summary it gives on all of them."""
    step = max(1, CHUNK_BYTES // derived_row_bytes(h.scenario))
    best = {"gap": (math.inf, 0), "norm": (math.inf, 0)}
    bad = None
    for start in range(0, len(times), step):
        t, y = times[start:start + step], states[start:start + step]
        with np.errstate(all="ignore"):
            margin = h.controls(t, y)[1]
        if bad is None and not np.all(margin > 0):
            bad = start + int(np.argmax(~np.all(margin > 0, axis=1)))
        gap, norm = h.edge_margins(t, y)
        for name, v in (("gap", gap), ("norm", norm)):
            v = np.where(np.isnan(v), -np.inf, v).reshape(len(t), -1)
            low = v.min(axis=1) if v.size else np.full(len(t), math.inf)
            k = int(np.argmin(low))
            if low[k] < best[name][0]:
                best[name] = (float(low[k]), start + k)
    rows = {0, len(times) - 1, best["gap"][1], best["norm"][1]} | (
        set() if bad is None else {bad})
    return np.array(sorted(rows))



def _run_continuous_post(scn: Scenario, settings: Settings, h: Harness, steady_rate: bool,
                         lean: bool = False) -> Result:
    """The continuous run integrated first and checked after, in Python, on 8 points of
    every step (the consensus baseline, whose own funnels need the whole series)."""
    traj, wall = integrate_scenario(h, settings, scn)
    per_step = int(np.clip(MAX_DENSE_SAMPLES // max(traj.n_steps, 1), 1,
                           settings.points_per_step))
    times, states = traj.sample(per_step)
    with np.errstate(all="ignore"):
        u, agent_margin = h.controls(times, states)
    gap, norm = h.edge_margins(times, states)
    st = traj.stats
    x = h.states(states)
    head, tail = _growth([x[:, :, 1:], h.theta_hat(states)], times, scn.duration)
    facts = {
        "status": {Status.OK: "ok", Status.BARRIER: "left_funnel",
                   Status.NONFINITE: "nonfinite"}.get(st.status, st.status.name.lower()),
        "gave_up": st.status in (Status.MAX_STEPS, Status.BUFFER_FULL, Status.STEP_UNDERFLOW),
        "t_end": float(st.t_end), "t_fail": float(st.t_fail),
        "max_abs_u": float(np.max(np.abs(u))) if u.size else 0.0,
        "max_abs_x": float(np.max(np.abs(x))) if x.size else 0.0,
        "max_abs_theta_hat": float(np.max(np.abs(h.theta_hat(states)))) if scn.nu else 0.0,
        "head_rms": head, "tail_rms": tail,
        "rhs_evals": int(st.n_rhs), "steps": int(st.n_accepted),
        "rejected_steps": int(st.n_rejected), "barrier_rejections": int(st.n_rejected_barrier),
        "saturated_fraction": 0.0, "points": len(times),
        "tail_error": None,  # from the edge errors _finish computes anyway
        "steady_rate": steady_rate,
        "integration_detail": (f"reached t = {st.t_end:g} s in {st.n_accepted} steps "
                               f"({st.n_rejected} rejected, {st.n_rejected_barrier} at the "
                               "barrier)"),
    }
    outside = ~((gap > 0) & (norm > 0))
    if outside.any():
        ti, edge, axis = np.unravel_index(int(np.argmax(outside)), outside.shape)
        facts["violation"] = {"t": float(times[ti]), "edge": int(edge) + 1,
                              "axis": int(axis) + 1}
    if st.status == Status.BARRIER and "violation" not in facts:
        _, last = _where(norm[-1:], times[-1:])  # left inside the rejected steps
        facts["violation"] = last | {"t": float(st.t_fail)}
    if st.status != Status.OK:
        facts["stop_detail"] = _stop_detail(st.status, settings, st.n_accepted, st.t_end)
    return _finish(scn, settings, h, times, states, u, agent_margin, gap, norm, wall, facts,
                   trajectory=traj, lean=lean)


def _underflow_detail(settings: Settings) -> str:
    if settings.rtol < 1e-12 or settings.atol < 1e-14:
        return (f"the step size collapsed: rtol = {settings.rtol:g}, atol = {settings.atol:g} "
                "ask for more accuracy than double precision gives; loosen them")
    return ("the step size collapsed below 1e-12 s: the error test could not be met (a stiff "
            "or non-smooth closed loop)")


def _run_sampled(scn: Scenario, settings: Settings, h: Harness, record: bool,
                 steady_rate: bool, lean: bool = False) -> Result:
    dep = scn.deployment
    assert dep is not None
    start = time.perf_counter()
    sr = run_sampled(h, scn, dep, rtol=settings.rtol, atol=settings.atol,
                     enforce=not settings.force and h.options.controller == "edge",
                     max_steps=settings.max_steps,
                     points_per_step=settings.points_per_step, record=record)
    wall = time.perf_counter() - start
    s = sr.stats
    times, states = sr.t, sr.y
    gap, norm = h.edge_margins(times, states)
    status = {RunStatus.OK: "ok", RunStatus.LEFT_FUNNEL: "left_funnel",
              RunStatus.NONFINITE: "nonfinite", RunStatus.MAX_STEPS: "max_steps",
              RunStatus.UNDERFLOW: "step_underflow"}[sr.status]
    facts = {
        "status": status, "gave_up": sr.status in (RunStatus.MAX_STEPS, RunStatus.UNDERFLOW),
        "t_end": float(s["t_end"]), "t_fail": float(s["t_end"]),
        "max_abs_u": float(s["max_abs_u"]), "max_abs_x": float(s["max_abs_x"]),
        "max_abs_theta_hat": float(s["max_abs_theta_hat"]),
        "head_rms": float(s["head_rms"]), "tail_rms": float(s["tail_rms"]),
        "rhs_evals": int(s["n_rhs"]), "steps": int(s["n_steps"] - s["n_rejected"]),
        "rejected_steps": int(s["n_rejected"]), "barrier_rejections": 0,
        "saturated_fraction": s["saturated"] / max(s["agent_samples"], 1),
        "points": int(s["checked_points"]), "samples": int(s["samples"]),
        "tail_error": s["tail_error"], "steady_rate": steady_rate,
        "stop_cues": int(s["stop_cues"]), "record_stride": sr.stride,
        "min_measured_margin": float(s["min_measured_margin"]),
        "min_measured_at": {"t": float(s["min_measured_t"]),
                            "agent": int(s["min_measured_agent"])},
        "run_min": (float(s["min_gap"]), {"t": s["min_gap_t"], "edge": s["min_gap_edge"],
                                          "axis": s["min_gap_axis"]},
                    float(s["min_norm"]), {"t": s["min_norm_t"], "edge": s["min_norm_edge"],
                                           "axis": s["min_norm_axis"]}),
        "violation": (None if math.isnan(s["violation_t"]) else
                      {"t": s["violation_t"], "edge": s["violation_edge"],
                       "axis": s["violation_axis"]}),
        "integration_detail": (f"reached t = {s['t_end']:g} s: {s['samples']} samples at "
                               f"{dep.rate:g} Hz, {s['n_steps']} plant steps "
                               f"({s['n_rejected']} rejected)"),
    }
    if sr.status == RunStatus.LEFT_FUNNEL:
        facts["stop_detail"] = ("{where} leaves its prescribed bound (the true state, between "
                                "two samples)")
    elif sr.status == RunStatus.NONFINITE:
        facts["stop_detail"] = "a state or control became non-finite: the closed loop diverged"
    elif sr.status == RunStatus.MAX_STEPS:
        facts["stop_detail"] = ("the plant's step budget ran out; raise --max-steps")
    elif sr.status == RunStatus.UNDERFLOW:
        facts["stop_detail"] = _underflow_detail(settings)
    if steady_rate and any(dep.noise):  # the noise prediction along the same run, noise-free
        twin = run_sampled(h, scn, dataclasses.replace(dep, noise=(0.0,) * len(dep.noise)),
                           rtol=settings.rtol, atol=settings.atol, enforce=False,
                           max_steps=settings.max_steps, points_per_step=1, record=True)
        if twin.stride == 1 and twin.status == RunStatus.OK and len(twin.t) > 2:
            facts["noise_free"] = (twin.t[:-1], h.states(twin.y[:-1]).reshape(
                len(twin.t) - 1, scn.agents, -1), h.theta_hat(twin.y[:-1]))
    return _finish(scn, settings, h, times, states, sr.u, sr.margin, gap, norm, wall, facts,
                   sampled=sr, lean=lean)


def _finish(scn: Scenario, settings: Settings, h: Harness, times: np.ndarray,
            states: np.ndarray, u: np.ndarray, agent_margin: np.ndarray, gap: np.ndarray,
            norm: np.ndarray, wall: float, facts: dict, trajectory: Trajectory | None = None,
            sampled: SampledRun | None = None, lean: bool = False) -> Result:
    """The checks and the summary (SPEC section 4) from one run's facts. ``lean`` (a
    campaign row): every check's verdict and every summary value as without it, but the
    steady_state check's certificate is :func:`sim.steady.quick_certificate` (the same
    verdict; its value, modes and detail only when the full one decides) and the Result's
    ``lower`` and ``upper`` are not computed (empty, shape (T, 0))."""
    errors = scn.edge_errors(h.positions(states), times)
    lower, upper = (_bounds(scn, times) if not lean else
                    (np.empty((len(times), 0)), np.empty((len(times), 0))))
    min_margin, at = _where(gap, times)
    min_norm, norm_at = _where(norm, times)
    if "run_min" in facts:  # the sampled loop saw every checked point, not only the records
        run_gap, run_at, run_norm, run_norm_at = facts["run_min"]
        if run_gap < min_margin:
            min_margin, at = run_gap, run_at
        if run_norm < min_norm:
            min_norm, norm_at = run_norm, run_norm_at
    ok = facts["status"] == "ok"
    checks = []
    if ok:
        checks.append(Check("integration", True, facts["integration_detail"]))
    else:
        where = facts.get("violation") or _where(gap[-1:], times[-1:])[1]
        detail = facts.get("stop_detail", "").replace(
            "{where}", f"edge {where['edge']} axis {where['axis']}")
        checks.append(Check("integration", False,
                            f"stopped at t = {facts['t_fail']:.6g} s ({facts['status']}): "
                            f"{detail}"))
    violation = facts.get("violation")
    baseline = h.options.controller == "consensus"
    inside = min_margin > 0 and min_norm > 0 and violation is None
    if sampled is None and not baseline:  # the C's own margins agree with the true state
        inside = (inside and bool(np.all(agent_margin > 0))
                  and facts.get("min_agent_margin", 1.0) > 0)
    first = (f"; first left at t = {violation['t']:.6g} s on edge {violation['edge']} axis "
             f"{violation['axis']}" if violation else "")
    checks.append(Check("bounds", inside,
                        f"min margin {min_margin:.6g} at t = {at['t']:.4g} s, edge {at['edge']} "
                        f"axis {at['axis']}; min normalized margin {min_norm:.4g} "
                        f"({facts['points']} checked points{first})"))
    extra: dict = {}
    if baseline:
        own = consensus_funnels(scn, times, h.positions(states))
        held = own["min_margin"] > 0 and (sampled is not None or bool(np.all(agent_margin > 0)))
        where_c = own["min_margin_at"]
        checks.append(Check("consensus_bounds", held,
                            f"the baseline's own funnels on eps_i: min margin "
                            f"{own['min_margin']:.6g} at t = {where_c['t']:.4g} s, agent "
                            f"{where_c['agent']} axis {where_c['axis']}; min normalized margin "
                            f"{own['min_normalized_margin']:.4g}"
                            + (" (at the samples)" if sampled is not None else "")))
        extra = {"consensus_min_margin": own["min_margin"],
                 "consensus_min_margin_at": where_c,
                 "consensus_min_normalized_margin": own["min_normalized_margin"],
                 "edge_funnel_violations": edge_funnel_violations(gap, norm, times)}
    if sampled is not None:
        cues = facts["stop_cues"]
        mm = facts["min_measured_at"]
        checks.append(Check("measured_margin", cues == 0,
                            f"every agent's own margin > 0 at all {facts['samples']} samples "
                            f"(min {facts['min_measured_margin']:.4g} at t = {mm['t']:.4g} s, "
                            f"agent {mm['agent']})" if cues == 0 else
                            f"{cues} agent-samples with margin <= 0 (the firmware's stop cue): "
                            f"first-smallest {facts['min_measured_margin']:.4g} at t = "
                            f"{mm['t']:.4g} s, agent {mm['agent']}"))
    final = float(np.max(np.abs(errors[-1]))) if errors.size else 0.0
    k_final, a_final = np.unravel_index(int(np.argmax(np.abs(errors[-1]))), errors[-1].shape)
    tol = convergence_tolerance(scn, settings)
    converged = ok and final < tol
    checks.append(Check("convergence", converged,
                        f"max |e~| = {final:.3g} at t = {times[-1]:g} s (edge {k_final + 1} axis "
                        f"{a_final + 1}; initial {float(np.max(np.abs(errors[0]))):.3g}); "
                        f"tolerance {tol:.3g}"))
    peaks = (facts["max_abs_x"], facts["max_abs_u"], facts["max_abs_theta_hat"])
    finite = all(math.isfinite(v) for v in peaks) and facts["status"] != "nonfinite"
    judged = facts["t_end"] >= HEAD_FRACTION * scn.duration  # a last quarter to look at
    growing = judged and facts["tail_rms"] > settings.growth_factor * max(facts["head_rms"],
                                                                          1e-300)
    limit_ok = settings.bound_limit is None or max(peaks) < settings.bound_limit
    limit = (f", limit {settings.bound_limit:g}" if settings.bound_limit is not None else "")
    if facts["tail_error"] is None:
        facts["tail_error"] = tail_envelope(times, errors, scn.duration)
    growth = exponential_growth(facts["tail_error"]) if judged else None
    checks.append(Check("boundedness", finite and not growing and limit_ok and growth is None,
                        f"max |x| = {peaks[0]:.4g}, max |u| = {peaks[1]:.4g}, max |theta_hat| = "
                        f"{peaks[2]:.4g}{limit}; "
                        + (f"RMS of velocities and up and theta_hat {facts['tail_rms']:.3g} "
                           f"over the last quarter vs {facts['head_rms']:.3g} before"
                           if judged else f"growth not judged: the run stopped at t = "
                           f"{facts['t_end']:.4g} s, before the last quarter")
                        + (" (growing)" if growing else "")
                        + (f"; the edge errors grow exponentially over the last quarter "
                           f"(x{growth:.3g}, envelope {facts['tail_error'][0]:.3g} -> "
                           f"{facts['tail_error'][-1]:.3g})" if growth is not None else "")
                        + ("" if finite else " (non-finite)")))
    cert = (quick_certificate(h, scn, h.theta_hat(states[-1])) if lean and not
            facts["steady_rate"] else certificate(h, scn, h.theta_hat(states[-1]),
                                                  facts["steady_rate"], facts.get("noise_free")))
    checks.append(Check("steady_state", cert.stable, cert.detail()))
    passed = all(c.passed for c in checks)
    failed_for_sure = (not inside or facts["status"] in ("left_funnel", "nonfinite")
                       or (ok and not passed))
    outcome = "passed" if passed else ("failed" if failed_for_sure or not facts["gave_up"]
                                       else "undecided")
    dep = scn.deployment
    summary = {
        "scenario": scn.name,
        "feasible": not scn.initial_violations(),
        "violations": [vars(v) for v in scn.initial_violations()],
        **({"consensus_violations": [vars(v) for v in consensus.initial_violations(scn)]}
           if baseline else {}),
        "passed": passed,
        "outcome": outcome,
        "controller": h.options.controller,
        "controller_sha256": h.key,
        "deployment": dep.as_dict() if dep is not None else None,
        **({"plant": scn.plant.as_dict()} if scn.plant is not None else {}),
        "min_margin": min_margin,
        "min_margin_at": at,
        "min_normalized_margin": min_norm,
        "min_normalized_margin_at": norm_at,
        "first_violation": violation,
        "final_max_abs_error": final,
        "max_abs_u": facts["max_abs_u"],
        "max_abs_x": facts["max_abs_x"],
        "max_abs_theta_hat": facts["max_abs_theta_hat"],
        "saturated_fraction": facts["saturated_fraction"],
        "theta_hat_final": h.theta_hat(states[-1]).tolist(),
        "wall_time_s": wall,
        "rhs_evals": facts["rhs_evals"],
        "steps": facts["steps"],
        "rejected_steps": facts["rejected_steps"],
        "barrier_rejections": facts["barrier_rejections"],
        "integration_status": facts["status"],
        "t_end": facts["t_end"],
        "duration": scn.duration,
        "rtol": settings.rtol,
        "atol": settings.atol,
        "integrator": facts.get("integrator", "dopri5"),
        "forced": bool(settings.force and infeasible_message(scn, h.options.controller)),
        "checks": [vars(c) for c in checks],
        "controllers": str(h.source_dir),
        "steady_state": cert.to_dict(),
    }
    summary |= extra
    if sampled is not None:
        summary |= {k: facts[k] for k in ("samples", "stop_cues", "min_measured_margin",
                                          "min_measured_at", "record_stride")}
    return Result(scn, h, settings, times, states, errors, lower, upper, u, agent_margin, norm,
                  tuple(checks), wall, summary, trajectory, sampled)

"""Closed-loop simulation with the compiled controllers, and its verification on dense output.

Checks (all must hold for ``passed``):

* ``integration``: the integrator reached the final time (a barrier escape names the time,
  edge and axis);
* ``bounds``: every edge and axis strictly inside P(-delta_lower beta(t)) < e~ < P(delta_upper
  beta(t)) at every dense-output sample (min_margin > 0);
* ``convergence``: max |e~_k| at t = duration below a tolerance (default: 10% of the tightest
  final bound, P(min(delta) beta_inf));
* ``boundedness``: x, u and theta_hat finite and below a limit (default 1e6) over the run.
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen.performance import NUMPY
from codegen.scenario import Scenario

from .harness import Harness, build
from .integrate import Status, Trajectory, integrate

DENSE_POINTS_PER_STEP = 8  # dense-output samples per accepted step for the bound checks
MAX_DENSE_SAMPLES = 400_000  # fewer points per step beyond this (very stiff runs)


@dataclass(frozen=True)
class Settings:
    """Integration and verification settings (the defaults pass the tolerance-halving test)."""

    rtol: float = 1e-8
    atol: float = 1e-10
    convergence_fraction: float = 0.1
    bound_limit: float = 1e6
    force: bool = False
    max_steps: int = 2_000_000  # step attempts before giving up (a stiff run ends, not hangs)
    memory_budget: int = 1 << 30  # bytes for stored nodes and dense output


@dataclass(frozen=True)
class Check:
    name: str
    passed: bool
    detail: str


@dataclass(frozen=True)
class Result:
    """Everything the report and the figures need."""

    scenario: Scenario
    harness: Harness
    settings: Settings
    trajectory: Trajectory
    times: np.ndarray  # dense grid
    states: np.ndarray  # (T, ny)
    errors: np.ndarray  # e~ (T, m, d)
    lower: np.ndarray  # (T, m)
    upper: np.ndarray  # (T, m)
    u: np.ndarray  # (T, N, d)
    agent_margin: np.ndarray  # (T, N) zeta-margins from the C
    checks: tuple[Check, ...]
    wall_time_s: float
    summary: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)


def _where(scn: Scenario, errors: np.ndarray, lower: np.ndarray, upper: np.ndarray,
           times: np.ndarray) -> tuple[float, dict]:
    """min over time, edges, axes of min(e~ - lower, upper - e~), and where it occurs."""
    with np.errstate(invalid="ignore"):
        gap = np.minimum(errors - lower[..., None], upper[..., None] - errors)
    gap = np.where(np.isnan(gap), -np.inf, gap)
    k = int(np.argmin(gap))
    ti, edge, axis = np.unravel_index(k, gap.shape)
    return float(gap.flat[k]), {"t": float(times[ti]), "edge": int(edge) + 1,
                                "axis": int(axis) + 1}


def integrate_scenario(h: Harness, settings: Settings) -> tuple[Trajectory, float]:
    """Integrate the closed loop over the scenario's duration; (trajectory, wall seconds).

    The barrier test is off only for a forced run from an infeasible initial state."""
    scn = h.scenario
    enforce = ctypes.c_int(0 if settings.force and scn.initial_violations() else 1)
    start = time.perf_counter()
    traj = integrate(h.library, "edgeform_rhs", ctypes.cast(ctypes.pointer(enforce),
                                                            ctypes.c_void_p),
                     h.initial_state(), 0.0, scn.duration, settings.rtol, settings.atol,
                     max_steps=settings.max_steps, cap=4096,
                     max_cap=max(4096, settings.memory_budget // (8 * 7 * h.ny)))
    return traj, time.perf_counter() - start


def run(scn: Scenario, settings: Settings = Settings(), generated_root: Path = Path("generated"),
        build_root: Path = Path("build"), harness: Harness | None = None) -> Result:
    """Compile (if needed), integrate and verify one scenario."""
    h = harness or build(scn, generated_root, build_root)
    traj, wall = integrate_scenario(h, settings)

    per_step = int(np.clip(MAX_DENSE_SAMPLES // max(traj.n_steps, 1), 1, DENSE_POINTS_PER_STEP))
    times, states = traj.sample(per_step)
    errors = scn.edge_errors(h.positions(states))
    lower = np.empty((len(times), scn.graph.m))
    upper = np.empty_like(lower)
    for k, perf in enumerate(scn.performance):
        lower[:, k], upper[:, k] = perf.bounds(times)
    with np.errstate(all="ignore"):
        u, agent_margin = h.controls(times, states)

    checks = []
    st = traj.stats
    if st.status == Status.OK:
        checks.append(Check("integration", True,
                            f"reached t = {st.t_end:g} s in {st.n_accepted} steps "
                            f"({st.n_rejected} rejected, {st.n_rejected_barrier} at the "
                            "barrier)"))
    else:
        _, last = _where(scn, errors[-1:], lower[-1:], upper[-1:], times[-1:])
        closest = f"edge {last['edge']} axis {last['axis']}"
        detail = f"stopped at t = {st.t_fail:.6g} s: {st.status.name.lower()}"
        if st.status == Status.BARRIER:
            detail += (f"; {closest} leaves its prescribed bound (every smaller step left the "
                       "funnel)")
        elif st.status in (Status.BUFFER_FULL, Status.MAX_STEPS):
            detail += (f" after {st.n_accepted} steps (mean step "
                       f"{st.t_end / max(st.n_accepted, 1):.2g} s): the closed loop is stiff, "
                       f"{closest} being closest to its bound; widen the funnel or raise the "
                       "limits")
        checks.append(Check("integration", False, detail))

    min_margin, at = _where(scn, errors, lower, upper, times)
    inside = min_margin > 0 and bool(np.all(agent_margin > 0))
    checks.append(Check("bounds", inside,
                        f"min margin {min_margin:.6g} at t = {at['t']:.4g} s, edge {at['edge']} "
                        f"axis {at['axis']} ({len(times)} dense samples)"))

    final = float(np.max(np.abs(errors[-1])))
    k_final, a_final = np.unravel_index(int(np.argmax(np.abs(errors[-1]))), errors[-1].shape)
    tol = settings.convergence_fraction * min(
        float(min(p.P.P(NUMPY, p.delta_lower * p.beta_inf),
                  p.P.P(NUMPY, p.delta_upper * p.beta_inf)))
        for p in scn.performance)
    converged = st.status == Status.OK and final < tol
    checks.append(Check("convergence", converged,
                        f"max |e~| = {final:.3g} at t = {times[-1]:g} s (edge {k_final + 1} axis "
                        f"{a_final + 1}; initial {float(np.max(np.abs(errors[0]))):.3g}); "
                        f"tolerance {tol:.3g}"))

    x_abs = float(np.max(np.abs(h.states(states)))) if states.size else 0.0
    u_abs = float(np.max(np.abs(u))) if u.size else 0.0
    th_abs = float(np.max(np.abs(h.theta_hat(states)))) if scn.nu else 0.0
    finite = all(np.isfinite(v) for v in (x_abs, u_abs, th_abs))
    bounded = finite and max(x_abs, u_abs, th_abs) < settings.bound_limit
    checks.append(Check("boundedness", bounded,
                        f"max |x| = {x_abs:.4g}, max |u| = {u_abs:.4g}, max |theta_hat| = "
                        f"{th_abs:.4g} (limit {settings.bound_limit:g})"))

    summary = {
        "scenario": scn.name,
        "feasible": not scn.initial_violations(),
        "violations": [vars(v) for v in scn.initial_violations()],
        "passed": all(c.passed for c in checks),
        "min_margin": min_margin,
        "min_margin_at": at,
        "final_max_abs_error": final,
        "max_abs_u": u_abs,
        "max_abs_x": x_abs,
        "max_abs_theta_hat": th_abs,
        "theta_hat_final": h.theta_hat(states[-1]).tolist(),
        "wall_time_s": wall,
        "rhs_evals": int(st.n_rhs),
        "steps": int(st.n_accepted),
        "rejected_steps": int(st.n_rejected),
        "barrier_rejections": int(st.n_rejected_barrier),
        "integration_status": st.status.name.lower(),
        "t_end": float(st.t_end),
        "duration": scn.duration,
        "rtol": settings.rtol,
        "atol": settings.atol,
        "forced": bool(settings.force and scn.initial_violations()),
        "checks": [vars(c) for c in checks],
        "controllers": str(h.source_dir),
    }
    return Result(scn, h, settings, traj, times, states, errors, lower, upper, u, agent_margin,
                  tuple(checks), wall, summary)

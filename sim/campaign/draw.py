"""One run's random data from (seed, run index) alone: results do not depend on the number of
workers, on batching or on resuming.

Run k's generator is ``numpy.random.default_rng([seed, k])``. Its draws, in this order: the
noise seed of a sampled run (one integer in [0, 2^63)); the start's positions (the common
shift, d values, then the spread, N x d, redrawn whole until feasible with
``feasible_only``); the velocities (N x d); the true theta (N x nu). A table that is absent
draws nothing. Every grid point of run k uses the same draws (common random numbers: rates
and precisions are compared on the same starts).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from codegen.performance import NUMPY
from codegen.scenario import Deployment, Scenario

from .spec import MAX_REDRAWS, MAX_SEED, Campaign


@dataclass(frozen=True)
class Draw:
    """What run k drew (None: not drawn, the scenario's own) and how many start draws it
    took (1, or more with feasible_only); ``scenario`` carries them (no deployment yet)."""

    run: int
    noise_seed: int
    attempts: int
    positions: tuple[tuple[float, ...], ...] | None
    velocities: tuple[tuple[float, ...], ...] | None
    theta: tuple[tuple[float, ...], ...] | None
    scenario: Scenario

    @property
    def feasible(self) -> bool:
        return not self.scenario.initial_violations()


def _spread(rng: np.random.Generator, distribution: str, scale: float,
            shape: tuple[int, ...]) -> np.ndarray:
    if distribution == "normal":
        return rng.normal(0.0, scale, shape)
    return rng.uniform(-scale, scale, shape)


def _rows(a: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(row) for row in a.tolist())


def draw(c: Campaign, k: int) -> Draw:
    """Run k of campaign c."""
    scn = c.scenario
    N, d = scn.agents, scn.dim
    rng = np.random.default_rng([c.seed, k])
    noise_seed = int(rng.integers(0, MAX_SEED, endpoint=True))
    positions = velocities = theta = None
    attempts = 1
    if c.positions is not None:
        p = c.positions
        base = np.asarray(c.formation if p.around == "formation" else scn.initial_positions)
        for attempts in range(1, MAX_REDRAWS + 1):  # noqa: B007  (the count is reported)
            shift = rng.uniform(-p.shift, p.shift, d)
            positions = _rows(base + shift + _spread(rng, p.distribution, p.scale, (N, d)))
            scn = dataclasses.replace(c.scenario, initial_positions=positions)
            if not p.feasible_only or not scn.initial_violations():
                break
    if c.velocities is not None:
        v = c.velocities
        velocities = _rows(np.asarray(scn.initial_velocities)
                           + _spread(rng, v.distribution, v.scale, (N, d)))
        scn = dataclasses.replace(scn, initial_velocities=velocities)
    if c.theta is not None:
        theta = _rows(rng.uniform(c.theta.low, c.theta.high, (N, scn.nu)))
        scn = dataclasses.replace(scn, theta=theta)
    return Draw(k, noise_seed, attempts, positions, velocities, theta, scn)


def run_scenario(d: Draw, point: Deployment | None) -> Scenario:
    """The scenario of run d at one grid point: its draws, and the point's deployment with
    the run's noise seed (None: continuous time)."""
    if point is None:
        return d.scenario
    return dataclasses.replace(d.scenario, deployment=dataclasses.replace(point,
                                                                          seed=d.noise_seed))


def initial_normalized_margin(scn: Scenario) -> float:
    """min over edges and axes of min(zeta + delta_lower, delta_upper - zeta) / (delta_lower
    + delta_upper) at t = 0, zeta = P^-1(e~(0)) / beta0: the start's normalized distance to
    its bound (SPEC section 4's normalization; < 0 outside, 0.5 in the middle)."""
    errors = scn.edge_errors(np.asarray(scn.initial_positions, dtype=float))
    worst = np.inf
    for k, p in enumerate(scn.performance):
        zeta = p.P.P_inv(NUMPY, errors[k]) / p.beta0
        gap = np.minimum(zeta + p.delta_lower, p.delta_upper - zeta)
        worst = min(worst, float(np.min(gap)) / (p.delta_lower + p.delta_upper))
    return worst

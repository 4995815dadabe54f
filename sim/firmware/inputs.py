"""The inputs of the processor-in-the-loop check: seeded random points inside the funnel, and
points recorded along a closed-loop run (including where the margin is smallest)."""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import casadi as ca
import numpy as np

from codegen.backstepping import AgentController
from codegen.performance import NUMPY
from codegen.scenario import Scenario
from codegen.signals import deferred

RANDOM_SAMPLES = 200  # seeded random inputs per agent (issue 9)
RECORDED_EVEN = 48  # closed-loop samples evenly spaced in time, per agent
RECORDED_LOWEST = 16  # closed-loop samples with the agent's smallest margins


@dataclass(frozen=True)
class Inputs:
    """K calls of one agent, one row each, and where each row came from."""

    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, n d)
    x_nbr: np.ndarray  # (K, |N_i| n d)
    theta_hat: np.ndarray  # (K, nu)
    source: tuple[str, ...]  # per row: "random", "closed loop" or "closed loop, min margin"

    def __len__(self) -> int:
        return len(self.t)

    def columns(self) -> tuple[np.ndarray, ...]:
        """(t (K, 1), x, x_nbr, theta_hat): the four inputs in call order."""
        return self.t[:, None], self.x, self.x_nbr, self.theta_hat

    def casadi_args(self) -> list[np.ndarray]:
        """The inputs as CasADi's arguments (one column per input row)."""
        return [c.T for c in self.columns()]

    def rounded(self, real: str) -> Inputs:
        """The values a casadi_real of this precision holds (float: rounded to nearest)."""
        if real == "double":
            return self
        with np.errstate(over="ignore"):
            t, x, x_nbr, th = (np.asarray(c, np.float32).astype(float) for c in
                               (self.t, self.x, self.x_nbr, self.theta_hat))
        return Inputs(t, x, x_nbr, th, self.source)

    def __add__(self, other: Inputs) -> Inputs:
        return Inputs(np.concatenate([self.t, other.t]), np.vstack([self.x, other.x]),
                      np.vstack([self.x_nbr, other.x_nbr]),
                      np.vstack([self.theta_hat, other.theta_hat]), self.source + other.source)


def seed(*key: object) -> int:
    """A stable seed from a key (independent of hash seeds and of the order of calls)."""
    return zlib.crc32(repr(key).encode())


def random_inside(scn: Scenario, ctrl: AgentController, rng: np.random.Generator,
                  count: int = RANDOM_SAMPLES, frac: float = 0.8, spread: float = 1.0
                  ) -> Inputs:
    """Random inputs near the formation with every used edge and axis inside its funnel:
    zeta uniform in (-frac delta_lower, frac delta_upper) at t uniform in [0, duration];
    own position normal, higher derivatives and theta_hat uniform in +-spread."""
    n, d, nu = scn.order, scn.dim, scn.nu
    t = rng.uniform(0.0, scn.duration, count)
    t[0] = 0.0
    x = np.zeros((count, n, d))
    x[:, 0] = rng.normal(size=(count, d))
    x[:, 1:] = rng.uniform(-spread, spread, (count, n - 1, d))
    nbr = np.zeros((count, len(ctrl.neighbours), n, d))
    nbr[:, :, 1:] = rng.uniform(-spread, spread, (count, len(ctrl.neighbours), n - 1, d))
    own = x[:, 0]
    # a leader's edge first: it places the agent itself (e = p_0(t) - x_i - e^d(t))
    for k1 in sorted(ctrl.edges, key=lambda k1: scn.all_edges[k1 - 1][0] != 0):
        k = k1 - 1
        perf = scn.performance[k]
        zeta = rng.uniform(-frac * perf.delta_lower, frac * perf.delta_upper, (count, d))
        e = perf.P.P(NUMPY, zeta * perf.beta(NUMPY, t)[:, None])
        tail, head = scn.all_edges[k]
        offset = scn.offset_at(NUMPY, t, k)  # (d,) constant, or (count, d) at the times t
        if tail == 0:
            own[:] = scn.leader_at(NUMPY, t) - offset - e
        elif head == ctrl.agent:  # e = x_tail - x_i - e^d
            nbr[:, ctrl.neighbours.index(tail), 0] = own + offset + e
        else:  # e = x_i - x_head - e^d (undirected edge used from its tail)
            nbr[:, ctrl.neighbours.index(head), 0] = own - offset - e
    return Inputs(t, x.reshape(count, n * d), nbr.reshape(count, len(ctrl.neighbours) * n * d),
                  rng.uniform(-spread, spread, (count, nu)), ("random",) * count)


def recorded(times: np.ndarray, x: np.ndarray, theta_hat: np.ndarray, margins: np.ndarray,
             ctrl: AgentController, even: int = RECORDED_EVEN, lowest: int = RECORDED_LOWEST
             ) -> Inputs:
    """Agent inputs along a closed-loop run: ``times`` (T,), states ``x`` (T, N, n, d),
    ``theta_hat`` (T, N, nu) and the agents' ``margins`` (T, N) of the same samples (dense
    output of a continuous run, or the samples of a sampled-data run).

    Takes ``even`` samples evenly spaced over the run, the ``lowest`` samples where this
    agent's margin is smallest, and the sample where the smallest margin of all agents
    occurs (for a tree's root, whose margin is +inf, that is its only "min margin" row);
    only samples where every agent's margin is > 0 (a run that left a funnel, at a rate too
    low, ends past the bound: there the firmware has stopped, and its outputs mean nothing)."""
    times, x, theta_hat, margins = (np.asarray(a, dtype=float)
                                    for a in (times, x, theta_hat, margins))
    with np.errstate(invalid="ignore"):
        inside = np.flatnonzero(np.all(margins > 0, axis=1))
    i = ctrl.agent - 1
    picks = set(inside[np.linspace(0, len(inside) - 1, min(even, len(inside))).round()
                       .astype(int)].tolist()) if len(inside) else set()
    own = margins[inside, i]
    finite = inside[np.isfinite(own)]
    low = set(finite[np.argsort(margins[finite, i], kind="stable")[:lowest]].tolist())
    if len(inside):
        low.add(int(inside[np.argmin(np.min(margins[inside], axis=1))]))
    rows = np.array(sorted(picks | low), dtype=int)
    K, nx = len(rows), x.shape[2] * x.shape[3]
    nbr = [x[rows, j - 1].reshape(K, nx) for j in ctrl.neighbours]
    return Inputs(times[rows], x[rows, i].reshape(K, nx),
                  np.hstack(nbr) if nbr else np.zeros((K, 0)),
                  theta_hat[rows, i].reshape(K, theta_hat.shape[2]),
                  tuple("closed loop, min margin" if r in low else "closed loop" for r in rows))


def evaluate(f: ca.Function, inp: Inputs) -> list[np.ndarray]:
    """The host's CasADi evaluation: (K, size) arrays of u, theta_hat_dot, margin."""
    with deferred():  # see codegen.signals
        out = f.map(len(inp))(*inp.casadi_args())
        return [np.array(o, dtype=float).reshape(o.shape).T for o in out]

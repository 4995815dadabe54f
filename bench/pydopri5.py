"""A line-by-line Python port of the stepping of ``sim/csrc/dopri5.c`` (the baseline's
integrator): same tableau, error norm, initial-step selection, step-size controller, FSAL and
barrier rejections (margin <= 0 or non-finite stage -> h *= 0.25), so that with the same
right-hand side it takes the same steps and the same number of rhs evaluations as the C.

The only work it leaves out is the quartic dense output of every accepted step (the C
computes it; the baseline is therefore slightly favoured).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

C = np.array([0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0])
A = [
    [],
    [1 / 5],
    [3 / 40, 9 / 40],
    [44 / 45, -56 / 15, 32 / 9],
    [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729],
    [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656],
]
B = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
E = np.array([-71 / 57600, 0.0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
SAFETY, MIN_FACTOR, MAX_FACTOR, BARRIER_FACTOR, EXPONENT = 0.9, 0.2, 10.0, 0.25, -0.2

OK, OUTSIDE, NONFINITE = 0, 1, 2

Rhs = Callable[[float, np.ndarray], tuple[np.ndarray, float]]


@dataclass
class PyStats:
    status: str = "invalid"
    n_steps: int = 0
    n_accepted: int = 0
    n_rejected: int = 0
    n_rejected_barrier: int = 0
    n_rhs: int = 0
    t_end: float = 0.0


class Capped(Exception):
    """The run exceeded its wall-time cap; carries how far it got."""

    def __init__(self, t: float, n_rhs: int, seconds: float) -> None:
        super().__init__(f"t = {t:.4g} s after {n_rhs} rhs evaluations in {seconds:.1f} s")
        self.t, self.n_rhs, self.seconds = t, n_rhs, seconds


def integrate(rhs: Rhs, y0: np.ndarray, t0: float, tf: float, rtol: float, atol: float,
              max_steps: int = 0, cap_s: float = math.inf
              ) -> tuple[list[float], list[np.ndarray], PyStats]:
    """Nodes t, states y and counters; ``rhs(t, y) -> (dydt, margin)``. Raises Capped."""
    st = PyStats(t_end=t0)
    started = time.perf_counter()
    deadline = started + cap_s
    ny = y0.size
    y0 = np.array(y0, dtype=float)

    def ev(t: float, y: np.ndarray) -> tuple[int, np.ndarray | None]:
        if not np.all(np.isfinite(y)):
            return NONFINITE, None
        st.n_rhs += 1
        k, margin = rhs(t, y)
        if not np.all(np.isfinite(k)):
            return NONFINITE, None
        if not (margin > 0.0) or not math.isfinite(margin):
            return OUTSIDE, None
        return OK, k

    def sum_sq(q: np.ndarray) -> float:
        """sum of q_i^2 in index order, as the C loop adds (cumsum is sequential)."""
        return float(np.cumsum(q * q)[-1])

    def rms(v: np.ndarray, w: np.ndarray) -> float:
        return math.sqrt(sum_sq(v / (atol + rtol * np.abs(w))) / ny)

    ts, ys = [t0], [y0]
    K = np.empty((7, ny))
    r, k0 = ev(t0, y0)
    if r != OK:
        st.status = "nonfinite" if r == NONFINITE else "barrier"
        return ts, ys, st
    K[0] = k0
    direction = 1.0 if tf >= t0 else -1.0
    # initial step (ef_initial_step)
    interval = abs(tf - t0)
    hmin0 = 1e-12 * max(abs(t0), 1.0)
    d0, d1 = rms(y0, y0), rms(K[0], y0)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, interval)
    r, f1 = OUTSIDE, None
    tries = 0
    while tries < 16 and h0 >= hmin0:
        r, f1 = ev(t0 + h0 * direction, y0 + h0 * direction * K[0])
        if r == OK:
            break
        h0 *= BARRIER_FACTOR
        tries += 1
    if r != OK:
        h = max(h0, hmin0)
    else:
        d2 = rms(f1 - K[0], y0) / h0
        if d1 <= 1e-15 and d2 <= 1e-15:
            h1 = max(h0 * 1e-3, 1e-6)
        else:
            h1 = (0.01 / max(d1, d2)) ** 0.2
        h = min(h1, 100.0 * h0, interval)

    t = t0
    while True:
        y = ys[-1]
        if t == tf:
            st.status = "ok"
            break
        if time.perf_counter() > deadline:
            st.t_end = t
            raise Capped(t, st.n_rhs, time.perf_counter() - started)
        hmin = max(1e-12 * max(abs(t), 1.0), 10.0 * abs(math.nextafter(t, direction * math.inf)
                                                         - t))
        h = max(h, hmin)
        rejected = False
        barrier = False
        while True:
            if h < hmin:
                st.status = "barrier" if barrier else "step_underflow"
                st.t_end = t
                return ts, ys, st
            if max_steps > 0 and st.n_steps >= max_steps:
                st.status = "max_steps"
                st.t_end = t
                return ts, ys, st
            t_new = t + direction * h
            if direction * (t_new - tf) > 0.0:
                t_new = tf
            hs = t_new - t
            h = abs(hs)
            st.n_steps += 1
            r = OK
            for s in range(1, 6):
                acc = A[s][0] * K[0]
                for j in range(1, s):
                    acc = acc + A[s][j] * K[j]
                r, k = ev(t + C[s] * hs, y + hs * acc)
                if r != OK:
                    break
                K[s] = k
            if r == OK:
                acc = B[0] * K[0]
                for j in range(1, 6):
                    acc = acc + B[j] * K[j]
                y_new = y + hs * acc
                r, k = ev(t_new, y_new)
                if r == OK:
                    K[6] = k
            if r != OK:
                st.n_rejected += 1
                st.n_rejected_barrier += 1
                rejected = barrier = True
                h *= BARRIER_FACTOR
                continue
            err_vec = E[0] * K[0]
            for j in range(1, 7):
                err_vec = err_vec + E[j] * K[j]  # j-order accumulation as in the C
            err_vec = err_vec * hs
            scale = atol + rtol * np.maximum(np.abs(y), np.abs(y_new))
            err = math.sqrt(sum_sq(err_vec / scale) / ny)
            if err <= 1.0:
                break
            st.n_rejected += 1
            rejected = True
            h *= max(SAFETY * err ** EXPONENT, MIN_FACTOR) if math.isfinite(err) else MIN_FACTOR
        ts.append(t_new)
        ys.append(y_new)
        K[0] = K[6]
        st.n_accepted += 1
        t = t_new
        st.t_end = t
        fac = MAX_FACTOR if err == 0.0 else min(SAFETY * err ** EXPONENT, MAX_FACTOR)
        if rejected and fac > 1.0:
            fac = 1.0
        h *= fac
    return ts, ys, st

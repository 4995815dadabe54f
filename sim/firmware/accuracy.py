"""The emulated outputs against the host's CasADi evaluation at the same inputs.

Both are measured normwise per call and output, err = ||c - py||_inf / max(1, ||py||_inf)
(NaN where both are NaN, or the same infinity, counts as equal).

* double: err <= DOUBLE_RTOL. IEEE double arithmetic is correctly rounded on both sides
  (the M4F does double in software, libgcc's soft-float, correctly rounded); only newlib's
  libm (exp, sqrt, atan, tanh) may differ from the host's by an ulp or so per call, amplified
  by the cancellation of the computation: 1e-12 leaves room for ~1e4 ulp.
* float: err <= FLOAT_FACTOR * max(1, kappa) * 2^-24, kappa the componentwise condition
  number of the output at that input, ||(|J| |in|)||_inf / max(1, ||py||_inf) with J the
  Jacobian of the output with respect to all inputs (CasADi, exact). Why: the inputs are
  float already (both sides read the same float-rounded values), so what differs is the
  rounding of every operation and constant in float. A backward-stable evaluation returns
  the exact output at inputs perturbed relatively by a few units u = 2^-24, whose first-order
  effect is at most kappa u times that growth; float libm (newlib's expf, atanf, tanhf) adds
  an ulp or two per call, and the float-rounded constants (gains, offsets, bounds) act like
  further relative perturbations of size u that kappa, taken over the inputs only, does not
  see. The growth constant this needs is measured (the host's float C: <= ~14; reported per
  run as err / (max(1, kappa) u)); FLOAT_FACTOR = 64 keeps a 4x margin over it, while a
  wrong operation misses by orders of magnitude. The same bound applies to the margin
  (margin < 1 inside the funnel, so normwise is absolute there).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .inputs import Inputs

DOUBLE_RTOL = 1e-12
FLOAT_FACTOR = 64.0
U32 = 2.0 ** -24
OUTPUTS = ("u", "theta_hat_dot", "margin")


def normwise(c: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Per row ||c - py||_inf / max(1, ||py||_inf); equal non-finite entries count as 0, a
    differing non-finite pattern as inf."""
    if c.shape[1] == 0:
        return np.zeros(len(c))
    with np.errstate(invalid="ignore"):
        equal = (c == py) | (np.isnan(c) & np.isnan(py))
        diff = np.where(equal, 0.0, np.abs(c - py))
    diff = np.where(np.isnan(diff), np.inf, diff)
    scale = np.max(np.where(np.isfinite(py), np.abs(py), 0.0), axis=1)
    return np.max(diff, axis=1) / np.maximum(1.0, scale)


def condition(f: ca.Function, inp: Inputs, py: list[np.ndarray]) -> list[np.ndarray]:
    """kappa per row for u, theta_hat_dot, margin: ||(|J| |in|)||_inf / max(1, ||py||_inf)."""
    sx = f.sx_in()
    y = f.call(sx)
    everything = ca.vertcat(*sx)
    jac = ca.Function("sensitivity", sx, [ca.jacobian(v, everything) for v in y])
    K = len(inp)
    rows = np.abs(np.hstack(inp.columns()))
    kappas = []
    for o, J in enumerate(jac.map(K)(*inp.casadi_args())):
        m = f.nnz_out(o)
        if m == 0:
            kappas.append(np.zeros(K))
            continue
        J = np.abs(np.array(J, dtype=float)).reshape(m, K, rows.shape[1])
        with np.errstate(invalid="ignore"):
            scale = np.einsum("mkc,kc->km", np.nan_to_num(J, posinf=np.inf), rows).max(axis=1)
        kappas.append(scale / np.maximum(1.0, np.abs(py[o]).max(axis=1)))
    return kappas


@dataclass(frozen=True)
class Comparison:
    """The largest differences of one agent and precision over its test inputs."""

    real: str
    max_error: dict[str, float]  # per output, normwise as above
    max_abs_error: dict[str, float]  # per output, max |c - py| over rows and entries
    max_ratio: float  # max over outputs and rows of error / allowed (<= 1: passed)
    max_growth: float  # float: max error / (max(1, kappa) u), the measured growth constant
    max_kappa: float
    worst: str  # where the largest ratio occurs
    passed: bool


def compare(f: ca.Function, inp: Inputs, real: str, emulated: list[np.ndarray],
            host: list[np.ndarray]) -> Comparison:
    """Emulated vs host outputs at the same inputs, against the precision's bound."""
    kappas = condition(f, inp, host) if real == "float" else None
    errors, absolute, ratio, growth, kmax, worst = {}, {}, 0.0, 0.0, 0.0, ""
    for o, name in enumerate(OUTPUTS):
        err = normwise(emulated[o], host[o])
        errors[name] = float(err.max(initial=0.0))
        with np.errstate(invalid="ignore"):
            same = (emulated[o] == host[o]) | (np.isnan(emulated[o]) & np.isnan(host[o]))
            absolute[name] = float(np.where(same, 0.0, np.abs(emulated[o] - host[o])).max(
                initial=0.0))
        if kappas is None:
            allowed = np.full(len(err), DOUBLE_RTOL)
        else:
            scale = np.maximum(1.0, kappas[o])
            allowed = FLOAT_FACTOR * scale * U32
            growth = max(growth, float((err / (scale * U32)).max(initial=0.0)))
            kmax = max(kmax, float(kappas[o].max(initial=0.0)))
        r = err / allowed
        if len(r) and float(r.max()) > ratio:
            k = int(np.argmax(r))
            ratio, worst = float(r[k]), (f"{name}, row {k} ({inp.source[k]}, t = "
                                         f"{inp.t[k]:.6g}): error {err[k]:.3g}, allowed "
                                         f"{allowed[k]:.3g}")
    return Comparison(real, errors, absolute, ratio, growth, kmax, worst, ratio <= 1.0)

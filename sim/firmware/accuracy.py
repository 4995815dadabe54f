"""The emulated outputs against the host's CasADi evaluation at the same inputs.

Both are measured normwise per call and output, err = ||c - py||_inf / max(1, ||py||_inf)
(NaN where both are NaN, or the same infinity, counts as equal).

* double: err <= max(DOUBLE_RTOL, FLOAT_FACTOR * max(1, kappa) * 2^-53). IEEE double
  arithmetic is correctly rounded on both sides (the M4F does double in software, libgcc's
  soft-float, correctly rounded); only newlib's libm (exp, atan, tanh) may differ from the
  host's by an ulp or so per call, amplified by the condition of the computation. 1e-12
  covers kappa up to ~140; beyond that the same rounding bound as for float applies, with
  double's unit roundoff (measured: paper_tree_asymmetric_feasible agent 3 at t = 0.094 s of
  its closed loop, kappa = 1.3e4, differs by 3.0e-12 = 2.0 kappa 2^-53).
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

from codegen.signals import deferred

from .inputs import Inputs

DOUBLE_RTOL = 1e-12
FLOAT_FACTOR = 64.0
U32 = 2.0 ** -24
U64 = 2.0 ** -53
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
    K = len(inp)
    with deferred():  # see codegen.signals
        sx = f.sx_in()
        y = f.call(sx)
        everything = ca.vertcat(*sx)
        jac = ca.Function("sensitivity", sx, [ca.jacobian(v, everything) for v in y])
        sensitivities = [np.array(J, dtype=float) for J in jac.map(K)(*inp.casadi_args())]
        sizes = [f.nnz_out(o) for o in range(len(sensitivities))]
    rows = np.abs(np.hstack(inp.columns()))
    kappas = []
    for o, (J, m) in enumerate(zip(sensitivities, sizes, strict=True)):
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
    max_growth: float  # max error / (max(1, kappa) u), the measured growth constant
    max_kappa: float
    worst: str  # where the largest ratio occurs
    passed: bool


def compare(f: ca.Function, inp: Inputs, real: str, emulated: list[np.ndarray],
            host: list[np.ndarray]) -> Comparison:
    """Emulated vs host outputs at the same inputs, against the precision's bound."""
    kappas = condition(f, inp, host)
    unit = U32 if real == "float" else U64
    errors, absolute, ratio, growth, kmax, worst = {}, {}, 0.0, 0.0, 0.0, ""
    for o, name in enumerate(OUTPUTS):
        err = normwise(emulated[o], host[o])
        errors[name] = float(err.max(initial=0.0))
        with np.errstate(invalid="ignore"):
            same = (emulated[o] == host[o]) | (np.isnan(emulated[o]) & np.isnan(host[o]))
            absolute[name] = float(np.where(same, 0.0, np.abs(emulated[o] - host[o])).max(
                initial=0.0))
        scale = np.maximum(1.0, kappas[o])
        allowed = FLOAT_FACTOR * scale * unit
        if real == "double":
            allowed = np.maximum(DOUBLE_RTOL, allowed)
        growth = max(growth, float((err / (scale * unit)).max(initial=0.0)))
        kmax = max(kmax, float(kappas[o].max(initial=0.0)))
        r = err / allowed
        if len(r) and float(r.max()) > ratio:
            k = int(np.argmax(r))
            ratio, worst = float(r[k]), (f"{name}, row {k} ({inp.source[k]}, t = "
                                         f"{inp.t[k]:.6g}): error {err[k]:.3g}, allowed "
                                         f"{allowed[k]:.3g}")
    return Comparison(real, errors, absolute, ratio, growth, kmax, worst, ratio <= 1.0)

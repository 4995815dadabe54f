"""Unified performance functions and the error transformation (paper section III).

Every function here takes an ``ops`` namespace (:data:`NUMPY`, :data:`CASADI` or a
Taylor-series namespace from :mod:`codegen.derivatives`) so that one definition serves the
symbolic controller, its Taylor-mode derivatives and the numerical verification.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

NUMPY = SimpleNamespace(
    name="numpy", sqrt=np.sqrt, atan=np.arctan, tan=np.tan, exp=np.exp, tanh=np.tanh,
    fabs=np.abs, sign=np.sign,
)
CASADI = SimpleNamespace(
    name="casadi", sqrt=ca.sqrt, atan=ca.atan, tan=ca.tan, exp=ca.exp, tanh=ca.tanh,
    fabs=ca.fabs, sign=ca.sign,
)


@dataclass(frozen=True)
class PerformanceFunction:
    """A unified performance function P: (-iota, iota) -> R (Definition 1)."""

    name: str
    iota: float

    def P(self, ops: Any, y: Any) -> Any:
        """P(y)."""
        if self.name == "sqrt":
            return y / ops.sqrt(1 - y * y)
        return ops.tan(y)

    def P_inv(self, ops: Any, e: Any) -> Any:
        """eta = P^{-1}(e) (eq. zeta)."""
        if self.name == "sqrt":
            return e / ops.sqrt(1 + e * e)
        return ops.atan(e)

    def P_inv_robust(self, ops: Any, e: Any) -> Any:
        """P^{-1}(e) that stays exact in sign and saturates for huge or infinite e.

        e/sqrt(1+e^2) returns 0 at e = 1e300 (e^2 overflows); sign(e)/sqrt(1 + 1/e^2)
        returns 1 there and at +-inf, 0 at 0, NaN at NaN, and is a few ulp accurate (no
        cancellation). Used for the ``margin`` output only, never differentiated.
        """
        if self.name == "sqrt":
            return ops.sign(e) / ops.sqrt(1 + 1 / (e * e))
        return ops.atan(e)

    def xi(self, ops: Any, e: Any) -> Any:
        """xi = d eta / d e~ (eq. ds)."""
        if self.name == "sqrt":
            one_plus = 1 + e * e
            return 1 / (one_plus * ops.sqrt(one_plus))
        return 1 / (1 + e * e)


FUNCTIONS = {
    "sqrt": PerformanceFunction("sqrt", 1.0),
    "tan": PerformanceFunction("tan", math.pi / 2),
}


@dataclass(frozen=True)
class EdgePerformance:
    """The prescribed bound of one edge: P(-delta_lower beta(t)) < e~ < P(delta_upper beta(t))."""

    function: str
    delta_lower: float
    delta_upper: float
    beta0: float
    beta_inf: float
    decay: float

    @property
    def P(self) -> PerformanceFunction:
        return FUNCTIONS[self.function]

    def beta(self, ops: Any, t: Any) -> Any:
        """beta(t) = (beta0 - beta_inf) exp(-lambda t) + beta_inf."""
        return (self.beta0 - self.beta_inf) * ops.exp(-self.decay * t) + self.beta_inf

    def beta_dot(self, ops: Any, t: Any) -> Any:
        """d beta / dt."""
        return -self.decay * (self.beta0 - self.beta_inf) * ops.exp(-self.decay * t)

    @property
    def lower_is_global(self) -> bool:
        """delta_lower beta0 = iota: no lower bound at t = 0."""
        return math.isclose(self.delta_lower * self.beta0, self.P.iota, rel_tol=1e-12)

    @property
    def upper_is_global(self) -> bool:
        """delta_upper beta0 = iota: no upper bound at t = 0."""
        return math.isclose(self.delta_upper * self.beta0, self.P.iota, rel_tol=1e-12)

    @property
    def kind(self) -> str:
        """The paper's constraint cases (section III-A): global, one-sided or asymmetric."""
        if self.lower_is_global and self.upper_is_global:
            return "global"
        if self.upper_is_global:
            return "lower one-sided"
        if self.lower_is_global:
            return "upper one-sided"
        return "asymmetric"

    def bounds(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(lower(t), upper(t)) in position units; +-inf where a bound is global at t = 0."""
        t = np.asarray(t, dtype=float)
        beta = self.beta(NUMPY, t)
        iota = self.P.iota
        with np.errstate(divide="ignore", invalid="ignore"):
            lower = np.where(self.delta_lower * beta >= iota, -np.inf,
                             self.P.P(NUMPY, -np.minimum(self.delta_lower * beta, iota)))
            upper = np.where(self.delta_upper * beta >= iota, np.inf,
                             self.P.P(NUMPY, np.minimum(self.delta_upper * beta, iota)))
        return lower, upper

    def transform(self, ops: Any, e: Any, t: Any) -> SimpleNamespace:
        """eta, zeta, s (eqs. s, zeta) and mu, xi, J, W (eq. ds) of edge error e at time t."""
        beta = self.beta(ops, t)
        dl, du = self.delta_lower, self.delta_upper
        eta = self.P.P_inv(ops, e)
        zeta = eta / beta
        lo, hi = dl + zeta, du - zeta
        s = zeta / (lo * hi)  # eq. (s)
        mu = (dl * du + zeta * zeta) / (lo * lo * hi * hi)
        xi = self.P.xi(ops, e)
        J = mu / beta
        return SimpleNamespace(beta=beta, eta=eta, zeta=zeta, s=s, mu=mu, xi=xi, J=J, W=J * xi)

    def zeta_robust(self, ops: Any, e: Any, t: Any) -> Any:
        """zeta for the margin output: saturating P^{-1}, NaN in, NaN out."""
        return self.P.P_inv_robust(ops, e) / self.beta(ops, t)

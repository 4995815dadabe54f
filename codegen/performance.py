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


def casadi_reciprocal(x: Any) -> Any:
    """1/x as a value that products keep: CasADi rewrites a * (1/x) into a / x, which would
    turn one shared division into one per use; 0.5 * (2/x) is the same number (power-of-two
    scalings are exact) and stays a multiplication."""
    return 0.5 * (2 / x)


NUMPY = SimpleNamespace(
    name="numpy", sqrt=np.sqrt, atan=np.arctan, tan=np.tan, exp=np.exp, tanh=np.tanh,
    fabs=np.abs, sign=np.sign, recip=lambda x: 1 / x,
)
CASADI = SimpleNamespace(
    name="casadi", sqrt=ca.sqrt, atan=ca.atan, tan=ca.tan, exp=ca.exp, tanh=ca.tanh,
    fabs=ca.fabs, sign=ca.sign, recip=casadi_reciprocal,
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
        return self.inverse_and_slope(ops, e)[0]

    def inverse_and_slope(self, ops: Any, e: Any) -> tuple[Any, Any]:
        """(eta, xi) from one reciprocal: sqrt: r^2 = 1/(1+e^2), eta = e r, xi = r^3;
        tan: eta = atan(e), xi = 1/(1+e^2)."""
        eta, r2 = self._inverse_parts(ops, e)
        return eta, (r2 * ops.sqrt(r2) if self.name == "sqrt" else r2)

    def inverse_times_slope(self, ops: Any, e: Any) -> tuple[Any, Any]:
        """(eta, eta xi) with the fewest series products: sqrt: eta xi = e r^4 = e (r^2)^2."""
        eta, r2 = self._inverse_parts(ops, e)
        return eta, (e * (r2 * r2) if self.name == "sqrt" else eta * r2)

    def _inverse_parts(self, ops: Any, e: Any) -> tuple[Any, Any]:
        """(eta, 1/(1+e^2)), written identically for every caller so that CSE shares them."""
        r2 = ops.recip(1 + e * e)
        return (e * ops.sqrt(r2) if self.name == "sqrt" else ops.atan(e)), r2

    def P_inv_saturating(self, eta: Any, e: Any) -> Any:
        """eta of :meth:`inverse_and_slope`, corrected where it breaks down (CasADi only).

        Beyond |e| ~ 1e154 (1e19 in float) e^2 overflows and e/sqrt(1+e^2) gives 0 (NaN at
        +-inf); for |e| > 1e18 the exact value is sign(e) to double precision, and 1e18 is
        inside the float range too. NaN stays NaN. For the ``margin`` output, which must stay
        <= 0 outside the bounds whatever the input; never differentiated.
        """
        if self.name == "sqrt":
            return ca.if_else(ca.fabs(e) < 1e18, eta, ca.sign(e))
        return eta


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
    #: SPEC 1a: beta(t) as a formula of t (then beta0 = beta(0), beta_inf = its minimum over
    #: the scenario's duration, for reports, and decay = 0 is unused); None: the paper's
    beta_expr: str | None = None

    @property
    def P(self) -> PerformanceFunction:
        return FUNCTIONS[self.function]

    def beta(self, ops: Any, t: Any) -> Any:
        """beta(t) = (beta0 - beta_inf) exp(-lambda t) + beta_inf, or the formula."""
        if self.beta_expr is not None:
            return self._formula(ops, t, 0)
        return (self.beta0 - self.beta_inf) * ops.exp(-self.decay * t) + self.beta_inf

    def beta_dot(self, ops: Any, t: Any) -> Any:
        """d beta / dt."""
        if self.beta_expr is not None:
            return self._formula(ops, t, 1)
        return -self.decay * (self.beta0 - self.beta_inf) * ops.exp(-self.decay * t)

    def _formula(self, ops: Any, t: Any, order: int) -> Any:
        """beta^(order)(t) of the formula in the type of ``ops`` (numpy: the shape of t)."""
        from .reference import signal  # reference imports the expression language only
        sig = signal((self.beta_expr,))
        if ops.name == "numpy":
            return sig.values(np.asarray(t, dtype=float).reshape(-1), order).reshape(np.shape(t))
        if order == 0:
            value = sig.at(ops, t)
            return value if ops.name == "taylor" else value[0]
        return ca.substitute(sig.derivatives(order)[order], sig.t, t)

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
        """The paper's constraint cases (section III-A): global, one-sided, or two-sided
        ("asymmetric" when delta_lower != delta_upper, "symmetric" when they are equal)."""
        if self.lower_is_global and self.upper_is_global:
            return "global"
        if self.upper_is_global:
            return "lower one-sided"
        if self.lower_is_global:
            return "upper one-sided"
        return "symmetric" if self.delta_lower == self.delta_upper else "asymmetric"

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

    def weighted_s(self, ops: Any, e: Any, t: Any) -> Any:
        """W s of eq. (alpha1) in the form cheapest on Taylor series (one series division):
        W s = eta xi / beta^2 (dl du + zeta^2) / q^3 with q = (dl + zeta)(du - zeta)
        = dl du + (du - dl) zeta - zeta^2, since s = zeta / q, mu = (dl du + zeta^2) / q^2,
        J = mu / beta and zeta = eta / beta."""
        dl, du = self.delta_lower, self.delta_upper
        inv_beta = ops.recip(self.beta(ops, t))
        eta, eta_xi = self.P.inverse_times_slope(ops, e)
        zeta = eta * inv_beta
        zeta2 = zeta * zeta
        q = dl * du + (du - dl) * zeta - zeta2
        q2 = q * q
        return (eta_xi * (inv_beta * inv_beta)) * (dl * du + zeta2) / (q2 * q)

    def transform(self, ops: Any, e: Any, t: Any) -> SimpleNamespace:
        """eta, zeta, s (eqs. s, zeta) and mu, xi, J, W (eq. ds) of edge error e at time t.

        Written with one reciprocal of beta and one of (delta_lower + zeta)(delta_upper - zeta)
        so that the generated code divides twice per edge and axis (plus once per beta).
        """
        beta = self.beta(ops, t)
        inv_beta = ops.recip(beta)
        dl, du = self.delta_lower, self.delta_upper
        eta, xi = self.P.inverse_and_slope(ops, e)
        zeta = eta * inv_beta
        inv_q = ops.recip((dl + zeta) * (du - zeta))
        s = zeta * inv_q  # eq. (s)
        mu = (dl * du + zeta * zeta) * (inv_q * inv_q)
        J = mu * inv_beta
        return SimpleNamespace(beta=beta, inv_beta=inv_beta, eta=eta, zeta=zeta, s=s, mu=mu,
                               xi=xi, J=J, W=J * xi)

    def T(self, ops: Any, e: Any, t: Any) -> Any:
        """The error transformation e -> s (eqs. zeta, s) as one map, the T of the
        low-complexity consensus baseline (:mod:`codegen.consensus`): increasing in e, 0 at
        e = 0, +-inf at the bounds P(-delta_lower beta(t)) and P(delta_upper beta(t))."""
        return self.transform(ops, e, t).s

    def global_funnel(self) -> EdgePerformance:
        """The same function, beta_inf and decay with delta_lower = delta_upper = 1 and
        beta0 = iota: at t = 0 the bound is the whole real line, so it contains every finite
        value (the paper's global case, section III-A)."""
        return EdgePerformance(self.function, 1.0, 1.0, self.P.iota, self.beta_inf, self.decay)

    def fields(self) -> dict[str, Any]:
        """The bound as the scenario file writes it: function, deltas and beta0/beta_inf/decay
        or the formula beta."""
        out = {"function": self.function, "delta_lower": self.delta_lower,
               "delta_upper": self.delta_upper}
        if self.beta_expr is not None:
            return out | {"beta": self.beta_expr}
        return out | {"beta0": self.beta0, "beta_inf": self.beta_inf, "decay": self.decay}

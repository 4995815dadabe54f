"""Registry of known regressors phi_i: x_{i,n}' = u_i + phi_i(xbar_i)^T theta_i (SPEC section 1).

A regressor maps one agent's state (an n x d matrix of rows x_{i,1}..x_{i,n}) to the
nu x d matrix phi_i, so that phi_i^T theta_i is the d-vector of uncertain accelerations.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca


@dataclass(frozen=True)
class Regressor:
    """One registry entry: its parameter keys (with defaults) and phi.

    ``smooth`` is the same function written so that CasADi's automatic derivative is its true
    derivative everywhere (the linearization of :mod:`sim.steady` needs it); None when
    ``phi`` already is (no sign/abs in it)."""

    name: str
    parameters: Mapping[str, float]
    nu: Callable[[int], int]
    phi: Callable[[ca.SX, Mapping[str, float]], ca.SX]
    smooth: Callable[[ca.SX, Mapping[str, float]], ca.SX] | None = None


def _phi_none(state: ca.SX, params: Mapping[str, float]) -> ca.SX:
    return ca.SX(0, state.size2())


def _one_minus_tanh(x: ca.SX) -> ca.SX:
    """1 - tanh(x) for x >= 0, without cancellation."""
    q = ca.exp(-2 * x)
    return 2 * q / (1 + q)


def _phi_friction(state: ca.SX, params: Mapping[str, float]) -> ca.SX:
    """phi_i = -diag(tanh(k1 v) - tanh(k2 v)), v = x_{i,2}: the paper's robot friction (eq. vi).

    Evaluated as sign(v) ((1 - tanh k1|v|) - (1 - tanh k2|v|)): the literal difference of two
    tanh values near 1 cancels (all digits lost beyond |v| ~ 1.8 with k1 = 10).
    """
    v = state[1, :].T
    a = ca.fabs(v)
    return ca.diag(ca.sign(v) * (_one_minus_tanh(params["k1"] * a)
                                 - _one_minus_tanh(params["k2"] * a)))


def _phi_friction_smooth(state: ca.SX, params: Mapping[str, float]) -> ca.SX:
    """-diag(tanh(k1 v) - tanh(k2 v)) as printed: the same values (to rounding, near the
    operating point v = 0), and the true slope k2 - k1 at v = 0, where the automatic
    derivative of the sign/abs form of :func:`_phi_friction` is 0."""
    v = state[1, :].T
    return ca.diag(-(ca.tanh(params["k1"] * v) - ca.tanh(params["k2"] * v)))


REGRESSORS: dict[str, Regressor] = {
    "none": Regressor("none", {}, lambda d: 0, _phi_none),
    "friction": Regressor("friction", {"k1": 10.0, "k2": 100.0}, lambda d: d, _phi_friction,
                          _phi_friction_smooth),
}


def phi(name: str, state: Any, params: Mapping[str, float], smooth: bool = False) -> ca.SX:
    """phi_i (nu x d) of the regressor ``name`` at one agent's state (n x d SX); ``smooth``:
    the formulation whose automatic derivative is exact everywhere (for linearizations, never
    for the exported C)."""
    entry = REGRESSORS[name]
    return (entry.smooth if smooth and entry.smooth is not None else entry.phi)(state, params)

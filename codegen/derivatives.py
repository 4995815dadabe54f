"""Exact time derivatives along the integrator chains: the alpha-dot machinery.

One interface, :func:`time_jet`: given f(ops, t, positions) -- a function of time and of
the positions x_{j,1} of the agents involved -- return [f, f', ..., f^(K)] where d/dt is
the total derivative along x_{j,q}' = x_{j,q+1} plus the explicit d/dt (through beta).

Two methods:

* ``forward``: nested forward directional derivatives (``casadi.jtimes``) of the built
  expression; cost grows exponentially with K.
* ``taylor``: f evaluated once on truncated univariate Taylor series, the positions'
  series being known from the chains (x_{j,1}^{(p)} = x_{j,1+p}); cost quadratic in K.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from types import SimpleNamespace
from typing import Any

import casadi as ca

from .performance import CASADI

METHODS = ("taylor", "forward")

JetFunction = Callable[[Any, Any, Sequence[Any]], Any]


class Series:
    """A truncated Taylor series sum_p c_p tau^p with CasADi coefficients (c_p = f^(p)/p!)."""

    __slots__ = ("c",)
    __array_priority__ = 1000  # win over numpy/casadi operands in mixed arithmetic

    def __init__(self, coefficients: Sequence[Any]) -> None:
        self.c = list(coefficients)

    @property
    def order(self) -> int:
        return len(self.c) - 1

    def _lift(self, other: Any) -> Series:
        if isinstance(other, Series):
            return other
        return Series([other] + [0.0] * self.order)

    def __add__(self, other: Any) -> Series:
        o = self._lift(other)
        return Series([a + b for a, b in zip(self.c, o.c, strict=True)])

    __radd__ = __add__

    def __neg__(self) -> Series:
        return Series([-a for a in self.c])

    def __sub__(self, other: Any) -> Series:
        return self + (-self._lift(other))

    def __rsub__(self, other: Any) -> Series:
        return self._lift(other) - self

    def __mul__(self, other: Any) -> Series:
        if not isinstance(other, Series):
            return Series([a * other for a in self.c])
        a, b = self.c, other.c
        return Series([_dot(a[: p + 1], b[p::-1]) for p in range(len(a))])

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> Series:
        if not isinstance(other, Series):
            return Series([a / other for a in self.c])
        a, b = self.c, other.c
        q: list[Any] = []
        for p in range(len(a)):
            q.append((a[p] - _dot(b[1: p + 1], q[::-1])) / b[0])
        return Series(q)

    def __rtruediv__(self, other: Any) -> Series:
        return self._lift(other) / self

    def derivatives(self) -> list[Any]:
        """[f, f', ..., f^(K)]."""
        return [math.factorial(p) * c for p, c in enumerate(self.c)]


def _dot(a: Sequence[Any], b: Sequence[Any]) -> Any:
    total: Any = 0.0
    for x, y in zip(a, b, strict=False):
        total = total + x * y
    return total


def _sqrt(s: Series) -> Series:
    r = [ca.sqrt(s.c[0])]
    for p in range(1, len(s.c)):
        r.append((s.c[p] - _dot(r[1:p], r[p - 1: 0: -1])) / (2 * r[0]))
    return Series(r)


def _exp(s: Series) -> Series:
    e = [ca.exp(s.c[0])]
    for p in range(1, len(s.c)):
        e.append(_dot([i * s.c[i] for i in range(1, p + 1)], e[p - 1:: -1]) / p)
    return Series(e)


def _atan(s: Series) -> Series:
    h = 1 / (1 + s * s)  # d atan(a)/da along the series
    f = [ca.atan(s.c[0])]
    for p in range(1, len(s.c)):
        f.append(_dot([i * s.c[i] for i in range(1, p + 1)], h.c[p - 1:: -1]) / p)
    return Series(f)


SERIES = SimpleNamespace(name="taylor", sqrt=_sqrt, exp=_exp, atan=_atan)


def _chain_variables(chains: Sequence[Sequence[ca.SX]]) -> tuple[ca.SX, ca.SX]:
    """(x_{j,q} for q < n, their time derivatives x_{j,q+1}) stacked."""
    xs = [c[q] for c in chains for q in range(len(c) - 1)]
    vs = [c[q + 1] for c in chains for q in range(len(c) - 1)]
    return ca.vertcat(*xs), ca.vertcat(*vs)


def _forward(f: JetFunction, t: ca.SX, chains: Sequence[Sequence[ca.SX]], order: int
             ) -> list[ca.SX]:
    x, v = _chain_variables(chains)
    arg, direction = ca.vertcat(t, x), ca.vertcat(1, v)
    jet = [f(CASADI, t, [c[0] for c in chains])]
    for _ in range(order):
        jet.append(ca.jtimes(jet[-1], arg, direction))
    return jet


def _taylor(f: JetFunction, t: ca.SX, chains: Sequence[Sequence[ca.SX]], order: int
            ) -> list[ca.SX]:
    zero = ca.SX.zeros(chains[0][0].shape)
    tau = Series([t, 1.0] + [0.0] * (order - 1))
    positions = [Series([c[p] / math.factorial(p) if p < len(c) else zero
                         for p in range(order + 1)]) for c in chains]
    return f(SERIES, tau, positions).derivatives()


def time_jet(method: str, f: JetFunction, t: ca.SX, chains: Sequence[Sequence[ca.SX]],
             order: int) -> list[ca.SX]:
    """[f, df/dt, ..., d^order f/dt^order] along the integrator chains.

    ``chains[j][q]`` is x_{j,q+1} of the j-th agent involved (a d-vector); ``order`` must not
    exceed ``len(chains[j]) - 1`` (the chains give no higher derivative of the positions).
    """
    if any(order > len(c) - 1 for c in chains):
        raise ValueError("order exceeds what the integrator chains determine")
    if method == "forward":
        return _forward(f, t, chains, order)
    if method == "taylor":
        return _taylor(f, t, chains, order)
    raise ValueError(f"unknown alpha-dot method {method!r}; known: {', '.join(METHODS)}")

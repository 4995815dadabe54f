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

from .performance import CASADI, casadi_reciprocal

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

    def __radd__(self, other: Any) -> Series:
        # other + self, operands in that order: the value-level expressions then match the
        # plain CasADi ones exactly and CSE shares them
        return self._lift(other) + self

    def __neg__(self) -> Series:
        return Series([-a for a in self.c])

    def __sub__(self, other: Any) -> Series:
        o = self._lift(other)
        return Series([a - b for a, b in zip(self.c, o.c, strict=True)])

    def __rsub__(self, other: Any) -> Series:
        return self._lift(other) - self

    def __mul__(self, other: Any) -> Series:
        if not isinstance(other, Series):
            return Series([a * other for a in self.c])
        if other is self:
            return Series(_square(self.c))
        a, b = self.c, other.c
        return Series([_dot(a[: p + 1], b[p::-1]) for p in range(len(a))])

    def __rmul__(self, other: Any) -> Series:
        return Series([other * a for a in self.c])  # scalar * series, in that order

    def __truediv__(self, other: Any) -> Series:
        if not isinstance(other, Series):
            return Series([a / other for a in self.c])
        a, b = self.c, other.c
        inv = casadi_reciprocal(b[0])  # one division; every coefficient multiplies by it
        q: list[Any] = []
        for p in range(len(a)):
            q.append((a[p] - _dot(b[1: p + 1], q[::-1])) * inv)
        return Series(q)

    def __rtruediv__(self, other: Any) -> Series:
        return self._lift(other) / self

    def derivatives(self) -> list[Any]:
        """[f, f', ..., f^(K)]."""
        return [math.factorial(p) * c for p, c in enumerate(self.c)]


def _is_zero(c: Any) -> bool:
    return (c == 0.0) if isinstance(c, float) else bool(c.is_zero())


def _dot(a: Sequence[Any], b: Sequence[Any]) -> Any:
    """sum a_i b_i, added pairwise (short dependency chains in the generated C)."""
    terms = [x * y for x, y in zip(a, b, strict=False)]
    if not terms:
        return 0.0
    while len(terms) > 1:
        terms = [terms[i] + terms[i + 1] if i + 1 < len(terms) else terms[i]
                 for i in range(0, len(terms), 2)]
    return terms[0]


def _symmetric(a: Sequence[Any], p: int, start: int) -> Any:
    """sum over i + j = p, start <= i, j of a_i a_j, each product formed once."""
    pairs = _dot(a[start:(p + 1) // 2], a[p - start:p // 2:-1])
    total = 2 * pairs if (p + 1) // 2 > start else 0.0
    if p % 2 == 0 and p // 2 >= start:
        total = total + a[p // 2] * a[p // 2]
    return total


def _square(a: Sequence[Any]) -> list[Any]:
    """Coefficients of a(tau)^2: about half the products of a general Cauchy product."""
    return [_symmetric(a, p, 0) for p in range(len(a))]


def _sqrt(s: Series) -> Series:
    r = [ca.sqrt(s.c[0])]
    half_inv = 0.5 * casadi_reciprocal(r[0])  # shares 1/r_0 with a following reciprocal
    for p in range(1, len(s.c)):
        r.append((s.c[p] - _symmetric(r, p, 1)) * half_inv)
    return Series(r)


def _exp(s: Series) -> Series:
    e = [ca.exp(s.c[0])]
    if all(_is_zero(c) for c in s.c[2:]):
        # exp(a_0 + a_1 tau) (beta's exponent): e_p = e_{p-1} a_1 / p exactly
        for p in range(1, len(s.c)):
            e.append(e[-1] * (s.c[1] * (1.0 / p)))
        return Series(e)
    for p in range(1, len(s.c)):
        e.append(_dot([i * s.c[i] for i in range(1, p + 1)], e[p - 1:: -1]) * (1.0 / p))
    return Series(e)


def _atan(s: Series) -> Series:
    h = _recip(1 + s * s)  # d atan(a)/da along the series
    f = [ca.atan(s.c[0])]
    for p in range(1, len(s.c)):
        f.append(_dot([i * s.c[i] for i in range(1, p + 1)], h.c[p - 1:: -1]) * (1.0 / p))
    return Series(f)


def _recip(s: Series) -> Series:
    return 1.0 / s


SERIES = SimpleNamespace(name="taylor", sqrt=_sqrt, exp=_exp, atan=_atan, recip=_recip)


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
    positions = [Series([c[p] * (1.0 / math.factorial(p)) if p < len(c) else zero
                         for p in range(order + 1)]) for c in chains]
    return f(SERIES, tau, positions).derivatives()


def jet_kernel(name: str, f: Callable[[Any, Any, Any, ca.SX], Any], order: int, width: int,
               n_parameters: int) -> ca.Function:
    """The Taylor jet of an elementwise function of time and of a signal of ``width``
    components, as one small Function.

    ``f(ops, t, signal, p)`` is evaluated once on series; the Function maps (t, the signal's
    normalised Taylor coefficients as an (order+1) x width matrix, parameters p) to the
    (order+1) x width matrix of [f, f', ..., f^(order)]. Mapped over edges, the generated code
    holds this kernel once instead of once per edge.
    """
    t = ca.SX.sym("t")
    coefficients = ca.SX.sym("c", order + 1, width)
    p = ca.SX.sym("p", n_parameters)
    tau = Series([t, 1.0] + [0.0] * (order - 1))
    signal = Series([coefficients[i, :].T for i in range(order + 1)])
    jet = f(SERIES, tau, signal, p).derivatives()
    return ca.Function(name, [t, coefficients, p], [ca.cse(ca.horzcat(*jet).T)],
                       ["t", "coefficients", "parameters"], ["jet"])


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

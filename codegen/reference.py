"""Signals of time a scenario writes as formulas: time-varying offsets e^d_k(t), the virtual
leader's trajectory p_0(t) and custom funnels beta_k(t) (SPEC section 1a,
docs/moving-formations.md).

A :class:`TimeSignal` is a vector of formulas of ``t`` in edgeform's expression language
(:mod:`codegen.expressions`), parsed once into CasADi. Its time derivatives are exact: the
CasADi expression is differentiated symbolically (``ca.jacobian`` with respect to t, repeated),
so on the Taylor series of the alpha-dot machinery the signal enters as its known jet
sum_p r^(p)(t) tau^p / p!, and under the ``forward`` method the expression is built in t and
differentiated with the rest. One call, :meth:`TimeSignal.at`, serves every ``ops`` namespace
(numpy, CasADi, Taylor series).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from . import expressions

#: the variable a formula of time may use
TIME = "t"


def is_constant_text(text: str | float) -> bool:
    """A number, or a formula without t (evaluated once, as a number)."""
    return not isinstance(text, str) or TIME not in expressions.names(text)


def number_text(value: float) -> str:
    """A number as a formula that parses back to exactly this double."""
    return repr(float(value))


class TimeSignal:
    """d formulas of t; ``expr`` the CasADi column (d x 1) of the symbol ``t``."""

    def __init__(self, texts: tuple[str, ...], t: ca.SX | None = None,
                 expr: ca.SX | None = None) -> None:
        self.texts = texts
        self.t = ca.SX.sym(TIME) if t is None else t
        if expr is None:
            values = [expressions.parse(text, {TIME: self.t}) for text in texts]
            expr = ca.vertcat(*[ca.SX(v) for v in values])
        self.expr = expr
        self.size = int(expr.numel())
        self._jets: dict[int, ca.Function] = {}

    @classmethod
    def from_expr(cls, t: ca.SX, expr: ca.SX) -> TimeSignal:
        """A signal built from a CasADi expression of the symbol t (no formula text)."""
        return cls((), t, ca.vertcat(expr))

    @property
    def constant(self) -> bool:
        return not ca.depends_on(self.expr, self.t)

    def derivatives(self, order: int) -> list[ca.SX]:
        """[r, r', ..., r^(order)] as expressions of ``self.t``."""
        out = [self.expr]
        for _ in range(order):
            out.append(ca.jacobian(out[-1], self.t))
        return out

    def jet_function(self, order: int) -> ca.Function:
        """t -> (order+1) x d matrix of [r; r'; ...; r^(order)]."""
        if order not in self._jets:
            rows = [ca.reshape(v, 1, self.size) for v in self.derivatives(order)]
            self._jets[order] = ca.Function(f"signal_jet_{order}", [self.t],
                                            [ca.vertcat(*rows)])
        return self._jets[order]

    def at(self, ops: Any, time: Any, derivative: int = 0) -> Any:
        """r^(derivative)(time) in the type of ``ops``: a numpy array (len(time) x d, or d
        for a scalar time), a CasADi column, or a Taylor series (time = t + tau, its known
        jet)."""
        name = getattr(ops, "name", "")
        if name == "numpy":
            return self.values(time, derivative)
        if name == "taylor":
            from .derivatives import Series  # the series type lives with the jet machinery
            order = time.order
            if not all(isinstance(c, float) for c in time.c[1:]) or time.c[1:2] not in ([1.0], []) \
                    or any(c != 0.0 for c in time.c[2:]):
                raise ValueError("a signal of time takes the series of t itself (t + tau)")
            jet = self.jet_function(order + derivative)(time.c[0])
            return Series([jet[p + derivative, :].T * (1.0 / math.factorial(p))
                           for p in range(order + 1)])
        return ca.substitute(self.derivatives(derivative)[derivative], self.t, time)

    def values(self, times: Any, order: int = 0) -> np.ndarray:
        """r^(order) at numeric times: (len(times), d), or (d,) for a scalar time."""
        scalar = np.ndim(times) == 0
        ts = np.atleast_1d(np.asarray(times, dtype=float))
        f = ca.Function("signal", [self.t], [self.derivatives(order)[-1]])
        out = np.asarray(f.map(len(ts))(ca.DM(ts).T)).T.reshape(len(ts), self.size)
        return out[0] if scalar else out


@lru_cache(maxsize=4096)
def signal(texts: tuple[str, ...]) -> TimeSignal:
    """The TimeSignal of these formulas (parsed once per process)."""
    return TimeSignal(texts)

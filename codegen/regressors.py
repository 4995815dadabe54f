"""Registry of known regressors phi_i: x_{i,n}' = u_i + phi_i(xbar_i)^T theta_i (SPEC section 1).

A regressor maps one agent's state (an n x d matrix of rows x_{i,1}..x_{i,n}) to the
nu x d matrix phi_i, so that phi_i^T theta_i is the d-vector of uncertain accelerations.

Two kinds of entries: ``none`` and ``friction`` are written in Python (the paper's); every
other one is a list of *terms* in edgeform's expression language (:mod:`codegen.expressions`),
each applied per axis: term j on axis a is row (j-1) d + a of phi_i, so theta_i is
[term 1 axes 1..d, term 2 axes 1..d, ...]. ``expr`` takes its terms from the scenario
(``[model] phi``); ``drag``, ``bias`` and ``gravity`` are presets of the language, and
:func:`register` adds a user's own (docs/adaptation.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca

from . import expressions


@dataclass(frozen=True)
class Regressor:
    """One registry entry: its parameter keys (with defaults) and phi.

    ``smooth`` is the same function written so that CasADi's automatic derivative is its true
    derivative everywhere (the linearization of :mod:`sim.steady` needs it); None when
    ``phi`` already is (no sign/abs in it). ``terms`` (expression regressors): the formulas
    phi is built from, per axis; ``phi`` and ``nu`` then follow from them
    (:meth:`from_terms`)."""

    name: str
    parameters: Mapping[str, float]
    nu: Callable[[int], int]
    phi: Callable[[ca.SX, Mapping[str, float]], ca.SX]
    smooth: Callable[[ca.SX, Mapping[str, float]], ca.SX] | None = None
    terms: tuple[str, ...] = field(default=())

    @staticmethod
    def from_terms(name: str, terms: Sequence[str], parameters: Mapping[str, float]
                   | None = None) -> Regressor:
        """An expression regressor: one formula per unknown term (over x1..xn, p, v, a and
        the named ``parameters``), checked here (ExpressionError names the position)."""
        terms = tuple(terms)
        params = dict(parameters or {})
        check_terms(terms, params, order=3)
        return Regressor(name, params, lambda d: len(terms) * d,
                         lambda state, p: expression_phi(terms, state, p), terms=terms)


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


#: the aliases of x1, x2, x3 in expressions (position, velocity, acceleration)
ALIASES = {"p": 1, "v": 2, "a": 3}


def state_variables(order: int) -> tuple[str, ...]:
    """The state names an expression of an order-n agent may use: x1..xn and the aliases
    that exist at that order."""
    return (*(f"x{q}" for q in range(1, order + 1)),
            *(k for k, q in ALIASES.items() if q <= order))


def _variables(state: Any, params: Mapping[str, float]) -> dict[str, Any]:
    """name -> the d-vector (one agent, all axes) or the parameter's value."""
    rows = {f"x{q + 1}": state[q, :].T for q in range(state.size1())}
    rows |= {k: rows[f"x{q}"] for k, q in ALIASES.items() if f"x{q}" in rows}
    return rows | {k: float(v) for k, v in params.items()}


def expression_phi(terms: Sequence[str], state: Any, params: Mapping[str, float]) -> Any:
    """phi_i (len(terms) d x d) of expression terms: rows (j-1) d + a hold term j on axis a
    (diagonal blocks, one per term)."""
    d = state.size2()
    zero = type(state).zeros(d)
    blocks = []
    for term in terms:
        value = expressions.parse(term, _variables(state, params))
        column = zero + value  # a constant term is the same on every axis
        blocks.append(ca.diag(column))
    return ca.vertcat(*blocks) if blocks else type(state)(0, d)


def check_terms(terms: Sequence[str], params: Mapping[str, float], order: int) -> None:
    """Raise ExpressionError (with .term, 0-based) for a term outside the grammar or using a
    name that is neither a state variable of this order nor a parameter; ValueError for a
    parameter named like a state variable or a function."""
    reserved = set(state_variables(max(order, 3))) | {f"x{q}" for q in range(1, 100)}
    for name in params:
        if not name.isidentifier() or name in reserved or name in expressions.ALL_FUNCTIONS:
            exc = ValueError(f"a parameter needs a name other than the state variables "
                             f"({', '.join(state_variables(order))}, x<q>) and the "
                             f"functions ({', '.join(expressions.ALL_FUNCTIONS)})")
            exc.parameter = name  # type: ignore[attr-defined]
            raise exc
    state = ca.SX.sym("x", order, 1)
    for j, term in enumerate(terms):
        try:
            expressions.parse(term, _variables(state, params))
        except expressions.ExpressionError as exc:
            exc.term = j  # type: ignore[attr-defined]
            raise


REGRESSORS: dict[str, Regressor] = {
    "none": Regressor("none", {}, lambda d: 0, _phi_none),
    "friction": Regressor("friction", {"k1": 10.0, "k2": 100.0}, lambda d: d, _phi_friction,
                          _phi_friction_smooth),
    # presets of the expression language (docs/adaptation.md: what theta means in each)
    "drag": Regressor.from_terms("drag", ["-v"]),  # linear drag: theta = drag / mass
    "bias": Regressor.from_terms("bias", ["1"]),  # a constant acceleration per axis
    # the weight of an unknown mass: x_n' = u - g theta, theta = m / m_ref on the vertical axis
    "gravity": Regressor.from_terms("gravity", ["-g"], {"g": 9.81}),
}

#: the scenario-defined regressor: terms from ``[model] phi``, parameters any other number
EXPR = "expr"


def register(regressor: Regressor) -> None:
    """Add a regressor under a new name (the Python route for library users; a scenario then
    names it in ``[model] regressor``). Existing names are never replaced."""
    if regressor.name in REGRESSORS or regressor.name == EXPR:
        raise ValueError(f"a regressor named {regressor.name!r} exists already")
    if not regressor.name.isidentifier():
        raise ValueError(f"a regressor's name must be an identifier, got {regressor.name!r}")
    REGRESSORS[regressor.name] = regressor


def known() -> tuple[str, ...]:
    """Every name ``[model] regressor`` accepts."""
    return (*REGRESSORS, EXPR)


def nu(name: str, dim: int, terms: Sequence[str] = ()) -> int:
    """The number of unknown parameters per agent."""
    if name == EXPR:
        return len(terms) * dim
    return REGRESSORS[name].nu(dim)


def phi(name: str, state: Any, params: Mapping[str, float], terms: Sequence[str] = (),
        smooth: bool = False) -> ca.SX:
    """phi_i (nu x d) of the regressor ``name`` at one agent's state (n x d SX); ``terms``:
    the scenario's formulas of an ``expr`` regressor; ``smooth``: the formulation whose
    automatic derivative is exact everywhere (for linearizations, never for the exported C)."""
    if name == EXPR:
        return expression_phi(terms, state, params)
    entry = REGRESSORS[name]
    return (entry.smooth if smooth and entry.smooth is not None else entry.phi)(state, params)

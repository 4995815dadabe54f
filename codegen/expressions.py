"""edgeform's expression language: one small, safe grammar parsed into CasADi.

Scenario files write a few formulas as text (a user's regressor terms today; offsets, a
leader's trajectory and funnels of t later). This module is the only place that reads such
text. It has its own tokenizer and a recursive-descent parser that builds CasADi expressions
directly from a fixed table of operators and functions: nothing the user writes is ever
handed to ``eval``, ``ast``, sympy or any other parser that could reach Python. Grammar
(docs/expressions.md)::

    expression := term (("+" | "-") term)*
    term       := unary (("*" | "/") unary)*
    unary      := ("-" | "+") unary | power
    power      := atom ("^" unary)?          # right-associative; -x^2 = -(x^2)
    atom       := number | name | name "(" expression ")" | "(" expression ")"
                | "smoothstep" "(" expression "," expression ")"   # the order: an integer
    number     := digits ["." digits] [("e" | "E") ["+" | "-"] digits]  |  "." digits ...
    name       := [A-Za-z_][A-Za-z0-9_]*     # a variable or parameter the caller allows

Functions (one argument each): tanh exp log sqrt abs sign sin cos atan; and
``smoothstep(x, k)``, the polynomial step of order k (C^k, see :func:`smoothstep`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca

#: the functions of the language (name -> CasADi operation); nothing else can be called
FUNCTIONS: dict[str, Callable[[Any], Any]] = {
    "tanh": ca.tanh, "exp": ca.exp, "log": ca.log, "sqrt": ca.sqrt, "abs": ca.fabs,
    "sign": ca.sign, "sin": ca.sin, "cos": ca.cos, "atan": ca.atan,
}

#: functions of two arguments (name -> CasADi operation of (x, k)); k must be a number
BINARY_FUNCTIONS: dict[str, Callable[[Any, int], Any]] = {}
#: smoothstep's order k: 1..MAX_SMOOTHSTEP. Its derivatives of order p carry the coefficients
#: (2k+1)!/(2k+1-p)! binom(2k, k) at most; for k = 16 and p <= 16 that is ~1e28, inside float's
#: 3.4e38 with room for the chain rule's factors (1/window^p of a manoeuvre)
MAX_SMOOTHSTEP = 16


def smoothstep(x: Any, k: int) -> Any:
    """S_k(x): 0 for x <= 0, 1 for x >= 1, between them the polynomial of degree 2k + 1
    S_k(u) = u^(k+1) sum_{j=0..k} binom(k+j, j) (1-u)^j, whose derivatives of orders 1..k vanish
    at u = 0 and u = 1: the step is C^k (its k-th derivative is continuous, the (k+1)-th jumps).

    Built from fmin/fmax, + and * only (the powers as products, no pow): every derivative
    CasADi takes is a polynomial of the clamped u times derivatives of the clamp, finite at
    every x in double and float, so no 0 * inf can reach the C. Outside [0, 1] the clamp's
    derivative is exactly 0, so the step and its derivatives are exactly 0 or 1 and 0 there."""
    u = ca.fmin(ca.fmax(x, 0.0), 1.0)
    w = 1.0 - u
    poly = float(math.comb(2 * k, k))
    for j in range(k - 1, -1, -1):  # Horner in w: c_k w^k + ... + c_0
        poly = poly * w + float(math.comb(k + j, j))
    power = u
    for _ in range(k):
        power = power * u
    return power * poly


BINARY_FUNCTIONS["smoothstep"] = smoothstep
#: every function name of the language, for messages and reserved names
ALL_FUNCTIONS = (*FUNCTIONS, *BINARY_FUNCTIONS)

# Limits on what a scenario may write (the parser refuses larger inputs with a message).
MAX_LENGTH = 2000  # characters: a formula is a line of a scenario file, not a program
MAX_DEPTH = 64  # nesting of parentheses, calls, signs and powers: keeps recursion shallow
MAX_TOKENS = 1000  # operators and operands of one expression

_OPERATORS = "+-*/^(),"
_BINARY: dict[str, Callable[[Any, Any], Any]] = {
    "+": lambda a, b: a + b, "-": lambda a, b: a - b, "*": lambda a, b: a * b,
    "/": lambda a, b: a / b, "^": lambda a, b: a ** b,
}


class ExpressionError(ValueError):
    """A formula outside the grammar: ``position`` is the 1-based character it concerns."""

    def __init__(self, text: str, position: int, message: str) -> None:
        self.text = text
        self.position = position
        self.reason = message
        super().__init__(f"at character {position}: {message}")


@dataclass(frozen=True)
class _Token:
    kind: str  # "number", "name", "op", "end"
    text: str
    position: int  # 1-based


def _tokens(text: str) -> list[_Token]:
    """Split ``text`` into numbers, names and operators; anything else is an error."""
    out: list[_Token] = []
    i, size = 0, len(text)
    while i < size:
        ch = text[i]
        if ch in " \t":
            i += 1
            continue
        start = i
        if ch.isascii() and (ch.isdigit() or (ch == "." and i + 1 < size
                                              and text[i + 1].isascii() and text[i + 1].isdigit())):
            while i < size and text[i].isascii() and text[i].isdigit():
                i += 1
            if i < size and text[i] == ".":
                i += 1
                while i < size and text[i].isascii() and text[i].isdigit():
                    i += 1
            if i < size and text[i] in "eE":
                j = i + 1
                if j < size and text[j] in "+-":
                    j += 1
                if not (j < size and text[j].isascii() and text[j].isdigit()):
                    raise ExpressionError(text, i + 1, "an exponent needs digits (e.g. 1e-3)")
                i = j
                while i < size and text[i].isascii() and text[i].isdigit():
                    i += 1
            if i < size and (text[i].isalnum() or text[i] in "_."):
                raise ExpressionError(text, i + 1, f"unexpected {text[i]!r} after the number "
                                                   f"{text[start:i]!r}")
            out.append(_Token("number", text[start:i], start + 1))
        elif ch.isascii() and (ch.isalpha() or ch == "_"):
            while i < size and text[i].isascii() and (text[i].isalnum() or text[i] == "_"):
                i += 1
            out.append(_Token("name", text[start:i], start + 1))
        elif ch in _OPERATORS:
            if text.startswith("**", i):
                raise ExpressionError(text, i + 1, "'**' is not an operator here; write "
                                                   "powers as x^2")
            i += 1
            out.append(_Token("op", ch, start + 1))
        else:
            raise ExpressionError(text, i + 1, f"unexpected character {ch!r}; allowed: "
                                               "numbers, names, + - * / ^ ( ) ,")
        if len(out) > MAX_TOKENS:
            raise ExpressionError(text, start + 1, f"more than {MAX_TOKENS} tokens; an "
                                                   "expression is one formula")
    out.append(_Token("end", "", size + 1))
    return out


class _Parser:
    """Recursive descent over the token list, building CasADi as it goes."""

    def __init__(self, text: str, variables: Mapping[str, Any]) -> None:
        self.text = text
        self.variables = variables
        self.tokens = _tokens(text)
        self.at = 0
        self.depth = 0
        self.orders: list[int] = []  # the order k of every smoothstep, in order of reading

    def peek(self) -> _Token:
        return self.tokens[self.at]

    def take(self) -> _Token:
        token = self.tokens[self.at]
        self.at += 1
        return token

    def fail(self, token: _Token, message: str) -> ExpressionError:
        return ExpressionError(self.text, token.position, message)

    def deeper(self, token: _Token) -> None:
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise self.fail(token, f"nested more than {MAX_DEPTH} levels deep")

    def expression(self) -> Any:
        value = self.term()
        while self.peek().kind == "op" and self.peek().text in "+-":
            token_at = self.peek()
            op = self.take().text
            right = self.term()
            value = self.apply(token_at, op, value, right)
        return value

    def term(self) -> Any:
        value = self.unary()
        while self.peek().kind == "op" and self.peek().text in "*/":
            token_at = self.peek()
            op = self.take().text
            right = self.unary()
            value = self.apply(token_at, op, value, right)
        return value

    def unary(self) -> Any:
        token = self.peek()
        if token.kind == "op" and token.text in "+-":
            self.take()
            self.deeper(token)
            value = self.unary()
            self.depth -= 1
            return -value if token.text == "-" else value
        return self.power()

    def power(self) -> Any:
        base = self.atom()
        token = self.peek()
        if token.kind == "op" and token.text == "^":
            self.take()
            self.deeper(token)
            exponent = self.unary()
            self.depth -= 1
            return self.apply(token, "^", base, exponent)
        return base

    def apply(self, token: _Token, op: str, a: Any, b: Any) -> Any:
        """a op b; between two numbers evaluated here and refused unless finite and real
        (1/0, 0^-1, (-8)^(1/3), 10^400 are errors at parse time, not NaN in the C)."""
        operation = _BINARY[op]
        if not (isinstance(a, float) and isinstance(b, float)):
            return operation(a, b)
        try:
            value = operation(a, b)
        except (ZeroDivisionError, OverflowError):
            value = float("nan")
        if not isinstance(value, float) or not math.isfinite(value):
            raise self.fail(token, f"{a!r} {op} {b!r} is not a finite real number")
        return value

    def atom(self) -> Any:
        token = self.take()
        if token.kind == "number":
            value = float(token.text)
            if not math.isfinite(value):
                raise self.fail(token, f"the number {token.text} is beyond double's range")
            return value
        if token.kind == "name":
            if token.text in BINARY_FUNCTIONS:
                return self.binary_call(token)
            if token.text in FUNCTIONS:
                opening = self.take()
                if opening.kind != "op" or opening.text != "(":
                    raise self.fail(opening, f"the function {token.text} needs its argument "
                                             f"in parentheses: {token.text}(...)")
                self.deeper(token)
                argument = self.expression()
                self.close(opening)
                self.depth -= 1
                return FUNCTIONS[token.text](argument)
            if token.text in self.variables:
                if self.peek().kind == "op" and self.peek().text == "(":
                    raise self.fail(self.peek(), f"{token.text} is not a function; functions: "
                                                 f"{', '.join(ALL_FUNCTIONS)}")
                return self.variables[token.text]
            allowed = ", ".join(sorted(self.variables)) or "none"
            raise self.fail(token, f"unknown name {token.text!r}; names allowed here: "
                                   f"{allowed}; functions: {', '.join(ALL_FUNCTIONS)}")
        if token.kind == "op" and token.text == "(":
            self.deeper(token)
            value = self.expression()
            self.close(token)
            self.depth -= 1
            return value
        if token.kind == "end":
            raise self.fail(token, "the expression ends where a number, name or '(' is "
                                   "expected")
        raise self.fail(token, f"unexpected {token.text!r} where a number, name or '(' is "
                               "expected")

    def binary_call(self, token: _Token) -> Any:
        """smoothstep(x, k): k an integer 1..MAX_SMOOTHSTEP, written as a number."""
        opening = self.take()
        if opening.kind != "op" or opening.text != "(":
            raise self.fail(opening, f"the function {token.text} needs its arguments in "
                                     f"parentheses: {token.text}(x, k)")
        self.deeper(token)
        argument = self.expression()
        comma = self.take()
        if comma.kind != "op" or comma.text != ",":
            where = "the end" if comma.kind == "end" else repr(comma.text)
            raise self.fail(comma, f"{token.text}(x, k) takes two arguments: expected ',' "
                                   f"after x, found {where}")
        order_at = self.peek()
        order = self.expression()
        if not isinstance(order, float) or order != int(order) or \
                not 1 <= order <= MAX_SMOOTHSTEP:
            got = format(order, "g") if isinstance(order, float) else "a variable"
            raise self.fail(order_at, f"the order k of {token.text}(x, k) must be an integer "
                                      f"1..{MAX_SMOOTHSTEP} (the step is C^k), got {got}")
        self.close(opening)
        self.depth -= 1
        self.orders.append(int(order))
        value = BINARY_FUNCTIONS[token.text](argument, int(order))
        if isinstance(argument, float):  # a number in, a number out
            return float(ca.DM(value))
        return value

    def close(self, opening: _Token) -> None:
        token = self.take()
        if token.kind != "op" or token.text != ")":
            where = "the end" if token.kind == "end" else repr(token.text)
            raise self.fail(token, f"expected ')' closing the '(' at character "
                                   f"{opening.position}, found {where}")


def parse(text: str, variables: Mapping[str, Any], orders: list[int] | None = None) -> Any:
    """The CasADi expression of ``text`` over ``variables`` (name -> CasADi expression or
    number; only these names may appear besides the functions of :data:`FUNCTIONS`).

    Operations act elementwise, so variables may be vectors of one shape. A formula without
    variables gives a Python float. Raises :class:`ExpressionError` (one line, with the
    character position) for anything outside the grammar. ``orders``, when given, receives
    the order k of every ``smoothstep(x, k)`` of the formula (a caller that needs C^n checks
    them)."""
    if not isinstance(text, str):
        raise ExpressionError(str(text), 1, f"must be a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(text, MAX_LENGTH + 1, f"longer than {MAX_LENGTH} characters")
    for name in variables:
        if not name.isidentifier() or name in FUNCTIONS or name in BINARY_FUNCTIONS:
            raise ValueError(f"{name!r} cannot be a variable of an expression (a name that "
                             "is not an identifier, or a function of the language)")
    parser = _Parser(text, variables)
    value = parser.expression()
    token = parser.peek()
    if token.kind != "end":
        raise parser.fail(token, f"unexpected {token.text!r} after a complete expression")
    if orders is not None:
        orders.extend(parser.orders)
    return value


def names(text: str) -> tuple[str, ...]:
    """The names ``text`` uses that are not functions (in order of first use), after
    checking that it tokenizes: for messages that say which parameters a formula needs."""
    seen: list[str] = []
    for token in _tokens(text):
        if token.kind == "name" and token.text not in FUNCTIONS and \
                token.text not in BINARY_FUNCTIONS and token.text not in seen:
            seen.append(token.text)
    return tuple(seen)

"""The expression language (codegen/expressions.py) and the regressors written in it:

1. the grammar's values and precedence against numpy at seeded random points;
2. everything outside the grammar is refused with a one-line error naming the character,
   and nothing in a formula can reach Python (eval/exec are never called);
3. the presets (drag, bias, gravity) and an ``expr`` regressor: phi and its exact CasADi
   derivatives against hand derivations;
4. the scenario loader's keys for ``expr`` (errors name model.phi[k] or the parameter);
5. the plant's phi is the controller's: the plant's term equals the controller's
   u(theta_hat = 0) - u(theta_hat = theta) at random states.
"""

from __future__ import annotations

import builtins
import copy
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from codegen import expressions, regressors
from codegen.backstepping import build_agent
from codegen.errors import ScenarioError
from codegen.expressions import ExpressionError, parse
from codegen.scenario import parse as parse_scenario
from sim.harness import plant_function

#: CasADi double evaluation vs numpy of the same formula: a few roundings of O(1) values
#: through at most ~10 operations.
EVAL_RTOL = 1e-13

#: a regressor's CasADi Jacobian vs its hand derivative: both exact, rounding only.
JACOBIAN_RTOL = 1e-12

#: plant term vs the controller's u difference: u is affine in theta_hat, so the difference
#: cancels the rest of u (|u| ~ 10 at these states): ~1e-15 * |u| absolute.
AFFINE_ATOL = 1e-11

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("text, reference", [
    ("1 - 2 - 3", lambda x, y: -4.0 + 0 * x),
    ("8 / 4 / 2", lambda x, y: 1.0 + 0 * x),
    ("2^3^2", lambda x, y: 512.0 + 0 * x),  # right-associative
    ("-x^2", lambda x, y: -(x ** 2)),  # unary minus binds looser than ^
    ("2^-x", lambda x, y: 2.0 ** -x),
    ("x*y + x/y - (x - y)", lambda x, y: x * y + x / y - (x - y)),
    ("-(tanh(k1*y) - tanh(k2*y))", lambda x, y: -(np.tanh(10 * y) - np.tanh(100 * y))),
    ("exp(-x) + log(1 + x^2) + sqrt(abs(y)) * sign(y)",
     lambda x, y: np.exp(-x) + np.log(1 + x ** 2) + np.sqrt(np.abs(y)) * np.sign(y)),
    ("sin(x)*cos(y) + atan(x*y)", lambda x, y: np.sin(x) * np.cos(y) + np.arctan(x * y)),
    ("1.5e-3*x + .25 + 2E+1 - 3.", lambda x, y: 1.5e-3 * x + 0.25 + 20.0 - 3.0),
])
def test_values_and_precedence(text, reference):
    rng = np.random.default_rng(1)
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    f = ca.Function("f", [x, y], [parse(text, {"x": x, "y": y, "k1": 10.0, "k2": 100.0})])
    for _ in range(50):
        a, b = rng.uniform(-2, 2, 2)
        b = b if abs(b) > 1e-3 else 0.5
        assert float(f(a, b)) == pytest.approx(reference(a, b), rel=EVAL_RTOL, abs=EVAL_RTOL)


@pytest.mark.parametrize("text, position, words", [
    ("x.real", 2, "unexpected character '.'"),
    ("x**2", 2, "'**' is not an operator"),
    ("__import__('os')", 12, "unexpected character"),
    ("().__class__", 3, "unexpected character '.'"),
    ("eval(x)", 1, "unknown name 'eval'"),
    ("open(x)", 1, "unknown name 'open'"),
    ("x(1)", 2, "x is not a function"),
    ("lambda: 0", 7, "unexpected character ':'"),
    ("x; 1", 2, "unexpected character ';'"),
    ("(x", 3, "expected ')' closing the '(' at character 1"),
    ("x)", 2, "after a complete expression"),
    ("tanh x", 6, "needs its argument in parentheses"),
    ("2x", 2, "unexpected 'x' after the number"),
    ("1e", 2, "an exponent needs digits"),
    ("", 1, "the expression ends"),
    ("1/0", 2, "not a finite real number"),
    ("(-8)^(1/3)", 5, "not a finite real number"),
    ("10^400", 3, "not a finite real number"),
    ("1e999", 1, "beyond double's range"),
    ("x # comment", 3, "unexpected character '#'"),
    ("\u00e9", 1, "unexpected character"),
])
def test_refuses_outside_the_grammar(text, position, words):
    with pytest.raises(ExpressionError) as info:
        parse(text, {"x": ca.SX.sym("x")})
    assert info.value.position == position
    assert words in str(info.value)
    assert "\n" not in str(info.value)


def test_limits_refuse_without_recursion_errors():
    x = {"x": ca.SX.sym("x")}
    deep = "(" * 10_000 + "x" + ")" * 10_000
    with pytest.raises(ExpressionError, match="longer than"):
        parse(deep, x)
    with pytest.raises(ExpressionError, match="nested more than"):
        parse("(" * (expressions.MAX_DEPTH + 1) + "x" + ")" * (expressions.MAX_DEPTH + 1), x)
    with pytest.raises(ExpressionError, match="nested more than"):
        parse("-" * (expressions.MAX_DEPTH + 1) + "x", x)
    with pytest.raises(ExpressionError, match="tokens"):
        parse("+".join(["x"] * 600), x)
    assert parse("(" * expressions.MAX_DEPTH + "x" + ")" * expressions.MAX_DEPTH, x) is x["x"]


def test_never_calls_python_evaluation(monkeypatch):
    """Parsing builds CasADi from its own tables: with eval, exec and compile unusable (and
    __import__ refusing everything), formulas still parse to the same values."""
    def refuse(*args, **kwargs):
        raise AssertionError("the expression parser reached Python evaluation")
    v = ca.SX.sym("v")
    with monkeypatch.context() as patched:
        for name in ("eval", "exec", "compile", "__import__"):
            patched.setattr(builtins, name, refuse)
        value = parse("-(tanh(k*v) - 2^v) + sqrt(abs(v))", {"v": v, "k": 3.0})
    f = ca.Function("f", [v], [value])
    assert float(f(0.7)) == pytest.approx(-(np.tanh(2.1) - 2 ** 0.7) + np.sqrt(0.7),
                                          rel=EVAL_RTOL)


def test_variables_cannot_shadow_functions():
    with pytest.raises(ValueError, match="cannot be a variable"):
        parse("tanh(1)", {"tanh": 1.0})


# ---------------------------------------------------------------------- regressors
def _state(rng, n=3, d=2):
    return rng.uniform(-1.5, 1.5, (n, d))


@pytest.mark.parametrize("name, hand, parameters", [
    ("drag", lambda s, p: -np.diag(s[1]), {}),
    ("bias", lambda s, p: np.eye(s.shape[1]), {}),
    ("gravity", lambda s, p: -p["g"] * np.eye(s.shape[1]), {"g": 9.81}),
])
def test_preset_phi_against_hand(name, hand, parameters):
    rng = np.random.default_rng(2)
    sym = ca.SX.sym("x", 3, 2)
    f = ca.Function("phi", [sym], [regressors.phi(name, sym, parameters)])
    assert regressors.REGRESSORS[name].nu(2) == 2
    for _ in range(20):
        s = _state(rng)
        np.testing.assert_allclose(np.asarray(f(s)), hand(s, parameters), rtol=EVAL_RTOL,
                                   atol=0)


def test_expr_phi_and_its_exact_derivatives():
    """Two terms per axis over d = 2: phi (4 x 2) and d phi / d state from CasADi against
    the hand derivation, row (j-1) d + a = term j on axis a."""
    terms = ("-(tanh(k1*v) - tanh(k2*v))", "p*v^2")
    params = {"k1": 2.0, "k2": 5.0}
    sym = ca.SX.sym("x", 2, 2)  # rows p, v; columns the axes
    value = regressors.phi("expr", sym, params, terms)
    f = ca.Function("phi", [sym], [value, ca.jacobian(ca.vec(value), ca.vec(sym))])
    rng = np.random.default_rng(3)
    for _ in range(20):
        s = rng.uniform(-1, 1, (2, 2))
        p, v = s
        phi_val, jac = (np.asarray(m) for m in f(s))
        hand = np.zeros((4, 2))
        dhand = np.zeros((8, 4))  # vec(phi) (column-major) by vec(state) (column-major)
        for a in range(2):
            friction = -(np.tanh(2 * v[a]) - np.tanh(5 * v[a]))
            hand[a, a], hand[2 + a, a] = friction, p[a] * v[a] ** 2
            row_f, row_q = a * 4 + a, a * 4 + 2 + a  # vec index of phi[r, a] = a*4 + r
            col_p, col_v = a * 2, a * 2 + 1  # vec index of state[q, a] = a*2 + q
            dhand[row_f, col_v] = -(2 / np.cosh(2 * v[a]) ** 2 - 5 / np.cosh(5 * v[a]) ** 2)
            dhand[row_q, col_p] = v[a] ** 2
            dhand[row_q, col_v] = 2 * p[a] * v[a]
        np.testing.assert_allclose(phi_val, hand, rtol=EVAL_RTOL, atol=1e-15)
        np.testing.assert_allclose(jac, dhand, rtol=JACOBIAN_RTOL, atol=1e-14)


def test_expr_friction_equals_the_builtin():
    rng = np.random.default_rng(4)
    sym = ca.SX.sym("x", 2, 3)
    params = {"k1": 10.0, "k2": 100.0}
    f = ca.Function("f", [sym], [regressors.phi("friction", sym, params),
                                 regressors.phi("expr", sym, params,
                                                ("-(tanh(k1*v) - tanh(k2*v))",))])
    for _ in range(20):
        a, b = f(rng.uniform(-1, 1, (2, 3)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)


def test_register_route():
    reg = regressors.Regressor.from_terms("test_quadratic_drag", ["-v*abs(v)"], {})
    regressors.register(reg)
    try:
        sym = ca.SX.sym("x", 2, 1)
        f = ca.Function("f", [sym], [regressors.phi("test_quadratic_drag", sym, {})])
        assert float(f(np.array([[0.0], [-3.0]]))) == pytest.approx(9.0)
        with pytest.raises(ValueError, match="exists already"):
            regressors.register(reg)
        with pytest.raises(ValueError, match="exists already"):
            regressors.register(regressors.Regressor.from_terms("friction", ["1"]))
        with pytest.raises(ExpressionError):
            regressors.Regressor.from_terms("broken", ["v +"])
    finally:
        del regressors.REGRESSORS["test_quadratic_drag"]


# ---------------------------------------------------------------------- scenario keys
def _preset(name: str = "paper_tree_global") -> dict:
    with open(ROOT / "scenarios" / f"{name}.toml", "rb") as fh:
        return tomllib.load(fh)


def _with_model(model: dict) -> dict:
    data = copy.deepcopy(_preset())
    data["model"] = model
    return data


def test_expr_scenario_loads_and_round_trips():
    data = _with_model({"regressor": "expr", "phi": ["-(tanh(k1*v) - tanh(k2*v))", "1"],
                        "k1": 10.0, "k2": 100.0, "theta": [0.25, 0.25, 0.1, -0.1]})
    scn = parse_scenario(data, "<expr>")
    assert scn.nu == 4 and list(scn.terms) == data["model"]["phi"]
    assert scn.parameters == {"k1": 10.0, "k2": 100.0}
    again = parse_scenario(scn.to_dict(), "<expr>")
    assert again == scn and again.sha256 == scn.sha256
    assert scn.controller_content()["regressor_terms"] == list(scn.terms)
    # the preset keeps its content: no new keys for existing scenarios
    assert "regressor_terms" not in parse_scenario(_preset(), "<p>").controller_content()


@pytest.mark.parametrize("model, key, words", [
    ({"regressor": "expr", "phi": ["-v", "k3*v"], "theta": [0.0] * 4}, "model.phi[2]",
     "at character 1: unknown name 'k3'"),
    ({"regressor": "expr", "phi": ["-a"], "theta": [0.0] * 2}, "model.phi[1]",
     "unknown name 'a'"),  # order 2: no acceleration
    ({"regressor": "expr", "phi": ["v +"], "theta": [0.0] * 2}, "model.phi[1]",
     "the expression ends"),
    ({"regressor": "expr", "phi": ["v"], "v": 2.0, "theta": [0.0] * 2}, "model.v",
     "a parameter needs a name other than"),
    ({"regressor": "expr", "phi": ["v"], "k": "ten", "theta": [0.0] * 2}, "model.k",
     "unknown key"),
    ({"regressor": "expr", "theta": [0.0] * 2}, "model.phi", "missing required key"),
    ({"regressor": "expr", "phi": [], "theta": []}, "model.phi", "must be a list of 1.."),
    ({"regressor": "expr", "phi": ["v"], "theta": [0.0] * 3}, "model.theta",
     "must have 2 entries"),
    ({"regressor": "drag", "theta": [0.0] * 2, "k1": 1.0}, "model.k1", "unknown key"),
])
def test_expr_scenario_errors(model, key, words):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(_with_model(model), "<bad>")
    assert info.value.key == key
    assert words in str(info.value)


# ---------------------------------------------------------------------- plant = controller
@pytest.mark.parametrize("model", [
    {"regressor": "expr", "phi": ["-(tanh(k1*v) - tanh(k2*v))", "sin(p) + 1"], "k1": 3.0,
     "k2": 30.0, "theta": [0.25, 0.3, 0.1, -0.2]},
    {"regressor": "gravity", "theta": [0.0, 0.5]},
    {"regressor": "friction", "theta": [0.25, 0.25]},
])
def test_plant_phi_is_the_controllers(model):
    """w = phi(x)^T theta of the plant equals u(theta_hat = 0) - u(theta_hat = theta) of
    each agent's controller (u is affine in theta_hat with slope -phi^T)."""
    scn = parse_scenario(_with_model(model), "<plant>")
    plant = plant_function(scn)
    rng = np.random.default_rng(5)
    for agent in (1, 2):
        ctrl = build_agent(scn, agent)
        nbr = len(ctrl.neighbours) * scn.order * scn.dim
        for _ in range(10):
            x = rng.uniform(-0.3, 0.3, scn.order * scn.dim)
            x_nbr = x[np.tile(np.arange(x.size), len(ctrl.neighbours))][:nbr] + 0.01
            theta = rng.uniform(-1, 1, scn.nu)
            u0 = np.asarray(ctrl.function(0.1, x, x_nbr, np.zeros(scn.nu))[0]).ravel()
            u1 = np.asarray(ctrl.function(0.1, x, x_nbr, theta)[0]).ravel()
            w = np.asarray(plant(x, theta)).ravel()
            np.testing.assert_allclose(w, u0 - u1, rtol=0, atol=AFFINE_ATOL)

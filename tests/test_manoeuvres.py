"""Built-in manoeuvres, leader waypoints, piecewise funnel schedules and the leader's graph
condition (docs/moving-formations.md sections 1a and 3, docs/scenario-file.md).

1. smoothstep(x, k): C^k proved symbolically (sympy: the polynomial's derivatives 1..k vanish
   at both ends) and checked numerically on CasADi's derivatives; its derivatives are finite
   everywhere in double and in float C (no 0 * inf of a branch);
2. manoeuvres compose into the formulas of t: the built-in rotation equals the pentagon
   preset's formulas (offsets and controller outputs to 1e-12), scale and blend hold the start
   and target shapes outside their windows, every derivative up to order n is continuous at
   the window's ends; hostile tables are refused naming the key;
3. leader waypoints: through every waypoint at its time, at rest there, C^n at the joins;
4. a piecewise funnel schedule per edge: its values at the rows, the checks of a formula beta
   over the schedule (iota, > 0, the initial constraint at beta(0));
5. the leader's edge-Laplacian condition: undirected graphs with the leader's edges are
   accepted and converge in closed loop from compiled C; directed graphs where an agent hears
   the leader and a neighbour (a directed cycle with a leader) are refused with the reason.
"""

from __future__ import annotations

import copy
import ctypes
import math
import subprocess
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import sympy as sp

from codegen import expressions, reference
from codegen.backstepping import build_agent
from codegen.errors import ScenarioError
from codegen.expressions import ExpressionError, parse
from codegen.graph import leader_condition
from codegen.scenario import parse as parse_scenario
from sim.firmware.inputs import random_inside

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
#: distance from a window's end at which left and right limits are compared
EPS = 1e-7
#: continuity by the mean value theorem: |f^(p)(e + EPS) - f^(p)(e - EPS)| <= 2 EPS
#: max |f^(p+1)| near e; this factor covers the maximum's growth over 2 EPS (a jump of
#: f^(p) of size J would need J <= ~1e-6 |f^(p+1)| to pass)
LIPSCHITZ_MARGIN = 2.0
#: double rounding of a derivative's evaluation (coefficients up to ~1e4 times 1e-16); a
#: jump of the first discontinuous derivative is O(1) or more
ROUNDING = 1e-10
#: two ways of writing the same rotation (cos(a + b) against cos a cos b - sin a sin b):
#: double rounding of O(1) offsets, a few ulps, through the controller's arithmetic (outputs
#: compared relative to max(|u|, 1), as tests/test_moving.py's C against CasADi)
EQUIVALENT_ATOL = 1e-12
EQUIVALENT_RTOL = 1e-12
#: float C of smoothstep's jet against the double CasADi function: float rounding (6e-8) of
#: derivatives with coefficients up to ~1e4 (k = 4) relative to their scale
FLOAT_RTOL = 1e-4
#: |e~| at the end of an 8 s run: the funnel's final bound is P(0.1) ~ 0.1; a loop that only
#: stays inside it without converging ends well above this
CONVERGED = 0.02


def raw(name: str) -> dict:
    return tomllib.loads((SCENARIOS / f"{name}.toml").read_text())


def continuous(values, at: float, p: int) -> bool:
    """f^(p) continuous at ``at``: ``values(t, q)`` gives f^(q)(t) (arrays), compared by the
    mean value theorem with f^(p+1) on both sides."""
    left, right = np.asarray(values(at - EPS, p)), np.asarray(values(at + EPS, p))
    slope = np.maximum(np.abs(values(at - EPS, p + 1)), np.abs(values(at + EPS, p + 1)))
    floor = ROUNDING * np.maximum(1.0, np.maximum(np.abs(left), np.abs(right)))
    return bool(np.all(np.abs(right - left) <= LIPSCHITZ_MARGIN * 2 * EPS * slope + floor))


def jet(text: str, order: int) -> ca.Function:
    """t -> [f, f', ..., f^(order)] of a formula of t."""
    t = ca.SX.sym("t")
    e = ca.SX(parse(text, {"t": t}))
    rows = [e]
    for _ in range(order):
        rows.append(ca.jacobian(rows[-1], t))
    return ca.Function("jet", [t], [ca.vertcat(*rows)])


# ====================================================================== 1. smoothstep
@pytest.mark.parametrize("k", range(1, expressions.MAX_SMOOTHSTEP + 1))
def test_smoothstep_is_c_k_symbolically(k: int) -> None:
    """S_k(0) = 0, S_k(1) = 1 and S_k^(p) = 0 at both ends for p = 1..k (the pieces outside
    are the constants 0 and 1, so this is C^k), S_k^(k+1) != 0 at the ends (not C^(k+1));
    CasADi's step equals the sympy polynomial inside."""
    u = sp.Symbol("u")
    one_minus = sp.Poly(1 - u, u)
    poly = sp.Poly(u ** (k + 1), u) * sum((one_minus ** j * sp.binomial(k + j, j)
                                           for j in range(k + 1)), sp.Poly(0, u))
    assert poly.eval(0) == 0 and poly.eval(1) == 1
    dp = poly
    for p in range(1, k + 1):
        dp = dp.diff(u)
        assert dp.eval(0) == 0 and dp.eval(1) == 0, p
    assert dp.diff(u).eval(0) != 0 and dp.diff(u).eval(1) != 0
    x = ca.SX.sym("x")
    f = ca.Function("s", [x], [expressions.smoothstep(x, k)])
    for v in (0.0, 0.13, 0.5, 0.77, 1.0):
        assert float(f(v)) == pytest.approx(float(poly.eval(sp.Rational(v))), abs=1e-12)
    assert float(f(-3.0)) == 0.0 and float(f(7.0)) == 1.0


@pytest.mark.parametrize("k", [1, 2, 4, 6])
def test_smoothstep_derivatives_are_continuous_at_the_ends_numerically(k: int) -> None:
    """CasADi's derivatives up to order k: 0 at and beside both ends (continuity of the
    piecewise function); the (k+1)-th jumps, so the check would see a step that is less
    smooth than claimed."""
    f = jet(f"smoothstep(t, {k})", k + 2)

    def values(t: float, q: int) -> np.ndarray:
        return np.asarray(f(t)).ravel()[q]

    for end in (0.0, 1.0):
        for p in range(k + 1):
            assert continuous(values, end, p), (end, p)
        assert np.all(np.asarray(f(end)).ravel()[1:k + 1] == 0.0)
        assert not continuous(values, end, k + 1)  # the (k+1)-th derivative jumps


def test_smoothstep_derivatives_are_finite_everywhere_in_double() -> None:
    f = jet("smoothstep(1e3*t - 2, 6)", 8)
    for v in (-1e300, -1.0, 0.0, 0.002, 0.0025, 0.003, 1.0, 1e300, -0.0):
        out = np.asarray(f(v)).ravel()
        assert np.all(np.isfinite(out)), v
    outside = np.asarray(f(5.0)).ravel()
    assert outside[0] == 1.0 and np.all(outside[1:] == 0.0)  # exactly: a settled manoeuvre


def test_smoothstep_jet_in_float_c_has_no_nan(tmp_path: Path) -> None:
    """The jet of a smoothstep profile compiled as float C (casadi_real = float): finite at
    every x, including far outside the window and exactly at its ends, and equal to the double
    function to float rounding."""
    f = jet("0.5 + 3*smoothstep((t - 2)/1.5, 4)", 5)
    gen = ca.CodeGenerator("jet.c", {"casadi_real": "float", "with_header": False})
    gen.add(f)
    gen.generate(str(tmp_path) + "/")
    lib = tmp_path / "jet.so"
    subprocess.run(["gcc", "-O1", "-shared", "-fPIC", str(tmp_path / "jet.c"), "-o", str(lib),
                    "-lm"], check=True, capture_output=True)
    fn = ctypes.CDLL(str(lib)).jet
    fp = ctypes.POINTER(ctypes.c_float)
    w = np.zeros(max(int(f.sz_w()), 1), np.float32)
    iw = np.zeros(max(int(f.sz_iw()), 1), np.int64)
    for v in (-3.0e38, -1e10, 0.0, 2.0, 2.0 + 1e-7, 2.75, 3.5, 3.5 - 1e-7, 1e10, 3.0e38):
        x = np.array([v], np.float32)
        out = np.zeros(6, np.float32)
        arg = (fp * 1)(x.ctypes.data_as(fp))
        res = (fp * 1)(out.ctypes.data_as(fp))
        assert fn(arg, res, iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)),
                  w.ctypes.data_as(fp), 0) == 0
        assert np.all(np.isfinite(out)), (v, out)
        ref = np.asarray(f(float(x[0]))).ravel()
        assert np.allclose(out, ref, rtol=FLOAT_RTOL, atol=FLOAT_RTOL * np.max(np.abs(ref))), v


@pytest.mark.parametrize(("text", "position", "message"), [
    ("smoothstep(t)", 13, "takes two arguments"),
    ("smoothstep(t, 0)", 15, "must be an integer 1..16"),
    ("smoothstep(t, 2.5)", 15, "got 2.5"),
    ("smoothstep(t, t)", 15, "got a variable"),
    ("smoothstep(t, 17)", 15, "1..16"),
    ("smoothstep t", 12, "needs its arguments in parentheses"),
    ("tanh(t, 2)", 7, "expected ')'"),
])
def test_smoothstep_grammar_errors(text: str, position: int, message: str) -> None:
    with pytest.raises(ExpressionError) as info:
        parse(text, {"t": ca.SX.sym("t")})
    assert info.value.position == position and message in str(info.value)


def test_a_formula_with_a_step_less_smooth_than_the_order_is_refused() -> None:
    data = raw("docking_funnel")
    data["performance"]["beta"] = "0.9 - 0.8*smoothstep((t - 4)/2, 1)"
    with pytest.raises(ScenarioError, match=r"performance\.beta: .*k = 1 is only C\^1.*"
                                            r"n = 2: write k >= 2"):
        parse_scenario(data, "rough")
    data["performance"]["beta"] = "0.9 - 0.8*smoothstep((t - 4)/2, 2)"
    assert parse_scenario(data, "smooth").performance[0].beta_inf == pytest.approx(0.1)


# ====================================================================== 2. manoeuvres
PENTAGON = [[math.cos(2 * math.pi * k / 5), math.sin(2 * math.pi * k / 5)] for k in range(5)]


def rotating_pentagon() -> dict:
    """The pentagon preset with the built-in rotation instead of its formulas."""
    data = raw("pentagon_rotating_circle")
    data["formation"] = {"positions": PENTAGON,
                         "manoeuvre": [{"kind": "rotate", "start": 0.0, "rate": 0.3}]}
    data["leader"]["offsets"] = [[1.0, 0.0]]
    return data


def test_built_in_rotation_equals_the_pentagon_formulas() -> None:
    """Offsets, their derivatives and every agent's controller outputs (u, theta_hat_dot,
    margin) at random inputs agree with the preset's formulas to 1e-12."""
    a = parse_scenario(raw("pentagon_rotating_circle"), "formulas")
    b = parse_scenario(rotating_pentagon(), "built_in")
    ts = np.linspace(0.0, a.duration, 33)
    for ka, kb in zip(a.offset_terms, b.offset_terms, strict=True):
        for p in range(a.order + 1):
            assert np.allclose(reference.signal(ka).values(ts, p),
                               reference.signal(kb).values(ts, p), rtol=0, atol=EQUIVALENT_ATOL)
    rng = np.random.default_rng(3)
    for agent in range(1, a.agents + 1):
        ca_, cb = build_agent(a, agent), build_agent(b, agent)
        inputs = random_inside(a, ca_, rng, count=20, frac=0.8)
        outs_a = ca_.function.map(len(inputs))(*inputs.casadi_args())
        outs_b = cb.function.map(len(inputs))(*inputs.casadi_args())
        for oa, ob in zip(outs_a, outs_b, strict=True):
            oa, ob = np.asarray(oa), np.asarray(ob)
            finite = np.isfinite(oa)
            assert np.array_equal(finite, np.isfinite(ob))
            scale = np.maximum(np.abs(oa[finite]), 1.0)
            assert np.all(np.abs(oa[finite] - ob[finite]) <= EQUIVALENT_RTOL * scale)


def line_with(manoeuvres: list, order: int = 3) -> dict:
    """Three agents on a line (directed chain), order 3, with the given manoeuvres."""
    return {
        "name": "line", "system": {"agents": 3, "order": order, "dim": 2},
        "graph": {"directed": True, "edges": [[1, 2], [2, 3]]},
        "formation": {"positions": [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]],
                      "manoeuvre": manoeuvres},
        "performance": {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                        "beta0": 1.0, "beta_inf": 0.1, "decay": 1.0},
        "control": {"gains": [2.0] * order}, "model": {"regressor": "none"},
        "initial": {"positions": [[0.0, 0.0], [1.0, 0.1], [2.0, -0.1]]},
        "simulation": {"duration": 10.0}}


WEDGE = [[0.0, 0.0], [0.8, 0.6], [0.8, -0.6]]


@pytest.mark.parametrize("manoeuvre", [
    {"kind": "scale", "start": 2.0, "end": 5.0, "factor": 2.5, "centre": [1.0, 0.0]},
    {"kind": "rotate", "start": 2.0, "end": 5.0, "rate": 0.5, "centre": [1.0, 0.0]},
    {"kind": "blend", "start": 2.0, "end": 5.0, "positions": WEDGE},
])
def test_a_manoeuvre_holds_its_shapes_outside_the_window_and_is_c_n(manoeuvre: dict) -> None:
    scn = parse_scenario(line_with([manoeuvre]), "m")
    n = scn.order
    before = np.array([[-1.0, 0.0], [-1.0, 0.0]])  # p_1 - p_2, p_2 - p_3 of the line
    for k, row in enumerate(scn.offset_terms):
        sig = reference.signal(row)
        assert np.allclose(sig.values(1.0), before[k], atol=1e-15)
        for p in range(1, n + 1):
            assert np.all(sig.values(np.array([0.0, 1.9, 5.1, 9.0]), p) == 0.0), p
        for edge in (2.0, 5.0):
            for p in range(n + 1):
                assert continuous(sig.values, edge, p), (edge, p)
    mid = np.stack([reference.signal(row).values(3.5) for row in scn.offset_terms])
    assert not np.allclose(mid, before)  # it moves inside the window
    end = np.stack([reference.signal(row).values(6.0) for row in scn.offset_terms])
    if manoeuvre["kind"] == "scale":
        assert np.allclose(end, 2.5 * before, atol=1e-14)
    elif manoeuvre["kind"] == "rotate":  # turned by rate * (end - start) = 1.5 rad
        c, s = math.cos(1.5), math.sin(1.5)
        assert np.allclose(end, before @ np.array([[c, s], [-s, c]]), atol=1e-14)
    else:
        w = np.asarray(WEDGE)
        assert np.allclose(end, [w[0] - w[1], w[1] - w[2]], atol=1e-14)


def test_manoeuvres_compose_in_file_order() -> None:
    """A blend into a wedge, then a rotation of the wedge: the final shape is the rotated
    wedge (the other order would rotate the line, then replace it by the wedge)."""
    rot = {"kind": "rotate", "start": 4.0, "end": 6.0, "rate": math.pi / 4, "centre": [0.0, 0.0]}
    blend = {"kind": "blend", "start": 1.0, "end": 3.0, "positions": WEDGE}
    c, s = 0.0, 1.0  # turned by pi/2
    w = np.asarray(WEDGE) @ np.array([[c, s], [-s, c]])
    scn = parse_scenario(line_with([blend, rot]), "a")
    end = np.stack([reference.signal(row).values(7.0) for row in scn.offset_terms])
    assert np.allclose(end, [w[0] - w[1], w[1] - w[2]], atol=1e-14)
    other = parse_scenario(line_with([rot, blend]), "b")
    end = np.stack([reference.signal(row).values(7.0) for row in other.offset_terms])
    w = np.asarray(WEDGE)
    assert np.allclose(end, [w[0] - w[1], w[1] - w[2]], atol=1e-14)


@pytest.mark.parametrize(("manoeuvres", "key", "message"), [
    ([{"kind": "spin", "start": 0.0, "end": 1.0}], r"manoeuvre\[1\]\.kind",
     "must be one of rotate, scale, blend"),
    ([{"kind": "scale", "start": -1.0, "end": 1.0, "factor": 2.0}], r"manoeuvre\[1\]\.start",
     "must be >= 0"),
    ([{"kind": "scale", "start": 3.0, "end": 2.0, "factor": 2.0}], r"manoeuvre\[1\]\.end",
     r"must be > start = 3\.0"),
    ([{"kind": "scale", "start": 3.0, "end": 3.0, "factor": 2.0}], r"manoeuvre\[1\]\.end",
     r"must be > start"),
    ([{"kind": "scale", "start": 0.0, "end": 2.0, "factor": 0.0}], r"manoeuvre\[1\]\.factor",
     "> 0"),
    ([{"kind": "scale", "start": 0.0, "end": 2.0}], r"manoeuvre\[1\]\.factor", "missing"),
    ([{"kind": "rotate", "start": 1.0, "rate": 0.3}], r"manoeuvre\[1\]\.end",
     "only a rotation from start = 0"),
    ([{"kind": "rotate", "start": 0.0, "end": 1.0}], r"manoeuvre\[1\]\.rate", "missing"),
    ([{"kind": "rotate", "start": 0.0, "end": 1.0, "rate": 1.0, "factor": 2.0}],
     r"manoeuvre\[1\]\.factor", "does not apply to kind = 'rotate'"),
    ([{"kind": "rotate", "start": 0.0, "end": 1.0, "rate": 1.0, "axes": [1, 1]}],
     r"manoeuvre\[1\]\.axes", "two distinct axes"),
    ([{"kind": "rotate", "start": 0.0, "end": 1.0, "rate": 1.0, "centre": [1.0]}],
     r"manoeuvre\[1\]\.centre", "2"),
    ([{"kind": "blend", "start": 0.0, "end": 2.0, "positions": WEDGE},
      {"kind": "blend", "start": 1.0, "end": 3.0, "positions": WEDGE}],
     r"manoeuvre\[2\]\.start", r"overlaps the blend formation\.manoeuvre\[1\] \[0, 2\]"),
    ([{"kind": "blend", "start": 0.0, "end": 2.0, "positions": WEDGE[:2]}],
     r"manoeuvre\[1\]\.positions", "must be a list of 3 rows"),
    ([{"kind": "blend", "start": 0.0, "end": 2.0, "offsets": [[1.0, 0.0], [1.0, 0.0]]}],
     r"manoeuvre\[1\]", "the same key as"),
    ([{"kind": "blend", "start": 0.0, "end": 2.0, "positions": WEDGE,
       "leader_offsets": [[0.0, 0.0]]}], r"manoeuvre\[1\]\.leader_offsets", "no \\[leader\\]"),
    ({"kind": "scale"}, r"formation\.manoeuvre", "array of tables"),
    ([{"kind": "scale", "start": 0.0, "end": 1.0 + i, "factor": 1.1} for i in range(17)],
     r"formation\.manoeuvre", "at most 16"),
    ([{"kind": "rotate", "start": 0.0, "end": 1.0 + i, "rate": 0.1} for i in range(16)],
     r"formation\.manoeuvre\[\d+\]", "limits"),
])
def test_hostile_manoeuvres_are_refused_naming_the_key(manoeuvres, key: str,
                                                       message: str) -> None:
    with pytest.raises(ScenarioError, match=key + r".*" + message):
        parse_scenario(line_with(manoeuvres), "hostile")


def test_a_rotation_in_one_dimension_is_refused() -> None:
    data = line_with([{"kind": "rotate", "start": 0.0, "end": 1.0, "rate": 1.0}])
    data["system"]["dim"] = 1
    for table in ("positions",):
        data["formation"][table] = [[0.0], [1.0], [2.0]]
    data["initial"]["positions"] = [[0.0], [1.0], [2.0]]
    with pytest.raises(ScenarioError, match=r"manoeuvre\[1\]\.kind.*dim >= 2"):
        parse_scenario(data, "flat")


def test_a_blend_of_offsets_that_do_not_close_is_refused_at_its_time() -> None:
    """Offsets around an undirected triangle blend into offsets that do not close: the
    closing check over the grid names the time."""
    data = line_with([{"kind": "blend", "start": 2.0, "end": 4.0,
                       "offsets": [[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]}])
    data["graph"] = {"directed": False, "edges": [[1, 2], [2, 3], [3, 1]]}
    data["formation"] = {"offsets": [[-1.0, 0.0], [-1.0, 0.0], [2.0, 0.0]],
                         "manoeuvre": data["formation"]["manoeuvre"]}
    with pytest.raises(ScenarioError, match=r"formation\.offsets: the offsets do not close "
                                            r"around the cycle .* at t = 2\.025 s"):
        parse_scenario(data, "open")


# ====================================================================== 3. waypoints
def with_waypoints(points: list) -> dict:
    data = raw("pentagon_rotating_circle")
    data["leader"] = {"waypoints": points, "followers": [1],
                      "offsets": [["cos(0.3*t)", "sin(0.3*t)"]]}
    return data


def test_leader_waypoints_pass_through_each_point_at_rest_and_c_n() -> None:
    points = [[0.0, 0.0, 0.0], [3.0, 2.0, 0.0], [6.0, 2.0, 2.0]]
    scn = parse_scenario(with_waypoints(points), "tour")
    sig = reference.signal(scn.leader_trajectory)
    for t, *x in points:
        assert np.allclose(sig.values(t), x, atol=1e-15)
        for p in range(1, scn.order + 1):
            assert np.allclose(sig.values(t, p), 0.0, atol=1e-12)  # rounding of S^(p)(1)
    for p in range(scn.order + 1):
        assert continuous(sig.values, 3.0, p)
    assert np.allclose(sig.values(20.0), [2.0, 2.0])  # holds the last waypoint
    assert 0 < sig.values(1.5)[0] < 2.0


@pytest.mark.parametrize(("points", "key", "message"), [
    ([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0], [1.0, 2.0, 0.0]], r"leader\.waypoints\[3\]",
     "its time 1.0 is not after the previous 2.0"),
    ([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]], r"leader\.waypoints\[2\]", "not after"),
    ([[0.0, 0.0], [1.0, 1.0]], r"leader\.waypoints\[1\]", r"1 \+ 2 numbers \[t, x_1, .., x_d\]"),
    ([[-1.0, 0.0, 0.0]], r"leader\.waypoints\[1\]", "time must be >= 0"),
    ([[0.0, 0.0, "a"]], r"leader\.waypoints\[1\]", ""),
    ([], r"leader\.waypoints", "non-empty list"),
])
def test_bad_waypoints_are_refused_naming_the_key(points, key: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=key + r".*" + message):
        parse_scenario(with_waypoints(points), "bad")


def test_trajectory_and_waypoints_exclude_each_other() -> None:
    data = with_waypoints([[0.0, 0.0, 0.0]])
    data["leader"]["trajectory"] = ["0", "0"]
    with pytest.raises(ScenarioError, match=r": leader: give exactly one of trajectory"):
        parse_scenario(data, "both")
    del data["leader"]["trajectory"], data["leader"]["waypoints"]
    with pytest.raises(ScenarioError, match=r": leader: give exactly one of trajectory"):
        parse_scenario(data, "neither")


# ====================================================================== 4. schedules
def docking_with(performance: dict) -> dict:
    data = raw("docking_funnel")
    data["performance"] = {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                           **performance}
    return data


def test_a_schedule_holds_each_value_with_smooth_joins() -> None:
    rows = [[0.0, 0.9], [4.0, 0.9], [6.0, 0.1], [8.0, 0.1], [9.0, 0.4]]
    scn = parse_scenario(docking_with({"schedule": rows}), "sched")
    for p in scn.performance:
        beta = reference.signal((p.beta_expr,))
        for t, b in rows:
            assert beta.values(t)[0] == pytest.approx(b, abs=1e-15)
            assert beta.values(t, 1)[0] == 0.0
        assert beta.values(5.0)[0] == pytest.approx(0.5)  # the middle of the join
        for edge in (4.0, 6.0, 8.0, 9.0):
            for q in range(scn.order + 1):
                assert continuous(beta.values, edge, q)
        assert p.beta0 == pytest.approx(0.9) and p.beta_inf == pytest.approx(0.1)


def test_a_schedule_per_edge_overrides_the_default() -> None:
    data = docking_with({"beta0": 1.0, "beta_inf": 0.1, "decay": 1.0,
                         "edges": [{"edge": 2, "schedule": [[0.0, 0.9], [5.0, 0.2]]}]})
    scn = parse_scenario(data, "per_edge")
    assert scn.performance[0].beta_expr is None
    assert scn.performance[1].beta_expr is not None and scn.performance[1].beta_inf == \
        pytest.approx(0.2)
    assert "performance.edges[1].schedule" in scn.performance_keys[1]


@pytest.mark.parametrize(("performance", "key", "message"), [
    ({"schedule": [[0.0, 0.9], [3.0, 0.5], [2.0, 0.1]]}, r"performance\.schedule\[3\]",
     "not after the previous 3.0"),
    ({"schedule": [[0.0, 0.9], [3.0, 0.0]]}, r"performance\.schedule\[2\]", "must be > 0"),
    ({"schedule": [[0.0, 0.9, 1.0]]}, r"performance\.schedule\[1\]", r"1 \+ 1 numbers"),
    ({"schedule": [[0.0, 0.9]], "beta": "0.5"}, r"performance\.schedule",
     "give one of them in a table, not beta too"),
    ({"schedule": [[0.0, 0.9]], "beta0": 0.9}, r"performance\.schedule", "not beta0 too"),
    ({"schedule": [[0.0, 0.9], [5.0, 1.5]]}, r"performance\.schedule",
     r"beta\(t\) = 1\.5 at t = .* exceeds iota = 1\.0"),
    ({"schedule": [[0.0, 1.2]]}, r"performance\.schedule", r"beta\(0\) = 1\.2 must be <= iota"),
])
def test_bad_schedules_are_refused_naming_the_key(performance, key: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=key + r".*" + message):
        parse_scenario(docking_with(performance), "bad")


def test_the_initial_constraint_is_checked_at_the_schedule_start() -> None:
    """A schedule that starts tight makes the docking start infeasible (beta(0) = 0.2: the
    agents start 0.2 away from their offsets)."""
    scn = parse_scenario(docking_with({"schedule": [[0.0, 0.1], [3.0, 0.9]]}), "tight")
    assert scn.initial_violations()
    assert not parse_scenario(docking_with({"schedule": [[0.0, 0.9], [6.0, 0.1]]}),
                              "wide").initial_violations()


# ====================================================================== 5. leader condition
def ring_with_leader(directed: bool, followers: list, trajectory=("0.3*t", "0")) -> dict:
    """Four agents on a ring (directed cycle 1 -> 2 -> 3 -> 4 -> 1 or undirected), a square of
    side 1, a leader moving at 0.3 m/s, the first follower at the leader."""
    square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    return {
        "name": "ring_leader", "system": {"agents": 4, "order": 2, "dim": 2},
        "graph": {"directed": directed, "edges": [[1, 2], [2, 3], [3, 4], [4, 1]]},
        "formation": {"positions": square},
        "leader": {"trajectory": list(trajectory), "followers": followers,
                   "offsets": [square[j - 1] for j in followers]},
        "performance": {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                        "beta0": 1.0, "beta_inf": 0.1, "decay": 1.0},
        "control": {"gains": [2.0, 5.0], "adaptation": 1.0},
        "model": {"regressor": "friction", "k1": 10.0, "k2": 100.0, "theta": [0.25, 0.25]},
        "initial": {"positions": [[0.1, -0.1], [1.15, 0.1], [0.9, 1.1], [-0.1, 0.95]]},
        "simulation": {"duration": 8.0}}


def test_a_directed_cycle_with_a_leader_is_refused_with_the_reason() -> None:
    with pytest.raises(ScenarioError, match=r"leader\.followers: not covered by the "
                                            r"edge-Laplacian design: agents \[1\] receive both "
                                            r"the leader and a neighbour .* indefinite"):
        parse_scenario(ring_with_leader(True, [1]), "cycle")


def test_a_directed_agent_fed_by_the_leader_and_a_neighbour_is_refused() -> None:
    data = ring_with_leader(True, [1, 3])
    data["graph"]["edges"] = [[1, 2], [2, 3], [3, 4]]
    with pytest.raises(ScenarioError, match=r"agents \[3\] receive both"):
        parse_scenario(data, "chain")
    data["leader"]["followers"], data["leader"]["offsets"] = [1], [[0.0, 0.0]]
    parse_scenario(data, "chain_from_its_root")  # the augmented graph is a directed tree


def test_the_condition_of_an_undirected_graph_with_the_leader_is_the_papers_case_3() -> None:
    """L^s = E_f^T E_f exactly (kappa = 1, rank N) with one leader edge or several; a directed
    cycle's L^s is indefinite (the derivation in docs/moving-formations.md section 3)."""
    ring = ((1, 2), (2, 3), (3, 4), (4, 1))
    for followers in ((1,), (1, 3), (1, 2, 3, 4)):
        cond = leader_condition(4, ring, False, followers)
        assert cond.covered and cond.kappa == pytest.approx(1.0) and cond.rank == 4
    for followers in ((1,), (2, 4)):
        cond = leader_condition(4, ring, True, followers)
        assert not cond.covered and cond.lower < -0.1


@pytest.mark.parametrize("followers", [[1], [1, 3]])
def test_an_undirected_ring_following_a_leader_converges_from_compiled_c(
        followers: list, tmp_path: Path) -> None:
    """python -m sim's run (compiled C, every check) on an undirected ring with one and with
    two leader edges, the leader moving: the funnels hold and the errors converge."""
    from sim.simulate import Settings, run
    scn = parse_scenario(ring_with_leader(False, followers), "ring_leader")
    result = run(scn, Settings(), generated_root=tmp_path / "none",
                 build_root=tmp_path / "build")
    assert result.passed, [c for c in result.checks if not c.passed]
    assert np.max(np.abs(result.errors[-1])) < CONVERGED


def test_the_check_report_states_the_condition_of_an_undirected_graph(tmp_path: Path) -> None:
    from codegen.design import design_report
    text = design_report(parse_scenario(ring_with_leader(False, [1, 3]), "ring")).text
    assert "leader" in text and "kappa = 1" in text and "Case 3" in text
    assert "not proved" not in text


def test_to_toml_round_trips_the_new_keys_as_formulas(tmp_path: Path) -> None:
    """A scenario with manoeuvres, waypoints and a schedule writes itself as the formulas
    they compose into: read back, the same Scenario."""
    data = with_waypoints([[0.0, 0.0, 0.0], [4.0, 1.0, 1.0]])
    data["performance"] = {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                           "schedule": [[0.0, 1.0], [3.0, 0.3]]}
    scn = parse_scenario(data, "tour")
    again = parse_scenario(tomllib.loads(scn.to_toml()), "tour")
    assert again == scn
    built = parse_scenario(rotating_pentagon(), "rot")
    assert parse_scenario(tomllib.loads(built.to_toml()), "rot") == built
    assert copy.deepcopy(built) == built

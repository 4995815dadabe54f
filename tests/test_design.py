"""The design report (codegen/design.py, ``python -m codegen FILE --check``): constraint kinds
(paper section III-A), the initial constraint with its fixes (Lemma 2's precondition) and the
sufficient gain condition (section IV), on the paper's presets and on random scenarios.

Reference values are recomputed here from the raw TOML numbers with P(y) = y/sqrt(1-y^2)
(iota = 1) or P(y) = tan y (iota = pi/2), never taken from the code under test.
"""

from __future__ import annotations

import copy
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from factory import scenario_dict, to_toml

from codegen.design import design_report
from codegen.graph import DIRECTED_CYCLE, DIRECTED_TREE, UNDIRECTED
from codegen.performance import NUMPY, EdgePerformance
from codegen.scenario import load, parse

ROOT = Path(__file__).resolve().parents[1]
GRAPH_KINDS = {"tree": DIRECTED_TREE, "cycle": DIRECTED_CYCLE, "undirected": UNDIRECTED}
# the paper's six cases; further paper_<graph>_<constraint>_<variant>.toml files (e.g. a
# feasible variant of a case) are checked by the same rules
PAPER_CASES = sorted(f"paper_{g}_{c}" for g in GRAPH_KINDS for c in ("global", "asymmetric"))
PRESETS = sorted(ROOT.glob("scenarios/paper_*.toml"))
PRESET_IDS = [p.stem for p in PRESETS]
PRESET_NAME = re.compile(r"paper_(tree|cycle|undirected)_(global|asymmetric)(_[a-z0-9_]+)?")
IOTA = {"sqrt": 1.0, "tan": math.pi / 2}
INFEASIBLE_PRESETS = {"paper_tree_asymmetric"}


def P(function: str, y: float) -> float:
    return y / math.sqrt(1 - y * y) if function == "sqrt" else math.tan(y)


def P_inv(function: str, e: float) -> float:
    return e / math.sqrt(1 + e * e) if function == "sqrt" else math.atan(e)


def raw_preset(path: Path) -> dict:
    with path.open("rb") as f:
        return tomllib.load(f)


def reference_errors(raw: dict) -> np.ndarray:
    """e~_k(0) = x_i(0) - x_j(0) - (p_i - p_j) for edge [i, j]: (m, d)."""
    x0 = np.asarray(raw["initial"]["positions"], dtype=float)
    p = np.asarray(raw["formation"]["positions"], dtype=float)
    return np.array([x0[i - 1] - x0[j - 1] - (p[i - 1] - p[j - 1])
                     for i, j in raw["graph"]["edges"]])


def reference_bounds(perf: dict) -> tuple[float, float]:
    """(P(-delta_lower beta0), P(delta_upper beta0)), infinite on a global side."""
    iota = IOTA[perf["function"]]
    lo_arg, hi_arg = perf["delta_lower"] * perf["beta0"], perf["delta_upper"] * perf["beta0"]
    lower = -math.inf if math.isclose(lo_arg, iota) else P(perf["function"], -lo_arg)
    upper = math.inf if math.isclose(hi_arg, iota) else P(perf["function"], hi_arg)
    return lower, upper


def reference_violations(raw: dict) -> list[tuple[int, int, float, float, float]]:
    """(edge, axis, e~, lower, upper), 1-based, for a scenario without per-edge overrides."""
    assert "edges" not in raw["performance"]
    lower, upper = reference_bounds(raw["performance"])
    errors = reference_errors(raw)
    return [(k + 1, a + 1, float(errors[k, a]), lower, upper)
            for k in range(errors.shape[0]) for a in range(errors.shape[1])
            if not lower < errors[k, a] < upper]


def reference_fix_thresholds(raw: dict) -> dict[str, float]:
    """Smallest delta_lower, delta_upper, beta0 containing every initial error (no ranges)."""
    perf = raw["performance"]
    fn, b0 = perf["function"], perf["beta0"]
    eta = np.vectorize(lambda e: P_inv(fn, e))(reference_errors(raw))
    return {"delta_lower": float(np.max(-eta)) / b0, "delta_upper": float(np.max(eta)) / b0,
            "beta0": float(max(np.max(-eta) / perf["delta_lower"],
                               np.max(eta) / perf["delta_upper"]))}


def with_performance(raw: dict, **values: float) -> dict:
    out = copy.deepcopy(raw)
    out["performance"].update(values)
    return out


def run_cli(*args: str | Path, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "codegen", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


# --- the paper's six presets -----------------------------------------------------------------


def test_six_presets() -> None:
    assert set(PAPER_CASES) <= set(PRESET_IDS)
    assert all(PRESET_NAME.fullmatch(name) for name in PRESET_IDS)


@pytest.mark.parametrize("path", PRESETS, ids=PRESET_IDS)
def test_preset_design_report(path: Path) -> None:
    raw = raw_preset(path)
    scn = load(path)
    graph, constraint, _ = PRESET_NAME.fullmatch(path.stem).groups()
    report = design_report(scn)
    assert scn.name == path.stem
    assert scn.graph.kind == GRAPH_KINDS[graph]
    assert f"graph: {GRAPH_KINDS[graph]}" in report.text
    assert [p.kind for p in scn.performance] == [constraint] * len(scn.edges)
    for k, (i, j) in enumerate(scn.edges, start=1):
        assert f"edge {k} [{i}, {j}]: {constraint}" in report.text

    expected = reference_violations(raw)
    got = [(v.edge, v.axis, v.error, v.lower, v.upper) for v in scn.initial_violations()]
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        assert g[:2] == e[:2]
        assert g[2:] == pytest.approx(e[2:], rel=1e-12, abs=1e-12)
    feasible = path.stem not in INFEASIBLE_PRESETS
    assert (not expected) == feasible
    assert report.feasible == feasible
    assert ("initial constraint: holds on every edge and axis" in report.text) == feasible
    assert ("initial constraint: FAILS" in report.text) == (not feasible)
    # every preset's c_2 = 5 satisfies the sufficient gain condition
    assert report.gain_condition_holds
    assert report.warnings == ()


def test_paper_tree_asymmetric_initial_positions_violate_bound() -> None:
    """The paper (section V-A) claims -0.25 = P(-0.3 * 0.8) < e~_kq(0) < P(0.8 * 0.8) = 0.83 for
    all k, q; for its printed tree-case positions that is false, e.g. edge 3 = [4, 3], axis 1:
    e~ = (x4 - x3) - (p4 - p3) = (-1.4 + 0.8) - 0 = -0.6 < P(-0.24) = -0.24/sqrt(0.9424)."""
    path = ROOT / "scenarios/paper_tree_asymmetric.toml"
    raw = raw_preset(path)
    lower, upper = reference_bounds(raw["performance"])
    assert lower == pytest.approx(-0.24 / math.sqrt(1 - 0.24 ** 2), rel=1e-15)
    assert lower == pytest.approx(-0.2472, abs=1e-4)
    assert lower == pytest.approx(-0.25, abs=5e-3)  # the paper's rounded values
    assert upper == pytest.approx(0.83, abs=5e-3)
    e = reference_errors(raw)
    assert e[2, 0] == pytest.approx(-0.6, abs=1e-12)
    assert e[2, 0] < lower
    violations = {(v.edge, v.axis): v for v in load(path).initial_violations()}
    assert set(violations) == {(2, 1), (3, 1), (3, 2)}
    assert violations[3, 1].error == pytest.approx(-0.6, abs=1e-12)
    assert violations[3, 1].lower == pytest.approx(lower, rel=1e-14)


# --- feasibility fixes -----------------------------------------------------------------------


def check_fixes(raw: dict, file: str) -> dict[str, float]:
    """Every returned threshold works just above and fails just below; every parameter left
    out cannot make the scenario feasible alone even at the end of its range."""
    scn = parse(raw, file)
    assert scn.initial_violations()
    fixes = scn.feasibility_fixes()
    assert set(fixes) <= {"delta_lower", "delta_upper", "beta0"}
    reference = reference_fix_thresholds(raw)
    iota = IOTA[raw["performance"]["function"]]
    limit = {"delta_lower": 1.0, "delta_upper": 1.0, "beta0": iota}
    for key, threshold in fixes.items():
        assert threshold == pytest.approx(reference[key], rel=1e-12)
        assert 0 < threshold < limit[key]
        above = threshold + min(1e-6 * threshold, 0.5 * (limit[key] - threshold))
        below = threshold * (1 - 1e-6)
        assert parse(with_performance(raw, **{key: above}), file).initial_violations() == ()
        assert parse(with_performance(raw, **{key: below}), file).initial_violations() != ()
    for key in limit.keys() - fixes.keys():
        assert parse(with_performance(raw, **{key: limit[key]}), file).initial_violations()
    return fixes


def test_fixes_infeasible_preset() -> None:
    path = ROOT / "scenarios/paper_tree_asymmetric.toml"
    raw = raw_preset(path)
    fixes = check_fixes(raw, str(path))
    # only widening the lower bound helps: delta_lower > P^{-1}(0.6) / 0.8 = 0.6431...
    assert set(fixes) == {"delta_lower"}
    assert fixes["delta_lower"] == pytest.approx(0.6 / math.sqrt(1.36) / 0.8, rel=1e-12)
    assert "delta_lower > 0.64312" in design_report(load(path)).text


def test_fixes_feasible_presets_report_nothing() -> None:
    for path in PRESETS:
        if path.stem not in INFEASIBLE_PRESETS:
            assert "smallest single change" not in design_report(load(path)).text


def test_fixes_random_infeasible() -> None:
    rng = np.random.default_rng(7)
    seen = {"delta_lower": 0, "delta_upper": 0, "beta0": 0, "none": 0}
    cases = 0
    while cases < 150:
        kind = ("tree", "cycle", "undirected")[cases % 3]
        function = ("sqrt", "tan")[(cases // 3) % 2]
        raw = scenario_dict(rng, agents=int(rng.integers(2, 7)), dim=int(rng.integers(1, 3)),
                            kind=kind, function=function, spread=float(rng.uniform(2, 12)))
        if not parse(raw, "<random>").initial_violations():
            continue
        cases += 1
        fixes = check_fixes(raw, "<random>")
        for key in fixes:
            seen[key] += 1
        seen["none"] += not fixes
    assert min(seen.values()) >= 5, seen


# Regression: codegen/scenario.py Scenario.feasibility_fixes: the beta0 threshold ignores the other
# edges' beta_inf. With per-edge beta0/beta_inf it can return a value that the parser rejects
# for another edge (needs beta_inf < beta0), although the docstring says "any value above it
# works".
def test_fixes_beta0_respects_beta_inf() -> None:
    raw = raw_preset(ROOT / "scenarios/paper_tree_asymmetric.toml")
    raw["performance"].update(delta_lower=1.0, delta_upper=1.0, beta0=0.3, beta_inf=0.05)
    raw["performance"]["edges"] = [{"edge": 1, "beta0": 1.0, "beta_inf": 0.6}]
    fixes = parse(raw, "<beta0>").feasibility_fixes()
    assert "beta0" in fixes
    fixed = copy.deepcopy(raw)
    fixed["performance"]["beta0"] = fixes["beta0"] * (1 + 1e-6)
    fixed["performance"]["edges"][0]["beta0"] = fixes["beta0"] * (1 + 1e-6)
    assert parse(fixed, "<beta0>").initial_violations() == ()


# --- constraint kinds (section III-A) --------------------------------------------------------

# (delta_lower, delta_upper, beta0 / iota, kind, lower global, upper global)
CONSTRAINT_CASES = [
    (1.0, 1.0, 1.0, "global", True, True),
    (0.4, 1.0, 1.0, "lower one-sided", False, True),
    (1.0, 0.6, 1.0, "upper one-sided", True, False),
    (0.3, 0.8, 0.8, "asymmetric", False, False),
    (1.0, 1.0, 0.9, "symmetric", False, False),  # 0 < delta beta0 < iota on both sides
    (0.5, 0.5, 1.0, "symmetric", False, False),  # delta_lower = delta_upper: not asymmetric
]


@pytest.mark.parametrize("function", ["sqrt", "tan"])
@pytest.mark.parametrize(("dl", "du", "b0", "kind", "lo_global", "hi_global"),
                         CONSTRAINT_CASES)
def test_constraint_kinds(function: str, dl: float, du: float, b0: float, kind: str,
                          lo_global: bool, hi_global: bool) -> None:
    iota = IOTA[function]
    perf = EdgePerformance(function, dl, du, b0 * iota, 0.1 * b0 * iota, 1.0)
    assert perf.P.iota == iota
    assert perf.kind == kind
    lo, hi = (float(v) for v in perf.bounds(0.0))
    if lo_global:
        assert lo == -math.inf
    else:
        assert lo == pytest.approx(P(function, -dl * b0 * iota), rel=1e-12)
        assert -math.inf < lo < 0
    if hi_global:
        assert hi == math.inf
    else:
        assert hi == pytest.approx(P(function, du * b0 * iota), rel=1e-12)
        assert 0 < hi < math.inf
    # the funnel closes for t > 0: finite on both sides, P(-dl beta(t)) and P(du beta(t))
    t = np.array([0.01, 0.5, 3.0])
    lo_t, hi_t = perf.bounds(t)
    beta = (b0 * iota - 0.1 * b0 * iota) * np.exp(-t) + 0.1 * b0 * iota
    np.testing.assert_allclose(lo_t, [P(function, -dl * b) for b in beta], rtol=1e-12)
    np.testing.assert_allclose(hi_t, [P(function, du * b) for b in beta], rtol=1e-12)
    # zeta = P^{-1}(e)/beta0 lies inside (-delta_lower, delta_upper) for e inside the bound
    for e in (0.0, 0.5 * max(lo, -1e6), 0.5 * min(hi, 1e6)):
        z = float(perf.transform(NUMPY, np.float64(e), 0.0).zeta)
        assert -dl < z < du


@pytest.mark.parametrize("function", ["sqrt", "tan"])
def test_constraint_kinds_from_scenario(function: str) -> None:
    """The same four cases as performance parameters of one scenario (per-edge overrides)."""
    iota = IOTA[function]
    rng = np.random.default_rng(3)
    raw = scenario_dict(rng, agents=len(CONSTRAINT_CASES) + 1, kind="tree", function=function)
    raw["performance"].update(delta_lower=0.5, delta_upper=0.5, beta0=iota, beta_inf=0.1)
    raw["performance"]["edges"] = [
        {"edge": k, "delta_lower": dl, "delta_upper": du, "beta0": b0 * iota}
        for k, (dl, du, b0, *_) in enumerate(CONSTRAINT_CASES, start=1)]
    scn = parse(raw, "<kinds>")
    report = design_report(scn)
    for k, (p, case) in enumerate(zip(scn.performance, CONSTRAINT_CASES, strict=True), start=1):
        kind, lo_global, hi_global = case[3:]
        assert p.function == function
        assert p.kind == kind
        lo, hi = (float(v) for v in p.bounds(0.0))
        assert (lo == -math.inf) == lo_global
        assert (hi == math.inf) == hi_global
        (line,) = [x for x in report.text.splitlines() if x.strip().startswith(f"edge {k} [")]
        assert f": {kind} " in line
        assert line.endswith(f"({'-inf' if lo_global else f'{lo:.6g}'}, "
                             f"{'inf' if hi_global else f'{hi:.6g}'})")
    # a TOML round trip keeps pi/2 exact, so tan's global case survives a file
    assert tomllib.loads(to_toml(raw))["performance"]["beta0"] == iota


# --- the gain condition in the report --------------------------------------------------------


def low_gain_raw(c2: float) -> dict:
    raw = raw_preset(ROOT / "scenarios/paper_tree_global.toml")
    raw["name"] = "low_gain"
    raw["control"]["gains"] = [2.0, c2]  # threshold 3.618 / (4 * 2 * 0.19098) = 2.36803
    return raw


def test_gain_condition_threshold_in_report() -> None:
    lam = 2 - 2 * np.cos(np.arange(1, 5) * np.pi / 5)  # Et'Et of the path; L_e^s = Et'Et / 2
    threshold = lam[-1] / (4 * 2.0 * lam[0] / 2)
    above = design_report(parse(low_gain_raw(threshold * (1 + 1e-6)), "<above>"))
    below = design_report(parse(low_gain_raw(threshold * (1 - 1e-6)), "<below>"))
    assert above.gain_condition_holds and above.warnings == ()
    assert not below.gain_condition_holds and len(below.warnings) == 1
    assert f"= {threshold:.6g};" in below.text


# Regression: codegen/graph.py SensingGraph.gain_condition (seen through design.py): on a directed
# spanning tree where L_e^s is indefinite (an agent with >= 5 outgoing edges fed by another
# edge, see tests/test_graph.py) the report prints a negative threshold, says "holds" and
# "L_e^s positive definite, eigenvalues in [-0.118034, ...]".
def test_report_where_lemma1_fails() -> None:
    raw = scenario_dict(np.random.default_rng(5), agents=7, kind="tree", asymmetric=False)
    raw["graph"]["edges"] = [[1, 2], [2, 3], [2, 4], [2, 5], [2, 6], [2, 7]]
    report = design_report(parse(raw, "<star>"))
    assert not report.gain_condition_holds
    assert "L_e^s positive definite" not in report.text


# --- the command line ------------------------------------------------------------------------


def test_cli_check_presets_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    generated = ROOT / "generated"
    before = sorted(p.name for p in generated.iterdir()) if generated.exists() else None
    result = run_cli(*PRESETS, "--check", "--out", out)
    assert result.returncode == 0, result.stderr
    for name in PRESET_IDS:
        assert f"{name} (" in result.stdout
    assert result.stdout.count("gain condition (sufficient)") == len(PRESETS)
    assert result.stdout.count("initial constraint: FAILS") == len(INFEASIBLE_PRESETS)
    assert result.stderr == ""
    assert not out.exists()
    if before is not None:  # other tools may add folders; the presets' must not appear
        after = {p.name for p in generated.iterdir()}
        assert not (after - set(before)) & set(PRESET_IDS)
    # the default --out (generated/ under the working directory) is left alone as well
    default = run_cli(*PRESETS, "--check", cwd=tmp_path)
    assert default.returncode == 0, default.stderr
    assert default.stdout.replace(str(ROOT) + "/", "") == result.stdout.replace(
        str(ROOT) + "/", "")
    assert list(tmp_path.iterdir()) == []


def test_cli_check_low_gain(tmp_path: Path) -> None:
    path = tmp_path / "low_gain.toml"
    path.write_text(to_toml(low_gain_raw(2.0)))
    result = run_cli(path, "--check")
    assert result.returncode == 0, result.stderr
    (line,) = [x for x in result.stdout.splitlines() if "gain condition" in x]
    assert "FAILS" in line and "2.36803" in line
    assert "initial constraint: holds" in result.stdout
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("warning: ")
    assert "control.gains" in lines[0] and str(path) in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["low_gain.toml"]

"""The consensus-error baseline (SPEC section 6, codegen.consensus), checked against what it
must satisfy:

1. compiled C equals CasADi (>= 200 inputs per agent inside every funnel, 200 more anywhere;
   presets and random graphs, n = 2..4, d = 1..3; double to 1e-12, float within a
   conditioning bound), strict flags, no heap or writable globals, every symbol prefixed;
2. its own guarantee: on every shipped preset whose start is inside the consensus funnels the
   consensus errors (computed here in the classic form sum_j (delta_i - delta_j)) stay inside
   them, and xi_2..xi_n inside theirs, along the closed loop on dense output; the presets
   whose start is outside are reported by ``initial_violations``;
3. a constructed undirected path where the middle edge's error cancels inside both of its
   agents' consensus errors: the baseline keeps every consensus funnel and leaves that edge's
   funnel, the paper's edge controller keeps it on the same scenario;
4. a directed tree with symmetric bounds: eps_i = -e~_k, so the baseline keeps every edge funnel;
5. the margin output: <= 0 outside a consensus funnel, NaN for any NaN input or t < 0, +inf
   for an agent without edges.

Closed loops use tests/closed_loop.py (scipy DOP853 over the symbolic CasADi controllers), not
the product's C harness. Everything is written under tmp_path; measured numbers are printed at
the end of the module.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import casadi as ca
import factory
import numpy as np
import pytest
from closed_loop import ClosedLoop, formation_positions
from factory import scenario_dict
from scipy.integrate import solve_ivp
from test_cexport import (
    C_DOUBLE_RTOL,
    CC,
    DEFINED,
    FLOAT_COND_FACTOR,
    FLOAT_STRICT,
    HEAP,
    STRICT,
    U32,
    WRITABLE,
    Inputs,
    beta_of,
    bounds_of,
    condition,
    evaluate,
    evaluate_float,
    expected_neighbours,
    nm,
    normwise,
    perf_P,
    place_neighbour,
    require_ok,
    run,
    run_all,
)

from codegen import backstepping, consensus, export
from codegen.design import design_report
from codegen.scenario import Scenario, load, parse

# ---------------------------------------------------------------------- named tolerances
#: closed-loop integration of the checks 2-4 (DOP853), the product's sim defaults: the funnel
#: margins asserted are >= 1e-3 (normalised), far above the dense-output error (~1e-8).
RTOL, ATOL = 1e-8, 1e-10
#: dense-output samples per accepted step, as sim/ checks (8 interior points).
SAMPLES_PER_STEP = 8
#: eps recomputed here in the classic form vs the controller's internal eps: the same sum in
#: another order, of O(1) terms (measured <= 4e-16).
EPS_ATOL = 1e-12
#: a directed tree with symmetric bounds: the baseline's consensus margin IS the incoming
#: edge's margin (eps_i = -e~_k, zeta is odd); only rounding differs (measured <= 2e-16).
MIRROR_ATOL = 1e-12
#: random inputs per agent and per set for C vs CasADi (the brief: >= 200).
SAMPLES = 200

ROOT = Path(__file__).resolve().parents[1]
SCENARIO_DIR = ROOT / "scenarios"
# the baseline is a fixed-formation design (moving scenarios are refused: tests/test_moving.py)
PRESETS = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")
                 if not load(p).moving)
PAPER = [p for p in PRESETS if p.startswith("paper_")]
#: random scenarios for the C checks: n = 2..4, d = 1..3, every graph kind, both performance
#: functions and regressors, asymmetric and global bounds, a root with nu = 0; exported with a
#: symbol prefix so that prefixing is checked too.
RANDOM_CASES: dict[str, dict[str, Any]] = {
    "base_n2_tree_sqrt": dict(agents=3, order=2, dim=1, kind="tree", function="sqrt",
                              regressor="friction", asymmetric=True),
    "base_n3_cycle_tan": dict(agents=4, order=3, dim=2, kind="cycle", function="tan",
                              regressor="none", asymmetric=True),
    "base_n4_undirected_sqrt": dict(agents=5, order=4, dim=3, kind="undirected",
                                    function="sqrt", regressor="friction", asymmetric=True),
    "base_n3_undirected_tan_global": dict(agents=4, order=3, dim=2, kind="undirected",
                                          function="tan", regressor="friction",
                                          asymmetric=False),
    "base_n4_tree_tan_none": dict(agents=4, order=4, dim=2, kind="tree", function="tan",
                                  regressor="none", asymmetric=True),
    "base_n2_cycle_sqrt_global": dict(agents=3, order=2, dim=3, kind="cycle", function="sqrt",
                                      regressor="friction", asymmetric=False),
}
RANDOM_PREFIX = "base_"
ALL_KEYS = (*PAPER, *RANDOM_CASES)
REALS = ("double", "float")


# ---------------------------------------------------------------------- measurements report
_NOTES: list[str] = []


@pytest.fixture(scope="module", autouse=True)
def _print_measurements(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    reporter = request.config.pluginmanager.getplugin("terminalreporter")
    capture = request.config.pluginmanager.getplugin("capturemanager")
    if reporter is None or capture is None or not _NOTES:
        return
    with capture.global_and_fixture_disabled():
        reporter.write_line("")
        reporter.write_sep("-", "consensus baseline: measured")
        for note in _NOTES:
            reporter.write_line(note)


# ---------------------------------------------------------------------- scenarios
def entry(key: str) -> tuple[dict[str, Any], Scenario]:
    """(raw TOML-shaped dict, Scenario) of a shipped preset or a random case."""
    return factory.entry(key, RANDOM_CASES)


def funnel_of(raw: dict[str, Any]) -> SimpleNamespace:
    """The [performance] table of a scenario file (its defaults), read from the file's data,
    not from codegen: the funnel SPEC section 6 puts on every consensus error."""
    table = raw["performance"]
    return SimpleNamespace(**{k: table[k] for k in ("function", "delta_lower", "delta_upper",
                                                    "beta0", "beta_inf", "decay")},
                           beta_expr=table.get("beta"))  # a funnel formula (none in presets)


IOTA = {"sqrt": 1.0, "tan": math.pi / 2}


def xi_funnel_of(raw: dict[str, Any]) -> SimpleNamespace:
    """The documented rule for xi_2..xi_n: the consensus funnel made global."""
    f = funnel_of(raw)
    return SimpleNamespace(function=f.function, delta_lower=1.0, delta_upper=1.0,
                           beta0=IOTA[f.function], beta_inf=f.beta_inf, decay=f.decay,
                           beta_expr=None)


def classic_eps(scn: Scenario, positions: np.ndarray) -> np.ndarray:
    """eps_i = sum_{j in N_i} (delta_i - delta_j), delta = x - p (the formation), for positions
    (..., N, d): the textbook consensus error, from the edge list (not codegen's matrices)."""
    delta = positions - formation_positions(scn)
    eps = np.zeros_like(delta)
    for i in range(1, scn.agents + 1):
        for j in expected_neighbours(scn, i)[0]:
            eps[..., i - 1, :] += delta[..., i - 1, :] - delta[..., j - 1, :]
    return eps


def inside(value: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """lower < value < upper, an infinite bound always holding."""
    return (~np.isfinite(lower) | (value > lower)) & (~np.isfinite(upper) | (value < upper))


def initially_outside(scn: Scenario, raw: dict[str, Any]) -> set[tuple[int, int]]:
    """(agent, axis) pairs whose classic eps(0) is outside the consensus funnel at t = 0."""
    eps = classic_eps(scn, np.asarray(scn.initial_positions, dtype=float))
    lower, upper = bounds_of(funnel_of(raw), 0.0)
    found = set()
    for i in range(1, scn.agents + 1):
        if expected_neighbours(scn, i)[1]:
            for a in range(scn.dim):
                if not inside(eps[i - 1, a], lower, upper):
                    found.add((i, a + 1))
    return found


# ---------------------------------------------------------------------- building the C
@dataclass(frozen=True)
class Built:
    """One scenario's baseline C, written, compiled (strict flags) and linked under tmp."""

    key: str
    scn: Scenario
    gen: export.GeneratedSet
    directory: Path
    objects: dict[int, Path]
    library: Path
    prefix: str


def _build(root: Path, key: str, real: str) -> Built:
    scn = entry(key)[1]
    prefix = RANDOM_PREFIX if key in RANDOM_CASES else ""
    gen = export.generate(scn, export.ExportOptions(real=real, prefix=prefix,
                                                    controller="consensus"))
    assert gen.name == f"{scn.name}_consensus"
    d = export.write(gen, root / f"{key}-{real}").directory
    flags = [*export.CFLAGS.split(), "-fPIC", *(FLOAT_STRICT if real == "float" else [])]
    objects = {c.agent: d / f"{c.function.name()}.o" for c in gen.controllers}
    commands = [[CC, *flags, "-c", d / f"{c.function.name()}.c", "-o", objects[c.agent]]
                for c in gen.controllers]
    # and every .c, the firmware example included, as given (-O0) with the strict flags
    commands += [[CC, *STRICT, *(FLOAT_STRICT if real == "float" else []), "-c", src,
                  "-o", src.with_suffix(".strict.o")] for src in sorted(d.glob("*.c"))]
    require_ok(run_all(commands), f"compiling the baseline of {key} ({real})")
    library = d / f"lib{scn.name}_consensus.so"
    require_ok([run([CC, "-shared", "-o", library, *objects.values(), "-lm"])],
               f"linking {library.name}")
    return Built(key, scn, gen, d, objects, library, prefix)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str, str], Built]:
    root = tmp_path_factory.mktemp("consensus")
    cache: dict[tuple[str, str], Built] = {}

    def get(key: str, real: str = "double") -> Built:
        if (key, real) not in cache:
            cache[key, real] = _build(root, key, real)
        return cache[key, real]
    return get


# ---------------------------------------------------------------------- inputs
def rng_for(*key: Any) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def draw(scn: Scenario, raw: dict[str, Any], ctrl: Any, rng: np.random.Generator, count: int,
         frac: float = 0.8, spread: float = 1.0, chain: str = "inside",
         outside: bool = False, t: np.ndarray | None = None) -> Inputs:
    """Random inputs of one agent. Each used edge gets an error with zeta uniform in
    (-frac delta_lower, frac delta_upper) of its own bound; then the first edge is moved so
    that eps_i (every axis) has zeta uniform in the same fraction of the consensus funnel, or,
    with ``outside``, one random axis beyond a finite consensus bound. ``chain="inside"``:
    x_{i,q} = alpha_{q-1} + P(zeta beta_xi(t)) with zeta uniform in (-frac, frac), so every
    xi_q is inside its funnel too; "any": x_{i,q} uniform in +-spread. Neighbours' higher
    states and theta_hat: uniform in +-spread. Times: ``t``, or uniform over the duration
    with t = 0 first."""
    n, d, nu = scn.order, scn.dim, scn.nu
    assert len(ctrl.neighbours) == len(ctrl.edges), "one used edge per neighbour"
    if t is None:
        t = rng.uniform(0.0, scn.duration, count)
        t[0] = 0.0
    t = np.array(t, dtype=float)
    x = np.zeros((count, n, d))
    x[:, 0] = rng.normal(size=(count, d))
    x[:, 1:] = rng.uniform(-spread, spread, (count, n - 1, d))
    nb = np.zeros((count, len(ctrl.neighbours), n, d))
    nb[:, :, 1:] = rng.uniform(-spread, spread, (count, len(ctrl.neighbours), n - 1, d))
    inp = Inputs(t, x.reshape(count, -1), nb.reshape(count, -1),
                 rng.uniform(-spread, spread, (count, nu)))
    if ctrl.edges:
        funnel = funnel_of(raw)
        sign = {k1: -1.0 if scn.edges[k1 - 1][1] == ctrl.agent else 1.0 for k1 in ctrl.edges}
        if scn.directed:
            assert all(s == -1.0 for s in sign.values())
        errors = {}
        for k1 in ctrl.edges:
            p = scn.performance[k1 - 1]
            zeta = rng.uniform(-frac * p.delta_lower, frac * p.delta_upper, (count, d))
            errors[k1] = perf_P(p.function, zeta * beta_of(p, t)[:, None])
        zeta = rng.uniform(-frac * funnel.delta_lower, frac * funnel.delta_upper, (count, d))
        target = perf_P(funnel.function, zeta * beta_of(funnel, t)[:, None])
        if outside:
            lower, upper = bounds_of(funnel, t)
            for s in range(count):
                sides = [b for b in (lower[s], upper[s]) if math.isfinite(b)]
                assert sides, "outside needs a finite consensus bound: t > 0 or not global"
                bound = sides[int(rng.integers(len(sides)))]
                beyond = rng.uniform(0.05, 2.0) * (1 + abs(bound))
                target[s, int(rng.integers(d))] = bound + beyond if bound == upper[s] \
                    else bound - beyond
        first, *rest = ctrl.edges
        others = sum((sign[k1] * errors[k1] for k1 in rest), np.zeros((count, d)))
        errors[first] = (target - others) / sign[first]
        for k1, e in errors.items():
            place_neighbour(scn, ctrl, inp, k1, e)
    if chain == "inside":
        xi_funnel = xi_funnel_of(raw)
        for q in range(2, n + 1):
            alpha = np.array(ctrl.internals.map(count)(*inp.casadi_args())[4]).T  # (K, n d)
            zeta = rng.uniform(-frac, frac, (count, d))
            xi = perf_P(xi_funnel.function, zeta * beta_of(xi_funnel, t)[:, None])
            inp.x[:, (q - 1) * d:q * d] = alpha[:, (q - 2) * d:(q - 1) * d] + xi
    return inp


# ====================================================================== 1. C vs CasADi
@pytest.mark.parametrize("key", ALL_KEYS)
def test_double_c_matches_casadi(built: Callable[..., Built], key: str) -> None:
    """Inside every funnel (200) and with arbitrary chain states (200): normwise 1e-12."""
    b = built(key)
    raw = entry(key)[0]
    worst = 0.0
    for ctrl in b.gen.controllers:
        f = ctrl.function
        c_fn = ca.external(f.name(), str(b.library))
        for chain in ("inside", "any"):
            inp = draw(b.scn, raw, ctrl, rng_for(key, ctrl.agent, chain), SAMPLES, chain=chain)
            py, c = evaluate(f, inp), evaluate(c_fn, inp)
            if chain == "inside":
                assert np.isfinite(py[0]).all(), "inside every funnel u is finite"
                assert np.all(py[2] > 0), "inside the consensus funnel the margin is positive"
            for o, name in enumerate(("u", "theta_hat_dot", "margin")):
                err = normwise(c[o], py[o])
                k = int(np.argmax(err)) if len(err) else 0
                worst = max(worst, float(err.max(initial=0.0)))
                assert err.max(initial=0.0) <= C_DOUBLE_RTOL, (
                    f"{key} agent {ctrl.agent} ({chain}): {name} differs by {err[k]:.3e} at "
                    f"row {k}: C {c[o][k]} vs CasADi {py[o][k]}")
            assert np.all(py[1] == 0) and np.all(c[1] == 0), "no adaptation"
    _NOTES.append(f"double C vs CasADi {key}: worst normwise {worst:.3e}")


@pytest.mark.parametrize("key", ALL_KEYS)
def test_float_c_matches_casadi(built: Callable[..., Built], key: str) -> None:
    """float C vs double CasADi at the same float-rounded inputs inside every funnel: within
    FLOAT_COND_FACTOR max(1, kappa) U32 (test_cexport's bound), u and margin."""
    b = built(key, "float")
    raw = entry(key)[0]
    worst = 0.0
    for ctrl in b.gen.controllers:
        inp = draw(b.scn, raw, ctrl, rng_for(key, ctrl.agent, "float"), SAMPLES, frac=0.5,
                   spread=0.5).float32()
        py = evaluate(ctrl.function, inp)
        c = evaluate_float(b.library, ctrl.function, inp)
        kappas = condition(ctrl.function, inp, py)
        for o, name in ((0, "u"), (2, "margin")):
            if not ctrl.edges and o == 2:
                assert np.all(c[2] == np.inf) and np.all(py[2] == np.inf)
                continue
            err = normwise(c[o], py[o]) if o == 0 else np.abs(c[2][:, 0] - py[2][:, 0])
            ratio = err / (np.maximum(1.0, kappas[o]) * U32)
            k = int(np.argmax(ratio))
            worst = max(worst, float(ratio.max()))
            assert ratio.max() <= FLOAT_COND_FACTOR, (
                f"{key} agent {ctrl.agent}: float {name} error {err[k]:.3e} is "
                f"{ratio[k]:.1f} kappa U32 (kappa {kappas[o][k]:.3g}) at row {k}")
        assert np.all(c[1] == 0)
    _NOTES.append(f"float C vs CasADi {key}: worst error / (kappa U32) {worst:.2f}")


def test_random_cases_cover_the_brief() -> None:
    """The random scenarios span n = 2..4, d = 1..3, every graph kind, both functions, a root
    with nu = 0, asymmetric and global bounds."""
    scns = [entry(k)[1] for k in RANDOM_CASES]
    assert {s.order for s in scns} == {2, 3, 4}
    assert {s.dim for s in scns} == {1, 2, 3}
    assert {s.graph.kind for s in scns} == {"directed spanning tree", "directed cycle",
                                            "connected undirected graph"}
    assert {s.performance[0].function for s in scns} == {"sqrt", "tan"}
    assert any(s.nu == 0 and any(not s.graph.used_edges(i) for i in range(1, s.agents + 1))
               for s in scns)
    assert {p.kind for s in scns for p in s.performance} >= {"global", "asymmetric"}


# ====================================================================== strict C, heap, names
@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", ALL_KEYS)
def test_objects_clean(built: Callable[..., Built], key: str, real: str) -> None:
    """Built with the strict flags (the fixture fails otherwise); no heap, no writable data,
    every defined symbol <prefix>agent_<i> or <prefix>agent_<i>_..."""
    b = built(key, real)
    for agent, obj in b.objects.items():
        name = f"{b.prefix}agent_{agent}"
        symbols = nm(obj)
        assert ("T", name) in symbols
        assert not {s for _, s in nm(obj, "-u")} & HEAP, f"{obj.name} uses the heap"
        assert not [s for t, s in symbols if t in WRITABLE], f"{obj.name}: writable globals"
        foreign = [s for t, s in symbols if t in DEFINED
                   and not s.startswith(".L") and s != name and not s.startswith(name + "_")]
        assert not foreign, f"{obj.name} defines {foreign}"


# ====================================================================== closed loops
@dataclass(frozen=True)
class Run:
    """A closed loop on dense output: times (K,), states (ny, K), positions (K, N, d), the
    loop and its signals (n_signals, K)."""

    loop: ClosedLoop
    ts: np.ndarray
    ys: np.ndarray  # (ny, K)
    positions: np.ndarray
    signals: np.ndarray
    rhs_evals: int

    def named(self, agent: int, key: str) -> np.ndarray:
        return self.loop.named(self.signals, agent, key)


def simulate(scn: Scenario, build_all: Callable[..., Any]) -> Run:
    """DOP853 over [0, duration] with the symbolic controllers, sampled SAMPLES_PER_STEP
    times per accepted step."""
    loop = ClosedLoop(scn, build_all=build_all)
    sol = solve_ivp(loop.ydot, (0.0, scn.duration), loop.initial(), method="DOP853",
                    rtol=RTOL, atol=ATOL, dense_output=True)
    assert sol.success, sol.message
    ts = np.concatenate([np.linspace(a, b, SAMPLES_PER_STEP + 1)[:-1]
                         for a, b in zip(sol.t[:-1], sol.t[1:], strict=True)] + [sol.t[-1:]])
    ys = sol.sol(ts)
    positions = np.stack([loop.unpack(ys[:, k])[0][:, 0] for k in range(ts.size)])
    return Run(loop, ts, ys, positions, loop.signal_vector(ts, ys), int(sol.nfev))


def edge_margins(scn: Scenario, positions: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """(K, m, d) normalised edge margins min(zeta + delta_lower, delta_upper - zeta) /
    (delta_lower + delta_upper) (SPEC section 4's), from positions, numpy only."""
    errors = scn.edge_errors(positions)
    out = np.empty_like(errors)
    for k, p in enumerate(scn.performance):
        eta = errors[:, k] / np.sqrt(1 + errors[:, k] ** 2) if p.function == "sqrt" \
            else np.arctan(errors[:, k])
        zeta = eta / beta_of(p, ts)[:, None]
        out[:, k] = np.minimum(zeta + p.delta_lower, p.delta_upper - zeta) \
            / (p.delta_lower + p.delta_upper)
    return out


def consensus_check(scn: Scenario, raw: dict[str, Any], r: Run) -> float:
    """Assert every consensus error and every xi_q inside its funnel at every sample; return
    the smallest normalised consensus margin."""
    funnel, xi_funnel = funnel_of(raw), xi_funnel_of(raw)
    eps = classic_eps(scn, r.positions)  # (K, N, d)
    lower, upper = bounds_of(funnel, r.ts)
    worst = math.inf
    for i in range(1, scn.agents + 1):
        if not expected_neighbours(scn, i)[1]:
            assert np.all(r.named(i, "margin") == np.inf), f"agent {i}: no edge, margin +inf"
            continue
        assert np.allclose(r.named(i, "eps").T, eps[:, i - 1], rtol=0, atol=EPS_ATOL)
        ok = inside(eps[:, i - 1], lower[:, None], upper[:, None])
        if not ok.all():
            k, a = np.argwhere(~ok)[0]
            pytest.fail(f"{scn.name}: agent {i} axis {a + 1} leaves its consensus funnel at "
                        f"t = {r.ts[k]:.6g}: eps = {eps[k, i - 1, a]:.6g} outside "
                        f"({lower[k]:.6g}, {upper[k]:.6g})", pytrace=False)
        zeta = r.named(i, "zeta_eps").T
        norm = np.minimum(zeta + funnel.delta_lower, funnel.delta_upper - zeta) \
            / (funnel.delta_lower + funnel.delta_upper)
        worst = min(worst, float(norm.min()))
        assert np.all(r.named(i, "margin") > 0)
    for i in range(1, scn.agents + 1):  # xi_2..xi_n inside the global-at-t=0 funnels
        zeta_xi = r.named(i, "zeta_xi")
        assert np.all(np.abs(zeta_xi) < xi_funnel.delta_upper), (
            f"{scn.name}: agent {i} leaves a xi funnel, max |zeta| {np.abs(zeta_xi).max()}")
    return worst


FEASIBLE = [p for p in PRESETS if not initially_outside(entry(p)[1], entry(p)[0])]


def test_funnels_follow_the_documented_rule() -> None:
    """The consensus funnel is the file's [performance] table (octahedron_3d: despite its
    per-edge override); the xi funnels are it made global; when overrides outnumber the
    default, the bound most edges share is used (ties: the lowest edge number)."""
    for p in PRESETS:
        raw, scn = entry(p)
        assert vars(funnel_of(raw)) == vars(consensus.consensus_performance(scn)), p
        assert vars(xi_funnel_of(raw)) == vars(consensus.xi_performance(scn)), p
    raw = entry("paper_undirected_global")[0]
    overridden = {**raw, "performance": {**raw["performance"], "edges": [
        {"edge": k, "delta_lower": 0.5} for k in (2, 3, 4)]}}
    assert consensus.consensus_performance(parse(overridden, "<x>")).delta_lower == 0.5
    tie = {**raw, "performance": {**raw["performance"], "edges": [
        {"edge": 1, "delta_lower": 0.5}, {"edge": 2, "delta_lower": 0.5},
        {"edge": 3, "delta_lower": 0.6}]}}  # 0.5, 0.5, 0.6, 1, 1: 0.5 (edge 1) and 1 tie
    assert consensus.consensus_performance(parse(tie, "<x>")).delta_lower == 0.5


def test_initial_violations_are_reported() -> None:
    """consensus.initial_violations names exactly the (agent, axis) pairs outside the
    consensus funnel at t = 0 (classic eps, the file's [performance] table). Of the paper's
    presets two start outside: the asymmetric tree as printed (edge-infeasible too) and the
    asymmetric undirected graph, which is edge-feasible: its edge errors are inside, their sums
    at agents 3 and 4 are not (octahedron_3d's agent 6 likewise)."""
    outside = {}
    for p in PRESETS:
        raw, scn = entry(p)
        got = {(v.agent, v.axis) for v in consensus.initial_violations(scn)}
        assert got == initially_outside(scn, raw), p
        for v in consensus.initial_violations(scn):
            lower, upper = bounds_of(funnel_of(raw), 0.0)
            assert (v.lower, v.upper) == (float(lower), float(upper))
            assert v.error == pytest.approx(
                classic_eps(scn, np.asarray(scn.initial_positions))[v.agent - 1, v.axis - 1],
                abs=EPS_ATOL)
        if got:
            outside[p] = sorted(got)
    assert {p for p in outside if p in PAPER} == {"paper_tree_asymmetric",
                                                  "paper_undirected_asymmetric"}
    assert not entry("paper_undirected_asymmetric")[1].initial_violations()
    _NOTES.append(f"consensus funnels violated at t = 0 (agent, axis): {outside}")


@pytest.mark.parametrize("preset", FEASIBLE)
def test_baseline_keeps_its_consensus_funnels(preset: str) -> None:
    """The baseline's own guarantee on every preset that starts inside its consensus funnels:
    every consensus error and every xi_q inside its funnel over the whole duration."""
    raw, scn = entry(preset)
    r = simulate(scn, consensus.build_all)
    worst = consensus_check(scn, raw, r)
    edge = edge_margins(scn, r.positions, r.ts)
    u = max(float(np.abs(r.named(i, "u")).max()) for i in range(1, scn.agents + 1))
    final = float(np.abs(scn.edge_errors(r.positions[-1])).max())
    _NOTES.append(f"baseline {preset}: min normalised consensus margin {worst:.4f}, min "
                  f"normalised edge margin {edge.min():.4f}, max |u| {u:.4g}, final max |e~| "
                  f"{final:.3g}, {r.rhs_evals} rhs")


def test_baseline_keeps_them_on_the_undirected_asymmetric_case_once_inside() -> None:
    """paper_undirected_asymmetric starts outside the consensus funnel only because
    delta_lower = 0.3 is too tight for the sums at agents 3 and 4; with the smallest
    delta_lower that contains them (plus 0.05) the baseline keeps its funnels there too."""
    raw, scn = entry("paper_undirected_asymmetric")
    eps0 = classic_eps(scn, np.asarray(scn.initial_positions, dtype=float))
    f = funnel_of(raw)
    eta = eps0 / np.sqrt(1 + eps0**2)
    needed = float(np.max(-eta / f.beta0))
    assert needed > f.delta_lower
    changed = {**raw, "performance": {**raw["performance"], "delta_lower": needed + 0.05}}
    scn2 = parse(changed, "<undirected asymmetric, wider lower bound>")
    assert not consensus.initial_violations(scn2) and not scn2.initial_violations()
    worst = consensus_check(scn2, changed, simulate(scn2, consensus.build_all))
    _NOTES.append(f"baseline paper_undirected_asymmetric with delta_lower {needed + 0.05:.4f} "
                  f"(needs > {needed:.4f}): min normalised consensus margin {worst:.4f}")


# ---------------------------------------------------------------------- 3. cancellation
def path_scenario() -> dict[str, Any]:
    """Four robots on a line, undirected path 1-2-3-4, symmetric bounds |e~| < P(beta(t)),
    beta 0.9 -> 0.1 at rate 2, started at rest with e~ = (0.35, 0.7, 0.35): every edge well
    inside its funnel (the middle one at zeta = 0.64 of 1) and every consensus error too, since
    the middle edge's error cancels against the outer ones in eps_2 = e~_2 - e~_1 and
    eps_3 = e~_3 - e~_2 (|eps_i| = 0.35 for all four). The gains satisfy the paper's
    sufficient condition for the edge controller."""
    start = [0.0]
    for e in (0.35, 0.7, 0.35):  # e~_k = x_k - x_{k+1} - (p_k - p_{k+1}), p_k = k - 1
        start.append(start[-1] - e + 1.0)
    return {
        "name": "path4_cancellation",
        "system": {"agents": 4, "order": 2, "dim": 1},
        "graph": {"directed": False, "edges": [[1, 2], [2, 3], [3, 4]]},
        "formation": {"positions": [[0.0], [1.0], [2.0], [3.0]]},
        "performance": {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                        "beta0": 0.9, "beta_inf": 0.1, "decay": 2.0},
        "control": {"gains": [0.5, 5.0], "adaptation": 1.0},
        "model": {"regressor": "none"},
        "initial": {"positions": [[v] for v in start]},
        "simulation": {"duration": 3.0},
    }


def test_cancellation_baseline_leaves_an_edge_funnel_edge_controller_keeps_it() -> None:
    """On :func:`path_scenario` the baseline keeps every consensus funnel and leaves the
    funnel of an edge whose error cancels inside both of its agents' eps; the paper's
    controller keeps every edge funnel. Where and when come from the runs themselves."""
    raw = path_scenario()
    scn = parse(raw, "<path4>")
    assert not scn.initial_violations() and not consensus.initial_violations(scn)
    assert design_report(scn).gain_condition_holds

    base = simulate(scn, consensus.build_all)
    base_consensus = consensus_check(scn, raw, base)  # asserts every consensus funnel held
    margins = edge_margins(scn, base.positions, base.ts)  # (K, m, d)
    out = margins <= 0
    assert out.any(), "the baseline should leave an edge funnel here"
    k_first = int(np.argmax(out.any(axis=(1, 2))))
    edge, axis = (int(v) + 1 for v in np.argwhere(out[k_first])[0])
    t_first = float(base.ts[k_first])
    dt = np.diff(base.ts)
    time_outside = float(np.sum(dt * out[:-1, edge - 1, axis - 1]))
    errors = scn.edge_errors(base.positions)
    lower, upper = bounds_of(funnel_of(raw), base.ts)
    excess = float(np.max(np.maximum(lower - errors[:, edge - 1, axis - 1],
                                     errors[:, edge - 1, axis - 1] - upper)))
    assert t_first > 0 and excess > 0

    # the edge left is the one whose error cancels: both its agents use two edges, and at the
    # violation the two terms M_ik e~_k of their eps have opposite signs
    tail, head = scn.edges[edge - 1]
    M = scn.graph.alpha_matrix
    for i in (tail, head):
        used = expected_neighbours(scn, i)[1]
        assert len(used) == 2, f"agent {i} of the violated edge {edge} is a leaf"
        terms = [M[i - 1, k - 1] * errors[k_first, k - 1, axis - 1] for k in used]
        assert terms[0] * terms[1] < 0, f"agent {i}: no cancellation at t = {t_first}"
        eps = classic_eps(scn, base.positions[k_first])[i - 1, axis - 1]
        assert abs(eps) < abs(errors[k_first, edge - 1, axis - 1])
    # the paper's controller evaluated on the baseline's trajectory reads the same violation:
    # its margin output (the edge funnels of its agent) is <= 0 at both agents of that edge
    x, hats = base.loop.unpack(base.ys[:, k_first])
    for ctrl in backstepping.build_all(scn):
        if ctrl.agent in (tail, head):
            args = ClosedLoop.inputs_for(ctrl.neighbours, t_first, x, hats, ctrl.agent)
            assert float(ctrl.function(*args)[2]) <= 0, f"agent {ctrl.agent} at {t_first}"

    edge_run = simulate(scn, backstepping.build_all)
    edge_margin = edge_margins(scn, edge_run.positions, edge_run.ts)
    assert np.all(edge_margin > 0), "the paper's controller keeps every edge funnel"
    own = min(float(edge_run.named(i, "margin").min()) for i in range(1, scn.agents + 1))
    assert own > 0
    _NOTES.append(
        f"cancellation case: baseline leaves edge {edge} axis {axis} at t = {t_first:.4f} s, "
        f"{time_outside:.3f} s outside, worst excess {excess:.4f}, min normalised edge margin "
        f"{margins.min():.4f}; its min normalised consensus margin {base_consensus:.4f}; edge "
        f"controller min normalised margin on edge {edge} "
        f"{edge_margin[:, edge - 1].min():.4f} (all edges {edge_margin.min():.4f})")


# ---------------------------------------------------------------------- 4. symmetric trees
def symmetric_tree(seed: int, order: int, dim: int) -> dict[str, Any]:
    """A random directed spanning tree (tests/factory.py) with symmetric, not global bounds
    (delta_lower = delta_upper), started inside every edge funnel."""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        raw = scenario_dict(rng, agents=5, order=order, dim=dim, kind="tree", function="sqrt")
        raw["name"] = f"tree_symmetric_{seed}"
        table = raw["performance"]
        table["delta_upper"] = table["delta_lower"]
        if not parse(raw, "<tree>").initial_violations():
            return raw
    raise RuntimeError("no feasible draw")


TREES = [("paper_tree_global", None), ("random n = 2, d = 2", (11, 2, 2)),
         ("random n = 3, d = 1", (12, 3, 1))]


@pytest.mark.parametrize(("label", "spec"), TREES, ids=[t[0] for t in TREES])
def test_directed_tree_symmetric_bounds_keeps_every_edge_funnel(label: str, spec: Any) -> None:
    """On a directed tree eps_i = -e~_k (agent i's one incoming edge k), and with symmetric
    bounds the consensus funnel is that edge's funnel mirrored onto itself: the baseline's
    margin is the edge margin, so keeping its own funnels it keeps every edge funnel."""
    raw = entry(label)[0] if spec is None else symmetric_tree(*spec)
    scn = parse(raw, f"<{label}>")
    assert scn.graph.kind == "directed spanning tree"
    assert all(p.delta_lower == p.delta_upper for p in scn.performance)
    r = simulate(scn, consensus.build_all)
    consensus_check(scn, raw, r)
    margins = edge_margins(scn, r.positions, r.ts)
    assert np.all(margins > 0), f"{label}: an edge funnel left, min {margins.min()}"
    for i in range(1, scn.agents + 1):
        used = expected_neighbours(scn, i)[1]
        if used:  # the C's margin, un-normalised, is the incoming edge's margin
            (k,) = used
            p = scn.performance[k - 1]
            own = margins[:, k - 1].min(axis=1) * (p.delta_lower + p.delta_upper)
            assert np.allclose(r.named(i, "margin")[0], own, rtol=0, atol=MIRROR_ATOL)
    _NOTES.append(f"symmetric tree {label}: baseline min normalised edge margin "
                  f"{margins.min():.4f}")


def test_tree_root_holds_its_chain_at_zero() -> None:
    """A tree's root has no consensus error: alpha_1 = 0, u = alpha_n of the xi recursion
    from xi_2 = x_{i,2}; at rest it applies u = 0, and started moving (n = 3) it brings
    x_{i,2..n} to zero inside the xi funnels; its margin is +inf."""
    raw = symmetric_tree(13, 3, 2)
    raw["initial"]["velocities"] = [[0.4, -0.3]] * raw["system"]["agents"]
    scn = parse(raw, "<root>")
    (root,) = [i for i in range(1, scn.agents + 1) if not scn.graph.used_edges(i)]
    ctrl = consensus.build_agent(scn, root)
    assert ctrl.neighbours == () and ctrl.edges == ()
    rng = rng_for("root")
    for t in (0.0, 1.0):  # at rest: no force, whatever its position and estimate
        x = np.concatenate([rng.normal(size=2), np.zeros(4)])
        u, thd, margin = (np.array(v, float).ravel() for v in
                          ctrl.function(t, x, np.zeros(0), rng.normal(size=scn.nu)))
        assert np.all(u == 0) and np.all(thd == 0) and margin[0] == math.inf
    r = simulate(scn, consensus.build_all)
    consensus_check(scn, raw, r)  # includes the root's xi funnels and its +inf margin
    nd = scn.order * scn.dim
    states = r.ys[(root - 1) * nd:root * nd]  # x_root: [x_1 (d); x_2 (d); x_3 (d)]
    start, end = np.abs(states[scn.dim:, 0]).max(), np.abs(states[scn.dim:, -1]).max()
    xi_end = float(bounds_of(xi_funnel_of(raw), scn.duration)[1])
    assert start == pytest.approx(0.4) and end < xi_end, (start, end, xi_end)
    assert np.all(r.named(root, "alpha")[:scn.dim] == 0)  # alpha_1 = 0


# ---------------------------------------------------------------------- 5. the margin output
MARGIN_CASES = ("paper_undirected_asymmetric", "paper_tree_global", "base_n3_cycle_tan",
                "base_n4_tree_tan_none")


@pytest.mark.parametrize("key", MARGIN_CASES)
def test_margin_output(built: Callable[..., Built], key: str) -> None:
    """In CasADi and in the compiled C: <= 0 with a consensus error beyond a bound, > 0
    inside, NaN when t < 0 or any input is NaN, +inf for an agent without edges."""
    b = built(key)
    raw, scn = entry(key)
    for ctrl in b.gen.controllers:
        c_fn = ca.external(ctrl.function.name(), str(b.library))
        rng = rng_for(key, ctrl.agent, "margin")
        t = rng.uniform(0.2, scn.duration, 50)  # t > 0: finite bounds, global ones too
        base = draw(scn, raw, ctrl, rng, len(t), t=t)
        outside = draw(scn, raw, ctrl, rng, len(t), t=t, outside=True) if ctrl.edges else None
        for fn in (ctrl.function, c_fn):
            margin = evaluate(fn, base)[2][:, 0]
            if outside is not None:
                assert np.all(margin > 0)
                assert np.all(evaluate(fn, outside)[2] <= 0), f"{key} agent {ctrl.agent}"
            else:
                assert np.all(margin == np.inf)
            rows = base.rows()
            for col in range(rows.shape[1]):  # NaN anywhere -> NaN
                bad = rows.copy()
                bad[:, col] = np.nan
                got = evaluate(fn, Inputs.from_rows(bad, ctrl.function))[2][:, 0]
                assert np.all(np.isnan(got)), f"{key} agent {ctrl.agent}: NaN in input {col}"
            early = rows.copy()
            early[:, 0] = -rng.uniform(1e-9, 1.0, len(rows))
            assert np.all(np.isnan(evaluate(fn, Inputs.from_rows(early, ctrl.function))[2]))


"""The per-agent C export (SPEC sections 2-3), checked on the compiled code:

1. compiled double C equals the CasADi function it was generated from (>= 200 random inputs
   per agent inside the funnel), float C equals it within a conditioning-based bound;
2. every generated .c (and the firmware example) compiles with the strict C99 flags;
3. no heap, no writable globals, all agents of a scenario link into one binary;
4. every emitted symbol carries the agent's name;
5. headers document the layout, every file carries the banner, the manifest is complete;
6. a sanitizer run with hostile inputs (NaN, +-inf, 1e300, denormals, outside the funnel);
7. determinism (generate, CLI) and atomic output (failures keep a previous folder);
8. golden files: the committed generated/<preset>/ equals a fresh regeneration byte for byte;
9. the firmware example builds with its Makefile, runs, and prints the CasADi values;
10. --alpha-dot forward compiles and matches the taylor C.

Every scenario is generated and compiled once per session (``built`` fixture): each agent
with ``CFLAGS + -fPIC`` into an object, all objects of a scenario linked into ONE shared
library that ``casadi.external("agent_<i>", lib)`` loads. Everything is written under
pytest's tmp_path. Measured worst errors and timings are printed at the end of the module.
"""

from __future__ import annotations

import builtins
import ctypes
import difflib
import fnmatch
import hashlib
import importlib.metadata
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import factory
import numpy as np
import pytest
from factory import write_scenario

import codegen
from codegen import export
from codegen.__main__ import main as cli_main
from codegen.backstepping import AgentController
from codegen.scenario import PERFORMANCE_KEYS, Scenario, load, parse

# ---------------------------------------------------------------------- named tolerances
#: compiled double C vs the CasADi function it came from, normwise per output
#: ||c - py||_inf <= C_DOUBLE_RTOL * max(1, ||py||_inf): the same operation sequence in IEEE
#: double (no -ffast-math, same libm) is bitwise equal on x86-64 (measured 0); 1e-12 leaves
#: room for FMA contraction or another libm (~1e4 ulp of cancellation) on other targets.
C_DOUBLE_RTOL = 1e-12

#: float's unit roundoff.
U32 = 2.0 ** -24

#: float C vs double CasADi (same float-rounded inputs), u and theta_hat_dot:
#: ||c - py||_inf / max(1, ||py||_inf) <= FLOAT_COND_FACTOR * max(1, kappa) * U32, with kappa the
#: componentwise condition number ||(|J| |in|)||_inf / max(1, ||py||_inf) at that input: rounding
#: errors of a stable evaluation are kappa * U32 times a modest growth constant (kappa itself
#: reaches ~2e5 at n = 5); kappa leaves out the float-rounded constants (offsets, gains, bounds),
#: so the constant is measured <= ~14 here; 64 is a 4x margin, a wrong operation misses by >= 1e4.
FLOAT_COND_FACTOR = 64.0


#: random inputs per agent for the C-vs-CasADi comparisons (the brief: >= 200).
SAMPLES = 200

# ---------------------------------------------------------------------- paths and flags
TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
SCENARIO_DIR = ROOT / "scenarios"
GENERATED = ROOT / "generated"
DRIVER = TESTS / "c" / "agent_driver.c"
#: the shipped scenarios (`make regen` regenerates all of them); PAPER: the paper's presets
#: (`make regen` also writes their consensus baseline, generated/<name>_consensus/).
PRESETS = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
PAPER = [p for p in PRESETS if p.startswith("paper_")]
#: the presets of fixed formations: this file's helpers place inputs by constant offsets and
#: the exponential beta; the moving ones (docs/moving-formations.md) are checked by
#: tests/test_moving.py (their golden files here)
FIXED = [p for p in PRESETS if not load(SCENARIO_DIR / f"{p}.toml").moving]
CC = "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
#: --real float claims single precision throughout: no implicit float -> double promotion.
FLOAT_STRICT = ["-Wdouble-promotion"]
SANITIZE = ["-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined",
            "-fno-sanitize-recover=all"]
#: build products that may sit in a committed generated/<name>/ after `make` (see .gitignore).
ARTIFACTS = ("*.o", "*.a", "*.so", "example")
HEAP = {"malloc", "calloc", "realloc", "free", "aligned_alloc", "posix_memalign", "memalign",
        "valloc", "pvalloc", "reallocarray"}
WRITABLE = set("DdBbGgSsC")
DEFINED = set("TtRrDdBbGgSsCWwVvi")
IOTA = {"sqrt": 1.0, "tan": math.pi / 2}

# Random scenarios: N = 2..5, n = 2..6, d = 1..3, every graph kind with both performance
# functions, both regressors, asymmetric and global bounds; rand_n3_tree_none has a root with
# empty x_nbr and nu = 0 (theta_hat and theta_hat_dot empty too).
RANDOM_CASES: dict[str, dict[str, Any]] = {
    "rand_n2_tree_sqrt": dict(agents=2, order=2, dim=1, kind="tree", function="sqrt",
                              regressor="friction", asymmetric=True),
    "rand_n3_cycle_tan": dict(agents=3, order=3, dim=2, kind="cycle", function="tan",
                              regressor="none", asymmetric=True),
    "rand_n4_undirected_sqrt": dict(agents=4, order=4, dim=3, kind="undirected",
                                    function="sqrt", regressor="friction", asymmetric=True),
    "rand_n5_tree_tan": dict(agents=5, order=5, dim=2, kind="tree", function="tan",
                             regressor="friction", asymmetric=True),
    "rand_n2_cycle_sqrt_global": dict(agents=5, order=2, dim=3, kind="cycle", function="sqrt",
                                      regressor="friction", asymmetric=False),
    "rand_n5_undirected_tan": dict(agents=3, order=5, dim=1, kind="undirected",
                                   function="tan", regressor="none", asymmetric=True),
    "rand_n3_tree_none": dict(agents=4, order=3, dim=1, kind="tree", function="sqrt",
                              regressor="none", asymmetric=False),
    "rand_n4_undirected_tan": dict(agents=2, order=4, dim=2, kind="undirected",
                                   function="tan", regressor="friction", asymmetric=True),
    "rand_n6_cycle_sqrt": dict(agents=3, order=6, dim=2, kind="cycle", function="sqrt",
                               regressor="friction", asymmetric=True),
}
#: one random scenario per order n = 2..6 for the --alpha-dot forward comparison.
FORWARD_CASES = ("rand_n2_tree_sqrt", "rand_n3_cycle_tan", "rand_n4_undirected_sqrt",
                 "rand_n5_tree_tan", "rand_n6_cycle_sqrt")
ALL_KEYS = (*FIXED, *RANDOM_CASES)
REALS = ("double", "float")


# ---------------------------------------------------------------------- measurements report
_WORST: dict[str, tuple[float, str]] = {}
_NOTES: list[str] = []


def record(family: str, value: float, where: str) -> None:
    """Keep the largest value per family; printed at the end of the module."""
    if family not in _WORST or value > _WORST[family][0]:
        _WORST[family] = (float(value), where)


@pytest.fixture(scope="module", autouse=True)
def _print_measurements(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    reporter = request.config.pluginmanager.getplugin("terminalreporter")
    capture = request.config.pluginmanager.getplugin("capturemanager")
    if reporter is None or capture is None or not (_WORST or _NOTES):
        return
    with capture.global_and_fixture_disabled():
        reporter.write_line("")
        reporter.write_sep("-", "C export: worst measured errors and timings")
        for family in sorted(_WORST):
            value, where = _WORST[family]
            reporter.write_line(f"{family:44s} {value:10.3e}  {where}")
        for note in _NOTES:
            reporter.write_line(note)


# ---------------------------------------------------------------------- scenarios
def scenario_entry(key: str) -> tuple[dict[str, Any], Scenario]:
    """(raw TOML-shaped dict, validated Scenario) of a preset or a random case."""
    return factory.entry(key, RANDOM_CASES, feasible=True)


def scenario(key: str) -> Scenario:
    return scenario_entry(key)[1]


def expected_neighbours(scn: Scenario, agent: int) -> tuple[list[int], list[int]]:
    """SPEC section 2's N_i (ascending) and the 1-based edges agent i uses, from the edge list."""
    if scn.directed:
        used = [k for k, (_, j) in enumerate(scn.edges, 1) if j == agent]
    else:
        used = [k for k, e in enumerate(scn.edges, 1) if agent in e]
    others = sorted({a for k in used for a in scn.edges[k - 1] if a != agent})
    return others, used


# ---------------------------------------------------------------------- building
def run(cmd: list[Any], **kwargs: Any) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kwargs)


def run_all(commands: list[list[Any]]) -> list[subprocess.CompletedProcess]:
    """Run independent compiler commands in parallel (one per core)."""
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        return list(pool.map(run, commands))


def require_ok(procs: list[subprocess.CompletedProcess], what: str) -> None:
    bad = [p for p in procs if p.returncode != 0]
    if bad:
        pytest.fail(f"{what}: {len(bad)} command(s) failed\n" + "\n\n".join(
            f"$ {' '.join(p.args)}\n{p.stderr[-3000:]}" for p in bad), pytrace=False)


@dataclass(frozen=True)
class Built:
    """One scenario's C export written, compiled and linked (under tmp_path)."""

    key: str
    scn: Scenario
    gen: export.GeneratedSet
    directory: Path
    objects: dict[int, Path]
    library: Path
    real: str
    method: str
    seconds: float

    def controller(self, agent: int) -> AgentController:
        return self.gen.controllers[agent - 1]

    def sources(self) -> list[Path]:
        return sorted(self.directory.glob("*.c"))


def _build(root: Path, key: str, real: str, method: str) -> Built:
    scn = scenario(key)
    start = time.perf_counter()
    gen = export.generate(scn, export.ExportOptions(method, real))
    written = export.write(gen, root / f"{key}-{real}-{method}")
    d = written.directory
    flags = [*export.CFLAGS.split(), "-fPIC", *(FLOAT_STRICT if real == "float" else [])]
    objects = {c.agent: d / f"agent_{c.agent}.o" for c in gen.controllers}
    require_ok(run_all([[CC, *flags, "-c", d / f"agent_{i}.c", "-o", o]
                        for i, o in objects.items()]), f"compiling {key} ({real}, {method})")
    library = d / f"lib{scn.name}.so"
    require_ok([run([CC, "-shared", "-o", library, *objects.values(), "-lm"])],
               f"linking {library.name}")
    return Built(key, scn, gen, d, objects, library, real, method, time.perf_counter() - start)


@pytest.fixture(scope="session")
def built(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Built]:
    """built(key, real="double", method="taylor"): generated, compiled and linked once."""
    root = tmp_path_factory.mktemp("cexport")
    cache: dict[tuple[str, str, str], Built] = {}

    def get(key: str, real: str = "double", method: str = "taylor") -> Built:
        if (key, real, method) not in cache:
            cache[key, real, method] = _build(root, key, real, method)
        return cache[key, real, method]
    return get


# ---------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class Inputs:
    """K input vectors of one agent, one row each."""

    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, n d)
    x_nbr: np.ndarray  # (K, |N_i| n d)
    theta_hat: np.ndarray  # (K, nu)

    def __len__(self) -> int:
        return len(self.t)

    def rows(self) -> np.ndarray:
        return np.hstack([self.t[:, None], self.x, self.x_nbr, self.theta_hat])

    @classmethod
    def from_rows(cls, rows: np.ndarray, f: ca.Function) -> Inputs:
        cuts = np.cumsum([f.nnz_in(k) for k in range(4)])[:-1]
        t, x, x_nbr, th = np.split(np.asarray(rows, dtype=float), cuts, axis=1)
        return cls(t[:, 0].copy(), x, x_nbr, th)

    def float32(self) -> Inputs:
        """Rounded to float (values, not type: CasADi and the driver still read doubles)."""
        with np.errstate(over="ignore"):
            return Inputs(*(np.asarray(a, np.float32).astype(float) for a in
                            (self.t, self.x, self.x_nbr, self.theta_hat)))

    def casadi_args(self) -> list[np.ndarray]:
        return [self.t[None, :], self.x.T, self.x_nbr.T, self.theta_hat.T]


def beta_of(p: Any, t: Any) -> np.ndarray:
    with np.errstate(all="ignore"):
        return (p.beta0 - p.beta_inf) * np.exp(-p.decay * np.asarray(t, float)) + p.beta_inf


def perf_P(function: str, y: np.ndarray) -> np.ndarray:
    return y / np.sqrt(1 - y * y) if function == "sqrt" else np.tan(y)


def perf_P_inv(function: str, e: np.ndarray) -> np.ndarray:
    """P^{-1} accurate for every e, including +-inf and |e| > 1e154 (no e^2)."""
    e = np.asarray(e, dtype=float)
    with np.errstate(all="ignore"):
        if function == "sqrt":
            return np.where(np.isinf(e), np.sign(e), e / np.hypot(1.0, e))
        return np.arctan(e)


def bounds_of(p: Any, t: Any) -> tuple[np.ndarray, np.ndarray]:
    """(P(-delta_lower beta(t)), P(delta_upper beta(t))), -+inf where delta beta >= iota."""
    beta = beta_of(p, t)
    iota = IOTA[p.function]
    with np.errstate(all="ignore"):
        lower = np.where(p.delta_lower * beta >= iota, -np.inf,
                         perf_P(p.function, -np.minimum(p.delta_lower * beta, iota)))
        upper = np.where(p.delta_upper * beta >= iota, np.inf,
                         perf_P(p.function, np.minimum(p.delta_upper * beta, iota)))
    return lower, upper


def neighbour_position_slot(scn: Scenario, ctrl: AgentController, k1: int) -> tuple[int, int]:
    """(neighbour index in x_nbr, sign): e_k = sign * (x_nbr position - x position) - e^d_k."""
    tail, head = scn.edges[k1 - 1]
    if head == ctrl.agent:
        return ctrl.neighbours.index(tail), 1
    return ctrl.neighbours.index(head), -1


def place_neighbour(scn: Scenario, ctrl: AgentController, inp: Inputs, k1: int,
                    e: np.ndarray, rows: Any = slice(None), axes: Any = slice(None)) -> None:
    """Set the neighbour position of edge k1 so that its edge error is e."""
    n, d = scn.order, scn.dim
    p, sign = neighbour_position_slot(scn, ctrl, k1)
    off = np.asarray(scn.offsets[k1 - 1])[axes]
    own = inp.x[rows, :d][..., axes]
    inp.x_nbr[rows, p * n * d:p * n * d + d][..., axes] = own + sign * (off + e)


def view_positions(inp: Inputs, scn: Scenario, ctrl: AgentController
                   ) -> dict[int, np.ndarray]:
    n, d = scn.order, scn.dim
    pos = {ctrl.agent: inp.x[:, :d]}
    for p, j in enumerate(ctrl.neighbours):
        pos[j] = inp.x_nbr[:, p * n * d:p * n * d + d]
    return pos


def edge_errors(inp: Inputs, scn: Scenario, ctrl: AgentController) -> dict[int, np.ndarray]:
    """e~_k (K, d) of every edge agent i uses, from the positions in the inputs."""
    pos = view_positions(inp, scn, ctrl)
    out = {}
    with np.errstate(all="ignore"):
        for k1 in ctrl.edges:
            tail, head = scn.edges[k1 - 1]
            out[k1] = pos[tail] - pos[head] - np.asarray(scn.offsets[k1 - 1])
    return out


def draw_inside(scn: Scenario, ctrl: AgentController, rng: np.random.Generator, count: int,
                frac: float = 0.8, spread: float = 1.0) -> Inputs:
    """Random inputs near the desired formation: every used edge and axis has zeta uniform in
    (-frac delta_lower, frac delta_upper); derivatives and theta_hat uniform in +-spread."""
    n, d, nu = scn.order, scn.dim, scn.nu
    assert len(ctrl.neighbours) == len(ctrl.edges), "one used edge per neighbour"
    t = rng.uniform(0.0, scn.duration, count)
    t[0] = 0.0
    x = np.zeros((count, n, d))
    x[:, 0] = rng.normal(size=(count, d))
    x[:, 1:] = rng.uniform(-spread, spread, (count, n - 1, d))
    nb = np.zeros((count, len(ctrl.neighbours), n, d))
    nb[:, :, 1:] = rng.uniform(-spread, spread, (count, len(ctrl.neighbours), n - 1, d))
    inp = Inputs(t, x.reshape(count, -1), nb.reshape(count, -1),
                 rng.uniform(-spread, spread, (count, nu)))
    for k1 in ctrl.edges:
        p = scn.performance[k1 - 1]
        zeta = rng.uniform(-frac * p.delta_lower, frac * p.delta_upper, (count, d))
        place_neighbour(scn, ctrl, inp, k1, perf_P(p.function, zeta * beta_of(p, t)[:, None]))
    return inp


def draw_outside(scn: Scenario, ctrl: AgentController, rng: np.random.Generator, count: int
                 ) -> Inputs:
    """Like draw_inside, but one random used edge and axis beyond one of its finite bounds."""
    inp = draw_inside(scn, ctrl, rng, count)
    inp.t[:] = rng.uniform(0.3 * scn.duration, scn.duration, count)
    for k1 in ctrl.edges:  # re-place the others at the new times
        p = scn.performance[k1 - 1]
        zeta = rng.uniform(-0.8 * p.delta_lower, 0.8 * p.delta_upper, (count, scn.dim))
        place_neighbour(scn, ctrl, inp, k1, perf_P(p.function, zeta * beta_of(p, inp.t)[:, None]))
    for s in range(count):
        k1 = int(rng.choice(ctrl.edges))
        a = int(rng.integers(scn.dim))
        lower, upper = (float(b) for b in bounds_of(scn.performance[k1 - 1], inp.t[s]))
        sides = [b for b in (lower, upper) if math.isfinite(b)]
        bound = sides[int(rng.integers(len(sides)))]
        beyond = rng.uniform(0.05, 2.0) * (1 + abs(bound))
        e = bound + beyond if bound == upper else bound - beyond
        place_neighbour(scn, ctrl, inp, k1, np.array([e]), rows=s, axes=slice(a, a + 1))
    return inp


# ---------------------------------------------------------------------- evaluation
def evaluate(fn: ca.Function, inp: Inputs) -> list[np.ndarray]:
    """(K, size) arrays of u, theta_hat_dot, margin; fn: the CasADi function or an external."""
    out = fn.map(len(inp))(*inp.casadi_args())
    return [np.array(o, dtype=float).reshape(o.shape).T for o in out]


def evaluate_float(library: Path, f: ca.Function, inp: Inputs) -> list[np.ndarray]:
    """The float build through ctypes (casadi.external assumes casadi_real = double)."""
    lib = ctypes.CDLL(str(library))
    fn = getattr(lib, f.name())
    fn.restype = ctypes.c_int
    fp = ctypes.POINTER(ctypes.c_float)
    ins = [np.ascontiguousarray(a, dtype=np.float32)
           for a in (inp.t[:, None], inp.x, inp.x_nbr, inp.theta_hat)]
    outs = [np.zeros((len(inp), f.nnz_out(o)), np.float32) for o in range(3)]
    w = np.zeros(max(int(f.sz_w()), 1), np.float32)
    iw = np.zeros(max(int(f.sz_iw()), 1), np.int64)
    arg = (fp * max(int(f.sz_arg()), 4))()
    res = (fp * max(int(f.sz_res()), 3))()
    for s in range(len(inp)):
        for j, a in enumerate(ins):
            arg[j] = a[s].ctypes.data_as(fp)
        for j, o in enumerate(outs):
            res[j] = o[s].ctypes.data_as(fp)
        status = fn(arg, res, iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)),
                    w.ctypes.data_as(fp), 0)
        assert status == 0
    return [o.astype(float) for o in outs]


def normwise(c: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Per row ||c - py||_inf / max(1, ||py||_inf); equal non-finite entries count as 0, a
    differing non-finite pattern as inf."""
    if c.shape[1] == 0:
        return np.zeros(len(c))
    with np.errstate(invalid="ignore"):
        equal = (c == py) | (np.isnan(c) & np.isnan(py))
        diff = np.where(equal, 0.0, np.abs(c - py))
    diff = np.where(np.isnan(diff), np.inf, diff)
    scale = np.max(np.where(np.isfinite(py), np.abs(py), 0.0), axis=1)
    return np.max(diff, axis=1) / np.maximum(1.0, scale)


_JACOBIANS: dict[int, ca.Function] = {}


def jacobian_of(f: ca.Function) -> ca.Function:
    """d(u, theta_hat_dot, margin)/d(all inputs), one Function per agent function."""
    if id(f) not in _JACOBIANS:
        sx = f.sx_in()
        y = f.call(sx)
        everything = ca.vertcat(*sx)
        _JACOBIANS[id(f)] = ca.Function("sensitivity", sx, [ca.jacobian(y[0], everything),
                                                            ca.jacobian(y[1], everything),
                                                            ca.jacobian(y[2], everything)])
    return _JACOBIANS[id(f)]


def condition(f: ca.Function, inp: Inputs, py: list[np.ndarray]) -> list[np.ndarray]:
    """kappa per row for u, theta_hat_dot, margin: ||(|J| |in|)||_inf / max(1, ||py||_inf)."""
    K = len(inp)
    rows = np.abs(inp.rows())
    jac = jacobian_of(f).map(K)(*inp.casadi_args())
    kappas = []
    for o, J in enumerate(jac):
        m = f.nnz_out(o)
        if m == 0:
            kappas.append(np.zeros(K))
            continue
        J = np.abs(np.array(J, dtype=float)).reshape(m, K, rows.shape[1])
        scale = np.einsum("mkc,kc->km", J, rows).max(axis=1)
        kappas.append(scale / np.maximum(1.0, np.abs(py[o]).max(axis=1)))
    return kappas


def check_double(c: list[np.ndarray | None], py: list[np.ndarray], where: str,
                 family: str = "double C vs CasADi") -> float:
    worst = 0.0
    for o, name in enumerate(("u", "theta_hat_dot", "margin")):
        if c[o] is None:
            continue
        err = normwise(c[o], py[o])
        k = int(np.argmax(err)) if len(err) else 0
        worst = max(worst, float(err.max(initial=0.0)))
        record(f"{family} ({name})", float(err.max(initial=0.0)), where)
        assert err.max(initial=0.0) <= C_DOUBLE_RTOL, (
            f"{where}: {name} differs, normwise relative {err[k]:.3e} at row {k}: "
            f"C {c[o][k]} vs CasADi {py[o][k]}")
    return worst


def check_float(scn: Scenario, ctrl: AgentController, inp: Inputs, c: list[np.ndarray | None],
                py: list[np.ndarray], where: str) -> None:
    """u, theta_hat_dot and margin within FLOAT_COND_FACTOR kappa U32."""
    kappas = condition(ctrl.function, inp, py)
    for o, name in enumerate(("u", "theta_hat_dot")):
        if c[o] is None or py[o].shape[1] == 0:
            continue
        err = normwise(c[o], py[o])
        allowed = FLOAT_COND_FACTOR * np.maximum(1.0, kappas[o]) * U32
        k = int(np.argmax(err / allowed))
        record(f"float C vs CasADi ({name}), relative", float(err.max()), where)
        record(f"float C vs CasADi ({name}), err/(kappa U32)",
               float(np.max(err / (np.maximum(1.0, kappas[o]) * U32))), where)
        record(f"float C ({name}), condition kappa", float(kappas[o].max()), where)
        assert np.all(err <= allowed), (
            f"{where}: float {name} error {err[k]:.3e} > {allowed[k]:.3e} "
            f"(kappa {kappas[o][k]:.3g}) at row {k}: C {c[o][k]} vs CasADi {py[o][k]}")
    margin_c, margin_py = c[2][:, 0], py[2][:, 0]
    if not ctrl.edges:
        assert np.all(margin_c == np.inf) and np.all(margin_py == np.inf), where
        return
    # the margin is as well conditioned as any output: the same kappa bound (margin < 1 here)
    allowed = FLOAT_COND_FACTOR * np.maximum(1.0, kappas[2]) * U32
    err = np.abs(margin_c - margin_py)
    k = int(np.argmax(err / allowed))
    record("float C vs CasADi (margin), absolute", float(err.max()), where)
    assert np.all(err <= allowed), (
        f"{where}: float margin error {err[k]:.3e} > {allowed[k]:.3e} at row {k}")


def rng_for(*key: Any) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def tree(directory: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under a folder (build artifacts excluded)."""
    out = {}
    for p in sorted(directory.rglob("*")):
        if p.is_file() and not any(fnmatch.fnmatch(p.name, a) for a in ARTIFACTS):
            out[p.relative_to(directory).as_posix()] = p.read_bytes()
    return out


# ====================================================================== 1. C vs CasADi
@pytest.mark.parametrize("key", ALL_KEYS)
def test_double_c_matches_casadi(built: Callable[..., Built], key: str) -> None:
    """>= 200 random inputs per agent strictly inside the funnel; normwise 1e-12 per output."""
    b = built(key)
    for ctrl in b.gen.controllers:
        f = ctrl.function
        inp = draw_inside(b.scn, ctrl, rng_for(key, ctrl.agent, "double"), SAMPLES)
        py = evaluate(f, inp)
        c = evaluate(ca.external(f.name(), str(b.library)), inp)
        for o in (py + c):
            assert not np.isnan(o).any(), "inside the funnel: no NaN"
        assert np.all(py[2] > 0), "inside the funnel the margin is positive"
        check_double(c, py, f"{key} agent {ctrl.agent}")


@pytest.mark.parametrize("key", ALL_KEYS)
def test_float_c_matches_casadi(built: Callable[..., Built], key: str) -> None:
    """float C vs the double CasADi function at the same float-rounded, moderate inputs."""
    b = built(key, "float")
    for ctrl in b.gen.controllers:
        inp = draw_inside(b.scn, ctrl, rng_for(key, ctrl.agent, "float"), SAMPLES,
                          frac=0.5, spread=0.5).float32()
        py = evaluate(ctrl.function, inp)
        c = evaluate_float(b.library, ctrl.function, inp)
        check_float(b.scn, ctrl, inp, list(c), py, f"{key} agent {ctrl.agent}")


def test_random_cases_cover_the_brief() -> None:
    """The random scenarios span N, n, d, graph kinds x functions, a root with nu = 0."""
    scns = [scenario(k) for k in RANDOM_CASES]
    assert {s.agents for s in scns} == {2, 3, 4, 5}
    assert {s.order for s in scns} == {2, 3, 4, 5, 6}
    assert {s.dim for s in scns} == {1, 2, 3}
    kinds = {(s.graph.kind, s.performance[0].function) for s in scns}
    assert len(kinds) == 6, kinds
    assert any(s.nu == 0 for s in scns) and any(s.nu > 0 for s in scns)
    assert any(s.nu == 0 and any(not s.graph.used_edges(i) for i in range(1, s.agents + 1))
               for s in scns), "a root agent (empty x_nbr) with nu = 0"
    assert {p.kind for s in scns for p in s.performance} >= {"global", "asymmetric"}


# ====================================================================== 2. strict flags
@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", ALL_KEYS)
def test_strict_compile(built: Callable[..., Built], key: str, real: str) -> None:
    """Every .c (agents and firmware_example.c with its headers) compiles with
    gcc -std=c99 -Wall -Wextra -Werror -pedantic -c (as given, i.e. -O0; the -O2 build of the
    fixture uses the same flags); float agents also with -Wdouble-promotion."""
    b = built(key, real)
    out = b.directory / "strict_O0"
    out.mkdir(exist_ok=True)
    commands = []
    for src in b.sources():
        extra = FLOAT_STRICT if real == "float" and src.name.startswith("agent_") else []
        commands.append([CC, *STRICT, *extra, "-c", src, "-o", out / (src.stem + ".o")])
    assert len(commands) == b.scn.agents + 1
    require_ok(run_all(commands), f"strict compile of {key} ({real})")


# ====================================================================== 3. heap, globals, link
def nm(obj: Path, *flags: str) -> list[tuple[str, str]]:
    proc = run(["nm", *flags, obj], check=True)
    symbols = []
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2:
            symbols.append((parts[-2], parts[-1].split("@")[0]))
    return symbols


def heap_calls(obj: Path) -> set[str]:
    return {name for _, name in nm(obj, "-u")} & HEAP


def writable_symbols(obj: Path) -> list[tuple[str, str]]:
    return [(t, name) for t, name in nm(obj) if t in WRITABLE]


def foreign_symbols(obj: Path, agent: int) -> list[tuple[str, str]]:
    """Defined symbols not named agent_<i> or agent_<i>_...; the assembler's local labels
    (.LC0: constants in mergeable sections, never linked) are not symbols of the program."""
    prefix = f"agent_{agent}"
    return [(t, s) for t, s in nm(obj) if t in DEFINED and not s.startswith(".L")
            and s != prefix and not s.startswith(prefix + "_")]


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", ALL_KEYS)
def test_no_heap_no_writable_globals(built: Callable[..., Built], key: str, real: str) -> None:
    b = built(key, real)
    for agent, obj in b.objects.items():
        assert not heap_calls(obj), f"agent_{agent}.o calls {sorted(heap_calls(obj))}"
        assert not writable_symbols(obj), (
            f"agent_{agent}.o has writable data/bss symbols {writable_symbols(obj)}")


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", ALL_KEYS)
def test_symbols_carry_agent_name(built: Callable[..., Built], key: str, real: str) -> None:
    """Every defined symbol of agent_<i>.o is agent_<i> or agent_<i>_..."""
    b = built(key, real)
    for agent, obj in b.objects.items():
        assert ("T", f"agent_{agent}") in nm(obj)
        assert not foreign_symbols(obj, agent), (
            f"{key}: agent_{agent}.o defines {foreign_symbols(obj, agent)}")


def test_object_checks_detect_violations(tmp_path: Path) -> None:
    """The nm-based checks above bite: heap use, writable globals, foreign names."""
    src = tmp_path / "agent_1.c"
    src.write_text("#include <stdlib.h>\nint counter;\nstatic int hidden = 3;\n"
                   "int agent_1_table[2] = {1, 2};\n"
                   "void *agent_1(void) { hidden++; return malloc((size_t)counter); }\n"
                   "void helper(void *p) { free(p); }\n", encoding="utf-8")
    obj = tmp_path / "agent_1.o"
    require_ok([run([CC, *export.CFLAGS.split(), "-c", src, "-o", obj])], "canary")
    assert heap_calls(obj) == {"malloc", "free"}
    assert {s for _, s in writable_symbols(obj)} == {"counter", "hidden", "agent_1_table"}
    assert {s for _, s in foreign_symbols(obj, 1)} == {"counter", "hidden", "helper"}
    assert {s for _, s in foreign_symbols(obj, 11)} >= {"agent_1", "agent_1_table"}


def parse_firmware(stdout: str, scn: Scenario) -> dict[int, tuple[np.ndarray, float]]:
    """agent -> (u, margin) from the firmware example's lines "agent i u ... margin m"."""
    found = {}
    for line in stdout.splitlines():
        m = re.fullmatch(r"agent (\d+) u((?: \S+)*) margin (\S+)", line.strip())
        assert m, f"unexpected firmware output line {line!r}"
        found[int(m.group(1))] = (np.array([float(v) for v in m.group(2).split()]),
                                  float(m.group(3)))
    assert sorted(found) == list(range(1, scn.agents + 1))
    return found


def initial_inputs(scn: Scenario, ctrl: AgentController) -> Inputs:
    """t = 0, the scenario's initial state and theta_hat (what firmware_example.c uses)."""
    x0 = scn.initial_state()
    nbr = [x0[j - 1].ravel() for j in ctrl.neighbours]
    return Inputs(np.zeros(1), x0[ctrl.agent - 1].reshape(1, -1),
                  np.concatenate(nbr).reshape(1, -1) if nbr else np.zeros((1, 0)),
                  np.asarray(scn.initial_theta_hat[ctrl.agent - 1], float).reshape(1, -1))


def compare_firmware(b: Built, stdout: str) -> None:
    printed = parse_firmware(stdout, b.scn)
    for ctrl in b.gen.controllers:
        u, margin = printed[ctrl.agent]
        inp = initial_inputs(b.scn, ctrl)
        where = f"{b.key} firmware agent {ctrl.agent}"
        if b.real == "double":
            py = evaluate(ctrl.function, inp)
            check_double([u[None, :], None, np.array([[margin]])], py, where,
                         "firmware example vs CasADi")
        else:
            inp = inp.float32()
            py = evaluate(ctrl.function, inp)
            check_float(b.scn, ctrl, inp, [u[None, :], None, np.array([[margin]])], py, where)


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", ALL_KEYS)
def test_all_agents_link_into_one_binary(built: Callable[..., Built], key: str, real: str
                                         ) -> None:
    """firmware_example.c + every agent object -> one executable (no duplicate symbols); it
    runs and prints every agent's u and margin at t = 0, equal to the CasADi function."""
    b = built(key, real)
    exe = b.directory / "firmware_linked"
    require_ok([run([CC, *export.CFLAGS.split(), "-o", exe, b.directory / "firmware_example.c",
                     *b.objects.values(), "-lm"])], f"linking {key} firmware ({real})")
    proc = run([exe])
    assert proc.returncode == 0, proc.stderr
    compare_firmware(b, proc.stdout)


# ====================================================================== 5. headers, banner
def banner_text(scn: Scenario) -> str:
    return f"generated by edgeform {codegen.__version__} from {scn.name} — do not edit"


def test_version_matches_package_metadata() -> None:
    assert codegen.__version__ == importlib.metadata.version("edgeform")


def c_work_sizes(library: Path, agent: int) -> dict[str, int]:
    """What the compiled agent_<i>_work() reports (the C's own work sizes)."""
    fn = getattr(ctypes.CDLL(str(library)), f"agent_{agent}_work")
    sizes = [ctypes.c_longlong(-1) for _ in range(4)]
    assert fn(*(ctypes.byref(v) for v in sizes)) == 0
    return dict(zip(("ARG", "RES", "IW", "W"), (int(v.value) for v in sizes), strict=True))


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", ALL_KEYS)
def test_header_documents_layout(built: Callable[..., Built], key: str, real: str) -> None:
    b = built(key, real)
    n, d, nu = b.scn.order, b.scn.dim, b.scn.nu
    for ctrl in b.gen.controllers:
        i = ctrl.agent
        nbrs, _ = expected_neighbours(b.scn, i)
        text = (b.directory / f"agent_{i}.h").read_text(encoding="utf-8")
        doc = text[:text.index("#ifndef")]
        sizes = {"t": 1, "x": n * d, "x_nbr": len(nbrs) * n * d, "theta_hat": nu}
        for k, (name, size) in enumerate(sizes.items()):
            assert re.search(rf"arg\[{k}\]\s+{name}\s+\(\s*{size}\s*\)", doc), (
                f"agent_{i}.h does not document input {k} {name} ({size})")
        for k, (name, size) in enumerate({"u": d, "theta_hat_dot": nu, "margin": 1}.items()):
            assert re.search(rf"res\[{k}\]\s+{name}\s+\(\s*{size}\s*\)", doc), (
                f"agent_{i}.h does not document output {k} {name} ({size})")
        io_sizes = {"T": 1, "X": n * d, "X_NBR": len(nbrs) * n * d, "THETA_HAT": nu, "U": d,
                    "THETA_HAT_DOT": nu, "MARGIN": 1}
        for name, size in io_sizes.items():
            assert re.search(rf"^#define agent_{i}_N_{name} {size}$", text, re.M), (
                f"agent_{i}.h: macro agent_{i}_N_{name} missing or not {size}")
        work = c_work_sizes(b.library, i)
        for w, size in work.items():
            m = re.search(rf"^#define agent_{i}_SZ_{w} (\d+)$", text, re.M)
            assert m and int(m.group(1)) == size, (
                f"agent_{i}.h: macro agent_{i}_SZ_{w} missing or not agent_{i}_work()'s {size}")
            m = re.search(rf"\b{w.lower()}: (\d+)\b", doc)
            assert m and int(m.group(1)) >= size, (
                f"agent_{i}.h: work size {w.lower()} (>= {size}) not documented")
        nbr_line = next(line for line in doc.splitlines() if "x_nbr order" in line)
        listed = [int(v) for v in re.findall(r"\d+", nbr_line.split("x_nbr order")[1])]
        assert listed == nbrs, f"agent_{i}.h neighbour order {listed} != {nbrs}"
        assert re.search(rf"^#define casadi_real {real}$", text, re.M)


@pytest.mark.parametrize("key", ALL_KEYS)
def test_every_file_carries_the_banner(built: Callable[..., Built], key: str) -> None:
    b = built(key)
    expected = {f"agent_{i}.{e}" for i in range(1, b.scn.agents + 1) for e in "ch"}
    assert set(b.gen.files) == expected | {"manifest.json", "Makefile", "firmware_example.c"}
    files = {name: (b.directory / name).read_text(encoding="utf-8") for name in b.gen.files}
    banner = banner_text(b.scn)
    for name, text in files.items():
        first = text.split("\n", 1)[0]
        if name == "Makefile":
            assert first == f"# {banner}", name
        elif name == "manifest.json":
            assert json.loads(text)["generator"] == f"edgeform {codegen.__version__}"
        else:
            assert first == f"/* {banner} */", name


def expected_parameters(raw: dict[str, Any]) -> dict[str, Any]:
    """The scenario's values straight from its TOML data (defaults of SPEC section 1)."""
    N, n, d = (raw["system"][k] for k in ("agents", "order", "dim"))
    edges = raw["graph"]["edges"]
    formation = raw["formation"]
    if "positions" in formation:
        p = formation["positions"]
        offsets = [[p[i - 1][a] - p[j - 1][a] for a in range(d)] for i, j in edges]
    else:
        offsets = formation["offsets"]
    perf = raw["performance"]
    per_edge = [{k: perf[k] for k in PERFORMANCE_KEYS} for _ in edges]
    for o in perf.get("edges", []):
        per_edge[o["edge"] - 1].update({k: v for k, v in o.items() if k != "edge"})
    model = raw["model"]
    friction = model["regressor"] == "friction"
    nu = d if friction else 0

    def per_agent(v: Any) -> list[list[float]]:
        if v and isinstance(v[0], list):
            return v
        return [list(v)] * N
    adaptation = raw["control"].get("adaptation", [])
    initial = raw["initial"]
    return {
        "name": raw["name"], "agents": N, "order": n, "dim": d,
        "directed": raw["graph"]["directed"], "edges": edges, "offsets": offsets,
        "performance": per_edge, "gains": raw["control"]["gains"],
        "adaptation": ([] if nu == 0 else adaptation if isinstance(adaptation, list)
                       else [adaptation] * nu),  # ignored without a regressor
        "regressor": model["regressor"],
        "regressor_parameters": ({"k1": model.get("k1", 10.0), "k2": model.get("k2", 100.0)}
                                 if friction else {}),
        "theta": per_agent(model.get("theta", [])),
        "initial_positions": initial["positions"],
        "initial_velocities": initial.get("velocities", [[0.0] * d] * N),
        "initial_theta_hat": per_agent(initial.get("theta_hat", [0.0] * nu)),
        "duration": raw["simulation"]["duration"],
    }


def assert_same(got: Any, want: Any, path: str = "") -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) >= set(want), f"{path}: {got!r}"
        for k in want:
            assert_same(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, list | tuple):
        assert isinstance(got, list) and len(got) == len(want), f"{path}: {got!r} vs {want!r}"
        for k, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_same(g, w, f"{path}[{k}]")
    elif isinstance(want, float | int) and not isinstance(want, bool):
        assert isinstance(got, float | int) and math.isclose(got, want, rel_tol=1e-15), (
            f"{path}: {got!r} vs {want!r}")
    else:
        assert got == want, f"{path}: {got!r} vs {want!r}"


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", ALL_KEYS)
def test_manifest(built: Callable[..., Built], key: str, real: str) -> None:
    """SPEC section 2: agent ids, neighbour order, every input/output name and size, all
    parameter values, CasADi version, generation options, scenario hash."""
    b = built(key, real)
    raw, scn = scenario_entry(key)
    man = json.loads((b.directory / "manifest.json").read_text(encoding="utf-8"))
    n, d, nu = scn.order, scn.dim, scn.nu
    assert man["generator"] == f"edgeform {codegen.__version__}"
    assert man["casadi_version"] == ca.__version__
    assert man["scenario"] == scn.name
    assert man["options"] == {"alpha_dot": "taylor", "real": real, "prefix": "",
                              "controller": "edge"}
    assert re.fullmatch(r"[0-9a-f]{64}", man["scenario_sha256"])
    assert man["scenario_sha256"] == scn.sha256
    assert man["controller_sha256"] == export.controller_key(scn, export.ExportOptions(
        "taylor", real))
    assert [a["id"] for a in man["agents"]] == list(range(1, scn.agents + 1))
    for entry in man["agents"]:
        i = entry["id"]
        nbrs, used = expected_neighbours(scn, i)
        f = b.controller(i).function
        assert entry["function"] == f"agent_{i}"
        assert {entry["source"], entry["header"]} == {f"agent_{i}.c", f"agent_{i}.h"}
        assert entry["neighbours"] == nbrs
        assert entry["edges"] == used
        assert entry["inputs"] == [{"name": "t", "size": 1}, {"name": "x", "size": n * d},
                                   {"name": "x_nbr", "size": len(nbrs) * n * d},
                                   {"name": "theta_hat", "size": nu}]
        assert entry["outputs"] == [{"name": "u", "size": d},
                                    {"name": "theta_hat_dot", "size": nu},
                                    {"name": "margin", "size": 1}]
        work = c_work_sizes(b.library, i)
        assert entry["work"]["sz_arg"] == work["ARG"] and entry["work"]["sz_res"] == work["RES"]
        assert entry["work"]["sz_iw"] >= work["IW"] and entry["work"]["sz_w"] >= work["W"]
        assert f.n_in() == 4 and f.n_out() == 3
        for name, digest in entry["sha256"].items():
            text = (b.directory / name).read_text(encoding="utf-8")
            assert hashlib.sha256(text.encode()).hexdigest() == digest, name
    assert_same(man["parameters"], expected_parameters(raw), "parameters")
    # the hash is a function of the scenario's content: same data, same hash; any change, new
    changed = json.loads(json.dumps(raw))
    changed["control"]["gains"][0] *= 1.5
    assert parse(json.loads(json.dumps(raw)), "<other path>").sha256 == scn.sha256
    assert parse(changed, "<changed>").sha256 != scn.sha256


# ====================================================================== 6. sanitizers
SPECIALS = (math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, -0.0, 5e-324, -5e-324,
            2.2250738585072014e-308, 1e-310, -1e-310)
#: (scenario, which agent, real): a tree root (margin +inf), the busiest agents of the paper's
#: undirected graph and of random n = 4, 5 scenarios, nu = 0, and one float build.
SANITIZER_CASES = [
    ("paper_tree_global", "root", "double"),
    ("paper_undirected_asymmetric", "busiest", "double"),
    ("rand_n5_tree_tan", "busiest", "double"),
    ("rand_n4_undirected_sqrt", "busiest", "double"),
    ("rand_n5_undirected_tan", "busiest", "double"),
    ("rand_n3_tree_none", "root", "double"),
    ("paper_cycle_asymmetric", "busiest", "float"),
]


def pick_agent(scn: Scenario, which: str) -> int:
    agents = range(1, scn.agents + 1)
    if which == "root":
        return next(i for i in agents if not scn.graph.used_edges(i))
    return max(agents, key=lambda i: len(scn.graph.used_edges(i)))


def hostile_inputs(scn: Scenario, ctrl: AgentController, rng: np.random.Generator) -> Inputs:
    """Inside and outside the funnel, every special value at every input position, all-special
    vectors and random mixtures of specials."""
    f = ctrl.function
    parts = [draw_inside(scn, ctrl, rng, 40).rows()]
    if ctrl.edges:
        parts.append(draw_outside(scn, ctrl, rng, 40).rows())
    base = parts[0][1]
    width = base.size
    single = np.repeat(base[None, :], width * len(SPECIALS), axis=0)
    for p in range(width):
        for s, v in enumerate(SPECIALS):
            single[p * len(SPECIALS) + s, p] = v
    parts += [single, np.array([np.full(width, v) for v in SPECIALS])]
    mixed = draw_inside(scn, ctrl, rng, 80).rows()
    mask = rng.random(mixed.shape) < 0.25
    mixed[mask] = rng.choice(np.array(SPECIALS), size=int(mask.sum()))
    parts.append(mixed)
    return Inputs.from_rows(np.vstack(parts), f)


def expected_margin(scn: Scenario, ctrl: AgentController, inp: Inputs, slack: float,
                    outputs: np.ndarray, real: str) -> list[str | None]:
    """Per row: "nan" (t NaN or < 0, a NaN position, or u / theta_hat_dot of the C not finite:
    the margin must not read as inside), "inf" (no edge), "nonpos" (an edge error outside
    (P(-delta_lower beta(t)), P(delta_upper beta(t))), clearly: zeta beyond by slack), "pos"
    (every edge clearly inside), None (within slack of a bound, or outputs so large that the
    sum of their magnitudes may overflow in ``real``: not asserted)."""
    with np.errstate(all="ignore"):
        magnitude = np.sum(np.abs(outputs), axis=1) if outputs.size else np.zeros(len(inp))
    huge = 0.5 * float(np.finfo(np.float32 if real == "float" else np.float64).max)
    nan = np.isnan(inp.t) | (inp.t < 0) | ~np.isfinite(magnitude)
    unsure = np.isfinite(magnitude) & (magnitude > huge)
    if not ctrl.edges:
        return ["nan" if nan[s] else None if unsure[s] else "inf" for s in range(len(inp))]
    errors = edge_errors(inp, scn, ctrl)
    outside = np.zeros(len(inp), bool)
    inside = np.ones(len(inp), bool)
    with np.errstate(all="ignore"):
        for k1, e in errors.items():
            p = scn.performance[k1 - 1]
            nan |= np.isnan(e).any(axis=1)
            lower, upper = (b[:, None] for b in bounds_of(p, inp.t))
            zeta = perf_P_inv(p.function, e) / beta_of(p, inp.t)[:, None]
            out = (np.isfinite(lower) & (e <= lower)) | (np.isfinite(upper) & (e >= upper))
            clear = (zeta <= -p.delta_lower - slack) | (zeta >= p.delta_upper + slack)
            outside |= (out & clear).any(axis=1)
            inside &= ((zeta > -p.delta_lower + slack) & (zeta < p.delta_upper - slack)
                       & ~out).all(axis=1)
    return ["nan" if nan[s] else None if unsure[s] else "nonpos" if outside[s]
            else "pos" if inside[s] else None for s in range(len(inp))]


def parse_hex(token: str) -> float:
    return math.nan if "nan" in token else float.fromhex(token)


@pytest.mark.parametrize(("key", "which", "real"), SANITIZER_CASES,
                         ids=[f"{k}-{w}-{r}" for k, w, r in SANITIZER_CASES])
def test_sanitizers_hostile_inputs(built: Callable[..., Built], key: str, which: str,
                                   real: str) -> None:
    b = built(key, real)
    scn = b.scn
    ctrl = b.controller(pick_agent(scn, which))
    f = ctrl.function
    i = ctrl.agent
    exe = b.directory / f"driver_{i}"
    macros = {"AGENT": f"agent_{i}", "AGENT_HEADER": f'"agent_{i}.h"', "N_X": f.nnz_in(1),
              "N_NBR": f.nnz_in(2), "N_TH": f.nnz_in(3), "N_U": f.nnz_out(0)}
    require_ok([run([CC, *STRICT, *SANITIZE, *(f"-D{k}={v}" for k, v in macros.items()),
                     "-I", b.directory, DRIVER, b.directory / f"agent_{i}.c", "-lm", "-o", exe])],
               "building the sanitizer driver")
    inp = hostile_inputs(scn, ctrl, rng_for(key, i, "hostile"))
    if real == "float":
        inp = inp.float32()
    stdin = "".join(" ".join(float(v).hex() for v in row) + "\n" for row in inp.rows())
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:halt_on_error=1",
               UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")
    proc = run([exe], input=stdin, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr, (
        proc.stderr[-3000:])
    lines = proc.stdout.splitlines()
    assert len(lines) == len(inp)
    table = np.array([[parse_hex(v) for v in line.split()[2:]] for line in lines])
    assert all(line.split()[:2] == ["0", "1"] for line in lines), (
        "status 0 and the same results with other work-array garbage / skipped outputs")
    margin = table[:, 0]
    c = [table[:, 1:1 + f.nnz_out(0)], table[:, 1 + f.nnz_out(0):], table[:, :1]]
    rules = expected_margin(scn, ctrl, inp, 1e-9 if real == "double" else 1e-4,
                            np.hstack([c[0], c[1]]), real)
    counts: dict[str | None, int] = {}
    for s, rule in enumerate(rules):
        counts[rule] = counts.get(rule, 0) + 1
        m, row = margin[s], inp.rows()[s]
        if rule == "inf":
            assert m == math.inf, f"row {s} {row}: margin {m}, want +inf (no edge)"
        elif rule == "nan":
            assert math.isnan(m), f"row {s} {row}: margin {m}, want NaN"
        elif rule == "nonpos":
            assert m <= 0, f"row {s} {row}: an edge is outside its bound, margin {m}"
        elif rule == "pos":
            assert m > 0, f"row {s} {row}: every edge inside, margin {m}"
    assert counts.get("nan", 0) > 0, counts
    if ctrl.edges:
        assert counts.get("nonpos", 0) >= 40, counts
        assert counts.get("pos", 0) >= 40, counts
    _NOTES.append(f"sanitizer run {key} agent {i} ({real}): {len(inp)} inputs, rules {counts}")
    if real == "double":  # hostile or not, the C is the CasADi function
        check_double(c, evaluate(f, inp), f"{key} agent {i} hostile", "hostile C vs CasADi")


FAKE_HEADER = """#define casadi_real double
#define casadi_int long long int
int agent_1(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
casadi_int agent_1_n_in(void);
casadi_int agent_1_n_out(void);
#define agent_1_SZ_ARG 4
#define agent_1_SZ_RES 3
#define agent_1_SZ_IW 0
#define agent_1_SZ_W 1
"""
FAKE_BODIES = {
    # reads x_nbr one past its end (2 entries)
    "overflow": "(void)w; if (res[2]) res[2][0] = arg[2][2];",
    # keeps state between calls
    "stateful": "static double calls = 0; (void)w; calls += 1; if (res[2]) res[2][0] = calls;",
    # reads work memory it never wrote
    "reads_work": "if (res[2]) res[2][0] = w[0];",
}


@pytest.mark.parametrize("fault", sorted(FAKE_BODIES))
def test_driver_detects_faulty_agents(tmp_path: Path, fault: str) -> None:
    """The sanitizer driver bites: an out-of-bounds read aborts under AddressSanitizer; state
    kept between calls or reads of unwritten work memory clear the "same" flag."""
    (tmp_path / "agent_1.h").write_text(FAKE_HEADER, encoding="utf-8")
    (tmp_path / "agent_1.c").write_text(
        '#include "agent_1.h"\ncasadi_int agent_1_n_in(void) { return 4; }\n'
        "casadi_int agent_1_n_out(void) { return 3; }\n"
        "int agent_1(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
        "casadi_real* w, int mem) {\n  (void)arg; (void)iw; (void)mem;\n"
        "  if (res[0]) res[0][0] = 0;\n"
        f"  {FAKE_BODIES[fault]}\n  return 0;\n}}\n", encoding="utf-8")
    exe = tmp_path / "driver"
    macros = ["-DAGENT=agent_1", '-DAGENT_HEADER="agent_1.h"', "-DN_X=2", "-DN_NBR=2",
              "-DN_TH=0", "-DN_U=1"]
    require_ok([run([CC, *STRICT, *SANITIZE, *macros, "-I", tmp_path, DRIVER,
                     tmp_path / "agent_1.c", "-lm", "-o", exe])], "building the canary driver")
    proc = run([exe], input="0 1 2 3 4\n0 1 2 3 4\n", timeout=120)
    if fault == "overflow":
        assert proc.returncode != 0 and "AddressSanitizer" in proc.stderr
    else:
        assert proc.returncode == 0, proc.stderr
        assert any(line.split()[1] == "0" for line in proc.stdout.splitlines()), proc.stdout


# ====================================================================== 7. determinism
@pytest.mark.parametrize(("key", "method", "real"), [
    ("paper_undirected_asymmetric", "taylor", "double"),
    ("rand_n5_tree_tan", "taylor", "float"),
    ("rand_n4_undirected_sqrt", "forward", "double"),
])
def test_generate_is_deterministic(key: str, method: str, real: str) -> None:
    raw, scn = scenario_entry(key)
    first = export.generate(scn, export.ExportOptions(method, real))
    again = parse(json.loads(json.dumps(raw)), "<again>") if key in RANDOM_CASES else load(
        SCENARIO_DIR / f"{key}.toml")
    second = export.generate(again, export.ExportOptions(method, real))
    assert first.files.keys() == second.files.keys()
    for name in first.files:
        assert first.files[name].encode() == second.files[name].encode(), name


def cli(args: list[Any], **env: str) -> subprocess.CompletedProcess:
    """python -m codegen in a fresh interpreter, from the project root."""
    return run([sys.executable, "-m", "codegen", *args], cwd=ROOT,
               env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1", **env}, timeout=600)


def test_cli_runs_give_identical_trees(tmp_path: Path) -> None:
    """Two CLI runs (different hash seeds, different folders) write identical trees."""
    toml = write_scenario(scenario_entry("rand_n4_undirected_sqrt")[0], tmp_path / "r.toml")
    files = [*(SCENARIO_DIR / f"{p}.toml" for p in PRESETS), toml]
    for out, seed in (("a", "0"), ("b", "12345")):
        proc = cli([*files, "--out", tmp_path / out], PYTHONHASHSEED=seed)
        assert proc.returncode == 0, proc.stderr
    a, b = tree(tmp_path / "a"), tree(tmp_path / "b")
    assert a.keys() == b.keys()
    assert len({k.split("/")[0] for k in a}) == len(files)
    assert [k for k in a if a[k] != b[k]] == []


def test_cli_output_independent_of_locale(tmp_path: Path) -> None:
    files = [SCENARIO_DIR / "paper_tree_global.toml"]
    assert cli([*files, "--out", tmp_path / "utf8"], PYTHONUTF8="1").returncode == 0
    proc = cli([*files, "--out", tmp_path / "c"], LC_ALL="C", LANG="C", PYTHONUTF8="0",
               PYTHONCOERCECLOCALE="0")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert tree(tmp_path / "c") == tree(tmp_path / "utf8")


class Injected(Exception):
    """The failure injected into a file write."""


def fail_writes_after(monkeypatch: pytest.MonkeyPatch, count: int, exc: BaseException) -> None:
    """The (count+1)-th file opened for writing (pathlib or open()) raises exc."""
    calls = {"n": 0}
    real_open = io.open

    def guarded(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if any(c in mode for c in "wax+"):
            calls["n"] += 1
            if calls["n"] > count:
                raise exc
        return real_open(file, mode, *args, **kwargs)
    monkeypatch.setattr(io, "open", guarded)
    monkeypatch.setattr(builtins, "open", guarded)


def only_entries(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir())


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), Injected("boom"),
                                 KeyboardInterrupt()], ids=["ENOSPC", "exception", "interrupt"])
def test_failing_write_keeps_previous_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             exc: BaseException) -> None:
    scn = scenario("paper_tree_global")
    export.write(export.generate(scn, export.ExportOptions("taylor", "float")), tmp_path)
    before = tree(tmp_path / scn.name)
    new = export.generate(scn)
    with monkeypatch.context() as m:
        fail_writes_after(m, 3, exc)
        with pytest.raises(type(exc)):
            export.write(new, tmp_path)
    assert tree(tmp_path / scn.name) == before
    assert only_entries(tmp_path) == [scn.name], "no temporary folders left behind"
    export.write(new, tmp_path)  # and a later write still works
    assert tree(tmp_path / scn.name) == {k: v.encode() for k, v in new.files.items()}


def test_a_build_interrupted_inside_write_leaves_the_previous_folder(tmp_path: Path) -> None:
    """export.write(..., then=build): the build runs in the temporary folder, so a build
    stopped half-way (a signal; make firmware left an ar temporary that blocked every later
    run) leaves the previous folder as it was and nothing else; a finished one goes in whole."""
    scn = scenario("paper_tree_global")
    gen = export.generate(scn)
    export.write(gen, tmp_path)
    before = tree(tmp_path / scn.name)

    def interrupted(folder: Path) -> None:
        (folder / "stZVPddm").write_bytes(b"")  # what ar leaves while it writes
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        export.write(gen, tmp_path, then=interrupted)
    assert tree(tmp_path / scn.name) == before
    assert only_entries(tmp_path) == [scn.name]
    written = export.write(gen, tmp_path, then=lambda f: (f / "lib_x.a").write_bytes(b"!"))
    assert (written.directory / "lib_x.a").read_bytes() == b"!"


@pytest.mark.parametrize("prefix", ["_", "__x", "p__q", "9p", "x" * 33, "p-q"])
def test_a_prefix_casadi_cannot_take_is_one_error_line(prefix: str, tmp_path: Path) -> None:
    """Leading or double underscores are not CasADi function names and a long prefix is not
    a file name: refused by the option's own rule (a CasADi traceback before)."""
    proc = subprocess.run([sys.executable, "-m", "codegen", str(SCENARIO_DIR /
                                                               "line4_order4.toml"),
                           "--out", str(tmp_path), "--prefix", prefix],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "prefix must be up to 32 letters" in proc.stderr and not any(tmp_path.iterdir())


def test_failing_cli_keeps_previous_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                           ) -> None:
    """CLI with two scenarios, the second's write fails mid-way: the first is fully replaced,
    the second keeps its previous folder, nothing temporary remains."""
    names = ("paper_tree_global", "paper_cycle_global")
    files = [str(SCENARIO_DIR / f"{n}.toml") for n in names]
    out = tmp_path / "out"
    assert cli_main([*files, "--out", str(out), "--real", "float"]) == 0
    before = {n: tree(out / n) for n in names}
    fresh = export.generate(scenario(names[0]))
    with monkeypatch.context() as m:
        fail_writes_after(m, len(fresh.files) + 2, Injected("disk full"))
        with pytest.raises(Injected):
            cli_main([*files, "--out", str(out)])
    assert tree(out / names[0]) == {k: v.encode() for k, v in fresh.files.items()}
    assert tree(out / names[1]) == before[names[1]]
    assert only_entries(out) == sorted(names)


def test_cli_bad_input_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                      ) -> None:
    raw = json.loads(json.dumps(scenario_entry("rand_n2_tree_sqrt")[0]))
    raw["control"]["gains"] = [1.0]  # n = 2 gains required
    bad = write_scenario(raw, tmp_path / "bad.toml")
    out = tmp_path / "out"
    assert cli_main([str(SCENARIO_DIR / "paper_tree_global.toml"), str(bad),
                     "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {bad}: control.gains")
    assert not out.exists() or only_entries(out) == []


def test_failing_final_rename_keeps_previous_output(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """The two-rename fallback (where renameat2's exchange is unavailable): an interrupt
    between moving the previous folder aside and moving the new one in puts the previous back."""
    import codegen.atomic as atomic

    scn = scenario("paper_tree_global")
    export.write(export.generate(scn, export.ExportOptions("taylor", "float")), tmp_path)
    before = tree(tmp_path / scn.name)
    real_rename = os.rename
    calls = {"n": 0}

    def rename(src: Any, dst: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:  # target -> .old succeeded; now tmp -> target
            raise KeyboardInterrupt
        return real_rename(src, dst)
    with monkeypatch.context() as m:
        m.setattr(atomic, "_LIBC", None)
        m.setattr(atomic.os, "rename", rename)
        with pytest.raises(KeyboardInterrupt):
            export.write(export.generate(scn), tmp_path)
    assert only_entries(tmp_path) == [scn.name]
    assert tree(tmp_path / scn.name) == before


# ====================================================================== 8. golden files
@pytest.fixture(scope="session")
def regenerated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every shipped scenario through the CLI, as `make regen` does, into tmp."""
    out = tmp_path_factory.mktemp("regen")
    assert cli_main([*(str(SCENARIO_DIR / f"{p}.toml") for p in PRESETS), "--out", str(out)]) == 0
    assert cli_main([*(str(SCENARIO_DIR / f"{p}.toml") for p in PAPER), "--out", str(out),
                     "--controller", "consensus"]) == 0
    return out


@pytest.mark.parametrize("preset", [*PRESETS, *(f"{p}_consensus" for p in PAPER)])
def test_golden_files(regenerated: Path, preset: str) -> None:
    fresh, committed = tree(regenerated / preset), tree(GENERATED / preset)
    hint = f"generated/{preset}/ is out of date: run `make regen`"
    missing, extra = sorted(fresh.keys() - committed.keys()), sorted(committed.keys() - fresh)
    assert not missing and not extra, f"{hint} (missing {missing}, unexpected {extra})"
    for name in sorted(fresh):
        if fresh[name] != committed[name]:
            diff = "".join(list(difflib.unified_diff(
                committed[name].decode("utf-8", "replace").splitlines(keepends=True),
                fresh[name].decode("utf-8", "replace").splitlines(keepends=True),
                f"generated/{preset}/{name} (committed)", f"{name} (regenerated)"))[:200])
            pytest.fail(f"{hint}; first differing file {name}:\n{diff}", pytrace=False)


# ====================================================================== 9. firmware example
def test_firmware_example_with_its_makefile(tmp_path: Path) -> None:
    """The committed generated/<preset>/ (copied to tmp): `make all shared example` builds the
    static library, the shared library and the example; the example prints the CasADi values
    at t = 0 and the shared library loads with casadi.external."""
    preset = "paper_undirected_asymmetric"
    d = tmp_path / preset
    shutil.copytree(GENERATED / preset, d, ignore=shutil.ignore_patterns(*ARTIFACTS))
    env = {k: v for k, v in os.environ.items()
           if k not in ("CFLAGS", "CC", "AR", "MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    proc = run(["make", "-C", d, "all", "shared", "example"], env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert (d / f"lib{preset}.a").is_file()
    example = run([d / "example"])
    assert example.returncode == 0, example.stderr
    scn = scenario(preset)
    gen = export.generate(scn)
    b = Built(preset, scn, gen, d, {}, d / f"lib{preset}.so", "double", "taylor", 0.0)
    compare_firmware(b, example.stdout)
    for ctrl in gen.controllers:
        inp = draw_inside(scn, ctrl, rng_for(preset, ctrl.agent, "make"), 20)
        ext = ca.external(f"agent_{ctrl.agent}", str(b.library))
        check_double(evaluate(ext, inp), evaluate(ctrl.function, inp),
                     f"make shared agent {ctrl.agent}")


# ====================================================================== 10. forward
@pytest.mark.parametrize("key", FORWARD_CASES)
def test_forward_matches_taylor_c(built: Callable[..., Built], key: str) -> None:
    """--alpha-dot forward: compiles (strict flags, in the fixture), its manifest says so, and
    its C equals the taylor C (and its own CasADi function) at random inputs to 1e-12."""
    fwd, tay = built(key, "double", "forward"), built(key, "double", "taylor")
    man = json.loads((fwd.directory / "manifest.json").read_text(encoding="utf-8"))
    assert man["options"]["alpha_dot"] == "forward" and man["options"]["real"] == "double"
    require_ok(run_all([[CC, *STRICT, "-c", src, "-o", os.devnull] for src in fwd.sources()]),
               f"strict compile of {key} (forward)")
    differs = 0.0
    for ctrl in fwd.gen.controllers:
        inp = draw_inside(fwd.scn, ctrl, rng_for(key, ctrl.agent, "forward"), SAMPLES)
        c_fwd = evaluate(ca.external(f"agent_{ctrl.agent}", str(fwd.library)), inp)
        c_tay = evaluate(ca.external(f"agent_{ctrl.agent}", str(tay.library)), inp)
        check_double(c_fwd, evaluate(ctrl.function, inp), f"{key} agent {ctrl.agent} forward")
        differs = max(differs, check_double(c_fwd, c_tay, f"{key} agent {ctrl.agent}",
                                            "forward C vs taylor C"))
    _NOTES.append(f"forward vs taylor C {key}: max normwise difference {differs:.3e}")


def test_cli_options_reach_the_output(tmp_path: Path) -> None:
    """--alpha-dot forward --real float through the CLI equals generate(scn, forward, float)."""
    toml = write_scenario(scenario_entry("rand_n3_cycle_tan")[0], tmp_path / "s.toml")
    assert cli_main([str(toml), "--out", str(tmp_path / "out"), "--alpha-dot", "forward",
                     "--real", "float"]) == 0
    gen = export.generate(load(toml), export.ExportOptions("forward", "float"))
    assert tree(tmp_path / "out" / gen.name) == {k: v.encode() for k, v in gen.files.items()}
    man = json.loads(gen.files["manifest.json"])
    assert man["options"] == {"alpha_dot": "forward", "real": "float", "prefix": "",
                              "controller": "edge"}


# ====================================================================== margin accuracy
def test_margin_accurate_for_small_edge_errors(built: Callable[..., Built]) -> None:
    b = built("paper_tree_asymmetric")
    ctrl = b.controller(1)
    rng = rng_for("small errors")
    inp = draw_inside(b.scn, ctrl, rng, SAMPLES)
    for k1 in ctrl.edges:
        e = rng.choice([-1, 1], (SAMPLES, b.scn.dim)) * 10 ** rng.uniform(-9, -5, (SAMPLES,
                                                                                   b.scn.dim))
        place_neighbour(b.scn, ctrl, inp, k1, e)
    errors = edge_errors(inp, b.scn, ctrl)
    want = np.full(SAMPLES, np.inf)
    for k1, e in errors.items():
        p = b.scn.performance[k1 - 1]
        zeta = perf_P_inv(p.function, e) / beta_of(p, inp.t)[:, None]
        want = np.minimum(want, np.minimum(zeta + p.delta_lower, p.delta_upper - zeta).min(1))
    c = evaluate(ca.external(f"agent_{ctrl.agent}", str(b.library)), inp)
    err = normwise(c[2], want[:, None])
    record("margin vs exact (small |e|, double)", float(err.max()), "paper_tree_asymmetric")
    assert err.max() <= C_DOUBLE_RTOL


# ====================================================================== timing (measured)
def test_measure_paper_codegen_and_compile_time(tmp_path: Path) -> None:
    """generate + write + `gcc -O2 -fPIC -shared` of all agents (one serial gcc), per preset."""
    total = 0.0
    for preset in PAPER:
        start = time.perf_counter()
        gen = export.generate(load(SCENARIO_DIR / f"{preset}.toml"))
        written = export.write(gen, tmp_path)
        mid = time.perf_counter()
        sources = sorted(written.directory.glob("agent_*.c"))
        require_ok([run([CC, "-O2", "-fPIC", "-shared", "-o", written.directory / "lib.so",
                         *sources, "-lm"])], f"compiling {preset}")
        end = time.perf_counter()
        total += end - start
        _NOTES.append(f"timing {preset}: codegen+write {mid - start:.2f} s, gcc -O2 "
                      f"{end - mid:.2f} s")
    _NOTES.append(f"timing all {len(PAPER)} paper presets: {total:.2f} s")

"""Shared fixtures and the NAMED TOLERANCES of the controller-math tests.

Every tolerance is a module constant with a one-line reason; the tests read them through the
``tol`` fixture (or import them). Measured worst errors are noted next to each (at the time of
writing), so a tolerance that is loose or tight by orders of magnitude stands out.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from closed_loop import ClosedLoop
from factory import scenario_dict

from codegen.scenario import Scenario, parse

# ---------------------------------------------------------------------- named tolerances
#: taylor vs forward alpha-dot methods, same inputs: both are exact derivatives, so only
#: rounding differs (~100 ulp through <= 5 nested derivative levels); the brief's 1e-12.
#: Measured <= 1e-13 (n = 6).
METHODS_RTOL = 1e-12

#: CasADi controller vs the SymPy/mpmath oracle (30 digits, rounded once): CasADi's double
#: rounding amplified by the derivative nesting; the brief's 1e-10. Measured <= 1.2e-14.
ORACLE_RTOL = 1e-10

#: jet entry alpha_q^(p) vs Richardson/Ridders central differences of alpha_q^(p-1) along the
#: DOP853 dense output: dense-output error ~1e-13 (closed_loop.RTOL) times 1/(2 h_min) = 800
#: times the alphas' state sensitivity, plus the extrapolated truncation error; measured
#: <= 8e-9, so 1e-6 leaves > 100x margin while a wrong term (gain, missing beta', a jet off by
#: 1e-4 relative) misses by >= 1e-4.
ALPHA_DOT_RTOL = 1e-6

#: the proof's closed-loop error equations (z_1 = S, z_2..z_n, theta_hat): the same
#: differencing budget as ALPHA_DOT_RTOL (z_q is x_q minus an alpha). Measured <= 5e-9.
ERROR_EQUATION_RTOL = 1e-6

#: agents sharing an undirected edge compute its s, zeta, W, D by the same formula from the same
#: numbers; only CSE / operation order may differ (a few ulp). Measured 0 (bitwise equal).
SHARED_EDGE_RTOL = 1e-13

#: a deliberately wrong equation (test family 5) must miss by at least this factor times the
#: tolerance it is checked with, so no tolerance is vacuous.
MUTANT_FACTOR = 100.0

#: agent-level (edge-level) relative errors are normed by max(||own||, SCALE_FLOOR *
#: max over agents (edges)): a signal that happens to be tiny at one agent is not judged by
#: rounding noise relative to its own size.
SCALE_FLOOR = 1e-3

# ---------------------------------------------------------------------- numerical settings
#: largest central-difference step (s) and Richardson levels (steps h, h/2, ..., h/16; the
#: table entry with the smallest error estimate is used, Ridders' method).
FD_STEP = 1e-2
FD_LEVELS = 5
#: closed-loop horizon (s) and the times at which derivatives are checked.
HORIZON = 1.0
CHECK_TIMES = (0.1, 0.45, 0.9)


@pytest.fixture(scope="session")
def tol() -> SimpleNamespace:
    """The named tolerances and numerical settings above."""
    return SimpleNamespace(
        methods=METHODS_RTOL, oracle=ORACLE_RTOL, alpha_dot=ALPHA_DOT_RTOL,
        error_equation=ERROR_EQUATION_RTOL, shared_edge=SHARED_EDGE_RTOL,
        mutant_factor=MUTANT_FACTOR, scale_floor=SCALE_FLOOR, fd_step=FD_STEP,
        fd_levels=FD_LEVELS, horizon=HORIZON, check_times=CHECK_TIMES)


# ---------------------------------------------------------------------- scenarios
def case_seed(*key: Any) -> int:
    """A stable seed from the case parameters (independent of test order and hash seeds)."""
    return zlib.crc32(repr(key).encode())


def build_scenario(agents: int, order: int, dim: int, kind: str, function: str,
                   regressor: str = "friction", seed: int = 0, k1: float = 10.0,
                   k2: float = 100.0, gains_scale: float = 1.0) -> Scenario:
    """A random feasible scenario from tests/factory.py, with per-agent true theta_i and a
    nonzero initial theta_hat (so theta~ is nontrivial), and the given friction constants."""
    rng = np.random.default_rng(case_seed(agents, order, dim, kind, function, regressor, seed))
    for _ in range(100):
        raw = scenario_dict(rng, agents=agents, order=order, dim=dim, kind=kind,
                            function=function, regressor=regressor)
        raw["control"]["gains"] = [gains_scale * g for g in raw["control"]["gains"]]
        if regressor == "friction":
            raw["model"] |= {"k1": k1, "k2": k2,
                             "theta": rng.uniform(0.1, 0.5, (agents, dim)).tolist()}
            raw["initial"]["theta_hat"] = rng.uniform(-0.3, 0.3, (agents, dim)).tolist()
            raw["control"]["adaptation"] = rng.uniform(0.5, 2.0, dim).tolist()
        scn = parse(raw, "<test>")
        if not scn.initial_violations():
            return scn
    raise RuntimeError("could not draw a feasible random scenario")


_SCENARIOS: dict[tuple, Scenario] = {}
_LOOPS: dict[tuple, tuple[ClosedLoop, Any]] = {}


@pytest.fixture(scope="session")
def scenario_of() -> Callable[..., Scenario]:
    """Cached :func:`build_scenario`."""
    def get(*args: Any, **kwargs: Any) -> Scenario:
        key = (args, tuple(sorted(kwargs.items())))
        if key not in _SCENARIOS:
            _SCENARIOS[key] = build_scenario(*args, **kwargs)
        return _SCENARIOS[key]
    return get


@pytest.fixture(scope="session")
def simulated(scenario_of) -> Callable[..., tuple[ClosedLoop, Any]]:
    """Cached closed loop: ``simulated(method, agents, order, dim, kind, function, ...)`` ->
    (ClosedLoop, solve_ivp solution over [0, HORIZON] with dense output). Shared by the
    alpha-dot and error-equation tests, so each trajectory is integrated once per session."""
    def get(method: str, *args: Any, **kwargs: Any) -> tuple[ClosedLoop, Any]:
        key = (method, args, tuple(sorted(kwargs.items())))
        if key not in _LOOPS:
            loop = ClosedLoop(scenario_of(*args, **kwargs), method)
            _LOOPS[key] = (loop, loop.simulate(HORIZON))
        return _LOOPS[key]
    return get


# ---------------------------------------------------------------------- one build cache
@pytest.fixture(scope="session")
def shared_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One build cache for the whole session, shared by the pytest-xdist workers (the folder
    above each worker's base folder), so a controller is compiled once however many test
    files run it. edgeform's cache is safe under concurrent builds (test_reliability's race
    tests); tests of the cache itself keep folders of their own."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    path = root / "shared-build"
    path.mkdir(mode=0o700, exist_ok=True)
    return path


@pytest.fixture(scope="session")
def build_root(shared_build: Path) -> Path:
    """The build cache of the simulation tests (see shared_build)."""
    return shared_build


# ---------------------------------------------------------------------- worst-error report
_WORST: dict[str, tuple[float, str]] = {}


@pytest.fixture(scope="session")
def record_worst() -> Callable[[str, float, str], None]:
    """record_worst(family, error, where): keep the largest error per test family; printed in
    the terminal summary (the measured numbers behind the tolerances above)."""
    def record(family: str, error: float, where: str) -> None:
        _merge_worst({family: (float(error), where)})
    return record


def _merge_worst(worst: dict[str, tuple[float, str]]) -> None:
    for family, (error, where) in worst.items():
        if family not in _WORST or error > _WORST[family][0]:
            _WORST[family] = (error, where)


def pytest_sessionfinish(session: Any) -> None:
    """Under pytest-xdist a worker hands its worst errors to the controller."""
    output = getattr(session.config, "workeroutput", None)
    if output is not None:
        output["worst"] = dict(_WORST)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: Any, error: Any) -> None:
    """The controller's side (an xdist hook, called only when xdist runs the suite)."""
    _merge_worst(getattr(node, "workeroutput", {}).get("worst", {}))


def pytest_terminal_summary(terminalreporter: Any) -> None:
    _firmware_skips(terminalreporter)
    if not _WORST:
        return
    terminalreporter.section("controller-math worst errors")
    for family in sorted(_WORST):
        error, where = _WORST[family]
        terminalreporter.write_line(f"{family:40s} {error:10.3e}  {where}")


def _firmware_skips(terminalreporter: Any) -> None:
    """One line when the firmware tests could not run here: which, why, and the command."""
    skipped = [r for r in terminalreporter.stats.get("skipped", []) if "firmware" in r.keywords]
    if skipped:
        reason = skipped[0].longrepr[2] if isinstance(skipped[0].longrepr, tuple) else ""
        terminalreporter.write_line(
            f"NOT RUN: {len(skipped)} firmware tests (tests/test_firmware.py): "
            f"{reason.removeprefix('Skipped: ')}", yellow=True, bold=True)

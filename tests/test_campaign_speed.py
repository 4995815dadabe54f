"""A campaign run's per-run work (issue 21): the certificate's rows are kept on the harness's
linearizer (the true theta's row is computed once per campaign, each run's final estimate is
its own), the operating point's Jacobians come from one CasADi call, BLAS is limited through
one threadpoolctl controller, and a worker thread calls the C directly. Every run's row of
runs.csv equals the one of the unoptimised path: a fresh linearizer per run, the
operating point by :func:`sim.steady.linearize_at` agent by agent."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest

from codegen.scenario import load
from sim import steady
from sim.campaign.__main__ import libraries
from sim.campaign.spec import parse_campaign
from sim.campaign.worker import harness, row
from sim.integrate import run_cancellable
from sim.simulate import Settings

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ["paper_tree_global", "paper_cycle_asymmetric", "ring4_order3_tan", "line4_order4"]


def _reference_operating_point(lin, theta_hat, theta):
    """The operating point as it was computed before: linearize_at at the formation."""
    scn = lin.scenario
    N, n, d = scn.agents, scn.order, scn.dim
    x = np.zeros((1, N, n * d))
    x[0, :, :d] = steady.formation_positions(scn)
    return steady.linearize_at(lin, np.array([steady.steady_time(scn)]), x,
                               np.asarray(theta_hat, dtype=float).reshape(1, N, scn.nu),
                               np.asarray(theta, dtype=float).reshape(N, scn.nu))[0]


@pytest.mark.parametrize("name", PRESETS)
def test_operating_point_in_one_call_is_bitwise_linearize_at(name: str) -> None:
    scn = load(ROOT / "scenarios" / f"{name}.toml")
    lin = steady.linearizer(scn)
    rng = np.random.default_rng(3)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    for _ in range(2):
        th = rng.uniform(-1.0, 1.0, (scn.agents, scn.nu))
        got = steady.operating_point(lin, th, theta)
        ref = _reference_operating_point(lin, th, theta)
        assert all(np.array_equal(a, b) for a, b in zip(got.gains, ref.gains, strict=True))
        assert all(np.array_equal(a, b) for a, b in zip(got.plant, ref.plant, strict=True))


@pytest.mark.parametrize("deployment", [None, {"rate": 1000.0}])
def test_campaign_rows_equal_the_unoptimised_path(deployment, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    data = {"name": "speed", "scenario": str(ROOT / "scenarios" / "paper_tree_global.toml"),
            "runs": 4, "seed": 5, "initial": {"positions": {"around": "scenario",
                                                             "scale": 0.1}},
            "model": {"theta": {"low": 0.2, "high": 0.3}}}
    if deployment:
        data["deployment"] = deployment
    c = parse_campaign(data, str(tmp_path / "speed.toml"))
    lib = libraries(c, tmp_path / "generated", tmp_path / "build", True)["double"]
    h = harness(lib, c.scenario, str(tmp_path / "build"))
    settings = Settings()
    runs = [0, 1, 2, 1]  # a repeated run hits the kept rows
    fast = [row(c, 0, k, h, settings) for k in runs]
    assert h.linearizer()._rows  # the rows were kept
    assert len({r["theta_1_1"] for r in fast}) == 3  # each run its own true theta

    monkeypatch.setattr(steady, "operating_point", _reference_operating_point)
    slow = []
    for k in runs:
        fresh = dataclasses.replace(h, memo={})  # a new linearizer, no kept rows
        slow.append(row(c, 0, k, fresh, settings))
    for a, b in zip(fast, slow, strict=True):
        a, b = dict(a), dict(b)
        a.pop("wall_time_s"), b.pop("wall_time_s")
        assert a == b
    assert {**fast[1], "wall_time_s": 0} == {**fast[3], "wall_time_s": 0}


def test_a_worker_thread_calls_directly() -> None:
    """Off the main thread no signal can arrive: run_cancellable calls in this thread."""
    import ctypes

    seen = {}

    def work() -> None:
        seen["value"] = run_cancellable(lambda: threading.current_thread().name,
                                        ctypes.c_int(0))

    t = threading.Thread(target=work, name="a-worker")
    t.start()
    t.join()
    assert seen["value"] == "a-worker"
    assert run_cancellable(lambda: threading.current_thread().name,
                           ctypes.c_int(0)) == "edgeform-integration"


@pytest.mark.parametrize("rate", [None, 500.0])
def test_kept_rows_give_each_estimate_its_own_certificate(rate) -> None:
    """certify on one linearizer over changing estimates and true thetas: every certificate
    equals the one of a fresh linearizer (nothing of another run's row leaks in)."""
    scn = load(ROOT / "scenarios" / "paper_tree_global.toml")
    shared = steady.linearizer(scn)
    rng = np.random.default_rng(11)
    draws = [rng.uniform(0.0, 0.5, (2, scn.agents, scn.nu)) for _ in range(3)]
    for th, theta in [*draws, draws[0]]:
        hats = [("final", th), ("true", theta)]
        got = steady.certify(shared, theta, rate, 0, hats, find_rate=False)
        ref = steady.certify(steady.linearizer(scn), theta, rate, 0, hats, find_rate=False)
        assert got.value == ref.value and got.theta_hat_used == ref.theta_hat_used
        assert got.candidates == ref.candidates and got.dominant == ref.dominant


def _rows_without_wall(path: Path) -> list[dict]:
    import csv

    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(fh)]


def test_a_small_campaign_runs_in_process_with_the_clusters_rows(tmp_path: Path) -> None:
    """At most IN_PROCESS_ROWS rows and no --workers: no cluster is started, and every file
    but the timing equals the one a local cluster (--workers 1) writes."""
    import subprocess
    import sys

    import tomli_w

    from sim.campaign.__main__ import IN_PROCESS_ROWS

    data = {"name": "small", "scenario": str(ROOT / "scenarios" / "paper_tree_global.toml"),
            "runs": 6, "seed": 3, "initial": {"positions": {"around": "scenario",
                                                             "scale": 0.1}}}
    assert data["runs"] <= IN_PROCESS_ROWS
    file = tmp_path / "small.toml"
    file.write_text(tomli_w.dumps(data))
    outs = {}
    for label, extra in (("here", []), ("cluster", ["--workers", "1"])):
        out = tmp_path / label
        proc = subprocess.run([sys.executable, "-m", "sim.campaign", str(file), "--out",
                               str(out), "--build", str(tmp_path / "build"), *extra],
                              capture_output=True, text=True, cwd=tmp_path, check=False)
        assert proc.returncode in (0, 3), proc.stderr
        outs[label] = (proc.stdout, out / "small")
    assert "in this process" in outs["here"][0] and "local cluster" in outs["cluster"][0]
    here, cluster = outs["here"][1], outs["cluster"][1]
    assert _rows_without_wall(here / "runs.csv") == _rows_without_wall(cluster / "runs.csv")
    for name in ("summary.json", "margin_histogram.png", "start_vs_min_margin.png"):
        assert (here / name).read_bytes() == (cluster / name).read_bytes(), name


def test_initial_violations_are_kept_per_scenario_and_never_carried_to_a_replaced_one() -> None:
    """A run asks a scenario for its initial violations five times: computed once, kept on
    the (frozen) scenario; a scenario made from it with other starts computes its own."""
    scn = load(ROOT / "scenarios" / "paper_tree_asymmetric.toml")  # the printed, infeasible
    assert scn.initial_violations() and scn.initial_violations() is scn.initial_violations()
    at_formation = tuple(map(tuple, steady.formation_positions(scn).tolist()))
    moved = dataclasses.replace(scn, initial_positions=at_formation)
    assert moved.initial_violations() == () and scn.initial_violations()


# --- issue 21 (21i): the quick steady-state verdict, the lean finish, the growth fit's
# shortcut, the compile order ---------------------------------------------------------------

#: two LAPACK eigenvalue computations of similar small matrices (the quotient in two
#: orthonormal bases of one subspace): their eigenvalues agree to a few ulps of ||A||
EIGEN_ATOL = 1e-9


class _Stub:
    """What certificate and quick_certificate use of a harness: its linearizer."""

    def __init__(self, lin) -> None:
        self.lin = lin

    def linearizer(self):
        return self.lin


def _at_rate(scn, rate):
    from codegen.scenario import Deployment

    return scn if rate is None else dataclasses.replace(scn, deployment=Deployment(rate=rate))


@pytest.mark.parametrize("rate", [None, 100.0, 1000.0])
@pytest.mark.parametrize("name", ["paper_tree_global", "paper_cycle_asymmetric",
                                  "ring4_order3_tan", "line4_order4"])
def test_the_quick_verdict_is_the_full_one(name: str, rate) -> None:
    """Over random estimates (and true thetas) on one linearizer: quick_certificate's
    verdict equals certificate's on a fresh one, every time; where it answers itself, its
    bound is at least the full verdict's value (the seen modes are among the quotient's)."""
    scn0 = _at_rate(load(ROOT / "scenarios" / f"{name}.toml"), rate)
    shared = _Stub(steady.linearizer(scn0))
    rng = np.random.default_rng(7)
    theta0 = np.asarray(scn0.theta, dtype=float).reshape(scn0.agents, scn0.nu)
    answered = 0
    for k in range(8):
        theta = theta0 * (1 + rng.uniform(-0.2, 0.2, theta0.shape)) if k % 3 == 2 else theta0
        scn = dataclasses.replace(scn0, theta=tuple(map(tuple, theta.tolist())))
        th = theta0 * (1 + rng.uniform(-0.5, 0.5, theta0.shape)) + rng.uniform(-0.1, 0.1,
                                                                              theta0.shape)
        quick = steady.quick_certificate(shared, scn, th)
        full = steady.certificate(_Stub(steady.linearizer(scn)), scn, th)
        assert quick.stable == full.stable, k
        if isinstance(quick, steady.QuickCertificate):
            answered += 1
            assert quick.bound >= full.value - EIGEN_ATOL
        else:
            assert quick.value == full.value and quick.dominant == full.dominant
    # the structures whose every estimate is stable at this rate are answered quickly
    # (paper_cycle_asymmetric's unequal estimates leave unstable common motion, which only
    # the full verdict's modes exclude; at 100 Hz most loops are unstable)
    if name != "paper_cycle_asymmetric" and (rate != 100.0 or name == "line4_order4"):
        assert answered >= 5


@pytest.mark.parametrize("name", ["paper_tree_global", "paper_cycle_asymmetric",
                                  "ring4_order3_tan", "octahedron_3d"])
def test_the_quick_verdicts_matrix_is_the_continuous_one(name: str) -> None:
    """The quick verdict's continuous matrix, placed straight from the operating point's
    CasADi column, is bitwise continuous_matrix's at the same estimates (kept coordinates)."""
    scn = load(ROOT / "scenarios" / f"{name}.toml")
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    keep = steady.verdict(steady.operating_point(lin, theta, theta), None).keep
    scatter = steady._quick_scatter(lin, keep)
    assert scatter is not None
    base, src, dst = scatter
    f, x0, _shapes = lin._mapped["operating"]
    rng = np.random.default_rng(2)
    for _ in range(3):
        th = theta * rng.uniform(0.5, 1.5, theta.shape)
        flat = np.asarray(f(x0, th.reshape(-1), theta.reshape(-1))).reshape(-1)
        got = base + np.bincount(dst, flat[src], base.size).reshape(base.shape)
        ref = steady.continuous_matrix(steady.operating_point(lin, th, theta))[0]
        assert np.array_equal(got, ref[np.ix_(keep, keep)])


@pytest.mark.parametrize("deployment", [None, {"rate": 1000.0}])
def test_a_lean_run_keeps_every_row_value(deployment, tmp_path: Path) -> None:
    """run(lean=True) (what a campaign row runs: the quick verdict, no bounds arrays) gives
    the same row as the full run, run after run on one harness; the quick verdict answers."""
    from sim.campaign.worker import outcome
    from sim.simulate import run

    data = {"name": "lean", "scenario": str(ROOT / "scenarios" / "paper_tree_global.toml"),
            "runs": 6, "seed": 2, "initial": {"positions": {"around": "scenario",
                                                             "scale": 0.1}}}
    if deployment:
        data["deployment"] = deployment
    c = parse_campaign(data, str(tmp_path / "lean.toml"))
    lib = libraries(c, tmp_path / "generated", tmp_path / "build", True)["double"]
    h = harness(lib, c.scenario, str(tmp_path / "build"))
    quick = 0
    from sim.campaign.draw import draw, run_scenario

    for k in range(c.runs):
        scn = run_scenario(draw(c, k), c.grid[0])
        lean = run(scn, Settings(), harness=h, record=False, lean=True)
        full = run(scn, Settings(), harness=dataclasses.replace(h, memo={}), record=False)
        a, b = outcome(lean), outcome(full)
        a.pop("wall_time_s"), b.pop("wall_time_s")
        assert a == b, k
        assert [(x.name, x.passed) for x in lean.checks] == [(x.name, x.passed)
                                                              for x in full.checks]
        quick += bool(lean.summary["steady_state"].get("quick"))
    assert quick >= c.runs - 1  # the first run's full verdict lends its unseen subspace


def test_the_growth_shortcut_gives_the_fits_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    """exponential_growth skips the fit only where the fit says None (random envelopes, some
    just above and below the ratio), and skips it for a converged run's flat envelope."""
    from sim import simulate

    rng = np.random.default_rng(5)
    cases = [list(3e-12 * (1 + 0.2 * rng.random(8)))]
    for _ in range(400):
        rise = rng.uniform(0.5, 40.0)
        n = int(rng.integers(3, 12))
        env = 1e-9 * rise ** (np.arange(n) / (n - 1)) * np.exp(rng.normal(0, rng.uniform(0, 1),
                                                                          n))
        cases.append(list(env))
    cases += [[1e-3, -1.0, 2e-3], [1.0, float("nan"), 2.0, 3.0], [1e-12] * 8]
    for env in cases:
        assert simulate.exponential_growth(env) == simulate.fitted_growth(env), env
    assert any(simulate.fitted_growth(env) is not None for env in cases)

    def no_fit(*args, **kwargs):
        raise AssertionError("fitted")

    monkeypatch.setattr(simulate.np, "polyfit", no_fit)
    assert simulate.exponential_growth(cases[0]) is None


def test_the_largest_sources_compile_first_into_the_serial_builds_library(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """build_shared_library submits the largest source first (on 2 cores the closed loop's
    loop.c no longer starts last) and links in the given order: the library is byte for byte
    the one of a build that compiles one file after another in that order."""
    import os
    import subprocess

    from sim import integrate

    sizes = {"small": 1, "large": 400, "middle": 40}
    sources = []
    for name, count in sizes.items():
        body = "".join(f"double {name}_{k}(double x) {{ return x * {k + 1}.0; }}\n"
                       for k in range(count))
        (tmp_path / f"{name}.c").write_text(body)
        sources.append(tmp_path / f"{name}.c")
    compiled: list[str] = []
    real = subprocess.run

    def record(cmd, *args, **kwargs):
        if "-c" in cmd:
            compiled.append(Path(cmd[cmd.index("-c") + 1]).stem)
        return real(cmd, *args, **kwargs)

    monkeypatch.setattr(integrate.subprocess, "run", record)
    monkeypatch.setattr(os, "cpu_count", lambda: 1)  # one at a time: the submission order
    integrate.build_shared_library(sources, tmp_path / "a" / "lib.so")
    assert compiled == ["large", "middle", "small"]
    monkeypatch.setattr(integrate.subprocess, "run", real)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    integrate.build_shared_library(sources, tmp_path / "b" / "lib.so")
    serial = tmp_path / "serial"
    serial.mkdir()
    objects = []
    for k, src in enumerate(sources):  # the reference: compiled in order, linked in order
        objects.append(serial / f"{k}_{src.stem}.o")
        real([integrate._compiler(None), *integrate.FLAGS, "-c", str(src), "-o",
              str(objects[-1])], check=True)
    real([integrate._compiler(None), "-shared", *integrate.FLAGS, *map(str, objects), "-o",
          str(serial / "lib.so"), *integrate.LIBS], check=True)
    reference = (serial / "lib.so").read_bytes()
    assert (tmp_path / "a" / "lib.so").read_bytes() == reference
    assert (tmp_path / "b" / "lib.so").read_bytes() == reference

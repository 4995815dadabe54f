"""The stiff integrator (issue 21, part B): SUNDIALS CVODES on the compiled closed loop agrees
with DOPRI5 on every preset, keeps the barrier (a stage outside the feasible set is rejected,
never accepted) and is what ``--integrator auto`` picks for a stiff loop."""

from __future__ import annotations

import csv
import ctypes
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from codegen.scenario import load
from sim import simulate, stiff
from sim.integrate import CSRC_DIR, Status, build_shared_library
from sim.simulate import Settings
from tests.deployments import harness_of

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
PRESETS = sorted(p.stem for p in SCENARIOS.glob("*.toml"))
# Two integrators at rtol 1e-8: the minima and the final errors differ by their integration
# errors, measured up to 3e-6 relative on the presets; 1e-4 leaves room and still fails any
# real disagreement (a missed step's margin, another edge)
AGREE_RTOL = 1e-4
# final errors are differences of positions; each integrator's absolute error on them is
# about rtol 1e-8 times the positions' size (up to ~10 m on the moving presets, which still
# track at t_end: square_tour ends at 1.1e-6 with 1.4e-8 between the two), while converged
# fixed formations reach ~1e-13 with one integrator and ~1e-12 with the other
CONVERGED_FLOOR = 1e-7
# y' = 1 from y = 0 with the barrier margin 1 - y: the feasible set ends at t = 1
BARRIER_RHS_C = """
int barrier_rhs(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    (void)ctx; (void)t;
    dydt[0] = 1.0;
    *margin = 1.0 - y[0];
    return 0;
}
"""


@pytest.fixture(scope="module")
def build_root(shared_build: Path) -> Path:
    root = shared_build
    if not stiff.available(root):
        if os.environ.get("CI") == "true":
            pytest.fail(f"SUNDIALS CVODES missing: {stiff.library(root)}")
        pytest.skip(f"SUNDIALS CVODES missing (apt-get install libsundials-dev): "
                    f"{stiff.library(root)}")
    return root


def close(a: float, b: float, floor: float = 0.0) -> bool:
    return math.isclose(a, b, rel_tol=AGREE_RTOL, abs_tol=floor)


@pytest.mark.parametrize("name", PRESETS)
def test_cvodes_agrees_with_dopri5(name: str, build_root: Path) -> None:
    """Every preset (the infeasible ones forced): the same verdicts, min margin, min
    normalized margin (same edge and axis), max |u|, first crossing and final error."""
    scn = load(SCENARIOS / f"{name}.toml")
    force = bool(scn.initial_violations())
    h = harness_of(scn, build_root)
    runs = {i: simulate._run_continuous(scn, Settings(force=force, integrator=i), h, False,
                                        build_root) for i in ("dopri5", "cvodes")}
    a, b = runs["dopri5"].summary, runs["cvodes"].summary
    assert (a["integrator"], b["integrator"]) == ("dopri5", "cvodes")
    assert [c["passed"] for c in a["checks"]] == [c["passed"] for c in b["checks"]]
    for key in ("min_margin", "min_normalized_margin", "max_abs_u"):
        assert close(a[key], b[key]), (key, a[key], b[key])
    at_a, at_b = a["min_normalized_margin_at"], b["min_normalized_margin_at"]
    assert (at_a["edge"], at_a["axis"]) == (at_b["edge"], at_b["axis"])
    assert close(a["final_max_abs_error"], b["final_max_abs_error"], CONVERGED_FLOOR)
    assert (a["first_violation"] is None) == (b["first_violation"] is None)
    if a["first_violation"] is not None:
        assert a["first_violation"] == b["first_violation"]
    assert b["t_end"] == a["t_end"] == scn.duration


def test_cvodes_rejects_a_stage_outside_the_barrier(build_root: Path, tmp_path: Path) -> None:
    """The driver on y' = 1 with margin 1 - y: the run stops at the barrier (t = 1) after
    rejected attempts, and no checked point (nodes and interpolated points) is outside."""
    src = tmp_path / "barrier_rhs.c"
    src.write_text(BARRIER_RHS_C)
    lib = ctypes.CDLL(str(build_shared_library([src], tmp_path / "libbarrier.so",
                                               include_dirs=[CSRC_DIR])))
    seen: list[tuple[float, float]] = []
    point_fn = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double,
                                ctypes.POINTER(ctypes.c_double))

    @point_fn
    def point(state, t, y):  # noqa: ANN001, ANN202 - a C callback
        seen.append((t, y[0]))
        return 0

    drv = stiff.require(build_root)
    fn = drv.ef_cvodes_run
    fn.restype = ctypes.c_int
    y0 = np.zeros(1)
    opt = stiff._Options(2.0, 1e-8, 1e-10, 0, 8, None)
    st = stiff._Stats()
    status = fn(ctypes.cast(lib.barrier_rhs, ctypes.c_void_p), None, 1,
                ctypes.c_void_p(y0.ctypes.data), ctypes.byref(opt),
                ctypes.cast(point, ctypes.c_void_p), None, ctypes.byref(st))
    assert status == Status.BARRIER
    assert st.n_rejected_barrier > 0
    assert seen and all(y < 1.0 for _, y in seen)
    assert 0.99 < st.t_end < 1.0 and st.t_fail == st.t_end
    times = [t for t, _ in seen]
    assert times == sorted(times)


def test_auto_picks_cvodes_for_a_stiff_loop_only(build_root: Path) -> None:
    """paper_undirected_asymmetric (~15,000 DOPRI5 steps) runs on CVODES under auto,
    paper_tree_global (~800) stays on DOPRI5, bit for bit the plain DOPRI5 run."""
    for name, expected in (("paper_undirected_asymmetric", "cvodes"),
                           ("paper_tree_global", "dopri5")):
        scn = load(SCENARIOS / f"{name}.toml")
        h = harness_of(scn, build_root)
        auto = simulate._run_continuous(scn, Settings(integrator="auto"), h, False, build_root)
        assert auto.summary["integrator"] == expected and auto.passed
        if expected == "dopri5":
            plain = simulate._run_continuous(scn, Settings(), h, False, build_root)
            assert auto.summary["min_margin"] == plain.summary["min_margin"]


def test_a_campaign_runs_on_the_integrator_it_is_given(build_root: Path, tmp_path: Path
                                                       ) -> None:
    """python -m sim.campaign --integrator cvodes: the same outcomes and min normalized
    margins (to AGREE_RTOL) as DOPRI5 on random starts that take DOPRI5 ~30,000 steps, in
    fewer steps."""
    file = Path(__file__).resolve().parents[1] / "campaigns" / "tree_global_anywhere.toml"
    rows = {}
    for integrator in ("dopri5", "cvodes"):
        proc = subprocess.run([sys.executable, "-m", "sim.campaign", str(file), "--runs", "2",
                               "--workers", "1", "--out", str(tmp_path / integrator),
                               "--build", str(tmp_path / "build"), "--integrator", integrator],
                              cwd=tmp_path, capture_output=True, text=True, check=False)
        assert proc.returncode in (0, 3), proc.stderr
        with open(tmp_path / integrator / "tree_global_anywhere" / "runs.csv") as f:
            rows[integrator] = list(csv.DictReader(f))
    assert len(rows["dopri5"]) == len(rows["cvodes"]) == 2
    for a, b in zip(rows["dopri5"], rows["cvodes"], strict=True):
        assert a["outcome"] == b["outcome"]
        assert close(float(a["min_normalized_margin"]), float(b["min_normalized_margin"]))
        assert int(b["steps"]) < int(a["steps"])

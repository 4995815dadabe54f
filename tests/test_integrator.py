"""Tests for the C Dormand-Prince 5(4) barrier integrator (sim/csrc/dopri5.c) and its wrapper."""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from sim.integrate import (
    CSRC_DIR,
    DOPRI5_SOURCE,
    Status,
    Trajectory,
    build_shared_library,
    integrate,
)

TEST_RHS_C = r"""
#include <math.h>
#include <stddef.h>

/* ctx: double[1 + n*n] = {n, A row-major}; y' = A y, no barrier. */
int rhs_linear(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    const double *p = (const double *)ctx;
    int n = (int)p[0], i, j;
    (void)t;
    for (i = 0; i < n; ++i) {
        double acc = 0.0;
        for (j = 0; j < n; ++j) {
            acc += p[1 + i * n + j] * y[j];
        }
        dydt[i] = acc;
    }
    *margin = 1.0;
    return 0;
}

/* ctx: double[1] = {mu}; Van der Pol oscillator, no barrier. */
int rhs_vdp(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    double mu = ((const double *)ctx)[0];
    (void)t;
    dydt[0] = y[1];
    dydt[1] = mu * (1.0 - y[0] * y[0]) * y[1] - y[0];
    *margin = 1.0;
    return 0;
}

/* y' = 1, margin = 1 - y; sign-flipped garbage outside the set. */
int rhs_ramp(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    (void)ctx;
    (void)t;
    *margin = 1.0 - y[0];
    dydt[0] = y[0] < 1.0 ? 1.0 : -5.0;
    return 0;
}

/* y' = -y (1 - y) decays towards the barrier y = 0 (margin = y); NaN outside. */
int rhs_logistic(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    (void)ctx;
    (void)t;
    *margin = y[0];
    dydt[0] = y[0] > 0.0 ? -y[0] * (1.0 - y[0]) : NAN;
    return 0;
}

/* y' = 1 - y rises towards the barrier y = 1 (margin = 1 - y); huge garbage outside. */
int rhs_saturate(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    (void)ctx;
    (void)t;
    *margin = 1.0 - y[0];
    dydt[0] = y[0] < 1.0 ? 1.0 - y[0] : 1e6;
    return 0;
}

/* y' = 1 with margin 1 everywhere, but a NaN derivative for y > 1. */
int rhs_nan_wall(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    (void)ctx;
    (void)t;
    *margin = 1.0;
    dydt[0] = y[0] > 1.0 ? NAN : 1.0;
    return 0;
}

/* y' = -y, NaN for y < 0 (reachable only by overshooting trial stages).
   ctx: long counter of NaN-producing evaluations. */
int rhs_decay_nan(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    (void)t;
    *margin = 1.0;
    if (y[0] < 0.0) {
        *(long *)ctx += 1;
        dydt[0] = NAN;
    } else {
        dydt[0] = -y[0];
    }
    return 0;
}

/* y' = 0, margin < 0 only for t in the open window (ctx[0], ctx[1]). */
int rhs_time_window(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    const double *w = (const double *)ctx;
    (void)y;
    dydt[0] = 0.0;
    *margin = (t > w[0] && t < w[1]) ? -1.0 : 1.0;
    return 0;
}

/* y' = -y with a forbidden band |y - ctx[0]| < ctx[1] (margin = |y - ctx[0]| - ctx[1]). */
int rhs_band(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    const double *b = (const double *)ctx;
    (void)t;
    dydt[0] = -y[0];
    *margin = fabs(y[0] - b[0]) - b[1];
    return 0;
}

/* y' = cos t; the rhs reports an error for t > 0.5. */
int rhs_error(void *ctx, double t, const double *y, double *dydt, double *margin)
{
    (void)ctx;
    (void)y;
    dydt[0] = cos(t);
    *margin = 1.0;
    return t > 0.5 ? 7 : 0;
}
"""

# Driver for the sanitizer build: exercises every exit path of ef_integrate.
SANITIZER_MAIN_C = r"""
#include <math.h>
#include <stdio.h>
#include "dopri5.h"

int rhs_linear(void *, double, const double *, double *, double *);
int rhs_ramp(void *, double, const double *, double *, double *);
int rhs_decay_nan(void *, double, const double *, double *, double *);
int rhs_error(void *, double, const double *, double *, double *);

#define CAP 4096
static double t_out[CAP], y_out[CAP * 3], dense[CAP * 5 * 3], work[EF_WORK_SIZE(3)];

int main(void)
{
    double A[10] = {3.0, -0.1, 2.0, 0.0, -2.0, -0.1, 0.0, 0.5, 0.0, -0.7};
    double y0[3] = {1.0, 0.0, 2.0}, z0[1] = {0.0}, one[1] = {1.0};
    ef_options opt = {1e-8, 1e-8, 0.0, 0.0, 0.0, 0, NULL, 0, NULL, NULL, NULL};
    static volatile int stop = 1;
    ef_stats st;
    long cnt = 0;
    int bad = 0;
    if (ef_integrate(rhs_linear, A, 3, 0.0, 10.0, y0, &opt, CAP, t_out, y_out, dense, work, &st)
        != EF_STATUS_OK || st.t_end != 10.0) bad |= 1;
    if (ef_integrate(rhs_linear, A, 3, 10.0, 0.0, y0, NULL, CAP, t_out, y_out, dense, work, &st)
        != EF_STATUS_OK || st.t_end != 0.0) bad |= 2;
    if (ef_integrate(rhs_ramp, NULL, 1, 0.0, 2.0, z0, &opt, CAP, t_out, y_out, dense, work, &st)
        != EF_STATUS_BARRIER || !(st.t_fail < 1.0)) bad |= 4;
    if (ef_integrate(rhs_decay_nan, &cnt, 1, 0.0, 100.0, one, NULL, CAP, t_out, y_out, dense,
                     work, &st) != EF_STATUS_OK || cnt != st.n_rejected_barrier) bad |= 8;
    if (ef_integrate(rhs_error, NULL, 1, 0.0, 2.0, z0, &opt, CAP, t_out, y_out, dense, work, &st)
        != EF_STATUS_RHS_ERROR) bad |= 16;
    if (ef_integrate(rhs_linear, A, 3, 0.0, 10.0, y0, &opt, 3, t_out, y_out, dense, work, &st)
        != EF_STATUS_BUFFER_FULL || st.n_accepted != 2) bad |= 32;
    opt.max_steps = 5;
    if (ef_integrate(rhs_linear, A, 3, 0.0, 10.0, y0, &opt, CAP, t_out, y_out, dense, work, &st)
        != EF_STATUS_MAX_STEPS || st.n_steps != 5) bad |= 64;
    opt.max_steps = 0;
    opt.cancel = &stop; /* a cancel request (SIGINT) stops before the first step */
    if (ef_integrate(rhs_linear, A, 3, 0.0, 10.0, y0, &opt, CAP, t_out, y_out, dense, work, &st)
        != EF_STATUS_CANCELLED || st.n_steps != 0) bad |= 256;
    opt.cancel = NULL;
    if (ef_integrate(rhs_linear, A, 0, 0.0, 1.0, y0, &opt, CAP, t_out, y_out, dense, work, &st)
        != EF_STATUS_INVALID) bad |= 128;
    printf("bad=%d\n", bad);
    return bad;
}
"""

LIN_A = np.array([[-0.1, 2.0, 0.0], [-2.0, -0.1, 0.0], [0.5, 0.0, -0.7]])
LIN_Y0 = np.array([1.0, 0.0, 2.0])


def _compiler() -> str:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler available")
    return cc


@pytest.fixture(scope="module")
def csrc_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Temporary directory holding the test rhs source."""
    d = tmp_path_factory.mktemp("dopri5")
    (d / "test_rhs.c").write_text(TEST_RHS_C)
    (d / "sanitizer_main.c").write_text(SANITIZER_MAIN_C)
    return d


@pytest.fixture(scope="module")
def lib(csrc_dir: Path) -> ctypes.CDLL:
    """Shared library with dopri5.c plus the test right-hand sides."""
    _compiler()
    so = build_shared_library(
        [DOPRI5_SOURCE, csrc_dir / "test_rhs.c"],
        csrc_dir / "libtest_dopri5.so",
        include_dirs=[CSRC_DIR],
        extra_flags=["-Wall", "-Wextra", "-Werror"],
    )
    return ctypes.CDLL(str(so))


def _linear_ctx() -> np.ndarray:
    return np.concatenate([[float(LIN_A.shape[0])], LIN_A.ravel()])


def _exact_linear(times: np.ndarray, t0: float = 0.0) -> np.ndarray:
    """expm(A (t - t0)) y0 for many t at once (eigen-decomposition; checked against expm)."""
    dt = np.atleast_1d(np.asarray(times, dtype=float)) - t0
    w, v = np.linalg.eig(LIN_A)
    coef = np.linalg.solve(v, LIN_Y0.astype(complex))
    return ((np.exp(np.outer(dt, w)) * coef) @ v.T).real


def test_exact_linear_helper_matches_expm() -> None:
    for dt in [0.0, 0.3, 2.0, 10.0]:
        np.testing.assert_allclose(
            _exact_linear(np.array([dt]))[0], expm(LIN_A * dt) @ LIN_Y0, rtol=1e-13, atol=1e-14
        )


def _vdp(t: float, y: np.ndarray) -> list[float]:
    return [y[1], (1.0 - y[0] ** 2) * y[1] - y[0]]


def _poly_end(traj: Trajectory) -> np.ndarray:
    """Each step's interpolant evaluated at theta = 1 (sum of its coefficients)."""
    return traj.dense.sum(axis=1)


# --------------------------------------------------------------------------- build


def test_strict_c99_compile(csrc_dir: Path) -> None:
    cc = _compiler()
    flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
    proc = subprocess.run(
        [cc, *flags, "-c", str(DOPRI5_SOURCE), "-o", str(csrc_dir / "dopri5_strict.o")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""


def test_sanitizers_clean(csrc_dir: Path) -> None:
    cc = _compiler()
    exe = csrc_dir / "sanitized"
    san = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g"]
    flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", *san]
    srcs = [str(DOPRI5_SOURCE), str(csrc_dir / "test_rhs.c"), str(csrc_dir / "sanitizer_main.c")]
    build = subprocess.run(
        [cc, *flags, f"-I{CSRC_DIR}", *srcs, "-o", str(exe), "-lm"],
        capture_output=True,
        text=True,
        check=False,
    )
    if build.returncode != 0 and "sanitize" in build.stderr and "dopri5" not in build.stderr:
        pytest.skip(f"sanitizer runtime unavailable: {build.stderr}")
    assert build.returncode == 0, build.stderr
    env = {"ASAN_OPTIONS": "detect_leaks=0:abort_on_error=0", "UBSAN_OPTIONS": "halt_on_error=1"}
    run = subprocess.run([str(exe)], capture_output=True, text=True, check=False, env=env)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "runtime error" not in run.stderr and "AddressSanitizer" not in run.stderr
    assert run.stdout.strip() == "bad=0"


def test_build_failure_reports_stderr(tmp_path: Path) -> None:
    _compiler()
    bad = tmp_path / "bad.c"
    bad.write_text("int f(void) { return undeclared_identifier; }\n")
    with pytest.raises(RuntimeError, match="undeclared_identifier"):
        build_shared_library([bad], tmp_path / "libbad.so")
    assert not (tmp_path / "libbad.so").exists()


# ------------------------------------------------------------------ (a) linear system


@pytest.mark.parametrize("tol", [1e-5, 1e-8, 1e-10])
def test_linear_matches_expm_at_nodes_and_between(lib: ctypes.CDLL, tol: float) -> None:
    ctx = _linear_ctx()
    traj = integrate(lib, "rhs_linear", ctx.ctypes.data, LIN_Y0, 0.0, 10.0, rtol=tol, atol=tol)
    assert traj.stats.status == Status.OK
    assert traj.t[0] == 0.0 and traj.t[-1] == 10.0
    assert np.all(np.diff(traj.t) > 0)
    assert traj.stats.n_accepted == traj.t.size - 1
    assert traj.stats.n_steps == traj.stats.n_accepted + traj.stats.n_rejected
    np.testing.assert_array_equal(traj.y[0], LIN_Y0)

    # Global error: a small multiple of the tolerance (observed ~5-7x), at nodes ...
    node_err = np.abs(traj.y - _exact_linear(traj.t)).max()
    assert node_err < 20 * tol
    # ... and at interior points of every step (quartic dense output).
    tt = (traj.t[:-1, None] + np.diff(traj.t)[:, None] * np.array([0.17, 0.5, 0.83])).ravel()
    dense_err = np.abs(traj(tt) - _exact_linear(tt)).max()
    assert dense_err < 20 * tol
    # The interpolant is far better than linear interpolation between nodes.
    lin = np.column_stack([np.interp(tt, traj.t, traj.y[:, i]) for i in range(3)])
    assert dense_err < 0.05 * np.abs(lin - _exact_linear(tt)).max()


def test_linear_backward_in_time(lib: ctypes.CDLL) -> None:
    ctx = _linear_ctx()
    traj = integrate(lib, "rhs_linear", ctx.ctypes.data, LIN_Y0, 5.0, 0.0, rtol=1e-9, atol=1e-9)
    assert traj.stats.status == Status.OK
    assert traj.t[-1] == 0.0 and np.all(np.diff(traj.t) < 0)
    tt = np.linspace(5.0, 0.0, 101)
    assert np.abs(traj(tt) - _exact_linear(tt, t0=5.0)).max() < 2e-8


# ------------------------------------------------- (b) continuity and agreement with scipy


def test_dense_output_continuous_across_steps(lib: ctypes.CDLL) -> None:
    mu = np.array([1.0])
    traj = integrate(lib, "rhs_vdp", mu.ctypes.data, [2.0, 0.0], 0.0, 20.0, rtol=1e-6, atol=1e-6)
    assert traj.stats.status == Status.OK and traj.n_steps > 50
    scale = 1.0 + np.abs(traj.y[1:])
    # theta = 1 of step s reproduces node s+1, which is theta = 0 of step s+1.
    assert np.all(np.abs(_poly_end(traj) - traj.y[1:]) <= 1e-13 * scale)
    np.testing.assert_array_equal(traj.dense[:, 0], traj.y[:-1])
    # Evaluating just left and right of every interior node gives the same value.
    nodes = traj.t[1:-1]
    left, right = traj(np.nextafter(nodes, -np.inf)), traj(np.nextafter(nodes, np.inf))
    assert np.abs(left - right).max() < 1e-12
    np.testing.assert_allclose(traj(traj.t), traj.y, rtol=0, atol=1e-13)


@pytest.mark.parametrize("problem", ["vdp", "linear"])
@pytest.mark.parametrize("tol", [1e-3, 1e-6, 1e-9])
def test_matches_scipy_rk45(lib: ctypes.CDLL, tol: float, problem: str) -> None:
    if problem == "vdp":
        ctx, y0, fun = np.array([1.0]), np.array([2.0, 0.0]), _vdp
    else:
        ctx, y0, fun = _linear_ctx(), LIN_Y0, lambda t, y: LIN_A @ y
    traj = integrate(lib, f"rhs_{problem}", ctx.ctypes.data, y0, 0.0, 20.0, rtol=tol, atol=tol)
    sol = solve_ivp(fun, (0.0, 20.0), y0, method="RK45", rtol=tol, atol=tol, dense_output=True)
    assert traj.stats.status == Status.OK
    # Same method, controller and initial step -> the same step sequence as scipy, up to
    # rounding in the (cancellation-prone) error estimate that feeds the controller.
    assert traj.t.size == sol.t.size
    assert traj.stats.n_rhs == sol.nfev
    np.testing.assert_allclose(traj.t, sol.t, rtol=1e-6, atol=1e-12)
    tt = np.linspace(0.0, 20.0, 4001)
    assert np.abs(traj(tt) - sol.sol(tt).T).max() < 0.1 * tol


# Dormand-Prince tableau, continuous extension and error weights as dopri5.c writes them
# (each a double quotient, as the C constant-folds it)
_A = [[], [1 / 5], [3 / 40, 9 / 40], [44 / 45, -56 / 15, 32 / 9],
      [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729],
      [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]]
_B = [35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84]
_P = [[1.0, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
      [0.0, 0.0, 0.0, 0.0],
      [0.0, 131558114200 / 32700410799, -68118460800 / 10900136933,
       87487479700 / 32700410799],
      [0.0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
      [0.0, 127303824393 / 49829197408, -318862633887 / 49829197408,
       701980252875 / 199316789632],
      [0.0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
      [0.0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423]]


def _in_order(terms: list[float]) -> float:
    """0.0 plus the terms one at a time, in order (Python floats: IEEE doubles)."""
    acc = 0.0
    for term in terms:
        acc += term
    return acc


def _vdp_c(y: list[float]) -> list[float]:
    """rhs_vdp with mu = 1 in the C's order of operations."""
    return [y[1], 1.0 * (1.0 - y[0] * y[0]) * y[1] - y[0]]


def test_step_sums_keep_their_bits(lib: ctypes.CDLL) -> None:
    """Every accepted step's new node and dense coefficients are, bit for bit, those of
    summing each component's stage terms from 0.0 in stage order (zero weights included):
    the fused per-component loops of dopri5.c (issue 21 part H) change no bit."""
    traj = integrate(lib, "rhs_vdp", np.array([1.0]).ctypes.data, np.array([2.0, 0.0]), 0.0,
                     5.0, rtol=1e-6, atol=1e-9)
    assert traj.stats.status == Status.OK and traj.t.size > 20
    for s in range(traj.t.size - 1):
        y, h = [float(v) for v in traj.y[s]], float(traj.t[s + 1] - traj.t[s])
        K = [_vdp_c(y)]
        for a in _A[1:]:
            K.append(_vdp_c([y[i] + h * _in_order([a[j] * K[j][i] for j in range(len(a))])
                             for i in range(2)]))
        y_new = [y[i] + h * _in_order([_B[j] * K[j][i] for j in range(6)]) for i in range(2)]
        K.append(_vdp_c(y_new))
        dense = [y] + [[h * _in_order([K[j][i] * _P[j][q] for j in range(7)]) for i in range(2)]
                       for q in range(4)]
        assert traj.y[s + 1].tolist() == y_new, s
        assert traj.dense[s].tolist() == dense, s


# ----------------------------------------------------------------------- (c) barriers


def test_barrier_escape_stops_at_crossing(lib: ctypes.CDLL) -> None:
    traj = integrate(lib, "rhs_ramp", None, [0.0], 0.0, 2.0, rtol=1e-6, atol=1e-9)
    st = traj.stats
    assert st.status == Status.BARRIER
    assert st.n_rejected_barrier > 0
    assert st.t_fail == st.t_end == traj.t[-1]
    # Exact solution y = t crosses the barrier y = 1 at t = 1.
    assert 1.0 - 1e-9 < st.t_fail < 1.0
    assert np.all(traj.y < 1.0)
    _, ys = traj.sample(16)
    assert np.all(ys < 1.0)
    np.testing.assert_allclose(traj.y[:, 0], traj.t, rtol=0, atol=1e-12)


def test_barrier_approached_asymptotically_from_above(lib: ctypes.CDLL) -> None:
    # y = 1 / (1 + e^t) -> 0, margin = y: never crosses, but loose absolute error control
    # lets trial steps overshoot below zero, which the barrier must reject.
    traj = integrate(lib, "rhs_logistic", None, [0.5], 0.0, 40.0, rtol=1e-6, atol=1e-9)
    st = traj.stats
    assert st.status == Status.OK and st.t_end == 40.0
    assert st.n_accepted >= 50
    assert st.n_rejected_barrier > 0
    assert np.all(traj.y > 0.0)
    exact = 1.0 / (1.0 + np.exp(traj.t))
    assert np.all(np.abs(traj.y[:, 0] - exact) <= 10 * (1e-9 + 1e-6 * exact))


def test_barrier_approached_asymptotically_from_below(lib: ctypes.CDLL) -> None:
    # y = 1 - e^-t -> 1 with margin 1 - y; tf keeps 1 - y representable.
    for rtol, atol in [(1e-6, 1e-9), (1e-2, 1e-1)]:
        traj = integrate(lib, "rhs_saturate", None, [0.0], 0.0, 25.0, rtol=rtol, atol=atol)
        assert traj.stats.status == Status.OK and traj.stats.t_end == 25.0
        assert traj.stats.n_accepted >= 20
        assert np.all(traj.y < 1.0)


def test_intermediate_stage_margin_is_checked(lib: ctypes.CDLL) -> None:
    # Forbidden window (0.25, 0.35): a first step 0 -> 1 has its endpoint and all stages
    # inside the set except stage 3 (t = 0.3), so only the intermediate check rejects it.
    window = np.array([0.25, 0.35])
    traj = integrate(lib, "rhs_time_window", window.ctypes.data, [0.0], 0.0, 1.0, h0=1.0, hmax=1.0)
    assert traj.stats.status == Status.BARRIER
    assert traj.stats.t_fail == pytest.approx(0.25, abs=1e-9)
    assert traj.stats.t_fail <= 0.25
    assert np.all(traj.t <= 0.25)
    # Past the window the integration is unobstructed.
    after = integrate(lib, "rhs_time_window", window.ctypes.data, [0.0], 0.4, 1.0, h0=1.0)
    assert after.stats.status == Status.OK and after.stats.n_rejected_barrier == 0


def test_endpoint_margin_is_checked(lib: ctypes.CDLL) -> None:
    # y' = -y, y(0) = 1, forbidden band (0.365, 0.371).  With h = 1 the stages are
    # 0.8, 0.745, 0.36, 0.111, 0.055 (all allowed) but y_new = 0.36833 lies in the band, so
    # only the check at the FSAL stage can reject the first trial step (retried with h/4).
    # (A band thinner than a step can later be stepped over: stages only sample the set.)
    band = np.array([0.368, 0.003])
    traj = integrate(
        lib, "rhs_band", band.ctypes.data, [1.0], 0.0, 3.0, rtol=1e-2, atol=1e-2, h0=1.0, hmax=1.0
    )
    assert traj.stats.n_rejected_barrier >= 1
    assert traj.stats.n_rejected == traj.stats.n_rejected_barrier
    assert traj.t[1] == 0.25
    assert np.all(np.abs(traj.y[:, 0] - 0.368) > 0.003)


def test_initial_point_outside_the_set(lib: ctypes.CDLL) -> None:
    traj = integrate(lib, "rhs_ramp", None, [1.5], 0.0, 1.0)
    assert traj.stats.status == Status.BARRIER
    assert traj.stats.t_fail == 0.0 and traj.n_steps == 0
    np.testing.assert_array_equal(traj(np.array([0.0])), [[1.5]])


# ------------------------------------------------------------------ (d) NaN regions


def test_nan_region_is_rejected_not_accepted(lib: ctypes.CDLL) -> None:
    traj = integrate(lib, "rhs_nan_wall", None, [0.0], 0.0, 3.0, rtol=1e-6, atol=1e-9)
    st = traj.stats
    assert st.status == Status.BARRIER
    assert st.n_rejected_barrier > 0
    assert 1.0 - 1e-9 < st.t_fail <= 1.0
    assert np.all(np.isfinite(traj.y)) and np.all(np.isfinite(traj.dense))
    assert np.all(traj.y <= 1.0)


def test_nan_from_overshooting_stages_forces_rejection(lib: ctypes.CDLL) -> None:
    # y' = -y with loose tolerances: large trial steps push stages below 0, where the rhs
    # returns NaN.  Every NaN evaluation must end its step attempt as a barrier rejection
    # (and nothing else is a barrier rejection here), yet the run must reach tf.
    count = ctypes.c_long(0)
    ctx = ctypes.cast(ctypes.byref(count), ctypes.c_void_p)
    traj = integrate(lib, "rhs_decay_nan", ctx, [1.0], 0.0, 100.0, rtol=1e-2, atol=1e-2)
    st = traj.stats
    assert st.status == Status.OK and st.t_end == 100.0
    assert count.value > 0
    assert count.value == st.n_rejected_barrier
    assert np.all(traj.y > 0.0) and np.all(np.isfinite(traj.dense))


# ------------------------------------------------------------------ (e) convergence


@pytest.mark.parametrize("problem", ["linear", "vdp"])
def test_tightening_tolerance_reduces_global_error(lib: ctypes.CDLL, problem: str) -> None:
    tols = 1e-5 / 2.0 ** np.arange(10)
    if problem == "linear":
        ctx, y0, tf = _linear_ctx(), LIN_Y0, 10.0
        ref = _exact_linear(np.array([tf]))[0]
    else:
        ctx, y0, tf = np.array([1.0]), np.array([2.0, 0.0]), 10.0
        ref = solve_ivp(_vdp, (0.0, tf), y0, method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
    errs = []
    for tol in tols:
        traj = integrate(lib, f"rhs_{problem}", ctx.ctypes.data, y0, 0.0, tf, rtol=tol, atol=tol)
        assert traj.stats.status == Status.OK
        errs.append(np.abs(traj.y[-1] - ref).max())
    err = np.array(errs)
    # Each halving of rtol/atol lowers the error (observed ratio ~0.4-0.53) ...
    assert np.all(err[1:] < 0.75 * err[:-1])
    # ... and the error is roughly proportional to the tolerance.
    slope = np.polyfit(np.log(tols), np.log(err), 1)[0]
    assert 0.8 < slope < 1.4


# ------------------------------------------------------- status codes and the wrapper


def test_cap_grows_and_reproduces_unbounded_run(lib: ctypes.CDLL) -> None:
    ctx = _linear_ctx()
    big = integrate(lib, "rhs_linear", ctx.ctypes.data, LIN_Y0, 0.0, 10.0, cap=100_000)
    small = integrate(lib, "rhs_linear", ctx.ctypes.data, LIN_Y0, 0.0, 10.0, cap=2)
    assert small.stats.status == Status.OK and small.stats.cap >= small.t.size
    np.testing.assert_array_equal(small.t, big.t)
    np.testing.assert_array_equal(small.y, big.y)
    np.testing.assert_array_equal(small.dense, big.dense)


def test_buffer_full_when_growth_capped(lib: ctypes.CDLL) -> None:
    ctx = _linear_ctx()
    traj = integrate(lib, "rhs_linear", ctx.ctypes.data, LIN_Y0, 0.0, 10.0, cap=4, max_cap=4)
    assert traj.stats.status == Status.BUFFER_FULL
    assert traj.t.size == 4 and traj.dense.shape == (3, 5, 3)
    assert traj.stats.t_end == traj.t[-1] < 10.0
    tt = np.linspace(0.0, traj.t[-1], 7)
    assert np.abs(traj(tt) - _exact_linear(tt)).max() < 1e-7


def test_max_steps_and_rhs_error(lib: ctypes.CDLL) -> None:
    ctx = _linear_ctx()
    traj = integrate(lib, "rhs_linear", ctx.ctypes.data, LIN_Y0, 0.0, 10.0, max_steps=7)
    assert traj.stats.status == Status.MAX_STEPS and traj.stats.n_steps == 7
    err = integrate(lib, "rhs_error", None, [0.0], 0.0, 2.0)
    assert err.stats.status == Status.RHS_ERROR
    assert err.stats.t_fail <= 0.5 and err.t[-1] <= 0.5
    np.testing.assert_allclose(err.y[:, 0], np.sin(err.t), atol=1e-8)


def test_sample_and_call_shapes(lib: ctypes.CDLL) -> None:
    ctx = _linear_ctx()
    traj = integrate(lib, "rhs_linear", ctx.ctypes.data, LIN_Y0, 0.0, 3.0)
    ts, ys = traj.sample(4)
    assert ts.shape == (4 * traj.n_steps + 1,) and ys.shape == (ts.size, 3)
    np.testing.assert_array_equal(ts[::4], traj.t)
    np.testing.assert_array_equal(ys[::4], traj.y)
    assert np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(ys, traj(ts), rtol=0, atol=1e-14)
    assert traj(np.array([1.5])).shape == (1, 3)
    with pytest.raises(ValueError):
        traj(np.array([3.5]))
    with pytest.raises(ValueError):
        traj.sample(0)


def test_run_cancellable_keeps_its_thread_and_survives_a_fork() -> None:
    """The worker thread is started once and reused (its start was 0.2-0.3 ms of a 15 ms
    sampled run); a call's exception reaches the caller; a forked child, which inherits the
    queue but not the thread, starts its own."""
    import os
    import threading

    from sim.integrate import run_cancellable

    cancel = ctypes.c_int(0)
    first = run_cancellable(threading.get_ident, cancel)
    assert first != threading.get_ident()
    assert run_cancellable(threading.get_ident, cancel) == first

    def fail() -> None:
        raise ValueError("from the worker")

    with pytest.raises(ValueError, match="from the worker"):
        run_cancellable(fail, cancel)
    assert run_cancellable(lambda: 7, cancel) == 7
    pid = os.fork()
    if pid == 0:  # the child: exit 0 only if the call comes back (else the parent's timeout)
        os._exit(0 if run_cancellable(lambda: 3, cancel) == 3 else 1)
    for _ in range(200):
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        threading.Event().wait(0.05)
    else:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("run_cancellable hangs in a forked child")
    assert os.waitstatus_to_exitcode(status) == 0
    assert cancel.value == 0

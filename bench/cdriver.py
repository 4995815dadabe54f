"""An in-process C timing loop around one generated agent function.

Each round is timed with two clocks: CLOCK_THREAD_CPUTIME_ID (the CPU time of the timing
thread: what the call costs, unaffected by other processes taking the core) and
CLOCK_MONOTONIC (wall). The reported ns/call is the median over the rounds of the CPU-time
figure; the wall figures are kept too (on an idle machine they agree).

The driver calls ``agent_<i>(arg, res, iw, w, 0)`` of a separately compiled object (no LTO, so
the call cannot be inlined or hoisted) in a tight loop. Every iteration changes t and x[0]
by a few 1e-9 (inside the funnel) and adds u[0] to a sink that is printed at the end, so no
iteration can be skipped. It calibrates the iteration count to ``round_seconds`` per round and
prints the ns per call of every round. :func:`time_interleaved` runs all drivers round-robin
(several passes of a few rounds each) and takes the median of each driver's pooled rounds.
The quoted time includes the loop's own work (two stores, one add: ~1 ns).
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

from .common import compile_c, median

DRIVER_FLAGS = ["-std=c99", "-O2"]


@dataclass(frozen=True)
class CallTiming:
    ns_rounds: tuple[float, ...]  # thread CPU time per call, per round
    wall_rounds: tuple[float, ...]  # wall time per call, per round
    base_outputs: tuple[float, ...]  # u, theta_hat_dot, margin at the base input

    @property
    def ns(self) -> float:
        return median(list(self.ns_rounds))

    @property
    def ns_wall(self) -> float:
        return median(list(self.wall_rounds))


def _array(name: str, values: list[float]) -> str:
    body = ", ".join(repr(float(v)) for v in values) or "0"
    return f"static const double {name}[{max(len(values), 1)}] = {{{body}}};"


def driver_source(fname: str, t0: float, x: list[float], x_nbr: list[float],
                  theta_hat: list[float], n_out: tuple[int, int, int], rounds: int,
                  round_seconds: float) -> str:
    nu_out, nthd, nm = n_out
    return "\n".join([
        "#define _POSIX_C_SOURCE 199309L",
        "#include <stdio.h>",
        "#include <time.h>",
        f'#include "{fname}.h"',
        _array("X0", x), _array("XN0", x_nbr), _array("TH0", theta_hat),
        f"#define NX {max(len(x), 1)}",
        f"#define NXN {max(len(x_nbr), 1)}",
        f"#define NTH {max(len(theta_hat), 1)}",
        "static double clock_s(clockid_t id) {",
        "  struct timespec ts; clock_gettime(id, &ts);",
        "  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;",
        "}",
        "static double now(void) { return clock_s(CLOCK_MONOTONIC); }",
        "static double cpu(void) { return clock_s(CLOCK_THREAD_CPUTIME_ID); }",
        f"static const casadi_real *arg[{fname}_SZ_ARG > 4 ? {fname}_SZ_ARG : 4];",
        f"static casadi_real *res[{fname}_SZ_RES > 3 ? {fname}_SZ_RES : 3];",
        f"static casadi_int iw[{fname}_SZ_IW > 0 ? {fname}_SZ_IW : 1];",
        f"static casadi_real w[{fname}_SZ_W > 0 ? {fname}_SZ_W : 1];",
        f"static double t, x[NX], xn[NXN], th[NTH], u[{max(nu_out, 1)}], "
        f"thd[{max(nthd, 1)}], margin;",
        "static double sink;",
        "static int loop(long iters) {",
        "  long k;",
        "  for (k = 0; k < iters; ++k) {",
        f"    t = {t0!r} + 1e-9 * (double)(k & 1023);",
        "    x[0] = X0[0] + 1e-9 * (double)(k & 511);",
        f"    if ({fname}(arg, res, iw, w, 0)) return 1;",
        "    sink += u[0];",
        "  }",
        "  return 0;",
        "}",
        "int main(void) {",
        "  long iters = 16, k;",
        "  int r;",
        "  double dt, dc;",
        "  for (k = 0; k < NX; ++k) x[k] = X0[k];",
        "  for (k = 0; k < NXN; ++k) xn[k] = XN0[k];",
        "  for (k = 0; k < NTH; ++k) th[k] = TH0[k];",
        "  arg[0] = &t; arg[1] = x; arg[2] = xn; arg[3] = th;",
        "  res[0] = u; res[1] = thd; res[2] = &margin;",
        f"  t = {t0!r};",
        f"  if ({fname}(arg, res, iw, w, 0)) return 1;",
        '  printf("base");',
        f'  for (k = 0; k < {nu_out}; ++k) printf(" %.17g", u[k]);',
        f'  for (k = 0; k < {nthd}; ++k) printf(" %.17g", thd[k]);',
        f'  for (k = 0; k < {nm}; ++k) printf(" %.17g", margin);',
        '  printf("\\n");',
        "  for (;;) {",
        "    dt = now(); if (loop(iters)) return 1; dt = now() - dt;",
        f"    if (dt > {0.25 * round_seconds!r} || iters > (1L << 40)) break;",
        "    iters *= 2;",
        "  }",
        f"  iters = (long)((double)iters * {round_seconds!r} / dt) + 1;",
        f"  for (r = 0; r < {rounds}; ++r) {{",
        "    dc = cpu(); dt = now(); if (loop(iters)) return 1; dt = now() - dt; dc = cpu() - dc;",
        '    printf("round %.6f %.6f %ld\\n", 1e9 * dc / (double)iters, 1e9 * dt / (double)iters,'
        ' iters);',
        "  }",
        '  printf("sink %.17g\\n", sink);',
        "  return 0;",
        "}",
        "",
    ])


def build_driver(folder: Path, fname: str, agent_object: Path, t0: float, x: list[float],
                 x_nbr: list[float], theta_hat: list[float], n_out: tuple[int, int, int],
                 rounds: int, round_seconds: float, exe_name: str = "driver") -> Path:
    """Compile the driver against ``agent_object`` (``fname.h`` in ``folder``)."""
    src = folder / f"{exe_name}.c"
    src.write_text(driver_source(fname, t0, x, x_nbr, theta_hat, n_out, rounds, round_seconds))
    exe = folder / exe_name
    compile_c([src, agent_object], exe, flags=DRIVER_FLAGS, link=True, include=[folder])
    return exe


def run_driver(exe: Path, timeout: float = 120.0) -> CallTiming:
    """One invocation: its rounds (calibrated afresh) and the base outputs."""
    proc = subprocess.run([str(exe)], capture_output=True, text=True, check=False,
                          timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{exe} failed ({proc.returncode}): {proc.stdout}{proc.stderr}")
    base: tuple[float, ...] = ()
    ns: list[float] = []
    wall: list[float] = []
    for line in proc.stdout.splitlines():
        head, *rest = line.split()
        if head == "base":
            base = tuple(float(v) for v in rest)
        elif head == "round":
            ns.append(float(rest[0]))
            wall.append(float(rest[1]))
    return CallTiming(tuple(ns), tuple(wall), base)


def time_interleaved(exes: list[Path], passes: int) -> list[CallTiming]:
    """Run every driver once per pass, round-robin, and pool each driver's rounds: a slow
    spell of the (shared, virtualised) machine then spreads over all variants instead of
    inflating the few measured during it, which keeps the ratios between them honest."""
    pooled: list[list[CallTiming]] = [[] for _ in exes]
    for _ in range(passes):
        for k, exe in enumerate(exes):
            pooled[k].append(run_driver(exe))
    out = []
    for runs in pooled:
        out.append(CallTiming(tuple(v for r in runs for v in r.ns_rounds),
                              tuple(v for r in runs for v in r.wall_rounds),
                              runs[0].base_outputs))
    return out

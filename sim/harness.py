"""The closed-loop library: a scenario's compiled agents wired to the plant, built once per
controller set and reused for every run.

One generated file (``closed_loop.c``) describes the controller set as an ``ef_model`` (sizes,
neighbour lists, the agents as one call with the precision conversion at the boundary, the
plant's uncertain term, the edges' bounds); the fixed ``sim/csrc/loop.c`` runs it: the
continuous right-hand side (one foreign call per evaluation), the sampled-data loop (one
foreign call per run) and the true-state bound check. The controllers are only the generated
C of ``generated/<name>/`` (or a fresh export); nothing of them is re-implemented here.

Compile once, run many: initial state, true theta, theta_hat(0), duration and deployment
settings are run-time arguments, never constants in the C. The reuse key of the agent C is
:func:`codegen.export.controller_key` (the controller content, the export options, the
edgeform and CasADi versions), checked in full; the library's folder is named by the SHA-256
of every source it is compiled from. Both are written into a temporary folder and renamed
into place, so concurrent runs never see (or leave) a half-written build.

State layout y of the continuous loop: [x_1 (n*d, order-major); ...; x_N; theta_hat_1 (nu);
...; theta_hat_N].
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import json
import os
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from codegen import export
from codegen.atomic import check_ours, private_cache, temporary
from codegen.errors import ScenarioError
from codegen.performance import CASADI
from codegen.scenario import Scenario
from codegen.signals import deferred

from .integrate import CSRC_DIR, DOPRI5_HEADER, DOPRI5_SOURCE, build_shared_library, toolchain

PLANT = "edgeform_plant"
PLANT_BLOCK = "edgeform_plant_block"
REFERENCE = "edgeform_reference"
LOOP_SOURCE = CSRC_DIR / "loop.c"
LOOP_HEADER = CSRC_DIR / "loop.h"
LIBRARY = "libclosed_loop.so"
LIBRARY_DIGEST = f"{LIBRARY}.sha256"  # the SHA-256 of the library, recorded when it was built
KEY_CHARS = 20  # hex digits of a key in a folder name (80 bits)
#: the closed-loop library's own flags: OpenMP for the continuous run's per-agent and per-edge
#: loops (loop.c; threads: EDGEFORM_THREADS, docs/scaling.md), which changes no arithmetic
LOOP_FLAGS = ("-fopenmp",)


class GeneratedError(ScenarioError):
    """A generated/ folder that cannot be used: damaged, or for another controller."""


@dataclass(frozen=True)
class Harness:
    """A loaded closed-loop library: its controller set, sizes and where it came from.

    Any scenario whose controller content matches ``key`` runs on it (:meth:`accepts`);
    the scenario of a run supplies the run-time data."""

    scenario: Scenario  # the scenario it was built for (its controller content)
    options: export.ExportOptions
    key: str  # controller_key of the agent C
    library: ctypes.CDLL
    path: Path
    source_dir: Path  # where the agent C came from
    note: str = ""  # why that C was used (current generated/, or a fresh export)
    memo: dict = field(default_factory=dict, compare=False, repr=False)  # see linearizer()

    def linearizer(self):
        """The Jacobian functions of these controllers (:func:`sim.steady.linearizer`), built
        on first use and kept with the harness (a campaign worker builds them once)."""
        if "linearizer" not in self.memo:
            from .steady import linearizer
            self.memo["linearizer"] = linearizer(self.scenario, self.options.controller,
                                                 self.options.alpha_dot)
        return self.memo["linearizer"]

    @property
    def nx(self) -> int:
        return self.scenario.order * self.scenario.dim

    @property
    def ny(self) -> int:
        s = self.scenario
        return s.agents * (self.nx + s.nu)

    def accepts(self, scn: Scenario) -> bool:
        """Whether scn's controllers are the ones compiled here."""
        return export.controller_key(scn, self.options) == self.key

    def initial_state(self, scn: Scenario | None = None) -> np.ndarray:
        """y(0) of the continuous layout: x(0), then theta_hat(0), of scn (default: the
        harness's own scenario)."""
        s = scn or self.scenario
        return np.concatenate([s.initial_state().reshape(-1),
                               np.asarray(s.initial_theta_hat, dtype=float).reshape(-1)])

    def theta(self, scn: Scenario | None = None) -> np.ndarray:
        """The true theta of scn (run-time data of the plant), flat."""
        s = scn or self.scenario
        return np.ascontiguousarray(np.asarray(s.theta, dtype=float).reshape(-1))

    def positions(self, y: np.ndarray) -> np.ndarray:
        """x_{i,1} from states y of shape (..., ny): (..., N, d)."""
        return self.states(y)[..., 0, :]

    def states(self, y: np.ndarray) -> np.ndarray:
        """x of shape (..., N, n, d)."""
        s = self.scenario
        return y[..., : s.agents * self.nx].reshape(*y.shape[:-1], s.agents, s.order, s.dim)

    def theta_hat(self, y: np.ndarray) -> np.ndarray:
        """theta_hat of shape (..., N, nu)."""
        s = self.scenario
        return y[..., s.agents * self.nx:].reshape(*y.shape[:-1], s.agents, s.nu)

    def controls(self, t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u of shape (len(t), N, d), margin of shape (len(t), N)) from the compiled agents."""
        s = self.scenario
        t = np.ascontiguousarray(t, dtype=float)
        y = np.ascontiguousarray(y, dtype=float)
        u = np.empty((len(t), s.agents, s.dim))
        margin = np.empty((len(t), s.agents))
        dbl = ctypes.POINTER(ctypes.c_double)
        fn = self.library.edgeform_controls
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_long, dbl, dbl, dbl, dbl]
        status = fn(len(t), t.ctypes.data_as(dbl), y.ctypes.data_as(dbl), u.ctypes.data_as(dbl),
                    margin.ctypes.data_as(dbl))
        if status:
            raise RuntimeError(f"edgeform_controls failed with status {status}")
        return u, margin

    def edge_margins(self, t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The true-state bound check at points (t, y) (y: any layout starting with x):
        (gap, normalized) of shape (len(t), m, d) -- gap = min(e~ - lower, upper - e~) in
        position units, normalized = min(zeta + delta_lower, delta_upper - zeta) /
        (delta_lower + delta_upper); NaN errors give -inf."""
        s = self.scenario
        t = np.ascontiguousarray(t, dtype=float)
        y = np.ascontiguousarray(y, dtype=float)
        gap = np.empty((len(t), len(s.all_edges), s.dim))
        norm = np.empty_like(gap)
        dbl = ctypes.POINTER(ctypes.c_double)
        fn = self.library.edgeform_edge_margins
        fn.restype = None
        fn.argtypes = [ctypes.c_long, dbl, dbl, ctypes.c_long, dbl, dbl]
        fn(len(t), t.ctypes.data_as(dbl), y.ctypes.data_as(dbl), y.shape[-1],
           gap.ctypes.data_as(dbl), norm.ctypes.data_as(dbl))
        return gap, norm


def plant_function(scn: Scenario) -> ca.Function:
    """phi_i(x_i)^T theta_i for one agent: the plant's uncertain term (not the controller)."""
    x = ca.SX.sym("x", scn.order * scn.dim)
    theta = ca.SX.sym("theta", scn.nu)
    w = ca.mtimes(scn.phi(ca.reshape(x, scn.dim, scn.order).T).T,
                  theta)
    # dense: a structurally zero output (no regressor) must still be written as zeros
    return ca.Function(PLANT, [x, theta], [ca.densify(w)], ["x", "theta"], ["w"])


def reference_function(scn: Scenario) -> ca.Function:
    """A moving formation's references for the true-state bound check (loop.c's
    ef_reference_call): t -> e^d_k(t) (all edges, d each), beta_k(t), the leader's p_0(t)."""
    t = ca.SX.sym("t")
    offsets = ca.vertcat(*[scn.offset_at(CASADI, t, k) for k in range(len(scn.all_edges))])
    beta = ca.vertcat(*[ca.SX(p.beta(CASADI, t)) for p in scn.performance])
    leader = scn.leader_at(CASADI, t) if scn.leader_trajectory else ca.SX.zeros(scn.dim)
    return ca.Function(REFERENCE, [t], [ca.densify(ca.SX(v)) for v in (offsets, beta, leader)],
                       ["t"], ["offset", "beta", "leader"])


#: the largest integer ratio m = k_hi / k_lo of the friction rates whose exp(-2 k_hi |v|) the
#: sampled plant forms as the m-th power of exp(-2 k_lo |v|) (square and multiply: at most
#: 2 log2 m products, cheaper than an exp); the power carries m times the base's relative
#: error, so m stays small (16: below 20 ulp of a term at most 1)
FRICTION_MAX_POWER = 16


def _power(q: ca.SX, k: int) -> ca.SX:
    """q^k for an integer k >= 1 by squaring and multiplying (no pow call in the C)."""
    out, square = None, q
    while k:
        if k & 1:
            out = square if out is None else out * square
        k >>= 1
        if k:
            square = square * square
    return out


def friction_exp_rate(scn: Scenario) -> float | None:
    """c of the one exp per axis, q = exp(c |v|) (c = -2 k_lo), when the sampled plant's
    friction needs no other (one rate an integer multiple m <= FRICTION_MAX_POWER of the
    other); None otherwise. Then the loop's C evaluates those exps of all axes at once,
    two at a time (loop.c edgeform_exp_scaled), and the plant block takes them as input q."""
    if scn.regressor != "friction" or not scn.nu:
        return None
    p = dict(scn.regressor_parameters)
    lo, hi = sorted((float(p["k1"]), float(p["k2"])))
    m = round(hi / lo) if lo > 0 else 0
    return -2.0 * lo if m == hi / lo and 1 <= m <= FRICTION_MAX_POWER else None


def _friction_c(scn: Scenario) -> list[str]:
    """The body of ef_plant_all for a friction with one exp per axis (friction_exp_rate): a
    loop over every agent and axis doing the operations of :func:`friction_terms` in its
    order (CasADi's block of it calls a function per sign and tests every argument)."""
    N, d, nu = scn.agents, scn.dim, scn.nu
    p = dict(scn.regressor_parameters)
    k1, k2 = float(p["k1"]), float(p["k2"])
    lo, hi = sorted((k1, k2))
    k, power, square, out = round(hi / lo), [], "q", None
    while k:  # q^m as _power forms it
        if k & 1:
            power.append(f"      const double p{len(power)} = "
                         f"{square if out is None else f'{out} * {square}'};")
            out = f"p{len(power) - 1}"
        k >>= 1
        if k:
            power.append(f"      const double p{len(power)} = {square} * {square};")
            square = f"p{len(power) - 1}"
    q1, q2 = ("q", out) if k1 <= k2 else (out, "q")
    assert nu == d  # the friction's theta_i: one component per axis (phi diagonal)
    return [
        f"  double q_all[{N * d}];",
        "  const double *restrict vel = y + " + f"{N * d}, *restrict th = theta;",
        "  double *restrict out = w;",
        "  int j;",
        f"  edgeform_exp_scaled({N * d}, {friction_exp_rate(scn)!r}, vel, q_all);",
        f"  for (j = 0; j < {N * d}; ++j) {{  /* agent j / {d}, axis j % {d}: one loop, "
        "vectorized */",
        "      const double v = vel[j], q = q_all[j];",
        *power,
        "      const double s = v < 0 ? -1.0 : v > 0 ? 1.0 : v;",
        f"      out[j] = s * (2.0 * ({q1} - {q2})) / ((1.0 + {q1}) * (1.0 + {q2})) * th[j];",
        "  }",
        "  return 0;",
    ]


def friction_terms(v: ca.SX, k1: float, k2: float, q: ca.SX | None = None) -> ca.SX:
    """tanh(k2 v) - tanh(k1 v), the friction's phi on one axis (codegen/regressors.py writes
    it sign(v) ((1 - tanh k1|v|) - (1 - tanh k2|v|)), 1 - tanh x = 2 q / (1 + q), q = exp(-2x)),
    as the sampled plant evaluates it: the two fractions over one division,
    sign(v) 2 (q1 - q2) / ((1 + q1) (1 + q2)), and, when one rate is an integer multiple m of
    the other (the paper's k1 = 10, k2 = 100), one exp per axis, the other q as its m-th
    power. Same values to a few ulp of the terms (tests/test_sampled_plant.py). ``q``: that
    exp, exp(-2 k_lo |v|), given (:func:`friction_exp_rate`)."""
    a = ca.fabs(v)
    lo, hi = sorted((float(k1), float(k2)))
    ratio = hi / lo
    q_lo = ca.exp(-2.0 * lo * a) if q is None else q
    m = round(ratio)
    q_hi = (_power(q_lo, m) if m == ratio and m <= FRICTION_MAX_POWER
            else ca.exp(-2.0 * hi * a))
    q1, q2 = (q_lo, q_hi) if float(k1) <= float(k2) else (q_hi, q_lo)
    return ca.sign(v) * (2.0 * (q1 - q2)) / ((1.0 + q1) * (1.0 + q2))


def _plant_term(scn: Scenario, state: ca.SX, theta: ca.SX, q: ca.SX | None = None) -> ca.SX:
    """phi_i(x_i)^T theta_i of one agent (d x 1), state n x d: the regressor's own formula,
    or for ``friction`` (phi diagonal: theta_a acts on axis a) :func:`friction_terms`."""
    if scn.regressor == "friction":
        p = dict(scn.regressor_parameters)
        return friction_terms(state[1, :].T, p["k1"], p["k2"], q) * theta
    return ca.mtimes(scn.phi(state).T, theta)


#: from this many agents on the plant block is one agent's function mapped over the agents (a
#: loop in C): unrolled, its C grows with N (700 kB and 20 s of gcc -O3 at N = 1,000)
MAPPED_PLANT = 64


def plant_block_function(scn: Scenario) -> ca.Function:
    """phi_i^T theta_i of every agent in one call, from the sampled loop's positions-first
    state y = [x_{1..N,1}; ...; x_{1..N,n}] (one foreign call per plant right-hand side);
    from MAPPED_PLANT agents on, one agent's expressions in a loop (the same operations)."""
    N, n, d, nu = scn.agents, scn.order, scn.dim, scn.nu
    given = friction_exp_rate(scn) is not None  # the exps of every axis: an input
    if N >= MAPPED_PLANT and nu:
        s = ca.SX.sym("s", d, n)  # column q: x_{i,q+1}
        th = ca.SX.sym("th", nu)
        qa = [ca.SX.sym("qa", d)] if given else []
        one = ca.Function(f"{PLANT_BLOCK}_agent", [s, th, *qa],
                          [ca.densify(_plant_term(scn, s.T, th, *qa))])
        y = ca.MX.sym("y", N * n * d)
        theta = ca.MX.sym("theta", N * nu)
        q_all = [ca.MX.sym("q", N * d)] if given else []
        columns = ca.reshape(y, d, N * n)  # column q N + i: x_{i,q+1}
        agent_major = columns[:, [q * N + i for i in range(N) for q in range(n)]]
        w = one.map(N, "serial")(agent_major, ca.reshape(theta, nu, N),
                                 *[ca.reshape(v, d, N) for v in q_all])
        return ca.Function(PLANT_BLOCK, [y, theta, *q_all], [ca.reshape(w, N * d, 1)],
                           ["y", "theta", *(["q"] if given else [])], ["w"])
    y = ca.SX.sym("y", N * n * d)
    theta = ca.SX.sym("theta", max(N * nu, 1))
    qs = ca.SX.sym("q", N * d) if given else None
    w = []
    for i in range(N):
        state = ca.vertcat(*[y[k * N * d + i * d:k * N * d + (i + 1) * d].T for k in range(n)])
        w.append(_plant_term(scn, state, theta[i * nu:(i + 1) * nu],
                             qs[i * d:(i + 1) * d] if given else None) if nu
                 else ca.SX.zeros(d))
    out = [ca.densify(ca.cse(ca.vertcat(*w)))]
    if given:
        return ca.Function(PLANT_BLOCK, [y, theta, qs], out, ["y", "theta", "q"], ["w"])
    return ca.Function(PLANT_BLOCK, [y, theta], out, ["y", "theta"], ["w"])


def theta_axes(scn: Scenario) -> list[int]:
    """For each component j of theta_i, the one axis (0-based) its column of phi_i^T acts
    on, or -1 when it acts on several (from phi's sparsity): the anti-windup's table."""
    pattern = ca.DM(scn.phi(ca.SX.sym("x", scn.order, scn.dim)).sparsity(), 1)
    axes = []
    for j in range(scn.nu):
        used = [a for a in range(scn.dim) if float(pattern[j, a]) != 0.0]
        axes.append(used[0] if len(used) == 1 else -1)
    return axes


def _array(name: str, ctype: str, values: list) -> str:
    body = ", ".join(repr(float(v)) if ctype == "double" else str(int(v)) for v in values)
    return f"static const {ctype} {name}[{max(len(values), 1)}] = {{{body or '0'}}};"


def _reference_lines(function: ca.Function) -> list[str]:
    """closed_loop.c's call of the references function (generated in double)."""
    return [
        f"int {REFERENCE}(const double **arg, double **res, long long int *iw, double *w, "
        "int mem);",
        "static int ef_reference(double t, double *offset, double *beta, double *leader) {",
        "  const double *arg[1];",
        "  double *res[3];",
        f"  long long int iw[{max(int(function.sz_iw()), 1)}];",
        f"  double wk[{max(int(function.sz_w()), 1)}];",
        "  arg[0] = &t; res[0] = offset; res[1] = beta; res[2] = leader;",
        f"  return {REFERENCE}(arg, res, iw, wk, 0);",
        "}",
        "",
    ]


def sizes_header(scn: Scenario, manifest: dict) -> str:
    """ef_sizes.h: the largest buffers loop.c keeps on the stack."""
    max_nbr = max(len(a["neighbours"]) for a in manifest["agents"])
    nx = scn.order * scn.dim
    return "\n".join([
        f"/* {export.banner(scn)} (closed-loop buffer sizes) */",
        "#ifndef EF_SIZES_H", "#define EF_SIZES_H",
        f"#define EF_MAX_NBR_X {max(max_nbr * nx, 1)}",
        f"#define EF_MAX_U {scn.agents * scn.dim}",
        f"#define EF_MAX_THD {max(scn.agents * scn.nu, 1)}",
        f"#define EF_MAX_AGENTS {scn.agents}",
        f"#define EF_MAX_DIM {scn.dim}",
        f"#define EF_MAX_NX {nx}",
        f"#define EF_REF_EDGES {len(scn.all_edges) if scn.moving else 1}",
        "#endif", ""])


#: the closed loop of a shared set calls the structures' kernels with each agent's table row
#: (copied from fleet.c) instead of compiling fleet.c's N wrappers and including N agent
#: headers (the same kernel calls on the same numbers: the same bits); False: the wrappers
DIRECT_KERNELS = True


def direct_kernels(manifest: dict) -> bool:
    """Whether the closed loop of this generated set calls its kernels directly
    (:data:`DIRECT_KERNELS`, layout "shared")."""
    return DIRECT_KERNELS and manifest.get("layout") == "shared" and bool(manifest.get("kernels"))


def _direct_call(manifest: dict, fleet_c: str) -> tuple[list[str], list[str], list[str]]:
    """(includes, tables and index arrays, the call) of ef_agent calling the kernels of a
    shared set directly: agent i's callee c = ef_callee[i] is kernel c with row ef_row[i] of
    its table (arg[4]), or an agent exported on its own (its function, four inputs)."""
    kernels = manifest["kernels"]
    index = {k["name"]: c for c, k in enumerate(kernels)}
    own = [a for a in manifest["agents"] if a.get("kernel") is None]
    callee, row = [], []
    for a in manifest["agents"]:
        if a.get("kernel") is None:
            callee.append(len(kernels) + own.index(a))
            row.append(0)
        else:
            callee.append(index[a["kernel"]])
            row.append(int(a["table_row"]))
    includes = [f'#include "{k["header"]}"' for k in kernels]
    includes += [f'#include "{a["header"]}"' for a in own]
    tables = [export.fleet_table(fleet_c, k["name"]) for k in kernels]
    tables += [_array("ef_callee", "int", callee), _array("ef_row", "int", row)]
    cases = [f"  case {c}: arg[4] = {k['name']}_table[ef_row[i]]; "
             f"rc = {k['name']}(arg, res, iw, w, 0); break;" for c, k in enumerate(kernels)]
    cases += [f"  case {len(kernels) + j}: rc = {a['function']}(arg, res, iw, w, 0); break;"
              for j, a in enumerate(own)]
    call = ["  switch (ef_callee[i]) {", *cases, "  default: rc = 1;", "  }",
            "  if (rc) return 1;"]
    return includes, tables, call


def _work_size(manifest: dict, key: str, macro: str) -> str:
    """The C constant expression of ef_agent's work array ``key`` (sz_arg, ...): the largest
    of the kernels' (their header macros ``<kernel>_SZ_<macro>``) and the other agents'."""
    own = [a["work"][key] for a in manifest["agents"] if a.get("kernel") is None]
    expr = str(max([*own, 1]))
    for k in manifest["kernels"]:
        expr = f"EF_MAX2({k['name']}_SZ_{macro}, {expr})"
    return expr


def _agent_in_float(work: dict, nbr_x: int, nu: int, direct: bool, call: list[str]
                    ) -> list[str]:
    """ef_agent of a float controller set: its inputs rounded to float, its outputs widened."""
    return [
        "/* agent i in its own precision, double at the interface */",
        "static int ef_agent(int i, double t, const double *x, const double *x_nbr,",
        "                    const double *theta_hat, double *u, double *thd, double *margin) {",
        f"  casadi_real a_t = (casadi_real)t, a_x[EF_NX], a_nbr[{max(nbr_x, 1)}], "
        "a_th[EF_NU];",
        "  casadi_real r_u[EF_DIM], r_thd[EF_NU], r_m;",
        f"  const casadi_real *arg[{work['sz_arg']}];",
        f"  casadi_real *res[{work['sz_res']}];",
        f"  casadi_int iw[{work['sz_iw']}];",
        f"  casadi_real w[{work['sz_w']}];",
        "  const int nn = (ef_nbr_start[i + 1] - ef_nbr_start[i]) * EF_NX;",
        "  int k;",
        *(["  int rc;"] if direct else []),
        "  for (k = 0; k < EF_NX; ++k) a_x[k] = (casadi_real)x[k];",
        "  for (k = 0; k < nn; ++k) a_nbr[k] = (casadi_real)x_nbr[k];",
        f"  for (k = 0; k < {nu}; ++k) a_th[k] = (casadi_real)theta_hat[k];",
        "  arg[0] = &a_t; arg[1] = a_x; arg[2] = a_nbr; arg[3] = a_th;",
        "  res[0] = r_u; res[1] = r_thd; res[2] = &r_m;",
        *call,
        "  for (k = 0; k < EF_DIM; ++k) u[k] = (double)r_u[k];",
        f"  for (k = 0; k < {nu}; ++k) thd[k] = (double)r_thd[k];",
        "  *margin = (double)r_m;",
        "  return 0;",
        "}",
    ]


def _agent_in_double(work: dict, direct: bool, call: list[str]) -> list[str]:
    """ef_agent of a double controller set: the caller's arrays are the controller's own
    inputs and outputs (copying doubles into doubles changed no bit and cost about 10 % of a
    sampled run's controller calls)."""
    return [
        "/* agent i: a double controller reads and writes the caller's arrays */",
        "static int ef_agent(int i, double t, const double *x, const double *x_nbr,",
        "                    const double *theta_hat, double *u, double *thd, double *margin) {",
        f"  const casadi_real *arg[{work['sz_arg']}];",
        f"  casadi_real *res[{work['sz_res']}];",
        f"  casadi_int iw[{work['sz_iw']}];",
        f"  casadi_real w[{work['sz_w']}];",
        *(["  int rc;"] if direct else []),
        "  arg[0] = &t; arg[1] = x; arg[2] = x_nbr; arg[3] = theta_hat;",
        "  res[0] = u; res[1] = thd; res[2] = margin;",
        *call,
        "  return 0;",
        "}",
    ]


def closed_loop_source(scn: Scenario, manifest: dict, fleet_c: str | None = None) -> str:
    """C of the ef_model of this controller set (see sim/csrc/loop.h); fleet_c: the text of
    a shared set's fleet.c, whose tables the closed loop calls the kernels with
    (:func:`direct_kernels`)."""
    n, d, nu, N = scn.order, scn.dim, scn.nu, scn.agents
    block = plant_block_function(scn)
    rate = friction_exp_rate(scn)
    nx = n * d
    agents = manifest["agents"]
    single = manifest["options"]["real"] == "float"
    max_nbr = max(len(a["neighbours"]) for a in agents)
    work = {k: max(max(a["work"][k] for a in agents), 1) for k in ("sz_arg", "sz_res", "sz_iw",
                                                                     "sz_w")}
    offsets, flat = [], []
    for a in agents:
        offsets.append(len(flat))
        flat += [j - 1 for j in a["neighbours"]]
    offsets.append(len(flat))
    functions = {"sqrt": 0, "tan": 1}
    projection = scn.adaptation_law == "projection"
    bounds = [v for p in scn.performance
              for v in (p.delta_lower, p.delta_upper, p.beta0, p.beta_inf, p.decay)]
    direct = fleet_c is not None and direct_kernels(manifest)
    if direct:
        includes, tables, call = _direct_call(manifest, fleet_c)
        work = {k: _work_size(manifest, k, k[3:].upper()) for k in work}
        callees = [*tables, "#define EF_MAX2(a, b) ((a) > (b) ? (a) : (b))"]
    else:
        includes = [f'#include "{a["header"]}"' for a in agents]
        call = ["  if (ef_agents[i](arg, res, iw, w, 0)) return 1;"]
        callees = ["typedef int (*ef_agent_fn)(const casadi_real**, casadi_real**, "
                   "casadi_int*, casadi_real*, int);",
                   "static const ef_agent_fn ef_agents[EF_N] = {"
                   + ", ".join(a["function"] for a in agents) + "};"]
    lines = [
        f"/* {export.banner(scn)} (closed-loop harness) */",
        "#include <string.h>",
        *includes,
        '#include "loop.h"',
        "",
        "/* the plant's uncertain term, generated in double (its header is not included: it",
        "   would define casadi_real, which the agents' headers set to their precision) */",
        f"int {PLANT}(const double **arg, double **res, long long int *iw, double *w, int mem);",
        f"int {PLANT_BLOCK}(const double **arg, double **res, long long int *iw, double *w,",
        "                  int mem);",
        "",
        f"#define EF_N {N}",
        f"#define EF_NX {nx}",
        f"#define EF_NU {max(nu, 1)}",
        f"#define EF_DIM {d}",
        *callees,
        _array("ef_nbr_start", "int", offsets),
        _array("ef_nbr", "int", flat),
        _array("ef_edge_tail", "int", [i - 1 for i, _ in scn.all_edges]),  # leader: -1
        _array("ef_edge_head", "int", [j - 1 for _, j in scn.all_edges]),
        _array("ef_edge_function", "int", [functions[p.function] for p in scn.performance]),
        _array("ef_edge_offset", "double", [v for row in scn.offsets for v in row]),
        _array("ef_edge_bound", "double", bounds),
        _array("ef_theta_lower", "double", [v for row in scn.theta_min for v in row]),
        _array("ef_theta_upper", "double", [v for row in scn.theta_max for v in row]),
        _array("ef_theta_axis", "int", theta_axes(scn)),
        "",
        *(_agent_in_float(work, max_nbr * nx, nu, direct, call) if single else
          _agent_in_double(work, direct, call)),
        "",
        *(_reference_lines(reference_function(scn)) if scn.moving else []),
        "static int ef_plant(int i, const double *x, const double *theta, double *w) {",
        "  const double *arg[2];",
        "  double *res[1];",
        "  (void)i;",
        "  memset(w, 0, EF_DIM * sizeof(double));",
        "  arg[0] = x; arg[1] = theta; res[0] = w;",
        f"  return {PLANT}(arg, res, 0, 0, 0);",
        "}",
        "",
        "static int ef_plant_all(const double *y, const double *theta, double *w) {",
        *(_friction_c(scn) if rate is not None else [
            "  const double *arg[2];",
            "  double *res[1];",
            f"  long long int iw[{max(int(block.sz_iw()), 1)}];",
            f"  double wk[{max(int(block.sz_w()), 1)}];",
            "  arg[0] = y; arg[1] = theta; res[0] = w;",
            f"  return {PLANT_BLOCK}(arg, res, iw, wk, 0);"]),
        "}",
        "",
        "static const ef_model ef_the_model = {",
        f"  {N}, {n}, {d}, {nu}, {len(scn.all_edges)}, {int(single)}, {max_nbr}, ef_agent, "
        "ef_plant,",
        "  ef_plant_all,",
        "  ef_nbr_start, ef_nbr, ef_edge_tail, ef_edge_head, ef_edge_function, ef_edge_offset,",
        "  ef_edge_bound, " + ("ef_theta_lower, ef_theta_upper" if projection else "0, 0")
        + ", ef_theta_axis, " + ("ef_reference" if scn.moving else "0") + "};",
        "",
        "const ef_model *edgeform_model(void) { return &ef_the_model; }",
        "",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------- agent sources
def _read_manifest(folder: Path) -> dict:
    path = folder / "manifest.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(manifest, dict) or not isinstance(manifest.get("agents"), list):
            raise ValueError("no agent list")
        return manifest
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise GeneratedError(str(path), "file", f"damaged ({exc}); run make regen, or delete "
                                                "the folder") from None


def c_sources(manifest: dict) -> list[str]:
    """The C files of a generated set, each once: the kernels and the fleet file of layout
    "shared" (codegen.kernels), then every agent's source in manifest order."""
    names = [k["source"] for k in manifest.get("kernels", [])]
    for a in manifest["agents"]:
        if a["source"] not in names:
            names.append(a["source"])
    return names


def _shared_files(manifest: dict) -> list[str]:
    """Files agents share (layout "shared"): kernels' and the fleet's sources and headers."""
    return list(manifest.get("files_sha256", {}))


def _verify(folder: Path, manifest: dict) -> None:
    """Every agent file the manifest lists exists with the SHA-256 it records (and every
    shared file of layout "shared")."""
    for agent in [*manifest["agents"], {"sha256": manifest.get("files_sha256", {"": ""})}]:
        digests = agent.get("sha256") if isinstance(agent, dict) else None
        if not isinstance(digests, dict) or not digests:
            raise GeneratedError(str(folder / "manifest.json"), "file",
                                 "lists no file hashes (written by an older edgeform); run "
                                 "make regen")
        for name, digest in digests.items():
            if not name:  # layout "agent": no shared files
                continue
            path = folder / name
            try:
                actual = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as exc:
                raise GeneratedError(str(path), "file", f"cannot read ({exc.strerror}); the "
                                                        "generated C is damaged: run make "
                                                        "regen") from None
            if actual != digest:
                raise GeneratedError(str(path), "file", "differs from its manifest (edited or "
                                                        "damaged); run make regen")


def _difference(scn: Scenario, options: export.ExportOptions, manifest: dict) -> str:
    """What makes a manifest's controller differ from the one wanted, in a few words."""
    want = export.controller_identity(scn, options)
    have_options = manifest.get("options", {})
    for k, v in want["options"].items():
        if have_options.get(k, "edge" if k == "controller" else "") != v:
            return f"it holds {k} = {have_options.get(k)!r} C, this run needs {v!r}"
    params = manifest.get("parameters", {})
    for k, v in want["controller"].items():
        if params.get(k) != v:
            return f"its {k} differ from the scenario's"
    if manifest.get("generator") != want["generator"]:
        return f"it was generated by {manifest.get('generator')}, this is {want['generator']}"
    if manifest.get("casadi_version") != want["casadi_version"]:
        return f"it was generated with CasADi {manifest.get('casadi_version')}"
    return "its controller hash differs"


def agent_sources(scn: Scenario, options: export.ExportOptions, generated_root: Path,
                  build_root: Path, explicit: bool = False) -> tuple[Path, dict, str]:
    """(folder, manifest, note) of the agent C to run: ``generated_root/<folder>`` when its
    reuse key equals this controller's (and every file matches its recorded hash), else a
    fresh export into ``build_root/<folder>/c-<key>`` (made once per key, atomically).

    A damaged generated folder is a :class:`GeneratedError`; so is an ``explicit`` one (the
    user's ``--generated``) that holds another controller, instead of being replaced silently
    (one that holds no C for this scenario is not an error: a fresh export runs).
    """
    key = export.controller_key(scn, options)
    folder = Path(generated_root) / options.folder(scn)
    if (folder / "manifest.json").exists():
        manifest = _read_manifest(folder)
        if manifest.get("controller_sha256") == key:
            _verify(folder, manifest)
            return folder, manifest, f"generated C of {folder} (current)"
        if explicit:
            flags = "" if options.real == "double" else f" --real {options.real}"
            raise GeneratedError(str(folder), "--generated", f"does not hold this run's "
                                 f"controller: {_difference(scn, options, manifest)}; "
                                 f"regenerate it (python -m codegen {scn.path} --out "
                                 f"{generated_root}{flags}) or leave out --generated")
        note = f"{folder} is for another controller ({_difference(scn, options, manifest)})"
    else:
        note = f"no {folder}"
    # the generator's own digest too: a cache made by another version of codegen (which
    # may write other C for the same scenario) is never taken for this one's
    cache_key = hashlib.sha256(f"{key}:{export.generator_digest()}".encode()).hexdigest()
    cache = Path(build_root) / options.folder(scn) / f"c-{cache_key[:KEY_CHARS]}"
    if not (cache / "manifest.json").exists():
        # the shared kernels (codegen.kernels): the same bits, built in a time nearly flat in N
        fresh = (dataclasses.replace(options, layout="shared") if options.controller == "edge"
                 else options)
        generated = export.generate(scn, fresh)
        _publish(cache, lambda tmp: [(tmp / f).write_bytes(t.encode("utf-8"))
                                     for f, t in generated.files.items()])
    manifest = _read_manifest(cache)
    if manifest.get("controller_sha256") != key:
        raise GeneratedError(str(cache), "--build", "holds another controller under this "
                                                    "controller's key; delete the build folder")
    _verify(cache, manifest)
    return cache, manifest, f"fresh C in {cache} ({note})"


def _publish(target: Path, fill) -> None:
    """Create the immutable folder target once: fill a private temporary sibling, rename it
    into place; if another process got there first, keep theirs."""
    with ExitStack() as stack:
        try:
            target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)  # private (umask)
            tmp = stack.enter_context(temporary(target.parent, f".{target.name}.tmp-",
                                                mode=0o700))
        except OSError as exc:  # a read-only or immutable folder inside --build
            raise ScenarioError(str(target.parent), "--build", f"cannot write into it: "
                                                               f"{exc.strerror}") from None
        fill(tmp)
        try:
            os.rename(tmp, target)
        except OSError:
            if not target.is_dir():
                raise


# ---------------------------------------------------------------------- the library
def library_sources(scn: Scenario, manifest: dict, folder: Path) -> dict[str, bytes]:
    """Every source of the closed-loop library by file name (agent C from folder)."""
    banner = f"{export.banner(scn)} (plant model, simulation only)"
    direct = direct_kernels(manifest)
    fleet_c = ((folder / manifest["fleet"]["source"]).read_text(encoding="utf-8") if direct
               else None)
    with deferred():  # CasADi: see codegen.signals
        code, _header = export.c_source(plant_function(scn), "double", banner)
        block, _header = export.c_source(plant_block_function(scn), "double", banner)
        if scn.moving:
            ref, _header = export.c_source(reference_function(scn), "double", banner)
            files_ref = {f"{REFERENCE}.c": ref.encode()}
        else:
            files_ref = {}
        files = files_ref | {f"{PLANT}.c": code.encode(), f"{PLANT_BLOCK}.c": block.encode(),
                 "closed_loop.c": closed_loop_source(scn, manifest, fleet_c).encode(),
                 "ef_sizes.h": sizes_header(scn, manifest).encode()}
    if direct:  # the kernels and the agents exported on their own: no fleet.c, no headers
        names = [n for k in manifest["kernels"] for n in (k["source"], k["header"])]
        names += [n for a in manifest["agents"] if a.get("kernel") is None
                  for n in (a["source"], a["header"])]
    else:
        names = [*(n for a in manifest["agents"] for n in (a["source"], a["header"])),
                 *_shared_files(manifest)]
    for name in names:
        if name not in files:
            files[name] = (folder / name).read_bytes()
    for p in (LOOP_SOURCE, LOOP_HEADER, DOPRI5_SOURCE, DOPRI5_HEADER):
        files[p.name] = p.read_bytes()
    return files


def build(scn: Scenario, generated_root: Path = Path("generated"),
          build_root: Path = Path("build"), options: export.ExportOptions | None = None,
          explicit_generated: bool = False) -> Harness:
    """The closed-loop library of scn's controllers, compiled once per distinct source set
    (``build_root/<folder>/lib-<sha256 of the sources>/``) and loaded (build_root must be a
    private cache: :func:`private_cache`)."""
    options = options or export.ExportOptions()
    build_root = private_cache(build_root)
    folder, manifest, note = agent_sources(scn, options, generated_root, build_root,
                                           explicit_generated)
    files = library_sources(scn, manifest, folder)
    lib = compile_library(files, link_order(manifest, files),
                          Path(build_root) / options.folder(scn))
    return Harness(scn, options, manifest["controller_sha256"], load_library(lib), lib, folder,
                   note)


def load_library(lib: Path, flag: str = "--build") -> ctypes.CDLL:
    """Load a library of :func:`compile_library` after checking it is this user's, private,
    and has the SHA-256 recorded when it was built (a changed or planted file is refused
    before its code, constructors included, can run)."""
    for path in (lib.parent.parent, lib.parent):
        check_ours(path, flag, "build cache folder")
    check_ours(lib, flag, "compiled library", folder=False)
    try:
        recorded = (lib.parent / LIBRARY_DIGEST).read_text(encoding="ascii").strip()
        actual = hashlib.sha256(lib.read_bytes()).hexdigest()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(lib), flag, f"cannot verify the compiled library "
                                            f"({getattr(exc, 'strerror', None) or exc}); it is "
                                            f"not loaded: delete {lib.parent}") from None
    if actual != recorded:
        raise ScenarioError(str(lib), flag, "differs from the SHA-256 recorded when it was "
                                            "built (changed or planted); it is not loaded: "
                                            f"delete {lib.parent}")
    _check_threads_setting()
    # libgomp reads its wait policy once, when first loaded: threads that sleep at the end of
    # a parallel region instead of spinning (spinning costs 8x the CPU on a shared, loaded
    # machine; docs/scaling.md), unless the user chose otherwise
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    library = ctypes.CDLL(str(lib.resolve()))
    _LOADED[str(lib.resolve())] = library
    return library


#: EDGEFORM_THREADS: the threads of a continuous run's loops (loop.c reads it; the same range)
MAX_THREADS = 4096


def _check_threads_setting() -> None:
    """A set EDGEFORM_THREADS that loop.c would ignore is an error here, not a silent
    default (a typo in a job script would otherwise run on every core)."""
    value = os.environ.get("EDGEFORM_THREADS", "")
    if value and not (value.isdigit() and 1 <= int(value) <= MAX_THREADS):
        raise ScenarioError("environment", "EDGEFORM_THREADS",
                            f"{value!r} is not a whole number of threads from 1 to "
                            f"{MAX_THREADS} (unset it to use every core)")


#: every closed-loop library loaded in this process: a forked child runs them on one thread
#: (OpenMP's thread pool does not survive a fork)
_LOADED: dict[str, ctypes.CDLL] = {}


def set_threads(library: ctypes.CDLL, threads: int = 0, min_agents: int = 0) -> int:
    """The threads of library's continuous per-agent and per-edge loops (loop.h
    edgeform_set_threads; 0: the default, EDGEFORM_THREADS or every core), used from
    min_agents agents on (0: the default, 256); the threads now in effect."""
    fn = library.edgeform_set_threads
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_int, ctypes.c_int]
    return int(fn(int(threads), int(min_agents)))


def _one_thread_after_fork() -> None:
    for library in _LOADED.values():
        set_threads(library, 1)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_one_thread_after_fork)


def link_order(manifest: dict, files: dict[str, bytes]) -> list[str]:
    """The C files of :func:`library_sources` in the order they are compiled and linked:
    the agents (manifest order), then the others in the order library_sources lists them."""
    agents = [name for name in c_sources(manifest) if name in files]
    return agents + [name for name in files if name.endswith(".c") and name not in agents]


#: the library's sources optimized together at the link (sim.integrate.LTO_FLAGS): the
#: loops and the generated model they call through (its sizes and calls become constants)
LOOP_LTO = ("loop.c", "dopri5.c", "closed_loop.c")


def compile_library(files: dict[str, bytes], sources: list[str], root: Path) -> Path:
    """``root/lib-<SHA-256>/libclosed_loop.so`` compiled from ``files`` (the C files named in
    ``sources``, in that order), once per distinct source set and toolchain (the key hashes
    both), with the SHA-256 of the library beside it (checked by :func:`load_library`); its
    path. ``root`` lies in a :func:`private_cache`. A worker of a campaign on another
    machine compiles the shipped files here too."""
    digest = hashlib.sha256(toolchain().encode() + b"\0" + " ".join(LOOP_FLAGS).encode()
                            + b"\0" + " ".join(LOOP_LTO).encode() + b"\0")
    for name, data in sorted(files.items()):
        digest.update(f"{name}\0{len(data)}\0".encode() + data)
    lib_dir = Path(root) / f"lib-{digest.hexdigest()[:KEY_CHARS]}"
    lib = lib_dir / LIBRARY
    if not lib.exists():
        def fill(tmp: Path) -> None:
            for name, data in files.items():
                (tmp / name).write_bytes(data)
            try:
                build_shared_library([tmp / name for name in sources], tmp / LIBRARY,
                                     include_dirs=(tmp,), extra_flags=LOOP_FLAGS,
                                     lto=[tmp / name for name in LOOP_LTO if name in sources])
            except RuntimeError as exc:  # e.g. no space left for the objects: one line
                lines = [line.strip() for line in str(exc).splitlines()[1:] if line.strip()]
                first = next((line for line in lines if "error" in line.lower()),
                             lines[0] if lines else str(exc).splitlines()[0])
                raise ScenarioError(str(lib_dir), "C compiler", f"cannot compile the closed "
                                                                f"loop: {first[:300]}") from None
            os.chmod(tmp / LIBRARY, 0o700)  # the linker follows the umask
            digest = hashlib.sha256((tmp / LIBRARY).read_bytes()).hexdigest()
            (tmp / LIBRARY_DIGEST).write_text(digest + "\n", encoding="ascii")
        _publish(lib_dir, fill)
    return lib

"""The closed loop in C: every agent's compiled controller wired to the plant.

One right-hand-side evaluation is one foreign call (``edgeform_rhs``): it gathers each
agent's neighbour states, calls agent_<i>, and applies the plant
x_{i,q}' = x_{i,q+1}, x_{i,n}' = u_i + phi_i^T theta_i (true theta), theta_hat_i' = its law.
The controllers are only the generated C of ``generated/<name>/``; nothing of them is
re-implemented here.

State layout y: [x_1 (n*d, order-major); ...; x_N; theta_hat_1 (nu); ...; theta_hat_N].
"""

from __future__ import annotations

import ctypes
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from codegen import export
from codegen.regressors import phi
from codegen.scenario import Scenario

from .integrate import CSRC_DIR, DOPRI5_HEADER, DOPRI5_SOURCE, build_shared_library

PLANT = "edgeform_plant"


@dataclass(frozen=True)
class Harness:
    """A loaded closed-loop library and the layout of its state vector."""

    scenario: Scenario
    library: ctypes.CDLL
    path: Path
    source_dir: Path  # where the agent C came from

    @property
    def nx(self) -> int:
        return self.scenario.order * self.scenario.dim

    @property
    def ny(self) -> int:
        s = self.scenario
        return s.agents * (self.nx + s.nu)

    def initial_state(self) -> np.ndarray:
        s = self.scenario
        return np.concatenate([s.initial_state().reshape(-1),
                               np.asarray(s.initial_theta_hat, dtype=float).reshape(-1)])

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


def plant_function(scn: Scenario) -> ca.Function:
    """phi_i(x_i)^T theta_i for one agent: the plant's uncertain term (not the controller)."""
    x = ca.SX.sym("x", scn.order * scn.dim)
    theta = ca.SX.sym("theta", scn.nu)
    w = ca.mtimes(phi(scn.regressor, ca.reshape(x, scn.dim, scn.order).T, scn.parameters).T,
                  theta)
    return ca.Function(PLANT, [x, theta], [w], ["x", "theta"], ["w"])


def _array(name: str, ctype: str, values: list) -> str:
    body = ", ".join(repr(float(v)) if ctype == "double" else str(int(v)) for v in values)
    return f"static const {ctype} {name}[{max(len(values), 1)}] = {{{body or '0'}}};"


def closed_loop_source(scn: Scenario, manifest: dict) -> str:
    """C of edgeform_rhs / edgeform_controls for this scenario's agents."""
    n, d, nu, N = scn.order, scn.dim, scn.nu, scn.agents
    nx = n * d
    agents = manifest["agents"]
    max_nbr = max(len(a["neighbours"]) for a in agents)
    work = {k: max(max(a["work"][k] for a in agents), 1) for k in ("sz_arg", "sz_res", "sz_iw",
                                                                     "sz_w")}
    lines = [
        f"/* {export.banner(scn)} (closed-loop harness) */",
        "#include <math.h>",
        "#include <string.h>",
        *[f'#include "{a["header"]}"' for a in agents],
        f'#include "{PLANT}.h"',
        "",
        f"#define EF_N {N}",
        f"#define EF_ORDER {n}",
        f"#define EF_DIM {d}",
        f"#define EF_NX {nx}",
        f"#define EF_NU {nu}",
        f"#define EF_NY {N * (nx + nu)}",
        _array("ef_theta", "double", [v for row in scn.theta for v in row]),
        "",
        "typedef int (*ef_agent_fn)(const casadi_real**, casadi_real**, casadi_int*, "
        "casadi_real*, int);",
        "static const ef_agent_fn ef_agents[EF_N] = {"
        + ", ".join(a["function"] for a in agents) + "};",
    ]
    offsets, flat = [], []
    for a in agents:
        offsets.append(len(flat))
        flat += [j - 1 for j in a["neighbours"]]
    offsets.append(len(flat))
    lines += [
        _array("ef_nbr_start", "int", offsets),
        _array("ef_nbr", "int", flat),
        "",
        "/* u (N*d), margin (N) of every agent at (t, y); returns nonzero on failure. */",
        "static int ef_step(double t, const double *y, double *u, double *thd, double *margin) {",
        f"  double x_nbr[{max(max_nbr * nx, 1)}];",
        f"  const casadi_real *arg[{work['sz_arg']}];",
        f"  casadi_real *res[{work['sz_res']}];",
        f"  casadi_int iw[{work['sz_iw']}];",
        f"  casadi_real w[{work['sz_w']}];",
        "  int i, p;",
        "  for (i = 0; i < EF_N; ++i) {",
        "    for (p = ef_nbr_start[i]; p < ef_nbr_start[i + 1]; ++p)",
        "      memcpy(x_nbr + (p - ef_nbr_start[i]) * EF_NX, y + ef_nbr[p] * EF_NX,",
        "             EF_NX * sizeof(double));",
        "    arg[0] = &t; arg[1] = y + i * EF_NX; arg[2] = x_nbr;",
        "    arg[3] = y + EF_N * EF_NX + i * EF_NU;",
        "    res[0] = u + i * EF_DIM; res[1] = thd + i * EF_NU; res[2] = margin + i;",
        "    if (ef_agents[i](arg, res, iw, w, 0)) return 1;",
        "  }",
        "  return 0;",
        "}",
        "",
        "int edgeform_rhs(void *ctx, double t, const double *y, double *dydt, double *margin) {",
        f"  double u[{N * d}], thd[{max(N * nu, 1)}], m[EF_N], wplant[EF_DIM], mm;",
        "  const casadi_real *parg[2];",
        "  casadi_real *pres[1];",
        "  int i, q, a;",
        "  (void)ctx;",
        "  if (ef_step(t, y, u, thd, m)) return 1;",
        "  mm = m[0];",
        "  for (i = 1; i < EF_N; ++i) if (m[i] < mm || m[i] != m[i]) mm = m[i];",
        "  *margin = mm;",
        "  for (i = 0; i < EF_N; ++i) {",
        "    const double *x = y + i * EF_NX;",
        "    double *dx = dydt + i * EF_NX;",
        "    for (q = 0; q + 1 < EF_ORDER; ++q)",
        "      for (a = 0; a < EF_DIM; ++a) dx[q * EF_DIM + a] = x[(q + 1) * EF_DIM + a];",
        "    parg[0] = x; parg[1] = ef_theta + i * EF_NU; pres[0] = wplant;",
        f"    if ({PLANT}(parg, pres, 0, 0, 0)) return 1;",
        "    for (a = 0; a < EF_DIM; ++a)",
        "      dx[(EF_ORDER - 1) * EF_DIM + a] = u[i * EF_DIM + a] + wplant[a];",
        "  }",
        "  for (i = 0; i < EF_N * EF_NU; ++i) dydt[EF_N * EF_NX + i] = thd[i];",
        "  return 0;",
        "}",
        "",
        "/* Batch evaluation for the verifier: u and margin at count (t, y) points. */",
        "int edgeform_controls(long count, const double *t, const double *y, double *u,",
        "                      double *margin) {",
        f"  double thd[{max(N * nu, 1)}];",
        "  long k;",
        "  for (k = 0; k < count; ++k)",
        "    if (ef_step(t[k], y + k * EF_NY, u + k * EF_N * EF_DIM, thd, margin + k * EF_N))",
        "      return 1;",
        "  return 0;",
        "}",
        "",
        "int edgeform_ny(void) { return EF_NY; }",
        "",
    ]
    return "\n".join(lines)


def agent_sources(scn: Scenario, generated_root: Path, build_dir: Path) -> tuple[Path, dict]:
    """The scenario's generated C: generated/<name>/ when it is current (same scenario hash,
    double precision), else a fresh export into the build folder. Returns (folder, manifest)."""
    folder = Path(generated_root) / scn.name
    mf = folder / "manifest.json"
    if mf.exists():
        manifest = json.loads(mf.read_text(encoding="utf-8"))
        if (manifest.get("scenario_sha256") == scn.sha256
                and manifest.get("options", {}).get("real") == "double"):
            return folder, manifest
    written = export.write(export.generate(scn, export.ExportOptions()), build_dir / "generated")
    manifest = json.loads((written.directory / "manifest.json").read_text(encoding="utf-8"))
    return written.directory, manifest


def build(scn: Scenario, generated_root: Path = Path("generated"),
          build_root: Path = Path("build")) -> Harness:
    """Compile the scenario's agents, the plant and the integrator into one shared library."""
    build_dir = Path(build_root) / scn.name
    build_dir.mkdir(parents=True, exist_ok=True)
    folder, manifest = agent_sources(scn, generated_root, build_dir)
    code, header = export.c_source(plant_function(scn), "double",
                                   f"{export.banner(scn)} (plant model, simulation only)")
    files = {f"{PLANT}.c": code, f"{PLANT}.h": header,
             "closed_loop.c": closed_loop_source(scn, manifest)}
    digest = hashlib.sha256()
    for name, text in sorted(files.items()):
        digest.update(name.encode() + text.encode())
    sources = [folder / a["source"] for a in manifest["agents"]]
    for p in [*sources, DOPRI5_SOURCE, DOPRI5_HEADER]:
        digest.update(p.read_bytes())
    lib = build_dir / f"libclosed_loop_{digest.hexdigest()[:16]}.so"
    if not lib.exists():
        for old in build_dir.glob("libclosed_loop_*.so"):
            old.unlink()
        for name, text in files.items():
            (build_dir / name).write_bytes(text.encode("utf-8"))
        build_shared_library(
            [*sources, build_dir / f"{PLANT}.c", build_dir / "closed_loop.c", DOPRI5_SOURCE],
            lib, include_dirs=(folder, build_dir, CSRC_DIR))
    return Harness(scn, ctypes.CDLL(str(lib.resolve())), lib, folder)

"""Table 1: cost of one agent's controller against the order n, taylor vs forward alpha-dot,
and the SymPy baseline.

The agent is agent 1 of the paper's undirected pentagon (:func:`bench.scenarios.pentagon_order`):
2 neighbours (agents 2 and 5), d = 2, sqrt performance function (global), friction regressor.

Per (method, n):

* build: wall time of ``codegen.backstepping.build_agent`` (CasADi SX graph, CSE, Function);
* C gen: ``codegen.export.c_source`` (CasADi code generator + post-processing);
* ops: scalar operations of ``function``: its instructions minus OP_INPUT, OP_OUTPUT and
  OP_CONST (every remaining instruction is one scalar +, -, *, /, sq, sqrt, exp, fabs,
  sign, ...: one assignment with an operator in the generated C);
* C bytes: size of agent_1.c;
* gcc: ``gcc -std=c99 -O2 -Wall -Wextra -Werror -pedantic -c agent_1.c`` (the export's CFLAGS);
* ns/call: :mod:`bench.cdriver`, all drivers run round-robin (5 passes of 3 rounds of
  20 ms), median of each one's 15 pooled rounds of thread CPU time per call (the wall-clock
  median is kept in results.json);
* taylor only, diagnostic: ns/call of the same C compiled with ``-march=native
  -ffp-contract=fast`` added (this CPU's instruction set, FMA contraction allowed).

forward: once build + C gen + gcc exceeds the cap (gcc runs with the remaining time as a hard
timeout) that n and every larger one are "cap". SymPy: n <= 5, each n in a subprocess killed
at the cap (build = derivation + lambdify); after a capped n the larger ones are "cap".
"""

from __future__ import annotations

import json
import queue
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from codegen import export
from codegen.backstepping import build_agent

from .cdriver import build_driver, time_interleaved
from .common import ROOT, median, progress
from .scenarios import pentagon_order

AGENT = 1
T0 = 0.1
EXCLUDED = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}
NATIVE_FLAGS = ("-march=native", "-ffp-contract=fast")  # diagnostic column (taylor only)
GROUPS = {
    "add/sub/mul/neg/sq": {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_NEG, ca.OP_SQ, ca.OP_TWICE},
    "div/inv": {ca.OP_DIV, ca.OP_INV},
    "sqrt/exp/tanh/...": {ca.OP_SQRT, ca.OP_EXP, ca.OP_TANH, ca.OP_ATAN, ca.OP_TAN, ca.OP_LOG,
                          ca.OP_POW, ca.OP_CONSTPOW, ca.OP_SIN, ca.OP_COS},
}


@dataclass
class Row:
    method: str
    n: int
    status: str = "ok"  # ok | cap | error: ...
    build_s: float | None = None
    cgen_s: float | None = None
    ops: int | None = None
    ops_groups: dict = field(default_factory=dict)
    c_bytes: int | None = None
    compile_s: float | None = None
    ns: float | None = None  # median thread CPU time per call
    ns_rounds: tuple = ()
    ns_wall: float | None = None  # median wall time per call
    wall_rounds: tuple = ()
    c_vs_casadi: float | None = None  # max |C - CasADi VM| over the outputs at the base input
    outputs: tuple = ()  # C outputs at the base input: u, theta_hat_dot, margin
    ns_native: float | None = None  # diagnostic: compiled with NATIVE_FLAGS added
    exe: str = ""  # timing driver
    exe_native: str = ""
    reference: tuple = ()  # CasADi VM outputs at the base input

    @property
    def total_s(self) -> float:
        return sum(v or 0.0 for v in (self.build_s, self.cgen_s, self.compile_s))


@dataclass
class SympyRow:
    n: int
    status: str = "ok"
    derive_s: float | None = None
    lambdify_s: float | None = None
    ops: int | None = None
    ns: float | None = None  # median thread CPU time per call
    ns_rounds: tuple = ()
    ns_wall: float | None = None
    wall_rounds: tuple = ()
    vs_c: float | None = None  # max |SymPy - C| of u, theta_hat_dot at the base input

    @property
    def build_s(self) -> float | None:
        if self.derive_s is None or self.lambdify_s is None:
            return None
        return self.derive_s + self.lambdify_s


def count_ops(function: ca.Function) -> tuple[int, dict]:
    """Scalar operations and their kinds; also how many distinct values the divisions divide
    by (work-slot versions), i.e. how many reciprocals would replace them. A function built
    from mapped Taylor kernels (MX) is counted expanded: the operations one call executes."""
    if not function.is_a("SXFunction"):
        function = function.expand()
    ids = [function.instruction_id(k) for k in range(function.n_instructions())]
    ops = [i for i in ids if i not in EXCLUDED]
    groups = {name: sum(1 for i in ops if i in members) for name, members in GROUPS.items()}
    groups["other (fabs, sign, ...)"] = len(ops) - sum(groups.values())
    version: dict[int, int] = {}
    denominators: set = set()
    for k, op in enumerate(ids):
        if op == ca.OP_DIV:
            slot = function.instruction_input(k)[1]
            denominators.add((slot, version.get(slot, 0)))
        elif op == ca.OP_INV:
            denominators.add(("inv", k))
        if op != ca.OP_OUTPUT:
            for slot in function.instruction_output(k):
                version[slot] = version.get(slot, 0) + 1
    groups["distinct denominators"] = len(denominators)
    return len(ops), groups


def base_input(n: int, neighbours: tuple[int, ...]) -> dict:
    """t = 0.1 s and the paper's initial positions; velocities and higher derivatives drawn
    once (seed 7, sd 0.1) for orders up to 10 and sliced, so every n sees the same values."""
    scn = pentagon_order(2)
    rng = np.random.default_rng(7)
    higher = rng.normal(0.0, 0.1, (scn.agents, 10, scn.dim))
    states = higher[:, :n, :].copy()
    states[:, 0, :] = np.asarray(scn.initial_positions)
    x = states[AGENT - 1].ravel().tolist()
    x_nbr = np.concatenate([states[j - 1].ravel() for j in neighbours]).tolist()
    return {"t": T0, "x": x, "x_nbr": x_nbr, "theta_hat": [0.1, -0.05]}


def _casadi_outputs(function: ca.Function, inp: dict) -> np.ndarray:
    out = function(inp["t"], inp["x"], inp["x_nbr"], inp["theta_hat"])
    return np.concatenate([np.asarray(o, dtype=float).ravel() for o in out])


def measure(method: str, n: int, folder: Path, cap_s: float, rounds: int,
            round_seconds: float, native: bool = False) -> Row:
    row = Row(method, n)
    scn = pentagon_order(n)
    start = time.perf_counter()
    ctrl = build_agent(scn, AGENT, method)
    row.build_s = time.perf_counter() - start
    f = ctrl.function
    row.ops, row.ops_groups = count_ops(f)
    start = time.perf_counter()
    code, header = export.c_source(f, "double", f"edgeform bench {method} n={n}")
    row.cgen_s = time.perf_counter() - start
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    name = f.name()
    (folder / f"{name}.c").write_text(code)
    (folder / f"{name}.h").write_text(header)
    row.c_bytes = len(code.encode())
    remaining = cap_s - row.build_s - row.cgen_s
    if remaining <= 0:
        row.status = "cap"
        return row
    cmd = ["gcc", *export.CFLAGS.split(), "-c", f"{name}.c", "-o", f"{name}.o"]
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True,
                              timeout=remaining)
    except subprocess.TimeoutExpired:
        row.compile_s = time.perf_counter() - start
        row.status = "cap"
        return row
    row.compile_s = time.perf_counter() - start
    if proc.returncode:
        row.status = f"error: gcc: {proc.stderr.strip()[:200]}"
        return row
    inp = base_input(n, ctrl.neighbours)
    args = (inp["t"], inp["x"], inp["x_nbr"], inp["theta_hat"], (scn.dim, scn.nu, 1), rounds,
            round_seconds)
    row.exe = str(build_driver(folder, name, folder / f"{name}.o", *args))
    row.reference = tuple(float(v) for v in _casadi_outputs(f, inp))
    if native:  # diagnostic: the same C for this CPU, with FMA contraction allowed
        obj = folder / f"{name}_native.o"
        subprocess.run(["gcc", *export.CFLAGS.split(), *NATIVE_FLAGS, "-c", f"{name}.c", "-o",
                        obj.name], cwd=folder, check=True, capture_output=True)
        row.exe_native = str(build_driver(folder, name, obj, *args, exe_name="driver_native"))
    return row


def time_rows(rows: list[Row], passes: int) -> None:
    """Per-call timings of every compiled row (and its native variant), interleaved."""
    exes: list[tuple[Row, str]] = []
    for r in rows:
        if r.status == "ok" and r.exe:
            exes.append((r, "ns"))
            if r.exe_native:
                exes.append((r, "ns_native"))
    timings = time_interleaved([Path(r.exe if kind == "ns" else r.exe_native)
                                for r, kind in exes], passes)
    for (r, kind), timing in zip(exes, timings, strict=True):
        if kind == "ns_native":
            r.ns_native = timing.ns
            continue
        r.ns, r.ns_rounds = timing.ns, timing.ns_rounds
        r.ns_wall, r.wall_rounds = timing.ns_wall, timing.wall_rounds
        c_out = np.asarray(timing.base_outputs)
        r.c_vs_casadi = float(np.max(np.abs(c_out - np.asarray(r.reference))))
        r.outputs = tuple(float(v) for v in c_out)
        margin = float(c_out[-1])
        if not margin > 0:
            r.status = f"error: base input outside the funnel (margin {margin:g})"


def _oracle_spec(n: int, rounds: int, round_seconds: float) -> dict:
    scn = pentagon_order(n)
    g = scn.graph
    neighbours = g.neighbours(AGENT)
    edges = []
    for k in g.used_edges(AGENT):
        tail, head = scn.edges[k]
        p = scn.performance[k]
        edges.append({"index": k + 1, "tail": tail, "head": head, "offset": list(scn.offsets[k]),
                      "function": p.function, "delta_lower": p.delta_lower,
                      "delta_upper": p.delta_upper, "beta0": p.beta0, "beta_inf": p.beta_inf,
                      "decay": p.decay})
    params = scn.parameters
    return {"agent": AGENT, "neighbours": list(neighbours), "edges": edges, "order": n,
            "dim": scn.dim, "directed": scn.directed, "gains": list(scn.gains),
            "regressor": scn.regressor, "k1": params.get("k1", 10.0), "k2": params.get("k2", 100.0),
            "adaptation": list(scn.adaptation), "rounds": rounds, "round_seconds": round_seconds,
            **base_input(n, neighbours)}


def measure_sympy(n: int, folder: Path, cap_s: float, rounds: int, round_seconds: float,
                  c_reference: np.ndarray | None) -> SympyRow:
    """Run bench.sympy_worker for order n; kill it when its build passes cap_s."""
    row = SympyRow(n)
    folder.mkdir(parents=True, exist_ok=True)
    spec_path = folder / f"sympy_n{n}.json"
    spec_path.write_text(json.dumps(_oracle_spec(n, rounds, round_seconds)))
    proc = subprocess.Popen([sys.executable, "-m", "bench.sympy_worker", str(spec_path)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    start = time.perf_counter()
    deadline = start + cap_s  # build (derivation + lambdify, incl. interpreter start) cap
    built = False
    try:
        while True:
            try:
                line = lines.get(timeout=max(0.05, deadline - time.perf_counter()))
            except queue.Empty:
                line = ""
            if line is None:  # worker exited
                proc.wait()
                if row.ns is None:
                    err = proc.stderr.read().strip().splitlines()  # type: ignore[union-attr]
                    row.status = "error: " + (err[-1][:200] if err else f"exit {proc.returncode}")
                break
            if not line:
                if time.perf_counter() >= deadline:
                    row.status = "cap"
                    break
                continue
            msg = json.loads(line)
            if msg["stage"] == "derived":
                row.derive_s = msg["seconds"]
            elif msg["stage"] == "lambdified":
                row.lambdify_s = msg["seconds"]
                row.ops = msg.get("ops")
                built = True
                deadline = time.perf_counter() + max(60.0, 4 * rounds * round_seconds)
            elif msg["stage"] == "timed":
                row.ns_rounds = tuple(msg["ns_rounds"])
                row.ns = median(list(row.ns_rounds))
                row.wall_rounds = tuple(msg["wall_rounds"])
                row.ns_wall = median(list(row.wall_rounds))
                if c_reference is not None:
                    out = np.asarray(msg["outputs"])
                    row.vs_c = float(np.max(np.abs(out - c_reference[: len(out)])))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if row.status == "cap" and built:
        row.status = "error: timing did not finish"
    return row


def run(out: Path, orders: range, cap_s: float, sympy_cap_s: float, sympy_max: int,
        rounds: int, round_seconds: float, with_sympy: bool = True, passes: int = 5,
        sympy_rounds: int = 15) -> tuple[list[Row], list[SympyRow]]:
    """rounds: per driver invocation; passes: interleaved invocations (rounds x passes pooled)."""
    rows: list[Row] = []
    work = out / "alpha_dot"
    for method in ("taylor", "forward"):
        capped = False
        for n in orders:
            if capped:
                rows.append(Row(method, n, status="cap"))
                progress(f"table 1: {method} n={n}: cap (a smaller n exceeded {cap_s:g} s)")
                continue
            try:
                row = measure(method, n, work / f"{method}_n{n}", cap_s, rounds, round_seconds,
                              native=method == "taylor")
            except Exception as exc:  # noqa: BLE001 -- report and go on
                row = Row(method, n, status=f"error: {type(exc).__name__}: {exc}"[:240])
            rows.append(row)
            if row.status == "cap":
                capped = True
                progress(f"table 1: {method} n={n}: CAP HIT -- build {row.build_s:.2f} s + C gen "
                         f"{row.cgen_s:.2f} s + gcc > {cap_s:g} s (gcc stopped after "
                         f"{row.compile_s or 0:.1f} s); larger n not attempted")
            elif row.status != "ok":
                progress(f"table 1: {method} n={n}: {row.status}")
            else:
                progress(f"table 1: {method} n={n}: build {row.build_s * 1e3:.0f} ms, "
                         f"{row.ops} ops, C {row.c_bytes / 1e3:.0f} kB, gcc {row.compile_s:.2f} s")
    n_exe = sum(1 + bool(r.exe_native) for r in rows if r.status == "ok")
    progress(f"table 1: timing {n_exe} compiled drivers, {passes} interleaved passes of "
             f"{rounds} rounds x {round_seconds * 1e3:.0f} ms each ...")
    time_rows(rows, passes)
    for r in rows:
        if r.ns is not None:
            native = f", native+FMA {r.ns_native:.0f} ns" if r.ns_native else ""
            progress(f"table 1: {r.method} n={r.n}: {r.ns:.0f} ns/call (wall {r.ns_wall:.0f})"
                     f"{native}; C vs CasADi VM {r.c_vs_casadi:.1e}")
    sym_rows: list[SympyRow] = []
    if not with_sympy:
        return rows, sym_rows
    taylor = {r.n: r for r in rows if r.method == "taylor"}
    capped = False
    for n in orders:
        if n > sympy_max:
            break
        if capped:
            sym_rows.append(SympyRow(n, status="cap"))
            progress(f"table 1: sympy n={n}: cap (a smaller n exceeded {sympy_cap_s:g} s)")
            continue
        t = taylor.get(n)
        ref = np.asarray(t.outputs) if t is not None and t.outputs else None
        progress(f"table 1: sympy n={n}: deriving in a subprocess (cap {sympy_cap_s:g} s) ...")
        row = measure_sympy(n, work, sympy_cap_s, sympy_rounds, max(round_seconds, 0.1), ref)
        sym_rows.append(row)
        if row.status == "cap":
            capped = True
            done = (f"derivation took {row.derive_s:.1f} s, lambdify unfinished"
                    if row.derive_s is not None else "derivation unfinished")
            progress(f"table 1: sympy n={n}: CAP HIT -- build > {sympy_cap_s:g} s ({done}); "
                     "killed, larger n not attempted")
        elif row.status != "ok":
            progress(f"table 1: sympy n={n}: {row.status}")
        else:
            progress(f"table 1: sympy n={n}: build {row.build_s:.2f} s (derive {row.derive_s:.2f}"
                     f" + lambdify {row.lambdify_s:.2f}), {row.ops} ops, {row.ns / 1e3:.1f} us/call"
                     f" (vs C {row.vs_c:.1e})")
    return rows, sym_rows


def as_dict(rows: list[Row], sym_rows: list[SympyRow]) -> dict:
    return {"rows": [asdict(r) for r in rows], "sympy": [asdict(r) for r in sym_rows]}

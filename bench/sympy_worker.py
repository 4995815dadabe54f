"""The SymPy baseline of table 1, run as ``python -m bench.sympy_worker SPEC.json`` in a
subprocess so that the parent can kill it at its time cap.

The derivation is the project's independent SymPy oracle (``tests/oracle_sympy.py``, loaded as a
module file with importlib, no sys.path change): the same recursion written out by hand with
nested ``sympy.diff`` total time derivatives. Its own evaluator runs mpmath at 30 digits (an
oracle, not a baseline), so it is built with ``evaluator=False`` and the baseline evaluator is
``sympy.lambdify(..., modules="math", cse=True)`` of u and theta_hat_dot: the fastest plain
lambdify for scalar calls, which is what a researcher would use in a Python simulation.

Prints one JSON object per line: ``derived`` (seconds), ``lambdified`` (seconds), ``timed``
(thread CPU ns and wall ns per call per round, outputs at the base input).
"""

from __future__ import annotations

import importlib.util
import json
import math
import resource
import sys
import time
from pathlib import Path

ORACLE = Path(__file__).resolve().parents[1] / "tests" / "oracle_sympy.py"
MEMORY_LIMIT = 8 << 30  # bytes of address space; a runaway derivation fails instead of swapping


def load_oracle():
    spec = importlib.util.spec_from_file_location("edgeform_bench_oracle_sympy", ORACLE)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {ORACLE}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses need the module registered
    spec.loader.exec_module(module)
    return module


def emit(**fields) -> None:
    print(json.dumps(fields), flush=True)


def main(argv: list[str]) -> int:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))
    spec = json.loads(Path(argv[0]).read_text())
    oracle_mod = load_oracle()
    import sympy as sp

    edges = [oracle_mod.OracleEdge(**{**e, "offset": tuple(e["offset"])}) for e in spec["edges"]]
    start = time.perf_counter()
    oracle = oracle_mod.OracleAgent(
        spec["agent"], spec["neighbours"], edges, order=spec["order"], dim=spec["dim"],
        directed=spec["directed"], gains=spec["gains"], regressor=spec["regressor"],
        k1=spec["k1"], k2=spec["k2"], adaptation=spec["adaptation"], evaluator=False)
    derive = time.perf_counter() - start
    emit(stage="derived", seconds=derive, oracle_derive_seconds=oracle.derive_seconds)

    start = time.perf_counter()
    parameters = list(oracle.parameter_values)
    args = [oracle.t, *oracle.state_symbols(), *oracle.theta_hat, *parameters]
    outputs = [*oracle.u_expr, *oracle.theta_hat_dot_expr]
    captured = []

    def cse(exprs):  # sympy.cse, as cse=True does, keeping the result to count operations
        captured.append(sp.cse(exprs))
        return captured[-1]

    function = sp.lambdify(args, outputs, modules="math", cse=cse)
    lam = time.perf_counter() - start
    replacements, reduced = captured[0]
    ops = int(sum(sp.count_ops(e) for _, e in replacements) + sum(sp.count_ops(e)
                                                                  for e in reduced))
    emit(stage="lambdified", seconds=lam, ops=ops)

    values = [float(spec["t"]), *map(float, spec["x"]), *map(float, spec["x_nbr"]),
              *map(float, spec["theta_hat"]), *(float(oracle.parameter_values[p])
                                               for p in parameters)]
    base = [float(v) for v in function(*values)]
    # calibrate to round_seconds per round, then time the rounds
    iters = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(iters):
            function(*values)
        dt = time.perf_counter() - t0
        if dt > 0.25 * spec["round_seconds"] or iters > 1 << 24:
            break
        iters *= 2
    iters = max(1, math.ceil(iters * spec["round_seconds"] / dt))
    rounds, wall = [], []
    for _ in range(spec["rounds"]):
        c0, t0 = time.thread_time(), time.perf_counter()
        for _ in range(iters):
            function(*values)
        rounds.append(1e9 * (time.thread_time() - c0) / iters)
        wall.append(1e9 * (time.perf_counter() - t0) / iters)
    emit(stage="timed", ns_rounds=rounds, wall_rounds=wall, iters=iters, outputs=base)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

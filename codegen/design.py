"""The design report of ``python -m codegen FILE --check``: constraint types, the initial
constraint (Lemma 2's precondition) and the proof's sufficient gain condition."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .graph import DIRECTED_TREE
from .scenario import Scenario


@dataclass(frozen=True)
class DesignReport:
    """The text of the report and its verdicts."""

    text: str
    feasible: bool
    gain_condition_holds: bool
    warnings: tuple[str, ...]


def _fmt(v: float) -> str:
    return f"{v:.6g}" if np.isfinite(v) else ("inf" if v > 0 else "-inf")


def fixes_text(scn: Scenario) -> str:
    """The smallest single change of delta_lower, delta_upper or beta0 that makes it feasible,
    with the key to change: the [performance] default, or a violating edge's own override."""
    fixes = scn.feasibility_fixes()
    if not fixes:
        return ("no single change of delta_lower, delta_upper or beta0 makes it feasible "
                "(each would leave its range)")
    parts = []
    for k, v in fixes.items():
        keys = scn.fix_keys(k)
        where = f" (set {' and '.join(keys)})" if keys and keys != (f"performance.{k}",) else ""
        parts.append(f"{k} > {v:.6g}{where}")
    return "smallest single change that makes it feasible: " + " or ".join(parts)


def design_report(scn: Scenario) -> DesignReport:
    """Check the design of one scenario; the text is what ``--check`` prints."""
    g = scn.graph
    lines = [
        f"{scn.name} ({scn.path})",
        f"  graph: {g.kind}, N = {scn.agents} agents, m = {g.m} edges; order n = {scn.order}, "
        f"dim d = {scn.dim}, regressor {scn.regressor} (nu = {scn.nu})",
        "  constraints (P(-delta_lower beta(t)) < e~_k < P(delta_upper beta(t))):",
    ]
    for k, ((i, j), p) in enumerate(zip(scn.edges, scn.performance, strict=True), start=1):
        lo, hi = p.bounds(0.0)
        lines.append(
            f"    edge {k} [{i}, {j}]: {p.kind:<15} {p.function}, delta_lower = {p.delta_lower:g},"
            f" delta_upper = {p.delta_upper:g}, beta0 = {p.beta0:g}, beta_inf = {p.beta_inf:g}, "
            f"lambda = {p.decay:g}; at t = 0: ({_fmt(float(lo))}, {_fmt(float(hi))})")
    violations = scn.initial_violations()
    if violations:
        lines.append(f"  initial constraint: FAILS on {len(violations)} edge/axis pair(s):")
        for v in violations:
            lines.append(f"    edge {v.edge} axis {v.axis}: e~(0) = {v.error:.6g} outside "
                         f"({_fmt(v.lower)}, {_fmt(v.upper)})")
        lines.append("    " + fixes_text(scn))
    else:
        lines.append("  initial constraint: holds on every edge and axis")

    c1, c2 = scn.gains[0], scn.gains[1]
    needed, formula = g.gain_condition(c1)
    holds = bool(c2 > needed)
    lines.append(f"  gain condition (sufficient): c_2 > {formula} = {needed:.6g}; "
                 f"c_2 = {c2:g}: {'holds' if holds else 'FAILS'}")
    ev = g.lemma1_eigenvalues()
    lemma_ok = bool(ev[0] > 1e-12)
    which = "L_e^s" if g.kind == DIRECTED_TREE else "E_t^T E_t"
    tree = ("" if g.kind == DIRECTED_TREE else
            f" (spanning tree: edges {', '.join(str(k + 1) for k in g.tree_edges)})")
    verdict = "positive definite" if lemma_ok else "NOT positive definite"
    lines.append(f"  Lemma 1: {which} {verdict}, eigenvalues in [{ev[0]:.6g}, {ev[-1]:.6g}]{tree}")
    warnings = []
    if not lemma_ok:
        warnings.append(f"{scn.path}: graph.edges: {which} is not positive definite for this "
                        f"{g.kind} (lambda_min = {ev[0]:.6g}), so Lemma 1 and the proof's gain "
                        "condition do not cover it; the controller is still built")
    elif not holds:
        warnings.append(f"{scn.path}: control.gains: c_2 = {c2:g} does not satisfy the "
                        f"sufficient gain condition c_2 > {needed:.6g} (stability is not "
                        "guaranteed by the proof, but may still hold)")
    return DesignReport("\n".join(lines), not violations, holds, tuple(warnings))

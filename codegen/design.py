"""The design report of ``python -m codegen FILE --check``: constraint types, the initial
constraint (Lemma 2's precondition) and the proof's sufficient gain condition."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .graph import DIRECTED_CYCLE, DIRECTED_TREE, GraphError, SensingGraph, leader_condition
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


def per_agent_gain_condition(scn: Scenario) -> tuple[float, str, float, str]:
    """The proof's sufficient condition for per-agent gains: (smallest min_i c_{2,i}, what it
    is, min_i c_{2,i}, the report's line without its verdict).

    alpha_1 = -C_1 M W z_1 with C_1 = diag(c_{1,i}) turns the paper's c_1 z^T W E^T M W z
    into z^T W E^T C_1 M W z; the c_{2,i} enter through -sum_i c_{2,i} |z_{2,i}|^2 >=
    -min_i c_{2,i} |z_2|^2, and c_{q,i} (q >= 3) only in agent i's own terms (any > 0 will do).
    Directed tree: c_1 lambda_min(L_e^s) becomes lambda_min of the symmetric part of
    E^T C_1 E_odot (exactly). Undirected: E^T C_1 E >= min_i c_{1,i} E^T E, so min_i c_{1,i}
    stands in for c_1. Directed cycle: the proof's identity for E^T E_odot holds for a
    scalar c_1 only, so unequal c_{1,i} are not covered (inf)."""
    g = scn.graph
    c1 = np.array([scn.gains_of(i)[0] for i in range(1, scn.agents + 1)])
    c2 = min(scn.gains_of(i)[1] for i in range(1, scn.agents + 1))
    lam_max = g.tree_gram_max()
    if g.kind == DIRECTED_TREE:
        weighted = g.incidence.T @ np.diag(c1) @ g.in_incidence
        lam = float(np.linalg.eigvalsh(0.5 * (weighted + weighted.T))[0])
        needed = lam_max / (4 * lam) if lam > 1e-12 else float("inf")
        formula = "lambda_max(Et'Et) / (4 lambda_min(sym(E' C_1 E_odot)))"
        if lam <= 1e-12:  # Lemma 1 with these weights fails: no c_2 satisfies the proof
            formula = (f"{formula}, but lambda_min(sym(E' C_1 E_odot)) = {lam:.6g} <= 0 for "
                       "these c_{1,i} (Lemma 1 fails; more equal c_1 restore it)")
    elif g.kind == DIRECTED_CYCLE and np.ptp(c1) > 0:
        needed = float("inf")
        formula = ("unequal c_1 on a directed cycle are not covered by the proof (give every "
                   "agent the same c_1)")
    else:
        needed, formula = g.gain_condition(float(c1.min()))
        formula = formula.replace("c1", "min_i c_{1,i}")
    head = "  gain condition (sufficient, per agent): "
    if np.isfinite(needed):
        line = head + f"min_i c_{{2,i}} > {formula} = {needed:.6g}; min_i c_{{2,i}} = {c2:g}: "
    else:
        line = head + f"none ({formula}): "
    return needed, formula, c2, line


def design_report(scn: Scenario) -> DesignReport:
    """Check the design of one scenario; the text is what ``--check`` prints."""
    g = scn.graph
    lines = [
        f"{scn.name} ({scn.path})",
        f"  graph: {g.kind}, N = {scn.agents} agents, m = {g.m} edges; order n = {scn.order}, "
        f"dim d = {scn.dim}, regressor {scn.regressor} (nu = {scn.nu})",
        "  constraints (P(-delta_lower beta(t)) < e~_k < P(delta_upper beta(t))):",
    ]
    for k, ((i, j), p) in enumerate(zip(scn.all_edges, scn.performance, strict=True), start=1):
        lo, hi = p.bounds(0.0)
        beta = (f"beta = {p.beta_expr} (beta(0) = {p.beta0:.6g}, smallest {p.beta_inf:.6g} over "
                f"the duration)" if p.beta_expr is not None else
                f"beta0 = {p.beta0:g}, beta_inf = {p.beta_inf:g}, lambda = {p.decay:g}")
        lines.append(
            f"    edge {k} [{i}, {j}]: {p.kind:<15} {p.function}, delta_lower = {p.delta_lower:g},"
            f" delta_upper = {p.delta_upper:g}, {beta}; at t = 0: ({_fmt(float(lo))}, "
            f"{_fmt(float(hi))})")
    if scn.moving:
        lines.append("  moving formation (docs/moving-formations.md): "
                     + ", ".join(part for part, on in (
                         ("time-varying offsets", bool(scn.offset_terms)),
                         (f"leader seen by agents {list(scn.leader_followers)} (edges [0, j] "
                          "follow the graph's; every agent reachable from it)",
                          bool(scn.leader_trajectory)),
                         ("funnel formulas of t", any(p.beta_expr for p in scn.performance)))
                         if on)
                     + "; the initial constraint uses e^d(0), p_0(0), beta(0)")
    violations = scn.initial_violations()
    if violations:
        lines.append(f"  initial constraint: FAILS on {len(violations)} edge/axis pair(s):")
        for v in violations:
            lines.append(f"    edge {v.edge} axis {v.axis}: e~(0) = {v.error:.6g} outside "
                         f"({_fmt(v.lower)}, {_fmt(v.upper)})")
        lines.append("    " + fixes_text(scn))
    else:
        lines.append("  initial constraint: holds on every edge and axis")
    leader_case = None
    if scn.leader_trajectory:
        # the leader is never a terminal node: its row of E_odot is zero, so E^T E_odot of the
        # graph with the leader as agent N + 1 is E_f^T E_odot,f (docs/moving-formations.md)
        augmented = SensingGraph(scn.agents + 1, tuple((i or scn.agents + 1, j)
                                                       for i, j in scn.all_edges), True)
        try:
            augmented.kind  # noqa: B018  (classification raises)
        except GraphError:
            augmented = None
        if augmented is None or not scn.directed:
            augmented = None
            cond = leader_condition(scn.agents, scn.edges, scn.directed, scn.leader_followers)
            lo, hi = cond.tree_eigenvalues
            case = "Case 3" if not scn.directed else "Case 2's form"
            lines.append(f"  with the leader's edges: L^s = sym(E_f^T M) positive semidefinite "
                         f"of rank N = {scn.agents}, L^s >= kappa E_f^T E_f with kappa = "
                         f"{cond.kappa:.6g} (the paper's {case} with E_f = E_t R; "
                         "docs/moving-formations.md section 3)")
            leader_case = (lo, hi, cond.kappa)
        else:
            g = augmented
            lines.append(f"  with the leader as agent {scn.agents + 1}: {g.kind} of "
                         f"{g.m} edges (the gain condition and Lemma 1 below are of it)")

    if leader_case is not None:  # the augmented graph's tree and kappa decide
        lo, hi, kappa = leader_case
        # per-agent gains: the smallest c_1 and c_2 of the agents (conservative)
        c1 = min(scn.gains_of(i)[0] for i in range(1, scn.agents + 1))
        c2 = min(scn.gains_of(i)[1] for i in range(1, scn.agents + 1))
        needed = hi / (4 * c1 * kappa * lo)
        formula = "lambda_max(Et'Et) / (4 c1 kappa lambda_min(Et'Et))"
        holds = bool(c2 > needed)
        lines.append(f"  gain condition (sufficient): c_2 > {formula} = {needed:.6g}; "
                     f"c_2 = {c2:g}{' (smallest of the agents)' if scn.agent_gains else ''}: "
                     f"{'holds' if holds else 'FAILS'}")
        lines.append(f"  E_t^T E_t of the spanning tree rooted at the leader: positive "
                     f"definite, eigenvalues in [{lo:.6g}, {hi:.6g}]")
        warnings = []
        if not holds:
            warnings.append(f"{scn.path}: control.gains: c_2 = {c2:g} does not satisfy the "
                            f"sufficient gain condition c_2 > {needed:.6g} (stability is not "
                            "guaranteed by the proof, but may still hold)")
        return DesignReport("\n".join(lines), not violations, holds, tuple(warnings))
    if scn.agent_gains:
        needed, formula, c2, line = per_agent_gain_condition(scn)
        holds = bool(c2 > needed)
        lines.append(line + f"{'holds' if holds else 'FAILS'}")
    else:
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
    elif not holds and scn.agent_gains:
        warnings.append(f"{scn.path}: control.gains: {formula}; the proof does not guarantee "
                        "stability here (it may still hold)")
    elif not holds:
        warnings.append(f"{scn.path}: control.gains: c_2 = {c2:g} does not satisfy the "
                        f"sufficient gain condition c_2 > {needed:.6g} (stability is not "
                        "guaranteed by the proof, but may still hold)")
    return DesignReport("\n".join(lines), not violations, holds, tuple(warnings))

"""Properties of the sensing graph (codegen/graph.py) on random admissible graphs.

Paper section II-A (incidence matrices, edge Laplacian, E = E_t R, Lemma 1), section IV (the
sufficient gain condition of the stability proof) and SPEC section 2 (neighbour sets). Every
reference value is rebuilt here from the plain edge list, never from SensingGraph itself.

Conventions (paper and SPEC section 1): agents 1..N, edges 1..m in file order; edge [i, j] means
agent j obtains information from agent i, i is the initial node, j the terminal node and
e_k = x_i - x_j.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from factory import KINDS, random_graph

from codegen.graph import (
    DIRECTED_CYCLE,
    DIRECTED_TREE,
    UNDIRECTED,
    GraphError,
    SensingGraph,
    classify,
)

SIZES = tuple(range(2, 13))
DRAWS = 25
KIND_NAMES = {"tree": DIRECTED_TREE, "cycle": DIRECTED_CYCLE, "undirected": UNDIRECTED}
# Log grid for the vartheta search of the gain condition: ratio between neighbours
# exp(ln(1e16) / 1e5) - 1 ~ 3.7e-4, finer than the 1e-3 relative margins used below.
VARTHETA = np.geomspace(1e-8, 1e8, 100_001)


def draws(kind: str, agents: int, count: int = DRAWS):
    """`count` random graphs of one kind and size, reproducible per (kind, agents)."""
    rng = np.random.default_rng([KINDS.index(kind), agents, 20240611])
    for _ in range(count):
        edges, directed = random_graph(rng, kind, agents)
        yield rng, edges, SensingGraph(agents, tuple(map(tuple, edges)), directed)


def reference_incidence(agents: int, edges: list[list[int]]):
    """(E, E_odot, E_otimes) straight from the paper's element-wise definitions."""
    m = len(edges)
    E, Ein, Eout = (np.zeros((agents, m)) for _ in range(3))
    for k, (i, j) in enumerate(edges):
        E[i - 1, k], E[j - 1, k] = 1.0, -1.0
        Ein[j - 1, k] = -1.0
        Eout[i - 1, k] = 1.0
    return E, Ein, Eout


def adjacency(agents: int, edges: list[list[int]]) -> np.ndarray:
    """The paper's A: a_ij = 1 iff (i, j) is an edge (j obtains information from i)."""
    A = np.zeros((agents, agents))
    for i, j in edges:
        A[i - 1, j - 1] = 1.0
    return A


def eig(M: np.ndarray) -> np.ndarray:
    return np.linalg.eigvalsh(0.5 * (M + M.T))


grid = pytest.mark.parametrize("agents", SIZES)
kinds = pytest.mark.parametrize("kind", KINDS)


# --- incidence matrices and Laplacians -------------------------------------------------------


@kinds
@grid
def test_incidence_matrices(kind: str, agents: int) -> None:
    for _, edges, g in draws(kind, agents):
        E, Ein, Eout = reference_incidence(agents, edges)
        assert g.kind == KIND_NAMES[kind]
        assert g.incidence.shape == (agents, len(edges))
        np.testing.assert_array_equal(g.incidence, E)
        np.testing.assert_array_equal(g.in_incidence, Ein)
        np.testing.assert_array_equal(g.out_incidence, Eout)
        # exactly one +1 (initial node) and one -1 (terminal node) per column
        assert np.all((g.incidence == 1).sum(axis=0) == 1)
        assert np.all((g.incidence == -1).sum(axis=0) == 1)
        assert np.all((g.incidence != 0).sum(axis=0) == 2)
        np.testing.assert_array_equal(g.incidence, g.in_incidence + g.out_incidence)
        # 1 is in Null(E^T)
        np.testing.assert_array_equal(np.ones(agents) @ g.incidence, np.zeros(len(edges)))


@kinds
@grid
def test_laplacians(kind: str, agents: int) -> None:
    """L = E_odot E^T (directed) / E E^T (undirected) against Delta - A built from the edges.

    What was verified, with the paper's a_ij = 1 iff (i, j) in E (j obtains info from i):
    - directed: E_odot E^T = Delta_in - A^T, the in-degree Laplacian: row j has the in-degree of
      j on the diagonal and -1 at every i with an edge (i, j), i.e. agent j's row only involves
      the agents j obtains information from. It is NOT the paper's literal "Delta - A with
      Delta_i the i-th row sum of A" (out-degree Laplacian); that one equals E_otimes E^T
      instead, and differs from E_odot E^T on every directed tree (the root's row) and every
      directed cycle with N >= 3 (A != A^T). The code follows E_odot E^T, as the design
      (alpha_1 = -c_1 E_odot W z_1, eq. alpha1) requires.
    - undirected: E E^T = Delta - A_sym for any orientation of the edges.
    - L 1 = 0 in every case; the edge Laplacian is L_e = E^T E_odot (directed), E^T E (undirected).
    """
    for _, edges, g in draws(kind, agents):
        E, Ein, Eout = reference_incidence(agents, edges)
        A = adjacency(agents, edges)
        ones = np.ones(agents)
        if g.directed:
            in_laplacian = np.diag(A.sum(axis=0)) - A.T
            out_laplacian = np.diag(A.sum(axis=1)) - A
            np.testing.assert_array_equal(g.laplacian, Ein @ E.T)
            np.testing.assert_array_equal(g.laplacian, in_laplacian)
            np.testing.assert_array_equal(Eout @ E.T, out_laplacian)
            if kind == "tree" or agents >= 3:
                assert not np.array_equal(g.laplacian, out_laplacian)
            np.testing.assert_array_equal(g.edge_laplacian, E.T @ Ein)
            np.testing.assert_array_equal(g.alpha_matrix, Ein)
        else:
            A_sym = A + A.T
            np.testing.assert_array_equal(g.laplacian, E @ E.T)
            np.testing.assert_array_equal(g.laplacian, np.diag(A_sym.sum(axis=1)) - A_sym)
            np.testing.assert_array_equal(g.edge_laplacian, E.T @ E)
            np.testing.assert_array_equal(g.alpha_matrix, E)
        np.testing.assert_array_equal(g.laplacian @ ones, np.zeros(agents))


# --- spanning tree, E = E_t R ----------------------------------------------------------------


@kinds
@grid
def test_tree_decomposition(kind: str, agents: int) -> None:
    for _, edges, g in draws(kind, agents):
        m = len(edges)
        E, _, _ = reference_incidence(agents, edges)
        perm = list(g.edge_permutation)
        assert sorted(perm) == list(range(m))
        assert tuple(perm[: agents - 1]) == g.tree_edges
        assert len(g.tree_edges) == agents - 1
        Et = g.tree_incidence
        assert Et.shape == (agents, agents - 1)
        np.testing.assert_array_equal(Et, E[:, list(g.tree_edges)])
        assert np.linalg.matrix_rank(Et) == agents - 1
        assert g.R.shape == (agents - 1, m)
        np.testing.assert_allclose(g.R[:, : agents - 1], np.eye(agents - 1), atol=1e-12)
        np.testing.assert_allclose(E[:, perm], Et @ g.R, rtol=0, atol=1e-12)
        # the tree edges span all agents without a cycle (as an undirected graph)
        t = nx.Graph()
        t.add_nodes_from(range(1, agents + 1))
        t.add_edges_from(edges[k] for k in g.tree_edges)
        assert nx.is_tree(t)
        if kind == "tree":  # G_t = G, E_t = E, R = I (paper, Case 1)
            assert g.tree_edges == tuple(range(m))
            np.testing.assert_allclose(g.R, np.eye(m), atol=1e-12)


# --- Lemma 1 and its counter-checks ----------------------------------------------------------


def parent_matrix(edges) -> np.ndarray:
    """P[k, l] = 1 iff edge l ends where edge k starts (l is k's parent edge in a tree)."""
    m = len(edges)
    P = np.zeros((m, m))
    for k, (i, _) in enumerate(edges):
        for l_, (_, j) in enumerate(edges):
            if j == i:
                P[k, l_] = 1.0
    return P


@grid
def test_lemma1_directed_tree(agents: int) -> None:
    """Lemma 1, tree case, and where it actually holds.

    In a directed spanning tree E_odot^T E_odot = I (one incoming edge per agent but the root),
    so L_e = E^T E_odot = I - P with P the parent relation of the edges, and
    L_e^s = I - (P + P^T)/2: its smallest eigenvalue is 1 - rho/2, rho the spectral radius of
    the "edge forest" (edges adjacent when one feeds the other). Hence L_e^s is positive
    definite iff rho < 2, which is NOT true of every directed spanning tree as Lemma 1 states:
    an edge whose terminal node has 4 outgoing edges gives rho >= 2 (singular, N = 6), 5 give
    rho >= sqrt(5) (indefinite, N = 7). It does hold for every tree with N <= 5 (every forest
    on <= 4 nodes has rho <= sqrt(3)), which covers the paper's five robots. What is true for
    every tree is that all eigenvalues of L_e equal 1 (unit triangular in topological order).
    """
    for _, edges, g in draws("tree", agents):
        E, Ein, Eout = reference_incidence(agents, edges)
        Les = 0.5 * (E.T @ Ein + Ein.T @ E)
        np.testing.assert_array_equal(Ein.T @ Ein, np.eye(len(edges)))
        P = parent_matrix(edges)
        np.testing.assert_array_equal(g.edge_laplacian, np.eye(len(edges)) - P)
        np.testing.assert_allclose(np.linalg.eigvals(g.edge_laplacian), 1.0, atol=1e-6)
        rho = eig(P + P.T)[-1]
        lam = eig(Les)[0]
        assert lam == pytest.approx(1 - rho / 2, abs=1e-9)
        if agents <= 5:
            assert lam > 0.1  # Lemma 1 as stated (N <= 5: lambda_min >= 1 - sqrt(3)/2)
        assert (lam > 1e-9) == (rho < 2 - 1e-9)
        # L_e^s = E^T E / 2 exactly when no agent has two outgoing edges (a directed path):
        # E^T E - (E^T E_odot + E_odot^T E) = E_otimes^T E_otimes - E_odot^T E_odot.
        branching = np.max(np.abs(Eout).sum(axis=1)) >= 2
        assert np.allclose(Les, 0.5 * E.T @ E) == (not branching)


LEMMA1_COUNTEREXAMPLES = [
    # directed spanning trees (Assumption 1) whose L_e^s is not positive definite
    pytest.param(6, ((1, 2), (2, 3), (2, 4), (2, 5), (2, 6)), 0.0, id="N6-singular"),
    pytest.param(7, ((1, 2), (2, 3), (2, 4), (2, 5), (2, 6), (2, 7)), 1 - 5 ** 0.5 / 2,
                 id="N7-indefinite"),
]


@pytest.mark.parametrize(("agents", "edges", "lam"), LEMMA1_COUNTEREXAMPLES)
def test_lemma1_tree_counterexamples(agents: int, edges, lam: float) -> None:
    g = SensingGraph(agents, edges, True)
    assert g.kind == DIRECTED_TREE
    Les = 0.5 * (g.edge_laplacian + g.edge_laplacian.T)
    assert eig(Les)[0] == pytest.approx(lam, abs=1e-12)


def test_lemma1_random_trees_include_counterexamples() -> None:
    """The random trees of this file do reach the graphs where Lemma 1 fails."""
    bad = sum(eig(0.5 * (g.edge_laplacian + g.edge_laplacian.T))[0] <= 1e-9
              for agents in SIZES for _, _, g in draws("tree", agents))
    assert bad > 0


# Regression: codegen/graph.py SensingGraph.gain_condition: where L_e^s is not positive definite it
# returns lambda_max/(4 c1 lambda_min) with lambda_min <= 0: a negative threshold (N7), or a
# divide-by-zero RuntimeWarning and inf (N6); design_report then says "holds" for every c_2.
# No c_2 satisfies the proof's condition there.
@pytest.mark.parametrize(("agents", "edges", "lam"), LEMMA1_COUNTEREXAMPLES)
def test_gain_condition_without_lemma1(agents: int, edges, lam: float) -> None:
    needed, _ = SensingGraph(agents, edges, True).gain_condition(1.0)
    assert not 1e12 > needed


def test_lemma1_tree_differs_from_half_ete() -> None:
    """The tree case is not the cycle identity in disguise: on branching trees they differ."""
    seen = 0
    for agents in SIZES[1:]:
        for _, edges, _ in draws("tree", agents):
            E, Ein, Eout = reference_incidence(agents, edges)
            if np.max(np.abs(Eout).sum(axis=1)) >= 2:
                seen += 1
                Les = 0.5 * (E.T @ Ein + Ein.T @ E)
                assert np.max(np.abs(Les - 0.5 * E.T @ E)) >= 0.5
                assert not np.allclose(E.T @ Ein + Ein.T @ E, E.T @ E)
    star = SensingGraph(4, ((1, 2), (1, 3), (1, 4)), True)
    Les = 0.5 * (star.edge_laplacian + star.edge_laplacian.T)
    E = star.incidence
    assert star.kind == DIRECTED_TREE
    assert not np.allclose(Les, 0.5 * E.T @ E)
    assert seen > 100


@grid
def test_lemma1_directed_cycle(agents: int) -> None:
    for _, edges, g in draws("cycle", agents):
        E, Ein, _ = reference_incidence(agents, edges)
        Et = E[:, list(g.tree_edges)]
        assert eig(Et.T @ Et)[0] > 1e-9
        np.testing.assert_array_equal(E.T @ Ein + Ein.T @ E, E.T @ E)


@grid
def test_lemma1_undirected(agents: int) -> None:
    for _, edges, g in draws("undirected", agents):
        E, _, _ = reference_incidence(agents, edges)
        Et = E[:, list(g.tree_edges)]
        assert eig(Et.T @ Et)[0] > 1e-9
        Le = g.edge_laplacian
        np.testing.assert_array_equal(Le, E.T @ E)
        np.testing.assert_array_equal(Le, Le.T)
        assert eig(Le)[0] > -1e-9
        assert np.linalg.matrix_rank(Le) == agents - 1


NOT_ADMISSIBLE = [
    # (agents, edges, directed, a word of the message)
    (3, ((1, 2), (3, 2)), True, "incoming"),  # agent 2 has two incoming edges
    (4, ((1, 2), (1, 3), (4, 3)), True, "incoming"),
    (3, ((1, 2), (2, 1)), True, "reached"),  # N - 1 edges, a 2-cycle and an isolated agent
    (4, ((1, 2), (2, 3), (3, 1)), True, "reached"),
    (3, ((1, 2), (2, 3), (1, 3)), True, "cycle"),  # N edges, agent 3 has two incoming
    (4, ((1, 2), (2, 1), (3, 4), (4, 3)), True, "disjoint"),  # two disjoint cycles
    (3, ((1, 2), (2, 3), (3, 1), (1, 3)), True, "neither"),  # N + 1 edges
    (4, ((1, 2),), True, "neither"),
    (4, ((1, 2), (3, 4)), False, "connected"),
    (3, ((1, 2),), False, "connected"),
]


@pytest.mark.parametrize(("agents", "edges", "directed", "word"), NOT_ADMISSIBLE)
def test_classify_rejects(agents: int, edges, directed: bool, word: str) -> None:
    with pytest.raises(GraphError, match=word):
        classify(agents, edges, directed)
    with pytest.raises(GraphError):
        SensingGraph(agents, edges, directed).kind  # noqa: B018


@kinds
@grid
def test_classify_random_variants(kind: str, agents: int) -> None:
    """Adding an incoming edge to any agent of a tree or a cycle leaves Assumption 1."""
    for rng, edges, g in draws(kind, agents, 10):
        assert classify(agents, g.edges, g.directed) == KIND_NAMES[kind]
        if kind == "undirected" or agents < 3:
            continue
        present = {tuple(e) for e in edges}
        candidates = [(i, j) for i in range(1, agents + 1) for j in range(1, agents + 1)
                      if i != j and (i, j) not in present]
        i, j = candidates[int(rng.integers(len(candidates)))]
        extra = g.edges + ((i, j),)
        closes_path = (kind == "tree" and max(np.abs(g.out_incidence).sum(axis=1)) == 1
                       and g.out_incidence[i - 1].sum() == 0 and g.in_incidence[j - 1].sum() == 0)
        if closes_path:  # leaf -> root of a directed path: a directed cycle through all
            assert classify(agents, extra, True) == DIRECTED_CYCLE
        else:
            with pytest.raises(GraphError):
                classify(agents, extra, True)
        # dropping an edge of a tree disconnects it; of a cycle, leaves a path that is a tree
        dropped = g.edges[:-1]
        if kind == "tree":
            with pytest.raises(GraphError):
                classify(agents, dropped, True)
        else:
            assert classify(agents, dropped, True) == DIRECTED_TREE


# --- neighbour sets (SPEC section 2) ---------------------------------------------------------


@kinds
@grid
def test_neighbours_and_used_edges(kind: str, agents: int) -> None:
    for _, edges, g in draws(kind, agents):
        users = {k: [] for k in range(len(edges))}
        for a in range(1, agents + 1):
            if g.directed:
                expect_edges = [k for k, (_, j) in enumerate(edges) if j == a]
                expect_nbrs = sorted({i for i, j in edges if j == a})
            else:
                expect_edges = [k for k, e in enumerate(edges) if a in e]
                expect_nbrs = sorted({b for e in edges if a in e for b in e if b != a})
            assert g.used_edges(a) == tuple(expect_edges)
            assert g.neighbours(a) == tuple(expect_nbrs)
            assert list(g.neighbours(a)) == sorted(g.neighbours(a))
            assert a not in g.neighbours(a)
            for k in g.used_edges(a):
                users[k].append(a)
        for k, (i, j) in enumerate(edges):
            # directed: only the terminal node uses an edge; undirected: both endpoints
            assert users[k] == ([j] if g.directed else sorted([i, j]))
        if kind == "tree":
            (root,) = [a for a in range(1, agents + 1) if all(j != a for _, j in edges)]
            assert g.neighbours(root) == ()
            assert g.used_edges(root) == ()
            assert all(len(g.neighbours(a)) == 1 for a in range(1, agents + 1) if a != root)
        if kind == "cycle":
            assert all(len(g.neighbours(a)) == 1 for a in range(1, agents + 1))


# --- the sufficient gain condition (section IV) ----------------------------------------------


def paper_constants(kind: str, g: SensingGraph, c1: float):
    """(threshold, c'_1(vartheta) up to its positive factor lambda_min(W^2) etc.)."""
    E, Ein, _ = reference_incidence(g.agents, [list(e) for e in g.edges])
    Et = E[:, list(g.tree_edges)]
    ete = eig(Et.T @ Et)
    lo, hi = ete[0], ete[-1]
    if kind == "tree":
        les = eig(0.5 * (E.T @ Ein + Ein.T @ E))[0]
        with np.errstate(divide="ignore"):  # les = 0 where Lemma 1 fails; threshold unused
            return hi / (4 * c1 * les), lambda v: c1 * les - 0.5 * v * hi
    if kind == "cycle":
        return hi / (2 * c1 * lo), lambda v: 0.5 * (c1 * lo - v * hi)
    return hi / (4 * c1 * lo), lambda v: c1 * lo - 0.5 * v * hi


@kinds
@grid
def test_gain_condition(kind: str, agents: int) -> None:
    for rng, _, g in draws(kind, agents, 8):
        c1 = float(rng.uniform(0.2, 4.0))
        expected, c1_prime = paper_constants(kind, g, c1)
        if kind == "tree" and eig(0.5 * (g.edge_laplacian + g.edge_laplacian.T))[0] <= 1e-9:
            # Lemma 1 fails on this tree: c'_1 > 0 for no vartheta > 0, whatever c_2
            # (what gain_condition returns here: test_gain_condition_without_lemma1)
            assert not (c1_prime(VARTHETA) > 0).any()
            continue
        needed, formula = g.gain_condition(c1)
        assert needed == pytest.approx(expected, rel=1e-10)
        assert "c1" in formula
        # meaning: a vartheta > 0 with c'_1 > 0 and c'_2 = c2 - 1/(2 vartheta) > 0 exists
        # just above the threshold and not just below it
        assert VARTHETA[0] < 1 / (2 * needed) < VARTHETA[-1]
        for c2, exists in ((needed * (1 + 1e-3), True), (needed * (1 - 1e-3), False)):
            ok = (c1_prime(VARTHETA) > 0) & (c2 - 1 / (2 * VARTHETA) > 0)
            assert bool(ok.any()) == exists, (kind, agents, c1, c2, needed)


def test_gain_condition_paper_graphs() -> None:
    """The five-robot graphs of the paper's section V, by hand: Et'Et of the path 1-2-3-4-5 has
    eigenvalues 2 - 2 cos(k pi / 5), L_e^s of the directed path is half of it."""
    path = ((2, 1), (3, 2), (4, 3), (5, 4))
    lam = 2 - 2 * np.cos(np.arange(1, 5) * np.pi / 5)
    tree = SensingGraph(5, path, True)
    cycle = SensingGraph(5, path + ((1, 5),), True)
    ring = SensingGraph(5, path + ((1, 5),), False)
    assert tree.gain_condition(1.0)[0] == pytest.approx(lam[-1] / (4 * lam[0] / 2))
    assert cycle.gain_condition(1.0)[0] == pytest.approx(lam[-1] / (2 * lam[0]))
    assert ring.gain_condition(2.0)[0] == pytest.approx(lam[-1] / (8 * lam[0]))
    assert tree.gain_condition(1.0)[0] == pytest.approx(4.7360679775)

"""The sensing graph and its edge Laplacian (paper section II-A, Assumption 1, Lemma 1).

Agents are numbered 1..N and edges 1..m in file order, as in the paper; matrices are
indexed from 0. Edge k = [i, j] means agent j obtains information from agent i, and
e_k = x_{i,1} - x_{j,1} (i initial node, j terminal node).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import networkx as nx
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

DIRECTED_TREE = "directed spanning tree"
DIRECTED_CYCLE = "directed cycle"
UNDIRECTED = "connected undirected graph"

#: from this many edges on, Lemma 1's and the gain condition's eigenvalues come from sparse
#: solvers (the extremes only, by Lanczos on the sparse matrices): the dense eigvalsh costs
#: O(m^3) time and m^2 memory (10,000 edges: 800 MB, minutes); below it the dense one, as
#: before (every preset and test graph is far below)
SPARSE_EDGES = 500
#: the sparse extremes' relative tolerance (ARPACK), far below the 1e-12 the checks compare to
#: relative to lambda_max: rounding of the dense solver is ~1e-16 lambda_max
EIGSH_TOL = 1e-14
#: from this many agents on, positions from offsets (E^T p = e^d) by a spanning tree's walk in
#: O(N) (:meth:`SensingGraph.tree_positions`), not a dense N x m least squares
SPARSE_POSITIONS = 500


class GraphError(ValueError):
    """The graph is outside Assumption 1; the message says which property fails."""


def classify(agents: int, edges: tuple[tuple[int, int], ...], directed: bool) -> str:
    """The Assumption 1 class of the graph, or GraphError naming the failing property."""
    m = len(edges)
    if directed and m not in (agents - 1, agents):
        raise GraphError(
            f"a directed graph with {agents} agents and {m} edges is neither a directed spanning "
            f"tree ({agents - 1} edges) nor a directed cycle ({agents} edges); Assumption 1 allows "
            "only those, or a connected undirected graph (directed = false)")
    if not directed:
        g = nx.Graph()
        g.add_nodes_from(range(1, agents + 1))
        g.add_edges_from(edges)
        parts = sorted(sorted(c) for c in nx.connected_components(g))
        if len(parts) > 1:
            others = sorted(a for part in parts[1:] for a in part)
            raise GraphError(
                f"the undirected graph is not connected: agents {others} cannot reach agent "
                f"{parts[0][0]}; Assumption 1 needs a connected undirected graph")
        return UNDIRECTED
    indeg = {a: 0 for a in range(1, agents + 1)}
    outdeg = dict(indeg)
    for i, j in edges:
        outdeg[i] += 1
        indeg[j] += 1
    roots = [a for a, d in indeg.items() if d == 0]
    if m == agents - 1:
        many = [a for a, d in indeg.items() if d > 1]
        if many:
            raise GraphError(
                f"not a directed spanning tree: agent {many[0]} has {indeg[many[0]]} incoming "
                "edges; every agent but the root needs exactly one")
        g = nx.DiGraph(edges)
        g.add_nodes_from(range(1, agents + 1))
        reach = nx.descendants(g, roots[0]) | {roots[0]}
        missing = sorted(set(range(1, agents + 1)) - reach)
        if len(roots) != 1 or missing:
            raise GraphError(
                f"not a directed spanning tree: agents {missing} cannot be reached from agent "
                f"{roots[0]}; a directed spanning tree has one root that reaches every agent")
        return DIRECTED_TREE
    bad = [a for a in indeg if indeg[a] != 1 or outdeg[a] != 1]
    if bad:
        a = bad[0]
        raise GraphError(
            f"not a directed cycle: agent {a} has {indeg[a]} incoming and {outdeg[a]} "
            "outgoing edges; a directed cycle needs exactly one of each at every agent")
    if not nx.is_strongly_connected(nx.DiGraph(edges)):
        raise GraphError(
            "not a directed cycle: the edges form several disjoint cycles; Assumption 1 "
            "needs one directed cycle through all agents")
    return DIRECTED_CYCLE


@dataclass(frozen=True)
class SensingGraph:
    """An admissible sensing graph with its incidence matrices and neighbour sets."""

    agents: int
    edges: tuple[tuple[int, int], ...]
    directed: bool

    @cached_property
    def kind(self) -> str:
        """The Assumption 1 class of the graph (GraphError if outside it)."""
        return classify(self.agents, self.edges, self.directed)

    @property
    def m(self) -> int:
        return len(self.edges)

    def _sparse(self, rows: list[int], values: list[float]) -> scipy.sparse.csr_array:
        return scipy.sparse.csr_array((values, (rows, list(range(self.m)))),
                                      shape=(self.agents, self.m))

    @cached_property
    def sparse_in_incidence(self) -> scipy.sparse.csr_array:
        """E_odot, sparse (2 m entries however large N)."""
        return self._sparse([j - 1 for _, j in self.edges], [-1.0] * self.m)

    @cached_property
    def sparse_out_incidence(self) -> scipy.sparse.csr_array:
        """E_otimes, sparse."""
        return self._sparse([i - 1 for i, _ in self.edges], [1.0] * self.m)

    @cached_property
    def sparse_incidence(self) -> scipy.sparse.csr_array:
        """E, sparse."""
        return (self.sparse_out_incidence + self.sparse_in_incidence).tocsr()

    @cached_property
    def incidence(self) -> np.ndarray:
        """E (N x m): +1 at the initial node, -1 at the terminal node of each edge."""
        return self.out_incidence + self.in_incidence

    @cached_property
    def in_incidence(self) -> np.ndarray:
        """E_odot (N x m): -1 at the terminal node."""
        return self.sparse_in_incidence.toarray()

    @cached_property
    def out_incidence(self) -> np.ndarray:
        """E_otimes (N x m): +1 at the initial node."""
        return self.sparse_out_incidence.toarray()

    @cached_property
    def edge_laplacian(self) -> np.ndarray:
        """L_e = E^T E_odot (directed), E^T E (undirected)."""
        E = self.incidence
        return E.T @ (self.in_incidence if self.directed else E)

    @cached_property
    def laplacian(self) -> np.ndarray:
        """L = E_odot E^T (directed), E E^T (undirected)."""
        E = self.incidence
        return (self.in_incidence if self.directed else E) @ E.T

    @cached_property
    def alpha_matrix(self) -> np.ndarray:
        """M of alpha_1 = -c_1 M W z_1: E_odot (eq. alpha1) or E (eq. alpha1undirected)."""
        return self.in_incidence if self.directed else self.incidence

    def alpha_coefficient(self, agent: int, k: int) -> float:
        """M_ik (agent 1-based, edge k 0-based) without the dense M: -1 at the terminal node,
        +1 at the initial node of an undirected edge, 0 elsewhere."""
        tail, head = self.edges[k]
        if agent == head:
            return -1.0
        return 1.0 if agent == tail and not self.directed else 0.0

    @cached_property
    def _used(self) -> dict[int, tuple[int, ...]]:
        used: dict[int, list[int]] = {a: [] for a in range(1, self.agents + 1)}
        for k, (tail, head) in enumerate(self.edges):
            used[head].append(k)
            if not self.directed and tail != head:
                used[tail].append(k)
        return {a: tuple(ks) for a, ks in used.items()}

    @cached_property
    def tree_edges(self) -> tuple[int, ...]:
        """0-based edges of a spanning tree G_t, chosen greedily in file order."""
        g = nx.utils.UnionFind(range(1, self.agents + 1))
        chosen = []
        for k, (i, j) in enumerate(self.edges):
            if g[i] != g[j]:
                g.union(i, j)
                chosen.append(k)
        return tuple(chosen)

    @cached_property
    def edge_permutation(self) -> tuple[int, ...]:
        """Edge order [tree edges, remaining edges] with E[:, perm] = [E_t E_c]."""
        tree = set(self.tree_edges)
        rest = [k for k in range(self.m) if k not in tree]
        return self.tree_edges + tuple(rest)

    @cached_property
    def tree_incidence(self) -> np.ndarray:
        """E_t (N x (N-1)), full column rank."""
        return self.incidence[:, list(self.tree_edges)]

    @cached_property
    def tree_gram(self) -> scipy.sparse.csr_array:
        """E_t^T E_t, sparse (positive definite: E_t has full column rank)."""
        et = self.sparse_incidence[:, list(self.tree_edges)]
        return (et.T @ et).tocsr()

    @cached_property
    def T(self) -> np.ndarray:
        """T = (E_t^T E_t)^{-1} E_t^T E_c."""
        Et = self.tree_incidence
        Ec = self.incidence[:, list(self.edge_permutation[len(self.tree_edges):])]
        return np.linalg.solve(Et.T @ Et, Et.T @ Ec)

    @cached_property
    def R(self) -> np.ndarray:
        """R = [I_{N-1} T], so that E[:, perm] = E_t R."""
        return np.hstack([np.eye(len(self.tree_edges)), self.T])

    def tree_positions(self, offsets: np.ndarray) -> np.ndarray:
        """The least-squares solution p (N, d) of E^T p = offsets (m, d) for consistent
        offsets, in O(N): walk the spanning tree from agent 1 (p_tail - p_head = e^d_k on its
        edges), then remove the mean (the minimum-norm solution, as lstsq's)."""
        offsets = np.asarray(offsets, dtype=float)
        adjacent: dict[int, list[tuple[int, int, float]]] = {a: [] for a in range(self.agents)}
        for k in self.tree_edges:
            tail, head = self.edges[k]
            adjacent[tail - 1].append((head - 1, k, -1.0))  # p_head = p_tail - e^d_k
            adjacent[head - 1].append((tail - 1, k, 1.0))
        p = np.zeros((self.agents, offsets.shape[1]))
        seen = {0}
        stack = [0]
        while stack:
            a = stack.pop()
            for b, k, sign in adjacent[a]:
                if b not in seen:
                    seen.add(b)
                    p[b] = p[a] + sign * offsets[k]
                    stack.append(b)
        return p - p.mean(axis=0)

    def used_edges(self, agent: int) -> tuple[int, ...]:
        """0-based edges agent i uses: incoming [j, i] (directed) or all containing i
        (the nonzero entries of row i of M, ascending)."""
        return self._used[agent]

    def neighbours(self, agent: int) -> tuple[int, ...]:
        """N_i (SPEC section 2): the other agents of the edges agent i uses, ascending."""
        others = {a for k in self.used_edges(agent) for a in self.edges[k] if a != agent}
        return tuple(sorted(others))

    def lemma1_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of the matrix Lemma 1 says is positive definite: L_e^s for a directed
        tree, E_t^T E_t otherwise; from SPARSE_EDGES edges on only the two extremes
        [lambda_min, lambda_max] (sparse Lanczos).

        For a directed tree L_e^s = I - (P + P^T)/2 (P: which edge feeds which), so it is
        positive definite only while the largest eigenvalue of P + P^T is below 2; a tree
        with an agent of four or more outgoing edges, fed by another, violates the lemma.
        """
        if self.m < SPARSE_EDGES:
            if self.kind == DIRECTED_TREE:
                return np.linalg.eigvalsh(0.5 * (self.edge_laplacian + self.edge_laplacian.T))
            Et = self.tree_incidence
            return np.linalg.eigvalsh(Et.T @ Et)
        if self.kind == DIRECTED_TREE:
            le = (self.sparse_incidence.T @ self.sparse_in_incidence).tocsr()
            return sparse_extremes((0.5 * (le + le.T)).tocsr(), definite=False)
        return sparse_extremes(self.tree_gram, definite=True)

    def tree_gram_max(self) -> float:
        """lambda_max(E_t^T E_t) (sparse from SPARSE_EDGES edges on)."""
        if self.m < SPARSE_EDGES:
            Et = self.tree_incidence
            return float(np.linalg.eigvalsh(Et.T @ Et)[-1])
        return float(sparse_extremes(self.tree_gram, definite=True)[-1])

    def gain_condition(self, c1: float) -> tuple[float, str]:
        """Smallest c_2 of the proof's sufficient condition (c'_1 > 0 and c'_2 > 0), and its
        formula; inf when Lemma 1 fails for this graph (no c_2 satisfies the proof)."""
        lam_max = self.tree_gram_max()
        lam_min = self.lemma1_eigenvalues()[0]
        if lam_min <= 1e-12:
            bound = float("inf")
        elif self.kind == DIRECTED_TREE:
            bound = lam_max / (4 * c1 * lam_min)
        elif self.kind == DIRECTED_CYCLE:
            bound = lam_max / (2 * c1 * lam_min)
        else:
            bound = lam_max / (4 * c1 * lam_min)
        formula = {
            DIRECTED_TREE: "lambda_max(Et'Et) / (4 c1 lambda_min(Le^s))",
            DIRECTED_CYCLE: "lambda_max(Et'Et) / (2 c1 lambda_min(Et'Et))",
            UNDIRECTED: "lambda_max(Et'Et) / (4 c1 lambda_min(Et'Et))",
        }[self.kind]
        return float(bound), formula


#: eigenvalues below this (relative to the largest) count as zero in the leader condition
LEADER_RANK_TOL = 1e-9


@dataclass(frozen=True)
class LeaderCondition:
    """The edge-Laplacian condition of a graph with a virtual leader (agent 0) seen through
    edges [0, j] (docs/moving-formations.md, section 3). E_f: the N x m_a incidence of the
    graph with the leader's edges, the leader's row removed; M: E_odot,f (directed) or E_f
    (undirected: the followers use the leader's edge like any other); L^s = sym(E_f^T M).

    Covered (the paper's Cases 1-3 with E_f = E_t R, E_t the N x N incidence of a spanning
    tree of the augmented graph rooted at the leader): L^s positive semidefinite with rank N,
    so that L^s >= kappa E_f^T E_f with kappa > 0."""

    lower: float  # smallest eigenvalue of L^s (negative: indefinite)
    rank: int  # numerical rank of L^s
    agents: int
    kappa: float  # largest kappa with L^s >= kappa E_f^T E_f (0 when not covered)
    tree_eigenvalues: tuple[float, float]  # lambda_min, lambda_max of E_t^T E_t

    @property
    def covered(self) -> bool:
        return self.lower >= -LEADER_RANK_TOL and self.rank == self.agents and self.kappa > 0


def leader_condition(agents: int, edges: tuple[tuple[int, int], ...], directed: bool,
                     followers: tuple[int, ...]) -> LeaderCondition:
    """L^s of the graph with the leader's edges, its rank, kappa and the spanning tree's
    E_t^T E_t (the leader the root; breadth first in file order, the leader's edges first)."""
    all_edges = tuple(edges) + tuple((0, j) for j in followers)
    m_a = len(all_edges)
    E = np.zeros((agents, m_a))
    for k, (i, j) in enumerate(all_edges):
        if i:
            E[i - 1, k] = 1.0
        E[j - 1, k] = -1.0
    M = np.minimum(E, 0.0) if directed else E  # E_odot: -1 at the terminal node
    Ls = 0.5 * (E.T @ M + M.T @ E)
    ev = np.linalg.eigvalsh(Ls)
    scale = max(1.0, float(np.max(np.abs(ev))))
    rank = int(np.sum(np.abs(ev) > LEADER_RANK_TOL * scale))
    # kappa: the smallest generalized eigenvalue of (L^s, E_f^T E_f) on the range of E_f^T
    # (E_f has rank N when the leader reaches every agent): with E_f^T = Q R_q (QR),
    # E_f^T E_f = Q R_q R_q^T Q^T and kappa is lambda_min of R_q^-1 (Q^T L^s Q) R_q^-T
    Q, Rq = np.linalg.qr(E.T)
    kappa = 0.0
    if rank == agents and abs(np.linalg.det(Rq)) > LEADER_RANK_TOL:
        inv = np.linalg.inv(Rq)
        pencil = inv @ (Q.T @ Ls @ Q) @ inv.T
        kappa = max(0.0, float(np.linalg.eigvalsh(0.5 * (pencil + pencil.T))[0]))
        # the kernel of L^s must be that of E_f: nothing of L^s outside the range of E_f^T
        outside = Ls - Q @ (Q.T @ Ls @ Q) @ Q.T
        if np.max(np.abs(outside)) > LEADER_RANK_TOL * scale:
            kappa = 0.0
    seen, tree = {0}, []
    for _ in range(agents):
        for k, (i, j) in enumerate(all_edges[len(edges):] + all_edges[:len(edges)]):
            kk = (k + len(edges)) % m_a
            if (i in seen) != (j in seen):
                seen |= {i, j}
                tree.append(kk)
    Et = E[:, tree]
    tev = np.linalg.eigvalsh(Et.T @ Et) if tree else np.array([0.0])
    return LeaderCondition(float(ev[0]), rank, agents, kappa, (float(tev[0]), float(tev[-1])))


def sparse_extremes(a: scipy.sparse.csr_array, definite: bool) -> np.ndarray:
    """[lambda_min, lambda_max] of a sparse symmetric matrix by Lanczos (ARPACK): the largest
    directly, the smallest by shift-invert at 0 when a is known positive definite (fast and
    accurate even when lambda_min is tiny, as a long path's (pi/N)^2), else directly."""
    if a.shape[0] == 1:
        v = float(a.toarray()[0, 0])
        return np.array([v, v])
    top = scipy.sparse.linalg.eigsh(a, k=1, which="LA", tol=EIGSH_TOL,
                                    return_eigenvectors=False)[0]
    if definite:
        low = scipy.sparse.linalg.eigsh(a.tocsc(), k=1, sigma=0.0, which="LM", tol=EIGSH_TOL,
                                        return_eigenvectors=False)[0]
    else:
        low = scipy.sparse.linalg.eigsh(a, k=1, which="SA", tol=EIGSH_TOL, maxiter=100 * a.shape[0],
                                        return_eigenvectors=False)[0]
    return np.array([float(low), float(top)])

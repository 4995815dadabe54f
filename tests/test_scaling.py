"""Issue 21 (scale): the scalable forms equal the dense ones where both are affordable.

* the steady certificate of a directed ring of identical agents from its N Fourier blocks
  (sim.steady.ring_verdict) against the dense eigendecomposition (sim.steady.verdict), and the
  whole certificate (rate search included) with the dense cutoff forced to 0;
* the sparse certificate (sim.steady.sparse_verdict: ARPACK on the sparse quotient) against
  the dense one on loops of 300 to 1,500 states, and "not computed" where ARPACK fails;
* one Jacobian function per agent structure against one per agent;
* the sparse graph analysis (Lemma 1, the gain condition, used edges, positions from offsets)
  against the dense one on the presets and random graphs.
"""

from __future__ import annotations

import numpy as np
import pytest
from factory import KINDS, SCENARIO_DIR, make_scenario, random_graph, ring_dict

import codegen.graph as graph_mod
from codegen.graph import SensingGraph
from codegen.scenario import load, parse
from sim import steady

#: the two eigendecompositions (N blocks of 6 x 6 against one of 6N x 6N) differ by rounding
#: only: observed <= 5e-14 relative on rings of 5 to 30 agents; 1e-10 leaves room for the
#: conditioning of a ring's clustered spectrum and is far below any margin a verdict turns on
EIG_RTOL = 1e-10
#: the rate search bisects to RATE_RTOL; equal radii give the same bracket, rounding may move
#: one bisection step
RATE_RTOL = 2 * steady.RATE_RTOL
#: Lanczos (ARPACK) extremes against LAPACK's eigvalsh: both accurate to ~1e-14 lambda_max
SPARSE_RTOL = 1e-9
#: shared Jacobians (numbers as an input) against folded constants: the same expression graph,
#: evaluated with other rounding
JACOBIAN_RTOL = 1e-12
#: ARPACK (residual tolerance steady.SPARSE_TOL = 1e-12) on the sparse quotient against LAPACK
#: on the dense one: observed <= 2e-13 relative on the cases below (300 to 1,500 states)
SPARSE_VERDICT_RTOL = 1e-10
RATES = (None, 30.0, 100.0, 400.0, 1000.0)
PRESETS = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _ring(agents: int):
    return parse(ring_dict(agents), f"<ring {agents}>")


def _operating_point(scn, scale: float = 1.0):
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    return lin, steady.operating_point(lin, scale * theta, theta)


def _same_verdict(dense: steady.Verdict, ring: steady.RingVerdict, scn) -> None:
    assert ring.value == pytest.approx(dense.value, rel=EIG_RTOL, abs=EIG_RTOL)
    assert ring.stable == dense.stable
    unseen = steady.describe_unseen(dense)
    for key in ("count", "common_motion", "theta_hat", "other"):
        assert ring.excluded[key] == unseen[key], key
    assert ring.excluded["largest_growth"] == pytest.approx(unseen["largest_growth"],
                                                            rel=EIG_RTOL, abs=EIG_RTOL)
    mode = steady._dominant(dense, scn)
    if "eigenvalue" in mode:  # a conjugate pair: either member
        assert ring.dominant["eigenvalue"][0] == pytest.approx(mode["eigenvalue"][0],
                                                               rel=EIG_RTOL, abs=EIG_RTOL)
        assert abs(ring.dominant["eigenvalue"][1]) == pytest.approx(
            abs(mode["eigenvalue"][1]), rel=EIG_RTOL, abs=1e-9)


@pytest.mark.parametrize("agents", [3, 5, 8, 13])
@pytest.mark.parametrize("delay", [0, 1, 2])
def test_ring_verdict_equals_the_dense_one(agents: int, delay: int) -> None:
    scn = _ring(agents)
    _, lz = _operating_point(scn, 0.4)
    blocks = steady.ring_blocks(lz)
    assert blocks is not None
    for rate in RATES:
        if rate is None and delay:
            continue
        _same_verdict(steady.verdict(lz, rate, delay),
                      steady.ring_verdict(lz, blocks, rate, delay), scn)


@pytest.mark.parametrize("name", PRESETS)
def test_presets_ring_verdict_or_no_structure(name: str) -> None:
    """A preset that is a ring of identical agents gets the dense verdict from its blocks;
    any other has no structure (above the cutoff it would be refused, not guessed)."""
    scn = load(SCENARIO_DIR / f"{name}.toml")
    if scn.moving and not steady.settles(scn):
        pytest.skip("no operating point (moving without settling)")
    _, lz = _operating_point(scn)
    blocks = steady.ring_blocks(lz)
    if blocks is None:
        assert (scn.graph.kind != graph_mod.DIRECTED_CYCLE
                or len({tuple(g.ravel()) for g in lz.gains}) > 1)
        return
    for rate in RATES:
        _same_verdict(steady.verdict(lz, rate), steady.ring_verdict(lz, blocks, rate), scn)


def test_some_preset_is_a_ring_of_identical_agents() -> None:
    """The preset comparison above is not vacuous."""
    rings = [name for name in PRESETS if steady.ring_blocks(
        _operating_point(load(SCENARIO_DIR / f"{name}.toml"))[1]) is not None]
    assert "paper_cycle_global" in rings or "ring4_order3_tan" in rings, rings


def test_structured_certificate_equals_the_dense_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole certificate (continuous verdict, the sampled rate search) of a 12-agent
    ring with the cutoff forced to 0 (every verdict from the blocks) against the dense."""
    scn = _ring(12)
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    hats = [("true", theta)]
    for rate in (None, 300.0):
        dense = steady.certify(lin, theta, rate, 0, hats)
        with monkeypatch.context() as m:
            m.setattr(steady, "DENSE_STATES", 0)
            ring = steady.certify(lin, theta, rate, 0, hats)
        assert ring.value == pytest.approx(dense.value, rel=EIG_RTOL, abs=EIG_RTOL)
        assert ring.rate_hz == pytest.approx(dense.rate_hz, rel=RATE_RTOL)
        assert ring.excluded["count"] == dense.excluded["count"]
        assert ring.stable == dense.stable
        assert "fourier_mode" in ring.dominant and "fourier_mode" not in dense.dominant


def test_unequal_blocks_take_the_sparse_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Above the cutoff a ring whose estimates differ per agent has no block-circulant
    structure: its verdict comes from the sparse path and equals the dense certificate; so
    does a loop with no ring at all (a tree, its root held); with sparse_search False an
    estimate on the sparse path gets its verdict but no rate search, and says so."""
    scn = _ring(6)
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    uneven = theta * np.linspace(0.5, 1.5, scn.agents)[:, None]
    hats = [("final", uneven), ("true", theta)]
    dense = steady.certify(lin, theta, None, 0, hats)
    with monkeypatch.context() as m:
        m.setattr(steady, "DENSE_STATES", 0)
        sparse = steady.certify(lin, theta, None, 0, hats)
        quick = steady.certify(lin, theta, None, 0, hats, sparse_search=False)
    assert not sparse.skipped and sparse.theta_hat_used == dense.theta_hat_used
    assert sparse.value == pytest.approx(dense.value, rel=SPARSE_VERDICT_RTOL)
    assert sparse.stable == dense.stable
    assert sparse.rate_hz == pytest.approx(dense.rate_hz, rel=RATE_RTOL)
    assert [c.get("value") for c in sparse.candidates] == pytest.approx(
        [c.get("value") for c in dense.candidates], rel=SPARSE_VERDICT_RTOL)
    assert quick.value == pytest.approx(sparse.value, rel=SPARSE_VERDICT_RTOL)
    assert not quick.skipped
    assert [r["label"] for r in quick.rate_skipped] == ["final"]  # true: the ring's blocks
    assert "the rate of theta_hat = final not searched" in quick.detail()
    assert quick.to_dict()["rate_skipped"][0]["label"] == "final"

    class Fleet:  # what sim.steady.certificate reads of a harness
        def linearizer(self):
            return steady.linearizer(tree)

    tree = load(SCENARIO_DIR / "paper_tree_global.toml")
    dense_tree = steady.certificate(Fleet(), tree)
    monkeypatch.setattr(steady, "DENSE_STATES", 0)
    out = steady.certificate(Fleet(), tree)
    assert isinstance(out, steady.Certificate) and out.stable == dense_tree.stable
    assert out.value == pytest.approx(dense_tree.value, rel=SPARSE_VERDICT_RTOL)
    assert out.excluded["root"] == dense_tree.excluded["root"]


def _sparse_cases():
    """(label, scenario, estimate) of 300 to 1,500 states: the benchmark's ring of 50 with
    per-agent estimates (the paper's friction: unstable; its friction reversed: stable), and
    a random tree (its root held) and undirected graph of 50 agents."""
    rng = np.random.default_rng(2121)
    out = []
    for label, k1, k2 in (("ring", 10.0, 100.0), ("ring reversed friction", 100.0, 10.0)):
        raw = ring_dict(50)
        raw["model"] = dict(raw["model"], k1=k1, k2=k2)
        out.append((label, parse(raw, f"<{label}>"), rng.uniform(0.0, 0.2, (50, 2))))
    for kind in ("tree", "undirected"):
        scn = make_scenario(rng, agents=50, kind=kind)
        out.append((kind, scn, rng.uniform(0.0, 0.5, (50, scn.nu))))
    return out


@pytest.mark.parametrize("label,scn,hat", _sparse_cases(), ids=lambda v: v if isinstance(
    v, str) else "")
def test_sparse_verdict_equals_the_dense_one(label: str, scn, hat: np.ndarray) -> None:
    """ARPACK on the sparse quotient against the dense eigendecomposition: the deciding
    eigenvalue, its verdict, the excluded common motion, estimates and roots, and the
    dominant eigenvalue; continuous, sampled, with a delay."""
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    lz = steady.operating_point(lin, hat * theta, theta)
    for rate, delay in ((None, 0), (1000.0, 0), (100.0, 1))[:3 if "ring" in label else 2]:
        dense = steady.verdict(lz, rate, delay)
        assert 300 <= dense.layout.size <= 1500
        sparse = steady.sparse_verdict(lz, rate, delay)
        assert sparse.value == pytest.approx(dense.value, rel=SPARSE_VERDICT_RTOL)
        assert sparse.stable == dense.stable
        unseen = steady.describe_unseen(dense)
        for key in ("common_motion", "theta_hat", "root"):
            assert sparse.excluded[key] == unseen[key], key
        mode = steady._dominant(dense, scn)["eigenvalue"]
        assert sparse.dominant["eigenvalue"][0] == pytest.approx(mode[0],
                                                                 rel=SPARSE_VERDICT_RTOL)
        assert abs(sparse.dominant["eigenvalue"][1]) == pytest.approx(
            abs(mode[1]), rel=SPARSE_VERDICT_RTOL, abs=1e-9)


def test_sparse_verdict_not_computed_when_arpack_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    """ARPACK that does not converge, or whose outermost search returns less than what the
    shift-invert search found, gives "not computed" (TooLarge), never a verdict."""
    import scipy.sparse.linalg as sla
    scn = _ring(30)
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    lz = steady.operating_point(lin, theta * np.linspace(0.5, 1.0, 30)[:, None], theta)
    assert steady.sparse_verdict(lz, 1000.0).value > 0  # converges as set
    with monkeypatch.context() as m:
        m.setattr(steady, "SPARSE_MAXITER", 1)
        m.setattr(steady, "SPARSE_TOL", 1e-15)
        with pytest.raises(steady.TooLarge, match="ARPACK did not converge"):
            steady.sparse_verdict(lz, 1000.0)
    eigs = sla.eigs

    def short(a, k=6, **kw):  # the outermost search returning the innermost instead
        values, vectors = eigs(a, k=k, **kw)
        return (values * 0.5, vectors) if "sigma" not in kw and kw.get("which") == "LM" \
            and k > 2 else (values, vectors)

    monkeypatch.setattr(sla, "eigs", short)
    with pytest.raises(steady.TooLarge, match="outermost search"):
        steady.sparse_verdict(lz, 1000.0)


@pytest.mark.parametrize("case", ["ring", "random"])
def test_shared_jacobians_equal_per_agent_ones(case: str,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """One Jacobian function per structure (the agent's numbers as input) gives every
    agent's gains as its own function does, on a ring and a random heterogeneous graph."""
    rng = np.random.default_rng(21)
    scn = _ring(7) if case == "ring" else make_scenario(rng, agents=8, kind="tree")
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    hat = theta * rng.uniform(0.2, 1.5, theta.shape)
    per_agent = steady.operating_point(steady.linearizer(scn), hat, theta)
    monkeypatch.setattr(steady, "SHARED_JACOBIANS", 0)
    lin = steady.linearizer(scn)
    assert lin.numbers and len({id(f) for f in lin.agent_jacobians}) < scn.agents
    shared = steady.operating_point(lin, hat, theta)
    assert shared.neighbours == per_agent.neighbours
    for a, b in zip(shared.gains, per_agent.gains, strict=True):
        np.testing.assert_allclose(a, b, rtol=JACOBIAN_RTOL,
                                   atol=JACOBIAN_RTOL * np.max(np.abs(b)))
    # several points, the neighbours one point late (the batched calls of linearize_at)
    T, nx = 3, scn.order * scn.dim
    t = np.array([0.5, 1.0, 1.5])
    x = np.zeros((T, scn.agents, nx))
    x[:, :, :scn.dim] = steady.formation_positions(scn)
    x += rng.normal(scale=0.02, size=x.shape)
    hats = np.repeat(hat[None], T, axis=0)
    many = steady.linearize_at(lin, t, x, hats, theta, delay=1)
    monkeypatch.setattr(steady, "SHARED_JACOBIANS", 10 ** 9)
    alone = steady.linearize_at(steady.linearizer(scn), t, x, hats, theta, delay=1)
    for a, b in zip(many, alone, strict=True):
        for ga, gb in zip(a.gains, b.gains, strict=True):
            np.testing.assert_allclose(ga, gb, rtol=JACOBIAN_RTOL,
                                       atol=JACOBIAN_RTOL * np.max(np.abs(gb)))
        for pa, pb in zip(a.plant, b.plant, strict=True):
            np.testing.assert_array_equal(pa, pb)


def _graphs():
    for name in PRESETS:
        scn = load(SCENARIO_DIR / f"{name}.toml")
        yield name, scn.graph
    rng = np.random.default_rng(7)
    for kind in KINDS:
        for agents in (3, 9, 40):
            edges, directed = random_graph(rng, kind, agents)
            yield f"{kind}{agents}", SensingGraph(agents, tuple(map(tuple, edges)), directed)


@pytest.mark.parametrize("name,graph", list(_graphs()), ids=lambda v: v if isinstance(v, str)
                         else "")
def test_sparse_graph_analysis_equals_the_dense(name: str, graph: SensingGraph,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    dense = graph.lemma1_eigenvalues()
    gain = graph.gain_condition(2.0)[0]
    used = [tuple(int(k) for k in np.flatnonzero(graph.alpha_matrix[i - 1]))
            for i in range(1, graph.agents + 1)]
    assert [graph.used_edges(i) for i in range(1, graph.agents + 1)] == used
    for i in range(1, graph.agents + 1):
        for k in graph.used_edges(i):
            assert graph.alpha_coefficient(i, k) == graph.alpha_matrix[i - 1, k]
    np.testing.assert_array_equal(graph.sparse_incidence.toarray(), graph.incidence)
    np.testing.assert_array_equal(graph.sparse_in_incidence.toarray(), graph.in_incidence)
    fresh = SensingGraph(graph.agents, graph.edges, graph.directed)
    monkeypatch.setattr(graph_mod, "SPARSE_EDGES", 0)
    sparse = fresh.lemma1_eigenvalues()
    scale = max(1.0, float(dense[-1]))
    assert sparse[0] == pytest.approx(dense[0], abs=SPARSE_RTOL * scale)
    assert sparse[-1] == pytest.approx(dense[-1], rel=SPARSE_RTOL)
    if np.isfinite(gain) and dense[0] > 1e-6:
        assert fresh.gain_condition(2.0)[0] == pytest.approx(gain, rel=1e-6)
    else:  # Lemma 1 fails: both say no c_2 satisfies the proof
        assert (fresh.gain_condition(2.0)[0] == gain) or dense[0] <= 1e-6


@pytest.mark.parametrize("name", PRESETS)
def test_tree_positions_equal_least_squares(name: str) -> None:
    scn = load(SCENARIO_DIR / f"{name}.toml")
    if scn.offset_terms:
        pytest.skip("offsets of t")
    offsets = np.asarray(scn.offsets, dtype=float)
    et = scn.graph.incidence.T
    expected = np.linalg.lstsq(et, offsets, rcond=None)[0]
    np.testing.assert_allclose(scn.graph.tree_positions(offsets), expected, atol=1e-12)


def test_estimates_that_feed_the_loop_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """A constant-bias regressor feeds theta_hat into u at rest: the block-circulant form
    (which takes the estimates as unseen) is not used; the cutoff says why."""
    raw = ring_dict(6)
    raw["model"] = {"regressor": "bias", "theta": [0.25, 0.25]}
    scn = parse(raw, "<bias ring>")
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    lz = steady.operating_point(lin, theta, theta)
    assert steady.ring_blocks(lz) is not None  # identical agents, but ...
    monkeypatch.setattr(steady, "DENSE_STATES", 0)
    with pytest.raises(steady.TooLarge, match="estimates feed the loop"):
        steady.certify(lin, theta, None, 0, [("true", theta)], find_rate=False)


def test_mapped_plant_block_equals_the_unrolled_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """From MAPPED_PLANT agents on the plant block is one agent's function in a loop: the
    same operations per agent, so the same bits as the unrolled block."""
    from sim import harness

    scn = _ring(harness.MAPPED_PLANT + 6)
    mapped = harness.plant_block_function(scn)
    monkeypatch.setattr(harness, "MAPPED_PLANT", 10 ** 9)
    unrolled = harness.plant_block_function(scn)
    assert mapped.n_instructions() < unrolled.n_instructions() / 10
    rng = np.random.default_rng(3)
    assert mapped.n_in() == unrolled.n_in()  # with the friction's exps as input q, or not
    for scale in (1e-4, 1e-2, 1.0):
        y = rng.normal(scale=scale, size=mapped.size1_in(0))
        theta = rng.normal(size=mapped.size1_in(1))
        q = [np.exp(-rng.uniform(0.0, 5.0, mapped.size1_in(2)))] if mapped.n_in() > 2 else []
        np.testing.assert_array_equal(np.asarray(mapped(y, theta, *q)),
                                      np.asarray(unrolled(y, theta, *q)))


def test_an_undecided_sparse_verdict_falls_back_to_the_dense_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Above DENSE_STATES, where ARPACK cannot decide, the dense verdict decides up to
    DENSE_FALLBACK_STATES (the same verdict as the dense path's); above that, "not
    computed"."""
    scn = _ring(30)
    lin = steady.linearizer(scn)
    theta = np.asarray(scn.theta, dtype=float).reshape(scn.agents, scn.nu)
    lz = steady.operating_point(lin, theta * np.linspace(0.5, 1.0, 30)[:, None], theta)
    dense = steady.verdict(lz, 1000.0)
    states = steady.state_count(scn, 0)
    monkeypatch.setattr(steady, "DENSE_STATES", states - 1)  # the sparse path, failing:
    monkeypatch.setattr(steady, "SPARSE_MAXITER", 1)
    monkeypatch.setattr(steady, "SPARSE_TOL", 1e-15)
    with pytest.raises(steady.TooLarge, match="ARPACK did not converge"):
        steady.sparse_verdict(lz, 1000.0)
    monkeypatch.setattr(steady, "DENSE_FALLBACK_STATES", states)
    fallback = steady.seen_verdict(lz, 1000.0)
    assert isinstance(fallback, steady.Verdict)
    assert fallback.value == dense.value and fallback.stable == dense.stable
    monkeypatch.setattr(steady, "DENSE_FALLBACK_STATES", states - 1)
    with pytest.raises(steady.TooLarge, match="ARPACK did not converge"):
        steady.seen_verdict(lz, 1000.0)

"""Issue 21, outputs at swarm scale: figures that draw a swarm as bands and one collection,
timeseries.npz streamed member by member (a lazy series derives its arrays in chunks), the
recording plan of the memory budget, and a report.json without a line per number."""

from __future__ import annotations

import dataclasses
import json
import types
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from PIL import Image  # noqa: E402

from bench.scenarios import ring  # noqa: E402
from codegen.scenario import load  # noqa: E402
from sim import api, figures, report, simulate, timeseries  # noqa: E402
from sim.timeseries import ARRAYS, DERIVED, SAVED_POINTS, TimeSeries  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SWARM = figures.SWARM_AGENTS + 10  # agents (and edges, a ring) of the synthetic swarm
SUMMARY = {"controller": "edge", "controller_sha256": "0" * 64, "passed": True,
           "outcome": "passed", "checks": [], "forced": False, "feasible": True,
           "violations": [], "min_margin": 0.1, "min_normalized_margin": 0.3,
           "final_max_abs_error": 1e-3, "max_abs_u": 2.0, "saturated_fraction": 0.0,
           "wall_time_s": 1.0, "rhs_evals": 10, "steps": 2, "rejected_steps": 0, "rtol": 1e-8,
           "atol": 1e-10, "deployment": None, "first_violation": None,
           "min_margin_at": {"t": 0.5, "edge": 7, "axis": 2},
           "min_normalized_margin_at": {"t": 0.4, "edge": 3, "axis": 1}}


def synthetic(agents: int, points: int, seed: int = 0) -> TimeSeries:
    """A ring's series of random numbers of the right shapes (no simulation), with ties in
    the margins (the first extreme must be kept, as np.nanargmin keeps it)."""
    scn = ring(agents, duration=1.0)
    rng = np.random.default_rng(seed)
    N, n, d, m, nu = scn.agents, scn.order, scn.dim, len(scn.all_edges), scn.nu
    t = np.linspace(0.0, 1.0, points)
    normalized = rng.uniform(0.1, 0.5, (points, m, d))
    normalized[points // 3:points // 2] = 0.1  # ties
    return TimeSeries(scn, dict(SUMMARY), t, rng.normal(size=(points, N, n, d)),
                      rng.normal(size=(points, N, nu)), rng.normal(size=(points, N, d)),
                      rng.normal(scale=0.1, size=(points, m, d)), np.full((points, m), -1.0),
                      np.full((points, m), 1.0), rng.uniform(0.0, 1.0, (points, N)),
                      normalized)


def lazy_twin(series: TimeSeries) -> TimeSeries:
    """The same series as a lazy one: its derived arrays computed from the rows on demand
    (y: the row index, so that derive can look them up)."""
    def derive(t, y, names):
        rows = y[:, 0].astype(int)
        return {k: getattr(series, k)[rows] for k in names}
    none = dict.fromkeys(DERIVED)
    y = np.arange(len(series.t), dtype=float)[:, None]
    return dataclasses.replace(series, **none, derive=derive, y=y)


def test_a_swarm_is_drawn_as_bands_and_one_collection(tmp_path: Path) -> None:
    series = synthetic(SWARM, 300)
    fig = figures.trajectories_figure(series)
    ax = fig.axes[0]
    paths = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert len(paths[0].get_segments()) == SWARM  # every agent, in one artist
    assert len(ax.lines) < 10  # not a line per agent
    assert f"{SWARM} agents, each drawn through" in fig._suptitle.get_text()
    plt.close(fig)
    fig = figures.edge_errors_figure(series)
    assert f"the band of all {SWARM} edges" in fig._suptitle.get_text()
    # the band panel, then the named edges: the run's closest approaches and edge 1
    assert len(fig.axes) == series.scenario.dim * (1 + figures.NAMED_EDGES)
    assert [k for k, _ in figures.named_edges(series)] == [2, 6, 0]
    plt.close(fig)
    for build in (figures.controls_figure, figures.margin_figure):
        fig = build(series)
        labels = [h.get_label() for a in fig.axes for h in a.get_legend_handles_labels()[0]]
        assert f"all {SWARM} agents (min to max)" in labels
        plt.close(fig)
    written = figures.make_figures(series, tmp_path)
    for path in written:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        with Image.open(path) as image:
            image.verify()


def test_a_lazy_series_draws_the_same_swarm_figures(tmp_path: Path) -> None:
    """The chunked passes of the swarm figures give the pictures of the arrays in memory."""
    series = synthetic(SWARM, 300)
    lazy = lazy_twin(series)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    timeseries.CHUNK_BYTES, saved = 1, timeseries.CHUNK_BYTES  # one row at a time
    try:
        for a, b in zip(figures.make_figures(series, tmp_path / "a"),
                        figures.make_figures(lazy, tmp_path / "b"), strict=True):
            assert a.read_bytes() == b.read_bytes(), a.name
    finally:
        timeseries.CHUNK_BYTES = saved


def test_the_agent_margins_are_each_agents_minimum() -> None:
    series = synthetic(6, 40)
    scn = series.scenario
    want = np.stack([np.min(series.normalized[:, list(scn.graph.used_edges(i)), :],
                            axis=(1, 2)) for i in range(1, scn.agents + 1)], 1)
    np.testing.assert_array_equal(figures.agent_margins(series), want)


@pytest.mark.parametrize("points", [50, SAVED_POINTS + 300])
def test_the_streamed_file_is_the_one_shot_file(tmp_path: Path, points: int) -> None:
    """Chunk size 1, the default and a lazy series write the same bytes, and np.load reads
    np.savez's arrays (kept rows, float32) from them."""
    series = synthetic(4, points)
    lazy = lazy_twin(series)
    for full in (False, True):
        series.save(tmp_path / "one.npz", full=full, chunk=10 ** 9)
        series.save(tmp_path / "tiny.npz", full=full, chunk=1)
        lazy.save(tmp_path / "lazy.npz", full=full, chunk=3)
        one = (tmp_path / "one.npz").read_bytes()
        assert (tmp_path / "tiny.npz").read_bytes() == one
        assert (tmp_path / "lazy.npz").read_bytes() == one
        keep = np.arange(points) if full else series.kept()
        np.testing.assert_array_equal(lazy.kept(), series.kept())
        with np.load(tmp_path / "one.npz") as data:
            for name in ARRAYS:
                want = getattr(series, name)[keep]
                if not full and name != "t":
                    want = want.astype(np.float32)
                assert data[name].dtype == want.dtype
                np.testing.assert_array_equal(data[name], want)
        TimeSeries.load(tmp_path / "one.npz")  # a valid series of its scenario
    assert points <= SAVED_POINTS or len(series.kept()) > SAVED_POINTS


def test_the_extremes_are_the_first_ones_for_every_chunk_size() -> None:
    series = synthetic(4, SAVED_POINTS + 500)
    lazy = lazy_twin(series)
    saved = timeseries.CHUNK_BYTES
    try:
        timeseries.CHUNK_BYTES = 1
        np.testing.assert_array_equal(lazy.kept(), series.kept())
    finally:
        timeseries.CHUNK_BYTES = saved
    assert len(series.kept()) > SAVED_POINTS  # the extremes beyond the even points


def test_the_memory_budget_records_the_documented_points() -> None:
    """At N = 10,000 (n = d = 2, two estimates each: 60,000 states) the derived arrays of
    8,000 points do not fit 1 GiB: the run records the SAVED_POINTS grid (its states fit),
    the rest is derived in chunks; a smaller budget records fewer and the report says so."""
    scn = ring(10_000, duration=10.0)
    h = types.SimpleNamespace(scenario=scn, ny=scn.agents * (scn.order * scn.dim + scn.nu))
    assert h.ny == 60_000
    points, lazy = simulate.record_plan(h, simulate.Settings())
    assert lazy and points == SAVED_POINTS  # what timeseries.npz keeps, and no more
    assert (points + 3 + simulate.EXTREMES) * (8 * h.ny + 4 * scn.agents) \
        + timeseries.CHUNK_BYTES <= simulate.Settings().memory_budget
    small = simulate.record_plan(h, simulate.Settings(memory_budget=512 << 20))
    assert small[1] and small[0] < SAVED_POINTS
    note = report.reduced_note({"record_limit": small[0]}, small[0] + 2)
    assert note and f"not {SAVED_POINTS}" in note
    assert report.reduced_note({}, small[0]) is None  # an early stop is not the budget's
    few = ring(10, duration=10.0)
    h10 = types.SimpleNamespace(scenario=few, ny=few.agents * 6)
    assert simulate.record_plan(h10, simulate.Settings()) == (simulate.RECORD_POINTS, False)


def test_a_lazy_run_reports_what_the_eager_run_reports(tmp_path: Path, monkeypatch) -> None:
    """A run whose derived arrays do not fit records the saved resolution, is checked on the
    rows that decide its checks and derives the rest on demand: the summary of the eager
    run, and the timeseries.npz its rows give in memory."""
    scn = load(ROOT / "scenarios" / "paper_tree_global.toml")
    h = api.harness(scn, build_root=tmp_path / "build", generated_root=ROOT / "generated")
    eager = simulate.run(scn, harness=h)
    monkeypatch.setattr(simulate, "CHUNK_BYTES", 4096)
    monkeypatch.setattr(timeseries, "CHUNK_BYTES", 4096)
    budget = simulate.RECORD_POINTS * (8 * h.ny + simulate.derived_row_bytes(scn)) - 1
    lazy = simulate.run(scn, simulate.Settings(memory_budget=budget), harness=h)
    assert eager.derive is None and lazy.derive is not None and lazy.u is None
    # the grid's first checked point at or after each of SAVED_POINTS divisions, the end
    # and the extremes (here some of them coincide)
    assert SAVED_POINTS <= len(lazy.times) <= SAVED_POINTS + 1 + simulate.EXTREMES
    assert len(eager.times) > len(lazy.times)
    a, b = (dict(r.summary, wall_time_s=0.0) for r in (eager, lazy))
    assert a == b
    series = lazy.series()
    assert len(series.kept()) == len(lazy.times)  # the record is what is saved
    series.save(tmp_path / "l.npz", chunk=7)
    series.materialized().save(tmp_path / "m.npz")
    assert (tmp_path / "l.npz").read_bytes() == (tmp_path / "m.npz").read_bytes()
    with np.load(tmp_path / "l.npz") as f:
        np.testing.assert_array_equal(f["u"], h.controls(lazy.times, lazy.states)[0].astype(
            np.float32))
        np.testing.assert_array_equal(f["normalized"], h.edge_margins(
            lazy.times, lazy.states)[1].astype(np.float32))


def test_merging_the_extremes_in_place_is_the_copy() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        r, k = int(rng.integers(1, 30)), int(rng.integers(0, simulate.EXTREMES + 1))
        rec_t = np.sort(rng.choice(60, r, replace=bool(rng.random() < 0.3))).astype(float)
        ext_t = rng.choice(60, k).astype(float)
        rows = np.zeros((r + simulate.EXTREMES, 3))
        rows[:r] = rng.random((r, 3))
        extra = rng.random((k, 3))
        _, first = np.unique(np.concatenate([rec_t, ext_t]), return_index=True)
        want = np.concatenate([rows[:r], extra])[first]
        np.testing.assert_array_equal(simulate.merge_rows(rows, r, extra, first), want)


def test_report_json_keeps_lists_of_numbers_on_one_line() -> None:
    record = {"a": [1.5, 2.25, None], "b": {"c": [[0.1, 0.2], [0.3, 0.4]], "d": []},
              "e": [{"f": float("inf")}], "g": float("nan"), "h": "x"}
    text = report.dumps(record)
    assert json.loads(text) == timeseries.json_safe(record)
    assert '"a": [1.5, 2.25, null]' in text and "[0.1, 0.2]" in text
    assert text == report.dumps(json.loads(text))  # a redraw writes it the same

"""Figures like the paper's Figs. 2 and 3, from a run's :class:`~sim.timeseries.TimeSeries`:
trajectories over the desired shape, edge errors inside their shaded prescribed bounds,
control inputs, parameter estimates against the true theta, each agent's normalized margin,
and a formation GIF. Each ``*_figure`` function returns the matplotlib Figure (the tests read
its artists); :func:`make_figures` saves them all."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from codegen import reference  # noqa: E402
from codegen.graph import SPARSE_POSITIONS  # noqa: E402

from .timeseries import TimeSeries  # noqa: E402

MAX_EDGE_PANELS = 12
MAX_AGENT_LINES = 20
MAX_LEGEND = 10
GIF_FRAMES = 60
AXES = "xyz"
MARGIN_STYLES = ("-", (0, (5, 2)), (0, (2, 2)), (0, (6, 2, 1, 2)), (0, (1, 1)))
MARGIN_WIDTHS = (3.0, 2.2, 1.6, 1.2, 0.9)
BOUND_LIMIT_FACTOR = 3.0  # y range: the bounds where finite, else this times the largest error
# a swarm: above this many agents the trajectories are one LineCollection of at most
# SWARM_POINTS points each (one Matplotlib line per agent took 31 s at N = 10,000), the
# desired shape's edges one collection, and the per-agent figures add the band of all agents
SWARM_AGENTS = 50
SWARM_POINTS = 300
# the bands (edges, agents' u and margins) are computed at this many decimated points: a
# chunked pass derives them (u: the controllers of every agent, 4 ms a point at N = 10,000)
SWARM_BAND_POINTS = 800
ZOOM_AGENTS = 5  # a 2-D swarm's trajectories: these agents again, zoomed, beside
NAMED_EDGES = 3  # above MAX_EDGE_PANELS edges: the band of all edges and this many named ones


def _axis_name(a: int, d: int) -> str:
    return AXES[a] if d <= 3 else f"axis {a + 1}"


def agent_colours(count: int) -> list:
    """One colour per agent, the same in every figure and the GIF."""
    cmap = plt.get_cmap("tab10" if count <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(count)]


def desired_shape(series: TimeSeries, index: int = -1) -> np.ndarray:
    """Desired positions p (N, d) with E^T p = e^d at sample ``index`` (the final one by
    default), centred on that sample's centroid; with a leader, placed where it puts them
    (p_j = p_0(t) + the first follower's offset, the others by the offsets)."""
    scn = series.scenario
    t = float(series.t[index])
    m = scn.graph.m
    offsets = (np.asarray(scn.offsets[:m]) if not scn.offset_terms else
               np.stack([reference.signal(row).values(t) for row in scn.offset_terms[:m]]))
    if scn.agents >= SPARSE_POSITIONS:  # O(N), not a dense N x m least squares
        p = scn.graph.tree_positions(offsets)
    else:
        p, *_ = np.linalg.lstsq(scn.graph.incidence.T, offsets, rcond=None)
    if scn.leader_trajectory:
        j = scn.leader_followers[0]
        anchor = (reference.signal(scn.leader_trajectory).values(t)
                  - reference.signal(scn.offset_terms[m]).values(t))  # e^d = -(p_j - p_0)
        return p - p[j - 1] + anchor
    return p - p.mean(axis=0) + series.positions[index].mean(axis=0)


def leader_path(series: TimeSeries) -> np.ndarray | None:
    """The leader's p_0(t) at the series' times (T, d), or None without a leader."""
    scn = series.scenario
    if not scn.leader_trajectory:
        return None
    return reference.signal(scn.leader_trajectory).values(series.t)


def _decimate(n: int, limit: int = 4000) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, limit)).astype(int))


def _legend(ax, count: int, **kwargs) -> None:
    if count <= MAX_LEGEND and ax.get_legend_handles_labels()[0]:
        ax.legend(**({"fontsize": 7} | kwargs))


def trajectories_figure(series: TimeSeries) -> Figure:
    """1-D: position against time; 2-D: the x-y plane; 3-D: the three coordinate planes.
    Start (circle) and end (square) markers and the desired shape (stars, dashed edges)."""
    scn = series.scenario
    pos = series.positions
    idx = _decimate(len(series.t))
    colours = agent_colours(scn.agents)
    labelled = scn.agents <= MAX_LEGEND
    if scn.dim == 1:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        if scn.agents > SWARM_AGENTS:
            few = _decimate(len(series.t), SWARM_POINTS)
            ax.add_collection(LineCollection(
                np.stack([np.broadcast_to(series.t[few, None], (len(few), scn.agents)),
                          pos[few, :, 0]], -1).transpose(1, 0, 2), colors=colours, lw=0.5))
            ax.autoscale_view()
        for i in range(scn.agents if scn.agents <= SWARM_AGENTS else 0):
            ax.plot(series.t[idx], pos[idx, i, 0], lw=1.1, color=colours[i],
                    label=f"agent {i + 1}" if labelled else None)
        ax.plot(np.full(scn.agents, series.t[0]), pos[0, :, 0], "o", color="0.3", ms=4,
                ls="none", label="start")
        ax.plot(np.full(scn.agents, series.t[-1]), pos[-1, :, 0], "s", color="0.3", ms=4,
                ls="none", label="end")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("x_{i,1}")
        ax.set_title(f"{scn.name}: positions against time")
        ax.grid(alpha=0.3)
        _legend(ax, scn.agents + 2, loc="best")
        fig.tight_layout()
        return fig
    planes = [(0, 1)] if scn.dim == 2 else [(0, 1), (0, 2), (1, 2)]
    zoom = scn.agents > SWARM_AGENTS and scn.dim == 2  # a panel beside: the first agents
    fig, axes = plt.subplots(1, len(planes) + zoom, figsize=(5.5 * (len(planes) + zoom), 5.2),
                             squeeze=False)
    shape = desired_shape(series)
    # a moving formation: its desired shape at the start and half-way too (lighter), and the
    # leader's reference trajectory
    earlier = ([desired_shape(series, 0), desired_shape(series, len(series.t) // 2)]
               if scn.moving else [])
    path = leader_path(series)
    swarm = scn.agents > SWARM_AGENTS
    few = _decimate(len(series.t), SWARM_POINTS) if swarm else idx
    marker = 5 if not swarm else 1.5
    for col, (a, b) in enumerate(planes):
        ax = axes[0, col]
        if swarm:  # one collection: N lines of SWARM_POINTS points
            ax.add_collection(LineCollection(pos[few][:, :, [a, b]].transpose(1, 0, 2),
                                             colors=colours, lw=0.5))
        for i in range(scn.agents if not swarm else 0):
            ax.plot(pos[idx, i, a], pos[idx, i, b], lw=1, color=colours[i],
                    label=f"agent {i + 1}" if labelled and col == 0 else None)
        ax.plot(pos[0, :, a], pos[0, :, b], "o", color="0.3", ms=marker, ls="none",
                label="start" if col == 0 else None)
        ax.plot(pos[-1, :, a], pos[-1, :, b], "s", color="0.3", ms=marker, ls="none",
                label="end" if col == 0 else None)
        if swarm:
            edges = np.array(scn.edges) - 1
            ax.add_collection(LineCollection(shape[edges][:, :, [a, b]], colors="0.45",
                                             linestyles="--", lw=0.4, zorder=1))
        for i, j in scn.edges if not swarm else ():
            ax.plot(*np.array([shape[i - 1, [a, b]], shape[j - 1, [a, b]]]).T, "k--", lw=0.8)
        ax.plot(shape[:, a], shape[:, b], "*", ms=8 if not swarm else 1,
                color="k" if not swarm else "0.45", ls="none",
                label=("desired shape" + (" at the end" if scn.moving else ""))
                if col == 0 else None)
        for n_shape, earlier_shape in enumerate(earlier):
            for i, j in scn.edges:
                ax.plot(*np.array([earlier_shape[i - 1, [a, b]],
                                   earlier_shape[j - 1, [a, b]]]).T, "--", color="0.6", lw=0.7)
            ax.plot(earlier_shape[:, a], earlier_shape[:, b], "*", color="0.6", ms=6,
                    ls="none", label=("desired shape at the start, half-way"
                                      if col == 0 and n_shape == 0 else None))
        if path is not None:
            ax.plot(path[idx, a], path[idx, b], "-", color="0.2", lw=2.2, alpha=0.5,
                    label="leader p_0(t)" if col == 0 else None)
        ax.set_xlabel(AXES[a] if scn.dim <= 3 else f"axis {a + 1}")
        ax.set_ylabel(AXES[b] if scn.dim <= 3 else f"axis {b + 1}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if len(planes) > 1:
            ax.set_title(f"{AXES[a]}-{AXES[b]} projection", fontsize=9)
    _legend(axes[0, 0], scn.agents + 3, loc="best")
    if zoom:
        _zoom_panel(axes[0, 1], series, shape, colours, idx)
    title = "trajectories" + (" (three projections of the 3-D motion)" if scn.dim == 3 else
                              " (first two coordinates)" if scn.dim > 3 else "")
    if swarm:
        title += (f"\n{scn.agents} agents, each drawn through {len(few)} of its "
                  f"{len(series.t)} saved points")
    fig.suptitle(f"{scn.name}: {title}", fontsize=10)
    fig.tight_layout()
    return fig


def _zoom_panel(ax, series: TimeSeries, shape: np.ndarray, colours: list, idx: np.ndarray
                ) -> None:
    """A swarm's first ZOOM_AGENTS agents as the small figure draws them: their paths,
    start and end, their desired positions and the desired edges among them."""
    scn = series.scenario
    pos = series.positions
    few = list(range(min(ZOOM_AGENTS, scn.agents)))
    for i in few:
        ax.plot(pos[idx, i, 0], pos[idx, i, 1], lw=1, color=colours[i], label=f"agent {i + 1}")
    ax.plot(pos[0, few, 0], pos[0, few, 1], "o", color="0.3", ms=5, ls="none", label="start")
    ax.plot(pos[-1, few, 0], pos[-1, few, 1], "s", color="0.3", ms=5, ls="none", label="end")
    for i, j in scn.edges:
        if i - 1 in few and j - 1 in few:
            ax.plot(*np.array([shape[i - 1], shape[j - 1]]).T, "k--", lw=0.8)
    ax.plot(shape[few, 0], shape[few, 1], "k*", ms=8, ls="none", label="desired shape")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x")
    ax.set_title(f"agents 1-{len(few)}, zoomed", fontsize=9)
    ax.legend(fontsize=7, loc="best")


def _edge_span(series: TimeSeries, k: int) -> tuple[float, float]:
    """y range of edge k's panels: the initial bounds where finite (never cut off), the
    error's own range, and a little room."""
    lo0, hi0 = float(series.lower[0, k]), float(series.upper[0, k])
    err = series.errors[:, k]
    finite = np.abs(err[np.isfinite(err)])
    big = float(finite.max()) if finite.size else 1.0
    bottom = lo0 if np.isfinite(lo0) else -BOUND_LIMIT_FACTOR * max(big, 1e-3)
    top = hi0 if np.isfinite(hi0) else BOUND_LIMIT_FACTOR * max(big, 1e-3)
    bottom = min(bottom, float(np.nanmin(err)) if err.size else bottom)
    top = max(top, float(np.nanmax(err)) if err.size else top)
    pad = 0.06 * (top - bottom)
    return bottom - pad, top + pad


def edge_errors_figure(series: TimeSeries) -> Figure:
    """Each edge error per axis inside its shaded prescribed bounds (upper red, lower blue)."""
    scn = series.scenario
    t = series.t
    idx = _decimate(len(t))
    m, d = len(scn.all_edges), scn.dim
    if m > MAX_EDGE_PANELS:
        return _edge_band_figure(series, _decimate(len(t), SWARM_BAND_POINTS))
    shown = list(range(min(m, MAX_EDGE_PANELS)))
    fig, axes = plt.subplots(len(shown), d, figsize=(4.4 * d, 1.9 * len(shown) + 0.8),
                             squeeze=False, sharex=True)
    for row, k in enumerate(shown):
        bottom, top = _edge_span(series, k)
        lo = np.clip(series.lower[idx, k], bottom, top)
        hi = np.clip(series.upper[idx, k], bottom, top)
        for a in range(d):
            ax = axes[row, a]
            ax.fill_between(t[idx], lo, hi, color="tab:blue", alpha=0.15, lw=0)
            ax.plot(t[idx], lo, "b--", lw=0.8, label="lower bound")
            ax.plot(t[idx], hi, "r--", lw=0.8, label="upper bound")
            ax.plot(t[idx], series.errors[idx, k, a], "k", lw=1.1, label="e~")
            ax.set_ylim(bottom, top)
            ax.set_ylabel(f"e~{k + 1},{_axis_name(a, d)}"
                          + (f" [0, {scn.all_edges[k][1]}]" if k >= scn.graph.m else ""),
                          fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    left = series.summary.get("first_violation")
    if left and left["edge"] - 1 in shown:  # mark where the run left a bound
        ax = axes[shown.index(left["edge"] - 1), left["axis"] - 1]
        k = int(np.searchsorted(t, left["t"]))
        k = min(k, len(t) - 1)
        ax.plot([t[k]], [series.errors[k, left["edge"] - 1, left["axis"] - 1]], "rx", ms=9,
                mew=2, label="bound left")
        ax.legend(fontsize=6, loc="upper right")
    for a in range(d):
        axes[-1, a].set_xlabel("t [s]")
    axes[0, -1].legend(fontsize=6, loc="upper right")
    more = f" (first {len(shown)} of {m} edges)" if m > len(shown) else ""
    stop = (f"; edge {left['edge']} axis {left['axis']} left its bound at t = {left['t']:.4g} s"
            if left else "")
    fig.suptitle(f"{scn.name}: edge errors and prescribed bounds{more}{stop}", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


def named_edges(series: TimeSeries) -> list[tuple[int, str]]:
    """The edges a swarm's edge figure draws on their own, 0-based, with why: the run's
    closest approach (normalized, then in position units), where a bound was left, edge 1."""
    s = series.summary
    named: list[tuple[int, str]] = []
    for key, why in (("first_violation", "left its bound"),
                     ("min_normalized_margin_at", "closest to its bound, normalized"),
                     ("min_margin_at", "closest to its bound"), (None, "the first edge")):
        where = s.get(key) if key else {"edge": 1}
        k = where.get("edge") if isinstance(where, dict) else None
        if isinstance(k, int) and 1 <= k <= len(series.scenario.all_edges) and k - 1 not in [
                e for e, _ in named]:
            named.append((k - 1, why))
    return named[:NAMED_EDGES]


def _edge_band_figure(series: TimeSeries, idx: np.ndarray) -> Figure:
    """A swarm's edge errors: per axis the band of every edge's e~ (min to max over edges)
    inside the bounds, then the named edges (:func:`named_edges`) as the small figure draws
    each edge; one chunked pass over the drawn points (a lazy series never holds e~)."""
    scn = series.scenario
    m, d = len(scn.all_edges), scn.dim
    named = named_edges(series)
    cols = [k for k, _ in named]
    parts: dict[str, list] = {k: [] for k in ("emin", "emax", "lo_in", "hi_in", "lo_out",
                                              "hi_out", "e", "lo", "hi")}
    for _, b in series.blocks(idx, ("errors", "lower", "upper")):
        e, lo, hi = b["errors"], b["lower"], b["upper"]
        with np.errstate(invalid="ignore"):
            parts["emin"].append(np.nanmin(e, axis=1))
            parts["emax"].append(np.nanmax(e, axis=1))
        parts["lo_in"].append(lo.max(axis=1))
        parts["hi_in"].append(hi.min(axis=1))
        parts["lo_out"].append(lo.min(axis=1))
        parts["hi_out"].append(hi.max(axis=1))
        parts["e"].append(e[:, cols])
        parts["lo"].append(lo[:, cols])
        parts["hi"].append(hi[:, cols])
    v = {k: np.concatenate(p) for k, p in parts.items()}
    t = series.t[idx]
    shared = bool(np.array_equal(v["lo_in"], v["lo_out"]) and
                  np.array_equal(v["hi_in"], v["hi_out"]))
    fig, axes = plt.subplots(1 + len(named), d, figsize=(4.4 * d, 1.9 * (1 + len(named))
                                                         + 1.0), squeeze=False, sharex=True)

    def span(lo0: float, hi0: float, values: np.ndarray) -> tuple[float, float]:
        finite = np.abs(values[np.isfinite(values)])
        big = float(finite.max()) if finite.size else 1.0
        bottom = lo0 if np.isfinite(lo0) else -BOUND_LIMIT_FACTOR * max(big, 1e-3)
        top = hi0 if np.isfinite(hi0) else BOUND_LIMIT_FACTOR * max(big, 1e-3)
        if finite.size:
            bottom = min(bottom, float(np.nanmin(values)))
            top = max(top, float(np.nanmax(values)))
        pad = 0.06 * (top - bottom)
        return bottom - pad, top + pad

    bottom, top = span(float(v["lo_out"][0]), float(v["hi_out"][0]),
                       np.concatenate([v["emin"].ravel(), v["emax"].ravel()]))
    for a in range(d):
        ax = axes[0, a]
        lo_in, hi_in = (np.clip(v[k], bottom, top) for k in ("lo_in", "hi_in"))
        ax.fill_between(t, lo_in, hi_in, color="tab:blue", alpha=0.15, lw=0)
        ax.plot(t, lo_in, "b--", lw=0.8, label="lower bound" + ("" if shared else
                                                                " (tightest)"))
        ax.plot(t, hi_in, "r--", lw=0.8, label="upper bound" + ("" if shared else
                                                                " (tightest)"))
        if not shared:
            ax.plot(t, np.clip(v["lo_out"], bottom, top), "b:", lw=0.8, label="loosest")
            ax.plot(t, np.clip(v["hi_out"], bottom, top), "r:", lw=0.8)
        ax.fill_between(t, v["emin"][:, a], v["emax"][:, a], color="0.25", alpha=0.45, lw=0,
                        label=f"e~ of all {m} edges (min to max)")
        ax.set_ylim(bottom, top)
        ax.set_ylabel(f"all edges, {_axis_name(a, d)}", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0, -1].legend(fontsize=6, loc="upper right")
    left = series.summary.get("first_violation")
    for row, (k, why) in enumerate(named, start=1):
        e, lo, hi = v["e"][:, row - 1], v["lo"][:, row - 1], v["hi"][:, row - 1]
        b_k, t_k = span(float(lo[0]), float(hi[0]), e)
        lo_c, hi_c = np.clip(lo, b_k, t_k), np.clip(hi, b_k, t_k)
        for a in range(d):
            ax = axes[row, a]
            ax.fill_between(t, lo_c, hi_c, color="tab:blue", alpha=0.15, lw=0)
            ax.plot(t, lo_c, "b--", lw=0.8)
            ax.plot(t, hi_c, "r--", lw=0.8)
            ax.plot(t, e[:, a], "k", lw=1.1)
            ax.set_ylim(b_k, t_k)
            ax.set_ylabel(f"e~{k + 1},{_axis_name(a, d)}\n({why})", fontsize=7)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        if left and left["edge"] - 1 == k:
            ax = axes[row, left["axis"] - 1]
            j = min(int(np.searchsorted(t, left["t"])), len(t) - 1)
            ax.plot([t[j]], [e[j, left["axis"] - 1]], "rx", ms=9, mew=2, label="bound left")
            ax.legend(fontsize=6, loc="upper right")
    for a in range(d):
        axes[-1, a].set_xlabel("t [s]")
    stop = (f"; edge {left['edge']} axis {left['axis']} left its bound at t = {left['t']:.4g} s"
            if left else "")
    fig.suptitle(f"{scn.name}: edge errors and prescribed bounds{stop}\nthe band of all {m} "
                 f"edges and {len(named)} named ones, at {len(t)} of {len(series.t)} saved "
                 "points", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig


def component_label(label: str, c: int, cols: int, per_axis: bool = True) -> str:
    """A panel's y label: ``u_x`` for an axis of u (``u_3`` beyond 3-D), ``theta_hat[2]``
    for an entry of theta_hat (whose entries need not be axes)."""
    if not per_axis:
        return f"{label}[{c + 1}]"
    return f"{label}_{_axis_name(c, cols)}" if cols <= 3 else f"{label}_{c + 1}"


def _per_agent(series: TimeSeries, values: np.ndarray, label: str, title: str,
               stairs: bool = False, reference: np.ndarray | None = None,
               per_axis: bool = True, rows: np.ndarray | None = None,
               band: tuple[np.ndarray, np.ndarray] | None = None) -> Figure:
    """One panel per component, one line per agent; ``reference`` (N, components): dashed
    true values; the legend sits outside the panels so that it hides no curve. A swarm:
    ``values`` holds only ``rows`` (time indices) and the first agents, ``band`` (min, max
    over every agent at those rows) is shaded behind them."""
    scn = series.scenario
    t = series.t if rows is None else series.t[rows]
    idx = _decimate(len(t), 20_000 if stairs else 4000) if rows is None else np.arange(len(t))
    cols = values.shape[-1]
    colours = agent_colours(scn.agents)
    fig, axes = plt.subplots(cols, 1, figsize=(8.2, 2.2 * cols + 0.6), squeeze=False,
                             sharex=True)
    for c in range(cols):
        ax = axes[c, 0]
        if band is not None:
            ax.fill_between(t[idx], band[0][idx, c], band[1][idx, c], color="0.6", alpha=0.4,
                            lw=0, step="post" if stairs else None,
                            label=f"all {scn.agents} agents (min to max)")
        for i in range(min(scn.agents, MAX_AGENT_LINES)):
            ax.plot(t[idx], values[idx, i, c], lw=1, color=colours[i],
                    drawstyle="steps-post" if stairs else "default",
                    label=f"agent {i + 1}" if scn.agents <= MAX_LEGEND else None)
            if reference is not None:
                ax.axhline(reference[i, c], color=colours[i], ls="--", lw=0.9,
                           label=("true theta" if i == 0 else None))
        ax.set_ylabel(component_label(label, c, cols, per_axis))
        magnitude = np.abs(values[:, :, c] if band is None else
                           np.stack([band[0][:, c], band[1][:, c]], 1))
        peak = float(np.nanmax(magnitude)) if magnitude.size else 0.0
        later = magnitude[t > 0.1 * t[-1]]
        typical = float(np.nanmax(later)) if later.size else 0.0
        if typical > 0 and peak > 20 * typical:  # an initial spike would flatten the rest
            thresh = 10.0 ** np.ceil(np.log10(typical))
            ax.set_yscale("symlog", linthresh=thresh, linscale=1.0)
            decades = 10.0 ** np.arange(np.log10(thresh), np.ceil(np.log10(peak)) + 1)
            ax.set_yticks(np.concatenate([-decades[::-1], [0.0], decades]))
            ax.minorticks_off()
            ax.set_ylabel(ax.get_ylabel() + " (symlog)")
        ax.grid(alpha=0.3)
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1, 0].set_xlabel("t [s]")
    if band is not None:
        title += (f"\nlines: agents 1-{MAX_AGENT_LINES}; band: all {scn.agents} agents, at "
                  f"{len(t)} of {len(series.t)} saved points")
    fig.suptitle(f"{scn.name}: {title}", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97 if band is None else 0.94))
    return fig


def _swarm_values(series: TimeSeries, name: str, stairs: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """(rows, values of the first MAX_AGENT_LINES agents there, (min, max) over every
    agent) of u or theta_hat, in one chunked pass over the drawn rows."""
    rows = _decimate(len(series.t), 20_000 if stairs else SWARM_BAND_POINTS)
    first, low, high = [], [], []
    if name == "u":
        parts = (b["u"] for _, b in series.blocks(rows, ("u",)))
    else:
        step = series.chunk_rows()
        parts = (series.theta_hat[rows[i:i + step]] for i in range(0, len(rows), step))
    for part in parts:
        first.append(part[:, :MAX_AGENT_LINES])
        with np.errstate(invalid="ignore"):
            low.append(np.nanmin(part, axis=1))
            high.append(np.nanmax(part, axis=1))
    return rows, np.concatenate(first), (np.concatenate(low), np.concatenate(high))


def controls_figure(series: TimeSeries) -> Figure:
    """u of every agent (stairs in a sampled run: the value held between samples)."""
    what = "control inputs" + (" (held between samples)" if series.sampled else "")
    if series.scenario.agents > MAX_AGENT_LINES or series.lazy:
        rows, values, band = _swarm_values(series, "u", series.sampled)
        return _per_agent(series, values, "u", what, stairs=series.sampled, rows=rows,
                          band=band)
    return _per_agent(series, series.u, "u", what, stairs=series.sampled)


def theta_hat_figure(series: TimeSeries) -> Figure:
    """theta_hat of every agent, the true theta dashed in the same colour."""
    true = np.asarray(series.scenario.theta, dtype=float)
    if series.scenario.agents > MAX_AGENT_LINES:
        rows, values, band = _swarm_values(series, "theta_hat")
        return _per_agent(series, values, "theta_hat",
                          "parameter estimates (dashed: true theta)", reference=true,
                          per_axis=False, rows=rows, band=band)
    return _per_agent(series, series.theta_hat, "theta_hat",
                      "parameter estimates (dashed: true theta)", reference=true,
                      per_axis=False)


def agent_margins(series: TimeSeries) -> np.ndarray:
    """(T, N): each agent's smallest normalized margin over the edges it uses (NaN for an
    agent that uses none): 0 on a bound, 0.5 in the middle of the funnel."""
    return _agent_min(series.normalized, _agent_edges(series.scenario), series.scenario.agents)


def _agent_edges(scn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(agents that use an edge, 0-based; their edges in agent order; where each agent's
    run starts) for np.minimum.reduceat."""
    leader = {}
    for p, j in enumerate(scn.leader_followers):
        leader.setdefault(j, []).append(scn.graph.m + p)
    agents, cols, starts = [], [], []
    for i in range(1, scn.agents + 1):
        used = list(scn.graph.used_edges(i)) + leader.get(i, [])
        if used:
            agents.append(i - 1)
            starts.append(len(cols))
            cols += used
    return np.array(agents, dtype=int), np.array(cols, dtype=int), np.array(starts, dtype=int)


def _agent_min(normalized: np.ndarray, index: tuple, agents: int) -> np.ndarray:
    """(rows, N): each agent's min over its edges and axes of normalized (rows, m, d), NaN
    for an agent without edges (min is exact: the same numbers as one min per agent)."""
    who, cols, starts = index
    out = np.full((len(normalized), agents), np.nan)
    if len(who):
        per_edge = np.min(normalized, axis=2) if normalized.shape[2] else np.full(
            normalized.shape[:2], np.inf)
        out[:, who] = np.minimum.reduceat(per_edge[:, cols], starts, axis=1)
    return out


def margin_figure(series: TimeSeries) -> Figure:
    """Each agent's normalized margin over time: how close the transient came to a bound."""
    scn = series.scenario
    if scn.agents > MAX_AGENT_LINES or series.lazy:
        return _margin_band_figure(series)
    margins = agent_margins(series)
    idx = _decimate(len(series.t))
    colours = agent_colours(scn.agents)
    fig, ax = plt.subplots(figsize=(8.2, 3.6))
    for i in range(min(scn.agents, MAX_AGENT_LINES)):
        if np.all(np.isnan(margins[:, i])):
            continue
        # symmetric agents have equal margins: a line style and width per agent keep every
        # curve visible where they coincide (wide solid under narrow dashed)
        ax.plot(series.t[idx], margins[idx, i], color=colours[i],
                lw=MARGIN_WIDTHS[i % len(MARGIN_WIDTHS)],
                ls=MARGIN_STYLES[i % len(MARGIN_STYLES)],
                label=f"agent {i + 1}" if scn.agents <= MAX_LEGEND else None)
    ax.axhline(0.0, color="k", lw=1.2, label="bound")
    ax.axhline(0.5, color="0.5", lw=0.8, ls=":", label="middle of the funnel")
    ax.set_ylim(min(-0.02, float(np.nanmin(margins)) - 0.02) if np.isfinite(
        np.nanmin(margins)) else -0.02, 0.55)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("normalized margin")
    ax.set_title(f"{scn.name}: smallest normalized margin of each agent's edges\n"
                 "min(zeta + delta_lower, delta_upper - zeta) / (delta_lower + delta_upper)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return fig


def _margin_band_figure(series: TimeSeries) -> Figure:
    """A swarm's margins: the band of every agent's (min to max), the first agents and the
    agent that came closest, from chunked passes over the drawn rows."""
    scn = series.scenario
    rows = _decimate(len(series.t), SWARM_BAND_POINTS)
    index = _agent_edges(scn)
    low, high, first = [], [], []
    lowest = np.full(scn.agents, np.inf)
    for _, b in series.blocks(rows, ("normalized",)):
        g = _agent_min(b["normalized"], index, scn.agents)
        with np.errstate(invalid="ignore"):
            low.append(np.nanmin(g, axis=1))
            high.append(np.nanmax(g, axis=1))
            lowest = np.fmin(lowest, np.nanmin(np.where(np.isnan(g), np.inf, g), axis=0))
        first.append(g[:, :MAX_AGENT_LINES])
    low, high, first = np.concatenate(low), np.concatenate(high), np.concatenate(first)
    worst = int(np.argmin(lowest))
    worst_line = np.concatenate([_agent_min(b["normalized"], index, scn.agents)[:, worst]
                                 for _, b in series.blocks(rows, ("normalized",))])
    t = series.t[rows]
    colours = agent_colours(scn.agents)
    fig, ax = plt.subplots(figsize=(8.2, 3.8))
    ax.fill_between(t, low, high, color="0.6", alpha=0.4, lw=0,
                    label=f"all {scn.agents} agents (min to max)")
    for i in range(min(scn.agents, MAX_AGENT_LINES)):
        ax.plot(t, first[:, i], color=colours[i], lw=0.8)
    ax.plot(t, worst_line, color="k", lw=1.6, label=f"agent {worst + 1} (came closest)")
    ax.axhline(0.0, color="k", lw=1.2, label="bound")
    ax.axhline(0.5, color="0.5", lw=0.8, ls=":", label="middle of the funnel")
    finite = low[np.isfinite(low)]
    ax.set_ylim(min(-0.02, float(finite.min()) - 0.02) if finite.size else -0.02, 0.55)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("normalized margin")
    ax.set_title(f"{scn.name}: smallest normalized margin of each agent's edges\n"
                 f"band: all {scn.agents} agents; lines: agents 1-{MAX_AGENT_LINES}; at "
                 f"{len(t)} of {len(series.t)} saved points", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return fig


def animation_figure(series: TimeSeries) -> tuple[Figure, Callable[[int], list], np.ndarray]:
    """The formation GIF's figure, its frame-drawing function and frame indices: agents
    (numbered, in the trajectory plot's colours), sensing edges, time in the title; a 3-D
    scenario in its three coordinate planes, as its trajectory figure."""
    scn = series.scenario
    pos = series.positions
    frames = np.unique(np.searchsorted(series.t, np.linspace(0, series.t[-1], GIF_FRAMES)))
    frames = np.clip(frames, 0, len(series.t) - 1)
    planes = [(0, 1), (0, 2), (1, 2)] if scn.dim == 3 else [(0, 1)]
    fig, axes = plt.subplots(1, len(planes), figsize=(4.8 * len(planes), 4.8), squeeze=False)
    colours = agent_colours(scn.agents)
    panels = []
    for ax, (h, v) in zip(axes[0], planes, strict=True):
        xy = (np.stack([pos[..., h], pos[..., v]], -1) if scn.dim >= 2 else
              np.stack([pos[..., 0], np.zeros_like(pos[..., 0])], -1))
        finite = xy.reshape(-1, 2)[np.all(np.isfinite(xy.reshape(-1, 2)), axis=1)]
        lo, hi = (finite.min(0), finite.max(0)) if finite.size else (np.zeros(2), np.ones(2))
        pad = 0.12 * max(float((hi - lo).max()), 1e-3)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_xlabel(AXES[h])
        ax.set_ylabel(AXES[v] if scn.dim >= 2 else "")
        ax.grid(alpha=0.3)
        edge_lines = [ax.plot([], [], "k-", lw=0.8)[0] for _ in scn.all_edges]
        dots = ax.scatter(xy[0, :, 0], xy[0, :, 1], c=colours, s=36, zorder=3)
        labels = [ax.annotate(str(i + 1), xy[0, i], xytext=(4, 4), textcoords="offset points",
                              fontsize=8, color=colours[i]) for i in range(scn.agents)
                  ] if scn.agents <= 30 else []
        star = (ax.plot([], [], "k*", ms=10, zorder=4)[0] if scn.leader_trajectory else None)
        panels.append((xy, edge_lines, dots, labels, (h, v), star))
    title = fig.suptitle("", fontsize=10)
    lead = leader_path(series)

    def draw(f: int) -> list:
        artists: list = [title]
        for xy, edge_lines, dots, labels, h_v, star in panels:
            p = xy[f]
            if lead is not None:  # the leader, agent 0, at index N
                p = np.vstack([p, lead[f, [h_v[0], h_v[1]]] if scn.dim >= 2 else
                               [lead[f, 0], 0.0]])
            for line, (a, b) in zip(edge_lines, scn.all_edges, strict=True):
                line.set_data([p[a - 1, 0], p[b - 1, 0]], [p[a - 1, 1], p[b - 1, 1]])
            dots.set_offsets(p[:scn.agents])
            for i, text in enumerate(labels):
                text.xy = p[i]
            artists += [*edge_lines, dots, *labels]
            if star is not None:
                star.set_data([p[-1, 0]], [p[-1, 1]])
                artists.append(star)
        title.set_text(f"{scn.name}  t = {series.t[f]:.2f} s")
        return artists

    draw(int(frames[0]))
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig, draw, frames


def animation(series: TimeSeries, path: Path) -> Path:
    """The formation GIF (see :func:`animation_figure`)."""
    fig, draw, frames = animation_figure(series)
    FuncAnimation(fig, draw, frames=frames, blit=False).save(path, writer=PillowWriter(fps=12))
    plt.close(fig)
    return path


FIGURES: dict[str, Callable[[TimeSeries], Figure]] = {
    "trajectories.png": trajectories_figure,
    "edge_errors.png": edge_errors_figure,
    "controls.png": controls_figure,
    "theta_hat.png": theta_hat_figure,
    "margins.png": margin_figure,
}


def make_figures(series: TimeSeries, folder: Path, gif: bool = False) -> list[Path]:
    """Every figure of one run (the formation GIF only with ``gif``: it takes longer than
    the rest together), written into folder; returns their paths."""
    folder = Path(folder)
    out = []
    if series.lazy and len(series.scenario.all_edges) <= MAX_EDGE_PANELS:
        series = series.materialized()  # only a swarm's figures derive in chunks
    for name, build in FIGURES.items():
        if name == "theta_hat.png" and not series.scenario.nu:
            continue
        fig = build(series)
        fig.savefig(folder / name, dpi=110)
        plt.close(fig)
        out.append(folder / name)
    if gif:
        out.append(animation(series, folder / "formation.gif"))
    return out

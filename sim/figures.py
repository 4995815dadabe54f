"""Figures like the paper's Figs. 2 and 3: trajectories and desired shape, edge errors inside
their shaded prescribed bounds, control inputs, parameter estimates, and a formation GIF."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

if TYPE_CHECKING:
    from .simulate import Result

MAX_EDGE_PANELS = 12
MAX_AGENT_LINES = 20
GIF_FRAMES = 60
AXES = "xyz"


def _axis_name(a: int, d: int) -> str:
    return AXES[a] if d <= 3 else f"axis {a + 1}"


def desired_shape(result: Result) -> np.ndarray:
    """Desired positions p (N, d) with E^T p = e^d, centred on the final centroid."""
    scn = result.scenario
    E = scn.graph.incidence
    offsets = np.asarray(scn.offsets)
    p, *_ = np.linalg.lstsq(E.T, offsets, rcond=None)
    final = result.harness.positions(result.states[-1])
    return p - p.mean(axis=0) + final.mean(axis=0)


def _decimate(n: int, limit: int = 4000) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, limit)).astype(int))


def trajectories(result: Result, path: Path) -> Path:
    scn = result.scenario
    pos = result.harness.positions(result.states)  # (T, N, d)
    idx = _decimate(len(result.times))
    fig, ax = plt.subplots(figsize=(6, 5.5))
    shape = desired_shape(result)
    if scn.dim == 1:
        for i in range(scn.agents):
            ax.plot(result.times[idx], pos[idx, i, 0], lw=1)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("x")
    else:
        for i in range(scn.agents):
            line, = ax.plot(pos[idx, i, 0], pos[idx, i, 1], lw=1,
                            label=f"agent {i + 1}" if scn.agents <= 10 else None)
            ax.plot(*pos[0, i, :2], "o", color=line.get_color(), ms=5)
            ax.plot(*pos[-1, i, :2], "s", color=line.get_color(), ms=5)
        for a, b in scn.edges:
            ax.plot(*np.array([shape[a - 1, :2], shape[b - 1, :2]]).T, "k--", lw=0.8)
        ax.plot(shape[:, 0], shape[:, 1], "k*", ms=8, label="desired shape")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_aspect("equal", adjustable="datalim")
        if scn.dim > 2:
            ax.set_title("(projection on the x-y plane)", fontsize=9)
    ax.set_title(f"{scn.name}: trajectories (o start, s end)")
    if scn.agents <= 10:
        ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def edge_errors(result: Result, path: Path) -> Path:
    """Each edge error per axis inside its shaded prescribed bounds."""
    scn = result.scenario
    t = result.times
    idx = _decimate(len(t))
    m, d = scn.graph.m, scn.dim
    shown = list(range(min(m, MAX_EDGE_PANELS)))
    fig, axes = plt.subplots(len(shown), d, figsize=(4.2 * d, 1.9 * len(shown)), squeeze=False,
                             sharex=True)
    for row, k in enumerate(shown):
        lo, hi = result.lower[idx, k], result.upper[idx, k]
        finite = np.abs(result.errors[:, k]).max()
        span = max(3 * finite, 1e-3)
        for a in range(d):
            ax = axes[row, a]
            ax.fill_between(t[idx], np.maximum(lo, -span), np.minimum(hi, span), color="tab:blue",
                            alpha=0.15, lw=0)
            ax.plot(t[idx], np.maximum(lo, -span), "b--", lw=0.8)
            ax.plot(t[idx], np.minimum(hi, span), "r--", lw=0.8)
            ax.plot(t[idx], result.errors[idx, k, a], "k", lw=1.1)
            ax.set_ylim(-span, span)
            ax.set_ylabel(f"e~{k + 1},{_axis_name(a, d)}", fontsize=8)
            ax.grid(alpha=0.3)
    for a in range(d):
        axes[-1, a].set_xlabel("t [s]")
    more = f" (first {len(shown)} of {m} edges)" if m > len(shown) else ""
    fig.suptitle(f"{scn.name}: edge errors and prescribed bounds{more}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _per_agent(result: Result, values: np.ndarray, label: str, path: Path, title: str) -> Path:
    scn = result.scenario
    t = result.times
    idx = _decimate(len(t))
    cols = values.shape[-1]
    fig, axes = plt.subplots(cols, 1, figsize=(7, 2.2 * cols), squeeze=False, sharex=True)
    for c in range(cols):
        ax = axes[c, 0]
        for i in range(min(scn.agents, MAX_AGENT_LINES)):
            ax.plot(t[idx], values[idx, i, c], lw=1,
                    label=f"agent {i + 1}" if scn.agents <= 10 else None)
        ax.set_ylabel(f"{label}{_axis_name(c, cols)}" if cols <= 3 else f"{label}{c + 1}")
        magnitude = np.abs(values[:, :, c])
        peak = float(magnitude.max()) if magnitude.size else 0.0
        later = magnitude[t > 0.1 * t[-1]]
        typical = float(later.max()) if later.size else 0.0
        if typical > 0 and peak > 20 * typical:  # an initial spike would flatten the rest
            thresh = 10.0 ** np.ceil(np.log10(typical))
            ax.set_yscale("symlog", linthresh=thresh, linscale=1.0)
            decades = 10.0 ** np.arange(np.log10(thresh), np.ceil(np.log10(peak)) + 1)
            ax.set_yticks(np.concatenate([-decades[::-1], [0.0], decades]))
            ax.minorticks_off()
            ax.set_ylabel(ax.get_ylabel() + " (symlog)")
        ax.grid(alpha=0.3)
    if scn.agents <= 10:
        axes[0, 0].legend(fontsize=7, ncol=min(scn.agents, 5))
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{scn.name}: {title}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def animation(result: Result, path: Path) -> Path:
    """The formation over time: agents, sensing edges and the desired shape."""
    scn = result.scenario
    pos = result.harness.positions(result.states)
    frames = np.unique(np.searchsorted(result.times,
                                       np.linspace(0, result.times[-1], GIF_FRAMES)))
    frames = np.clip(frames, 0, len(result.times) - 1)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    xy = pos[..., :2] if scn.dim >= 2 else np.stack([pos[..., 0], np.zeros_like(pos[..., 0])], -1)
    lo, hi = xy.reshape(-1, 2).min(0), xy.reshape(-1, 2).max(0)
    pad = 0.1 * max(float((hi - lo).max()), 1e-3)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    edge_lines = [ax.plot([], [], "k-", lw=0.8)[0] for _ in scn.edges]
    dots = ax.scatter(xy[0, :, 0], xy[0, :, 1], c=np.arange(scn.agents), cmap="tab10", s=30,
                      zorder=3)
    title = ax.set_title("")

    def draw(f: int):
        p = xy[f]
        for line, (a, b) in zip(edge_lines, scn.edges, strict=True):
            line.set_data([p[a - 1, 0], p[b - 1, 0]], [p[a - 1, 1], p[b - 1, 1]])
        dots.set_offsets(p)
        title.set_text(f"{scn.name}  t = {result.times[f]:.2f} s")
        return [*edge_lines, dots, title]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    anim.save(path, writer=PillowWriter(fps=12))
    plt.close(fig)
    return path


def make_figures(result: Result, folder: Path) -> list[Path]:
    """Every figure of one run, written into folder; returns their paths."""
    folder = Path(folder)
    out = [trajectories(result, folder / "trajectories.png"),
           edge_errors(result, folder / "edge_errors.png"),
           _per_agent(result, result.u, "u", folder / "controls.png", "control inputs")]
    if result.scenario.nu:
        out.append(_per_agent(result, result.harness.theta_hat(result.states), "theta_hat",
                              folder / "theta_hat.png", "parameter estimates"))
    out.append(animation(result, folder / "formation.gif"))
    return out

"""A campaign's figures (SPEC section 8), from its rows and summary: the minimum normalized
margin per grid point (histogram), the pass rate against the sample rate with its 95%
intervals (when the grid has rates), and each run's initial normalized distance to the bound
against its minimum normalized margin. Each ``*_figure`` returns the Figure; :func:`pngs`
renders them all."""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
from matplotlib.figure import Figure  # Figures of their own, no pyplot (0.5 s of import)
from matplotlib.ticker import MaxNLocator, ScalarFormatter


class SignedZeroFormatter(ScalarFormatter):
    """Matplotlib's tick labels without a negative zero: a tick a rounding below 0 read
    "-0.00" under a histogram's zero line (issue 20)."""

    def __call__(self, x, pos=None) -> str:
        text = super().__call__(x, pos)
        digits = text.lstrip("\u2212-")
        return digits if digits != text and not digits.strip("0.$") else text

MAX_PANELS = 12  # grid points drawn as panels (the rest are in summary.md)
COLOURS = {"passed": "tab:green", "failed": "tab:red", "undecided": "tab:orange"}


def _panels(count: int) -> tuple[Figure, list]:
    shown = min(count, MAX_PANELS)
    cols = min(shown, 4)
    rows = math.ceil(shown / cols)
    fig = Figure(figsize=(max(3.6 * cols + 0.6, 6.0), 2.9 * rows + 0.6),
                 constrained_layout=True)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.flat[shown:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:shown])


def _simulated(rows: list[dict[str, Any]], g: int) -> list[dict[str, Any]]:
    return [r for r in rows if r["grid"] == g and r["outcome"] != "infeasible"]


def _bins(values: list[float], count: int = 40) -> np.ndarray:
    """Bin edges over the values' own range (a narrow band still shows its shape)."""
    lo, hi = (min(values), max(values)) if values else (0.0, 0.5)
    pad = max(hi - lo, 1e-3 * max(abs(hi), 1e-12)) * 0.05
    return np.linspace(lo - pad, hi + pad, count + 1)


def margin_histogram_figure(summary: dict[str, Any], rows: list[dict[str, Any]]) -> Figure:
    """Per grid point: how close the runs came to a bound (0 on a bound, 0.5 in the
    middle), stacked by outcome; each panel over its own range (a run that left a bound is
    drawn at its most negative finite value)."""
    fig, axes = _panels(len(summary["points"]))
    for ax, p in zip(axes, summary["points"], strict=False):
        mine = _simulated(rows, p["grid"])
        finite = [r["min_normalized_margin"] for r in mine
                  if r.get("min_normalized_margin") is not None
                  and math.isfinite(r["min_normalized_margin"])]
        floor = min(finite, default=0.0)
        data, labels, colours = [], [], []
        for outcome, colour in COLOURS.items():
            v = [r["min_normalized_margin"] if r.get("min_normalized_margin") is not None
                 and math.isfinite(r["min_normalized_margin"]) else floor
                 for r in mine if r["outcome"] == outcome]
            if v:
                data.append(v)
                labels.append(f"{outcome} ({len(v)})")
                colours.append(colour)
        if data:
            ax.hist(data, bins=_bins([v for d in data for v in d]), stacked=True,
                    color=colours, label=labels)
            ax.legend(fontsize=7)
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.xaxis.set_major_formatter(SignedZeroFormatter())
        lo, hi = ax.get_xlim()
        if lo <= 0.0 <= hi:
            ax.axvline(0.0, color="k", lw=0.8)
        ax.set_title(f"{p['grid']}: {p['label']}", fontsize=8)
        ax.set_xlabel("min normalized margin")
        ax.set_ylabel("runs")
    fig.suptitle(f"{summary['campaign']}: minimum normalized margin per run", fontsize=10)
    return fig


def pass_rate_figure(summary: dict[str, Any]) -> Figure | None:
    """Pass rate (95% Wilson interval) against the sample rate, one line per setting of
    the other grid keys; None for a continuous-time campaign."""
    points = [p for p in summary["points"] if p["deployment"] is not None]
    if not points:
        return None
    fig = Figure(figsize=(6.4, 4.0), constrained_layout=True)
    ax = fig.subplots()
    series: dict[str, list[dict[str, Any]]] = {}
    for p in points:
        d = p["deployment"]
        rest = f"{d['real']}, noise {d['noise']}, delay {d['delay']}" + (
            f", u_max {d['u_max']:g}" if d["u_max"] is not None else "")
        series.setdefault(rest, []).append(p)
    for label, ps in series.items():
        ps = sorted(ps, key=lambda p: p["deployment"]["rate"])
        x = np.array([p["deployment"]["rate"] for p in ps])
        y = np.array([p["pass_rate"] for p in ps], dtype=float)
        lo = np.array([p["pass_rate_95"][0] for p in ps])
        hi = np.array([p["pass_rate_95"][1] for p in ps])
        ax.errorbar(x, y, yerr=[np.maximum(y - lo, 0), np.maximum(hi - y, 0)], marker="o",
                    capsize=3, label=label)
    ax.set_xscale("log")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("sample rate [Hz]")
    ax.set_ylabel("pass rate (95% Wilson interval)")
    ax.set_title(f"{summary['campaign']}: pass rate against sample rate", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def start_margin_figure(summary: dict[str, Any], rows: list[dict[str, Any]]) -> Figure:
    """Per grid point: the start's normalized distance to its bound against the run's
    minimum normalized margin (below the diagonal: the run came closer than it started)."""
    fig, axes = _panels(len(summary["points"]))
    for ax, p in zip(axes, summary["points"], strict=False):
        mine = _simulated(rows, p["grid"])
        span = [0.0]
        for outcome, colour in COLOURS.items():
            pts = [(r["initial_normalized_margin"], r["min_normalized_margin"]) for r in mine
                   if r["outcome"] == outcome and r.get("min_normalized_margin") is not None
                   and math.isfinite(r["min_normalized_margin"])]
            if pts:
                x, y = np.array(pts).T
                ax.scatter(x, y, s=6, color=colour, label=f"{outcome} ({len(pts)})")
                span += [float(x.max()), float(y.max())]
        top = max(span) * 1.05 or 0.5
        ax.plot([0, top], [0, top], color="0.6", lw=0.8, ls="--")  # as close as it started
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_title(f"{p['grid']}: {p['label']}", fontsize=8)
        ax.set_xlabel("initial normalized margin")
        ax.set_ylabel("min normalized margin")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(f"{summary['campaign']}: start against closest approach", fontsize=10)
    return fig


def pngs(summary: dict[str, Any], rows: list[dict[str, Any]]) -> dict[str, bytes]:
    """Every figure as PNG bytes by file name (no time stamp in the file: the same rows
    give the same bytes)."""
    figures = {"margin_histogram.png": margin_histogram_figure(summary, rows),
               "pass_rate_vs_rate.png": pass_rate_figure(summary),
               "start_vs_min_margin.png": start_margin_figure(summary, rows)}
    out = {}
    for name, fig in figures.items():
        if fig is None:
            continue
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
        out[name] = buf.getvalue()
    return out

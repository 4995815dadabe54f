"""results/<name>/ of a tuning: tuned.toml (the user's file with the chosen values written in,
everything else kept), tune.json (every trial), tune.md (before and after) and two figures
(the trial history; the edge errors and u before and after at the target deployment).

Each file is replaced atomically (:func:`codegen.atomic.write_file`) and all of them are
written in one block that a signal waits for, so an interrupt leaves the previous set or the
new one; ``tuned.toml`` is removed when nothing passed, so that it is always the design
tune.json names (or absent).
"""

from __future__ import annotations

import io
import json
import os
import re
import tomllib
from pathlib import Path

import numpy as np

from codegen import export
from codegen.atomic import RESULTS, check_output, write_file
from codegen.scenario import _toml_entry, parse
from codegen.signals import deferred

from ..timeseries import json_safe
from . import STAGES, Tuning

FILES = ("tune.json", "tune.md", "tuned.toml", "tune_history.png", "tune_before_after.png")
HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\s\"']+?)\s*\]\]?\s*(#.*)?$")
STRING = re.compile(r'"(?:\\.|[^"\\])*"|\'[^\']*\'')  # a TOML basic or literal string
U_DECADES = 1e-6  # |u| panels show six decades below the peak
STAGE_COLOURS = {"gain_condition": "tab:purple", "spectral_radius": "tab:red",
                 "noise": "tab:orange", "run": "tab:brown", "campaign": "tab:gray"}


# ---------------------------------------------------------------------- tuned.toml
def _tables(lines: list[str]) -> list[tuple[str, int]]:
    """(table name, header line) of every table header, [[arrays]] included, in order."""
    out = []
    depth = 0
    for k, line in enumerate(lines):
        if depth == 0:
            m = HEADER.match(line)
            if m and not line.lstrip().startswith("#"):
                out.append((m.group(1).replace(" ", ""), k))
                continue
        depth += _bracket_change(line)
    return out


def _comment_at(line: str) -> int:
    """Where a line's comment starts (outside strings), or its length."""
    quote = ""
    k = 0
    while k < len(line):
        ch = line[k]
        if quote:
            if ch == "\\" and quote == '"':
                k += 1
            elif ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return k
        k += 1
    return len(line)


def _bracket_change(line: str) -> int:
    """Net [ minus ] of a line outside strings and comments."""
    code = STRING.sub("", line[:_comment_at(line)])
    return code.count("[") - code.count("]")


def _entry(lines: list[str], start: int, stop: int, key: str) -> tuple[int, int] | None:
    """Lines [first, last) of ``key = value`` inside lines[start:stop] (a value may span
    several lines: a matrix one row per line)."""
    pattern = re.compile(rf"^\s*{re.escape(key)}\s*=")
    for k in range(start, stop):
        if pattern.match(lines[k]):
            depth = _bracket_change(lines[k].split("=", 1)[1])
            end = k + 1
            while depth > 0 and end < stop:
                depth += _bracket_change(lines[end])
                end += 1
            return k, end
    return None


def _set(lines: list[str], table: str, key: str, value, occurrence: int | None = None,
         only_if_present: bool = False) -> None:
    """Write ``key = value`` into every table called ``table`` (or its occurrence-th),
    replacing the key's line(s) or adding it under the header."""
    heads = _tables(lines)
    positions = [k for k, (name, _) in enumerate(heads) if name == table]
    for n, k in reversed(list(enumerate(positions))):  # from the end: earlier lines stay
        if occurrence is not None and n != occurrence:
            continue
        line = heads[k][1]
        stop = heads[k + 1][1] if k + 1 < len(heads) else len(lines)
        span = _entry(lines, line + 1, stop, key)
        text = _toml_entry(key, value).split("\n")
        if span is not None:
            first = lines[span[0]]
            tail = first[_comment_at(first):] if span[1] - span[0] == 1 else ""
            if tail:  # the user's comment on a one-line entry stays
                text[-1] += "  " + tail
            lines[span[0]:span[1]] = text
        elif not only_if_present:
            lines[line + 1:line + 1] = text


def _drop_table(lines: list[str], table: str) -> None:
    """Remove every table called ``table`` (its header to the next header)."""
    heads = _tables(lines)
    for k, (name, line) in reversed(list(enumerate(heads))):
        if name == table:
            stop = heads[k + 1][1] if k + 1 < len(heads) else len(lines)
            del lines[line:stop]


def comment(tuning: Tuning) -> list[str]:
    """The lines that say what the file was tuned for."""
    dep = tuning.scenario.deployment
    best = tuning.best
    values = ", ".join(f"{k} = {v:.6g}" for k, v in best.values.items())
    return [f"# tuned by python -m sim.tune from {tuning.scenario.path} for its deployment: "
            f"{dep.rate:g} Hz, {dep.real}, noise {list(dep.noise)}, delay {dep.delay}, "
            + ("no saturation" if dep.u_max is None else f"u_max {dep.u_max:g}")
            + " (the [deployment] table below)",
            f"# chosen (trial {best.index} of {len(tuning.trials)}, seed {tuning.seed}): "
            f"{values}; objective {best.objective:.6g}",
            "# every check of python -m sim passed at that deployment; see tune.md beside it"]


def tuned_text(tuning: Tuning, source: str | None) -> str:
    """tuned.toml: the user's file (``source``, its text) with the chosen values written in
    and its [deployment] the target's, everything else as it was; or, without a source file
    or when the rewrite does not read back to the tuned controller, the tuned scenario
    written whole (Scenario.to_toml). Either way it is checked to load to the tuned
    controller."""
    tuned = tuning.tuned
    assert tuned is not None
    want = export.controller_key(tuned, export.ExportOptions(real=tuned.real))
    head = comment(tuning)
    text = None
    if source is not None:
        lines = [line for line in source.splitlines()
                 if not line.startswith("# tuned by python -m sim.tune")
                 and not line.startswith("# chosen (trial ")
                 and not line.startswith("# every check of python -m sim passed")]
        _set(lines, "control", "gains", list(tuned.gains))
        if tuned.nu:
            _set(lines, "control", "adaptation", tuned.adaptation[0])
        for key in ("decay", "beta_inf"):
            if key in tuning.space.names:
                value = getattr(tuned.performance[0], key)
                _set(lines, "performance", key, value)
                _set(lines, "performance.edges", key, value, only_if_present=True)
        _drop_table(lines, "deployment")
        while lines and not lines[-1].strip():
            lines.pop()
        lines += ["", "[deployment]"] + [_toml_entry(k, v)
                                         for k, v in tuned.deployment.table().items()]
        text = "\n".join(head + lines) + "\n"
        if _key(text, tuned.path) != want:
            text = None
    if text is None:
        text = "\n".join(head) + "\n" + tuned.to_toml()
    if _key(text, tuned.path) != want:  # never written: a file that is not the design
        raise RuntimeError("the tuned scenario does not read back to the tuned controller")
    return text


def _key(text: str, path: str) -> str | None:
    try:
        scn = parse(tomllib.loads(text), path)
    except (tomllib.TOMLDecodeError, ValueError):
        return None
    return export.controller_key(scn, export.ExportOptions(real=scn.real))


# ---------------------------------------------------------------------- tune.md
def _fmt(value, spec: str = ".4g", none: str = "-") -> str:
    if value is None:
        return none
    if isinstance(value, float) and not np.isfinite(value):
        return "inf" if value > 0 else "-inf"
    return format(value, spec)


def markdown(tuning: Tuning, figures: list[str]) -> str:
    """tune.md: the verdict, before and after, the chosen values, the search and its cost."""
    scn = tuning.scenario
    dep = scn.deployment
    best = tuning.best
    cost = tuning.cost()
    where = (f"{dep.rate:g} Hz, {dep.real}, noise {list(dep.noise)}, delay {dep.delay}, "
             + ("no saturation" if dep.u_max is None else f"u_max {dep.u_max:g}")
             + f", seed {dep.seed}")
    verdict = ("**TUNED**: a design in the ranges passes every check" if tuning.passed
               else f"**NO CANDIDATE PASSED** (of {len(tuning.trials)} tried in the ranges)"
               if not tuning.interrupted
               else "**INTERRUPTED** before any candidate passed")
    if tuning.passed and tuning.interrupted:
        verdict += " (interrupted: the best found so far, not assessed again)"
    lines = [f"# Tuning {scn.name} for {where}", "", verdict, ""]
    rows = [("passes every check at the target", "passed", lambda v: "yes" if v else "NO"),
            ("certified minimum rate [Hz] (--find-rate)", "certified_rate_hz", _fmt),
            ("min normalized margin at the target", "min_normalized_margin", _fmt),
            ("peak \\|u\\| at the target", "max_abs_u", _fmt),
            ("predicted noise margin [std]", "noise_margin_in_std", _fmt),
            ("campaign pass rate", "campaign_pass_fraction",
             lambda v: "-" if v is None else f"{v:.1%}")]
    before, after = tuning.before.to_dict(), tuning.after.to_dict() if tuning.after else None
    lines += ["| | before | after |", "| --- | --- | --- |"]
    for label, key, show in rows:
        lines.append(f"| {label} | {show(before[key])} | "
                     f"{show(after[key]) if after else '-'} |")
    start = dict(zip(tuning.space.names, tuning.space.design(scn), strict=True))
    lines += ["", "| parameter | range | before | after |", "| --- | --- | --- | --- |"]
    for name, lo, hi in zip(tuning.space.names, tuning.space.low, tuning.space.high,
                            strict=True):
        lines.append(f"| {name} | [{lo:g}, {hi:g}] | {start[name]:.6g} | "
                     f"{_fmt(best.values[name], '.6g') if best else '-'} |")
    if tuning.binding:
        b = tuning.binding
        lines += ["", f"Binding check: **{b['check']}**. {b['detail']}.", "",
                  f"Suggestion: {b['suggestion']}."]
    counts = {s: sum(t.failed == s for t in tuning.trials) for s in STAGES}
    passed = sum(t.passed for t in tuning.trials)
    lines += ["", "## The search", "",
              f"CMA-ES (package cma), seed {tuning.seed}: {len(tuning.trials)} candidates, "
              f"{cost['compiled']} of them compiled and run (budget {tuning.budget}; "
              f"{'interrupted' if tuning.interrupted else 'done'}), {tuning.workers} worker "
              f"thread(s), {cost['wall_time_s']:.1f} s. Objective "
              "(maximised): min normalized margin - 0.001 log10(peak |u|).", "",
              "| stopped by | candidates |", "| --- | --- |",
              *[f"| {s} | {n} |" for s, n in counts.items() if n],
              f"| (passed every check) | {passed} |", "",
              f"Cost of a candidate (median): the cheap checks {_fmt(cost['checks_s'], '.2f')} s"
              f"; generating and compiling its C {_fmt(cost['build_s'], '.2f')} s and the "
              f"sampled run {_fmt(cost['run_s'], '.2f')} s for the {cost['compiled']} that "
              "reached the run" + (f"; the campaign {_fmt(cost['campaign_s'], '.1f')} s"
                                   if cost["campaign_s"] is not None else "") + ".", ""]
    lines += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- figures
def history_figure(tuning: Tuning):
    """Every trial: the objective of those that passed (and the best so far), the stage
    that stopped the others; below, each parameter against the trial."""
    import matplotlib.pyplot as plt

    trials = tuning.trials
    fig, (top, mid, bottom) = plt.subplots(3, 1, figsize=(7.5, 7.5), sharex=True,
                                           height_ratios=(3, 1.2, 3))
    ok = [t for t in trials if t.passed]
    if ok:
        top.plot([t.index for t in ok], [t.objective for t in ok], "o", color="tab:green",
                 label="passed every check")
        best, xs, ys = -np.inf, [], []
        for t in trials:
            if t.passed:
                best = max(best, t.objective)
            if np.isfinite(best):
                xs.append(t.index)
                ys.append(best)
        top.step(xs, ys, where="post", color="k", lw=1, label="best so far")
        top.legend(fontsize=7)
    top.set_ylabel("objective")
    top.grid(alpha=0.3)
    for s in STAGES:
        pts = [t.index for t in trials if t.failed == s]
        if pts:
            mid.plot(pts, [STAGES.index(s)] * len(pts), "x", color=STAGE_COLOURS[s])
    mid.set_yticks(range(len(STAGES)), STAGES, fontsize=7)
    mid.set_ylim(-0.5, len(STAGES) - 0.5)
    mid.set_ylabel("stopped by", fontsize=8)
    mid.grid(alpha=0.3)
    for name in tuning.space.names:
        bottom.plot([t.index for t in trials], [t.values[name] for t in trials], ".-", lw=0.6,
                    label=name)
    if tuning.best is not None:
        bottom.axvline(tuning.best.index, color="k", ls=":", lw=0.8, label="chosen")
    bottom.set_yscale("log")
    bottom.set_ylabel("parameter")
    bottom.set_xlabel("trial")
    bottom.grid(alpha=0.3, which="both")
    bottom.legend(fontsize=7, ncol=3)
    dep = tuning.scenario.deployment
    fig.suptitle(f"{tuning.scenario.name}: tuning for {dep.rate:g} Hz ({dep.real}"
                 + (f", noise {list(dep.noise)}" if any(dep.noise) else "")
                 + ("" if dep.u_max is None else f", |u| <= {dep.u_max:g}") + ")", fontsize=10)
    fig.tight_layout()
    return fig


def before_after_figure(tuning: Tuning):
    """The edge errors inside their bounds and |u| over time, before and after, at the target
    deployment (the after column empty when there is no tuned design)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for col, (label, a) in enumerate((("before", tuning.before), ("after", tuning.after))):
        ax_e, ax_u = axes[0, col], axes[1, col]
        if a is None or a.series is None:
            ax_e.set_title(f"{label}: no tuned design", fontsize=9)
            continue
        s = a.series
        errors = s.errors.reshape(len(s.t), -1)
        ax_e.plot(s.t, errors, lw=0.8)
        finite = np.isfinite(s.lower) & np.isfinite(s.upper)
        for k in range(s.lower.shape[1]):
            ax_e.plot(s.t, np.where(finite[:, k], s.lower[:, k], np.nan), "k--", lw=0.6)
            ax_e.plot(s.t, np.where(finite[:, k], s.upper[:, k], np.nan), "k--", lw=0.6)
        span = np.nanmax(np.abs(np.where(finite, np.maximum(-s.lower, s.upper), np.nan)))
        if np.isfinite(span):
            ax_e.set_ylim(-1.2 * span, 1.2 * span)
        verdict = "passes" if a.passed else "FAILS"
        ax_e.set_title(f"{label}: {verdict}; min normalized margin "
                       f"{a.min_normalized_margin:.3g}", fontsize=9)
        ax_e.set_ylabel("edge errors e~ (dashed: bounds)", fontsize=8)
        ax_e.grid(alpha=0.3)
        u = np.abs(s.u.reshape(len(s.t), -1))
        ax_u.step(s.t, np.where(u > 0, u, np.nan), where="post", lw=0.7)
        ax_u.set_yscale("log")
        if np.isfinite(a.max_abs_u) and a.max_abs_u > 0:
            ax_u.set_ylim(bottom=a.max_abs_u * U_DECADES)
        ax_u.set_title(f"peak |u| {a.max_abs_u:.4g}", fontsize=9)
        ax_u.set_ylabel("|u| per agent and axis", fontsize=8)
        ax_u.set_xlabel("t [s]")
        ax_u.grid(alpha=0.3, which="both")
    dep = tuning.scenario.deployment
    limit = "" if dep.u_max is None else f", |u| <= {dep.u_max:g}"
    fig.suptitle(f"{tuning.scenario.name} at {dep.rate:g} Hz ({dep.real}, noise "
                 f"{list(dep.noise)}{limit}): before and after tuning", fontsize=10)
    fig.tight_layout()
    return fig


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    plt.close(fig)
    return buf.getvalue()


def write(tuning: Tuning, out: Path, figures: bool = True) -> Path:
    """out/<name>/: tune.json, tune.md, the figures and (when a design passed) tuned.toml;
    returns the folder. Everything is drawn and checked first, then written in one block
    that a signal waits for."""
    name = tuning.scenario.name
    folder = check_output(Path(out), name, RESULTS)
    source = None
    path = tuning.scenario.path
    if os.path.isfile(path):
        try:
            source = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            source = None
    files: dict[str, bytes] = {}
    if tuning.tuned is not None:
        files["tuned.toml"] = tuned_text(tuning, source).encode()
    pngs = {}
    if figures:
        pngs = {"tune_history.png": _png(history_figure(tuning)),
                "tune_before_after.png": _png(before_after_figure(tuning))}
    record = tuning.to_dict() | {"files": [*files, *pngs]}
    files["tune.json"] = (json.dumps(json_safe(record), indent=2, allow_nan=False)
                          + "\n").encode()
    files["tune.md"] = markdown(tuning, list(pngs)).encode()
    files |= pngs
    with deferred():
        folder.mkdir(parents=True, exist_ok=True)
        for f, data in files.items():
            write_file(folder / f, data)
        for stale in FILES:  # a previous tuning's file this one does not write
            if stale not in files and (folder / stale).is_file():
                (folder / stale).unlink()
    return folder


__all__ = ["before_after_figure", "history_figure", "markdown", "tuned_text", "write"]

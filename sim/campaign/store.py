"""The campaign's folder ``OUT/<name>/`` while it runs: append-only runs.csv plus a progress
record, so an interrupted campaign loses at most the batches in flight and ``--resume`` runs
only the rows that are missing.

A fresh campaign replaces the folder (only if it holds nothing but campaign outputs,
:data:`codegen.atomic.CAMPAIGN`) with one holding a copy of the campaign file, the header of
runs.csv and progress.json. Every finished batch is appended to runs.csv in one write, then
flushed to disk, and progress.json (replaced atomically) counts it. Finalizing rewrites
runs.csv sorted by (grid point, run index), so the final files do not depend on which batch
finished first.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import time
from pathlib import Path
from typing import Any

from codegen.atomic import (
    CAMPAIGN,
    WORST_FILES,
    check_output,
    hold,
    replace_directory,
    worst_file,
    write_file,
)
from codegen.errors import ScenarioError

from ..simulate import Settings
from .spec import Campaign

RUNS = "runs.csv"
PROGRESS = "progress.json"
COPY = "campaign.toml"
CHECKS_CONTINUOUS = ("integration", "bounds", "convergence", "boundedness", "steady_state")
CHECKS_SAMPLED = ("integration", "bounds", "measured_margin", "convergence", "boundedness",
                  "steady_state")
OUTCOMES = ("passed", "failed", "undecided", "infeasible")
TIMING = ("workers", "batch_size", "rows_run", "run_s", "rows_per_s")  # progress.json
_WHERE = ("t", "edge", "axis")


def columns(c: Campaign) -> list[str]:
    """runs.csv's header: the run's identity and draws, its deployment, its outcome and
    checks, then SPEC section 4's numbers (wall_time_s last: the one column that differs
    between two executions of the same campaign)."""
    scn = c.scenario
    cols = ["grid", "run", "seed", "attempts", "drawn_feasible"]
    for name, drawn, width in (("x0", c.positions, scn.dim), ("v0", c.velocities, scn.dim),
                               ("theta", c.theta, scn.nu)):
        if drawn is not None:
            cols += [f"{name}_{i}_{a}" for i in range(1, scn.agents + 1)
                     for a in range(1, width + 1)]
    if c.sampled:
        cols += ["rate", "real", *(f"noise_{q}" for q in range(1, scn.order + 1)), "delay",
                 "u_max", "noise_seed"]
    checks = list(CHECKS_SAMPLED if c.sampled else CHECKS_CONTINUOUS)
    if c.controller == "consensus":  # the baseline's own funnels: one more check
        checks.insert(checks.index("bounds") + 1, "consensus_bounds")
    cols += ["outcome", "passed", *(f"check_{n}" for n in checks), "initial_normalized_margin"]
    for key in ("min_margin", "min_normalized_margin", "first_violation"):
        cols += ([key] if key != "first_violation" else []) + [f"{key}_{w}" for w in _WHERE]
    return cols + ["max_abs_u", "final_max_abs_error", "saturated_fraction",
                   "integration_status", "steps", "rhs_evals", "edge_funnels_left",
                   "wall_time_s"]


def _kind(column: str) -> str:
    if column in ("outcome", "real", "integration_status"):
        return "str"
    if column in ("passed", "drawn_feasible") or column.startswith("check_"):
        return "bool"
    if column in ("grid", "run", "seed", "attempts", "delay", "noise_seed", "steps",
                  "rhs_evals", "edge_funnels_left") or column.endswith(("_edge", "_axis")):
        return "int"
    return "float"


def cell(value: Any) -> str:
    """One CSV cell: floats exactly (repr), booleans as true/false, None as empty."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def parse_cell(column: str, text: str) -> Any:
    """A runs.csv cell back to its value (the column's type; empty: None)."""
    if text == "":
        return None
    kind = _kind(column)
    if kind == "bool":
        return text == "true"
    if kind == "int":
        return int(text)
    if kind == "float":
        return float(text)
    return text


def csv_text(cols: list[str], rows: list[dict[str, Any]], header: bool = False) -> str:
    """Rows as CSV text in the columns' order (with the header if asked)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    if header:
        writer.writerow(cols)
    for row in rows:
        unknown = set(row) - set(cols)
        if unknown:  # a new check or number in sim.simulate needs its column here
            raise RuntimeError(f"runs.csv has no column for {sorted(unknown)}")
        writer.writerow([cell(row.get(k)) for k in cols])
    return buf.getvalue()


class Store:
    """An open campaign folder: ``append`` finished rows, ``finish`` the final files."""

    def __init__(self, folder: Path, campaign: Campaign, settings: Settings,
                 done: dict[tuple[int, int], dict]):
        self.folder = folder
        self.campaign = campaign
        self.settings = settings
        self.columns = columns(campaign)
        self.rows = done  # (grid, run) -> row
        self.started = time.time()
        self.timing: dict[str, Any] = {}  # of the last execution that ran rows
        self.lock: int | None = None  # the folder's lock (codegen.atomic.hold), while it runs

    def close(self) -> None:
        """Release the folder's lock (the process's end does too)."""
        if self.lock is not None:
            os.close(self.lock)
            self.lock = None

    @property
    def fingerprint(self) -> str:
        """The campaign's fingerprint and the verification settings: what a resumed folder
        must have been written with."""
        text = json.dumps([self.campaign.fingerprint, dataclasses.asdict(self.settings)],
                          sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def total(self) -> int:
        return self.campaign.rows

    def missing(self) -> list[tuple[int, int]]:
        """The (grid point, run) pairs not on disk yet, in order."""
        return [(g, k) for g in range(len(self.campaign.grid))
                for k in range(self.campaign.runs) if (g, k) not in self.rows]

    @classmethod
    def create(cls, out: Path, c: Campaign, settings: Settings) -> Store:
        """A fresh folder (replacing a previous campaign's outputs, nothing else)."""
        lock = None
        try:
            with replace_directory(out, c.name, CAMPAIGN) as tmp:
                (tmp / COPY).write_bytes(Path(c.path).read_bytes())
                (tmp / RUNS).write_text(csv_text(columns(c), [], header=True))
                store = cls(Path(out) / c.name, c, settings, {})
                (tmp / PROGRESS).write_text(store._progress("running"))
                lock = hold(tmp)  # taken before the folder appears: it moves with it
        except BaseException:
            if lock is not None:
                os.close(lock)
            raise
        store.lock = lock
        return store

    @classmethod
    def reopen(cls, out: Path, c: Campaign, settings: Settings) -> Store:
        """The folder of an interrupted run of the same campaign, with its finished rows."""
        folder = check_output(out, c.name, CAMPAIGN)
        if not folder.is_dir():
            raise ScenarioError(str(folder), "--resume", "no campaign to resume here (No such "
                                                         "file or directory); run without "
                                                         "--resume")
        lock = hold(folder)
        try:
            store = cls._reopen(folder, c, settings)
        except BaseException:
            os.close(lock)
            raise
        store.lock = lock
        return store

    @classmethod
    def _reopen(cls, folder: Path, c: Campaign, settings: Settings) -> Store:
        progress = folder / PROGRESS
        try:
            record = json.loads(progress.read_text(encoding="utf-8"))
            text = (folder / RUNS).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            why = getattr(exc, "strerror", None) or str(exc)
            raise ScenarioError(str(folder), "--resume", f"no campaign to resume here ({why}); "
                                                         "run without --resume") from None
        store = cls(folder, c, settings, {})
        if not isinstance(record, dict) or record.get("fingerprint") != store.fingerprint:
            raise ScenarioError(str(progress), "--resume",
                                "holds a campaign with other settings (the campaign file, its "
                                "scenario or --max-steps changed); run without --resume to "
                                "start over")
        if not text.endswith("\n"):  # a batch cut short by a hard kill: drop its part line
            text = text[: text.rfind("\n") + 1]
            write_file(folder / RUNS, text.encode())
        reader = csv.reader(io.StringIO(text))
        header = next(reader, None)
        cols = columns(c)
        if header != cols:
            raise ScenarioError(str(folder / RUNS), "--resume",
                                "its columns differ from this campaign's; run without "
                                "--resume to start over")
        done: dict[tuple[int, int], dict] = {}
        for number, line in enumerate(reader, start=2):
            try:
                row = {k: parse_cell(k, v) for k, v in zip(cols, line, strict=True)}
                key = (int(row["grid"]), int(row["run"]))
                if min(key) < 0 or row["outcome"] not in OUTCOMES:
                    raise ValueError(f"grid {key[0]}, run {key[1]}, outcome {row['outcome']!r}")
                if key in done and _differ(done[key], row):  # a run is deterministic
                    raise ValueError(f"grid point {key[0]} run {key[1]} again, with other "
                                     "results")
            except (ValueError, TypeError) as exc:
                raise ScenarioError(str(folder / RUNS), "--resume", f"line {number} is not a "
                                    f"row this campaign wrote ({exc}); run without --resume "
                                    "to start over") from None
            done.setdefault(key, row)
        store.rows = {key: r for key, r in done.items()
                      if key[1] < c.runs and key[0] < len(c.grid)}
        store.started = time.time() - float(record.get("elapsed_s", 0.0))
        store.timing = {k: record[k] for k in TIMING if k in record}
        return store

    @staticmethod
    def state(folder: Path) -> str | None:
        """The state a campaign folder's progress record gives, if any."""
        try:
            record = json.loads((folder / PROGRESS).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return None
        return record.get("state") if isinstance(record, dict) else None

    def append(self, rows: list[dict[str, Any]]) -> None:
        """One finished batch: appended to runs.csv (one write, flushed to disk), then
        counted in progress.json."""
        fresh = [r for r in rows if (r["grid"], r["run"]) not in self.rows]
        if not fresh:
            return
        with open(self.folder / RUNS, "a", encoding="utf-8") as fh:
            fh.write(csv_text(self.columns, fresh))
            fh.flush()
            os.fsync(fh.fileno())
        for r in fresh:
            self.rows[(r["grid"], r["run"])] = r
        self.mark("running")

    def mark(self, state: str, extra: dict[str, Any] | None = None) -> None:
        """Replace progress.json with this state (running, interrupted, complete)."""
        write_file(self.folder / PROGRESS, self._progress(state, extra).encode())

    def _progress(self, state: str, extra: dict[str, Any] | None = None) -> str:
        c = self.campaign
        record = {"campaign": c.name, "file": c.path, "fingerprint": self.fingerprint,
                  "state": state, "runs": c.runs, "grid_points": len(c.grid),
                  "rows_total": self.total, "rows_done": len(self.rows),
                  "elapsed_s": round(time.time() - self.started, 3)} | (extra or {})
        return json.dumps(record, indent=2) + "\n"

    def sorted_rows(self) -> list[dict[str, Any]]:
        """The rows so far, by (grid point, run)."""
        return [self.rows[key] for key in sorted(self.rows)]

    def write_final(self, files: dict[str, bytes]) -> None:
        """runs.csv sorted by (grid point, run), then the summary, figures and worst/ files
        (every name relative to the folder; worst/ is emptied of older scenario files)."""
        write_file(self.folder / RUNS, csv_text(self.columns, self.sorted_rows(),
                                                header=True).encode())
        worst = self.folder / "worst"
        worst.mkdir(exist_ok=True)
        for old in worst.glob(WORST_FILES):
            if f"worst/{old.name}" not in files and worst_file(old):
                old.unlink()
        for name, data in files.items():
            write_file(self.folder / name, data)


def _differ(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two rows of one run disagree in anything but their wall time."""
    def same(x: Any, y: Any) -> bool:
        return x == y or (x != x and y != y)  # NaN: the same NaN
    return not all(same(a[k], b[k]) for k in a if k != "wall_time_s")

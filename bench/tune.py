"""Table 7: tuning for a deployment (issue 18).

* the target case: ``python -m sim.tune scenarios/paper_cycle_asymmetric.toml --rate 500``
  (double, no noise, the default budget, 2 workers) as a subprocess: the wall time of the
  whole command (the design as it is assessed, the search, the tuned design assessed, the
  files written), the candidates tried and compiled, what one cost, and the certified rate of
  the result (``--find-rate`` on it: the larger of the transient and the steady-state rate);
* with ``--tune-presets``: the same for every paper preset at 200 Hz and 500 Hz, in double
  and as firmware runs it (float, 1 mm / 1 mm/s noise, neighbours one sample late): whether a
  design was found and its certified rate there.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .common import ROOT, load_text, progress
from .report import Table, Target
from .simulation import paper_scenarios

TARGET_CASE = ("paper_cycle_asymmetric", 500.0)
TARGET_WALL_S = 120.0  # issue 18: <= 2 minutes on 2 cores
PRESET_RATES = (200.0, 500.0)
#: the deployment of the presets' second table: float, 1 mm and 1 mm/s noise, one sample late
DEPLOYED = ("--real", "float", "--noise", "0.001,0.001", "--delay", "1")


@dataclass
class TuneRow:
    scenario: str
    rate_hz: float
    deployment: str
    exit: int
    wall_s: float
    trials: int
    compiled: int
    checks_s: float | None
    build_s: float | None
    run_s: float | None
    before_rate_hz: float | None
    after_rate_hz: float | None
    after_margin: float | None
    after_u: float | None
    best: dict | None
    load: str


def tune_one(out: Path, scenario: Path, rate: float, flags: tuple[str, ...] = ()) -> TuneRow:
    """One ``python -m sim.tune`` command (deployment ``flags`` besides the rate), timed
    whole."""
    folder = out / "tune" / ("-".join([f"{rate:g}", *(f.lstrip("-") for f in flags)]))
    load = load_text()
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "sim.tune", str(scenario), "--rate", f"{rate:g}",
                           *flags, "--out", str(folder), "--build", str(out / "cache"),
                           "--no-figures"],
                          capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - start
    record_path = folder / scenario.stem / "tune.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    cost = record.get("cost", {})
    after = record.get("after") or {}
    row = TuneRow(scenario.stem, rate, " ".join(flags) or "double", proc.returncode, wall,
                  cost.get("trials", 0),
                  cost.get("compiled", 0), cost.get("checks_s"), cost.get("build_s"),
                  cost.get("run_s"), (record.get("before") or {}).get("certified_rate_hz"),
                  after.get("certified_rate_hz"), after.get("min_normalized_margin"),
                  after.get("max_abs_u"), record.get("best"), load)
    progress(f"  {scenario.stem} at {rate:g} Hz {' '.join(flags)}: exit {proc.returncode}, "
             f"{wall:.1f} s, "
             f"certified rate after {row.after_rate_hz}"
             + (f"; {proc.stderr.strip().splitlines()[-1]}" if proc.stderr.strip() else ""))
    return row


def run_target(out: Path) -> TuneRow:
    name, rate = TARGET_CASE
    return tune_one(out, ROOT / "scenarios" / f"{name}.toml", rate)


def run_presets(out: Path) -> list[TuneRow]:
    """Every paper preset at every PRESET_RATES, in double, then deployed as DEPLOYED."""
    return [tune_one(out, p, rate, flags) for flags in ((), DEPLOYED)
            for p in paper_scenarios() for rate in PRESET_RATES]


def _f(v: float | None, spec: str = ".4g") -> str:
    return "-" if v is None else format(v, spec)


def tables(target: TuneRow, presets: list[TuneRow]) -> list[Table]:
    rows = [target, *presets]
    return [Table("Table 7: python -m sim.tune (default budget, 2 worker threads): the whole "
                  "command",
                  ["scenario", "rate [Hz]", "deployment", "exit", "wall [s]", "candidates",
                   "compiled",
                   "cheap checks [s]", "build [s]", "run [s]", "certified before [Hz]",
                   "certified after [Hz]", "chosen"],
                  [[r.scenario, f"{r.rate_hz:g}", r.deployment, str(r.exit), f"{r.wall_s:.1f}",
                    str(r.trials), str(r.compiled), _f(r.checks_s, ".3f"), _f(r.build_s, ".2f"),
                    _f(r.run_s, ".2f"), _f(r.before_rate_hz), _f(r.after_rate_hz),
                    ", ".join(f"{k} {v:.3g}" for k, v in (r.best or {}).items()) or "-"]
                   for r in rows],
                  ["build: generating and compiling one candidate's C (median); cheap checks: "
                   "the gain condition and the steady-state certificate (median); load "
                   f"average at the target case's start: {target.load}"])]


def targets(target: TuneRow) -> list[Target]:
    name, rate = TARGET_CASE
    ok_rate = target.after_rate_hz is not None and target.after_rate_hz <= rate
    return [Target(f"tuning {name} for {rate:g} Hz <= {TARGET_WALL_S:g} s on 2 cores",
                   "PASS" if target.wall_s <= TARGET_WALL_S and target.exit == 0 else "FAIL",
                   f"{target.wall_s:.1f} s (exit {target.exit}; load {target.load})"),
            Target(f"the tuned {name} is certified at <= {rate:g} Hz",
                   "PASS" if ok_rate else "FAIL", f"{_f(target.after_rate_hz)} Hz")]


def as_dict(target: TuneRow, presets: list[TuneRow]) -> dict:
    return {"target": dataclasses.asdict(target),
            "presets": [dataclasses.asdict(r) for r in presets]}

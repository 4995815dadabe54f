"""The time series of one run, as the figures draw them and as ``timeseries.npz`` keeps them.

``results/<name>/timeseries.npz`` holds the arrays below plus the scenario (as TOML text) and
the report's summary (as JSON), so ``python -m sim.plot results/<name>`` redraws every figure
without simulating again.
"""

from __future__ import annotations

import io
import json
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from codegen.errors import ScenarioError
from codegen.scenario import Scenario, parse

ARRAYS = ("t", "x", "theta_hat", "u", "errors", "lower", "upper", "agent_margin", "normalized")
# timeseries.npz keeps at most this many evenly spaced points of time (plus the extremes
# below), in single precision: a 1,000-pixel-wide figure shows fewer, and a run's numbers come
# from the full series and are in report.json. full=True keeps every point in double.
SAVED_POINTS = 2000


@dataclass(frozen=True, eq=False)
class TimeSeries:
    """One run: t (T,), x (T, N, n, d), theta_hat (T, N, nu), u (T, N, d) (sampled: held from
    t[k] to t[k+1]), errors e~ (T, m, d), lower / upper bounds (T, m), agent_margin (T, N)
    (the C's margins), normalized margins (T, m, d)."""

    scenario: Scenario
    summary: dict
    t: np.ndarray
    x: np.ndarray
    theta_hat: np.ndarray
    u: np.ndarray
    errors: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    agent_margin: np.ndarray
    normalized: np.ndarray

    @property
    def sampled(self) -> bool:
        return self.summary.get("deployment") is not None

    @property
    def positions(self) -> np.ndarray:
        return self.x[:, :, 0, :]

    def kept(self) -> np.ndarray:
        """The time indices :meth:`save` keeps by default: :data:`SAVED_POINTS` evenly spaced
        in time, the first and last, and where each edge and axis came closest to a bound (its
        min normalized margin and min distance), each agent's smallest C margin and each agent
        and axis's largest |u|, so that the saved series shows every extreme the report names."""
        n = len(self.t)
        if n <= SAVED_POINTS:
            return np.arange(n)
        even = np.searchsorted(self.t, np.linspace(self.t[0], self.t[-1], SAVED_POINTS))
        with np.errstate(invalid="ignore"):
            gap = np.minimum(self.errors - self.lower[..., None], self.upper[..., None]
                             - self.errors)
        extremes = [np.nanargmin(np.where(np.isnan(a), -np.inf, a), axis=0).ravel()
                    for a in (self.normalized, gap, self.agent_margin)
                    if a.size and not np.all(np.isnan(a))]
        if self.u.size:
            extremes.append(np.nanargmax(np.abs(np.nan_to_num(self.u, nan=np.inf)),
                                         axis=0).ravel())
        return np.unique(np.concatenate([even, [0, n - 1], *extremes]).clip(0, n - 1))

    def save(self, path: Path, full: bool = False) -> None:
        """Write the npz, uncompressed (zlib took 53 of a 66 s run at N = 50; stored, the
        file is a third larger and written 15-30x faster, docs/outputs.md): every recorded
        point in double with ``full``, else :meth:`kept`'s in single precision (time stays
        double)."""
        keep = slice(None) if full else self.kept()
        arrays = {k: getattr(self, k)[keep] for k in ARRAYS}
        if not full:
            arrays = {k: v if k == "t" else v.astype(np.float32) for k, v in arrays.items()}
        buffer = io.BytesIO()
        np.savez(
            buffer, **arrays,
            scenario=np.array(self.scenario.to_toml()),
            summary=np.array(json.dumps(json_safe(self.summary))))
        Path(path).write_bytes(buffer.getvalue())

    @classmethod
    def load(cls, path: Path) -> TimeSeries:
        """Read a saved npz; ScenarioError naming the file when it is not one."""
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in ARRAYS}
                text, summary = str(data["scenario"]), json.loads(str(data["summary"]))
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise ScenarioError(str(path), "file", f"not a timeseries.npz of edgeform "
                                                   f"({exc or type(exc).__name__})") from None
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(str(path), "scenario", f"not a scenario ({exc})") from None
        scn = parse(raw, str(path))
        why = damage(scn, summary, arrays)
        if why:
            raise ScenarioError(str(path), "file", f"damaged: {why}; run python -m sim again")
        return cls(scn, summary, **arrays)


#: the summary keys the report and the figures read
SUMMARY_KEYS = ("controller", "controller_sha256", "passed", "outcome", "checks", "forced",
                "feasible", "violations", "min_margin", "min_normalized_margin",
                "final_max_abs_error", "max_abs_u", "saturated_fraction", "wall_time_s",
                "rhs_evals", "steps", "rejected_steps", "rtol", "atol")


def damage(scn: Scenario, summary: object, arrays: dict[str, np.ndarray]) -> str | None:
    """What is wrong with a loaded npz's content (shapes that do not fit its scenario, times
    that are not finite and increasing, a summary without the report's keys), or None."""
    if not isinstance(summary, dict):
        return f"its summary is a {type(summary).__name__}, not a record"
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    if missing:
        return f"its summary lacks {', '.join(missing)}"
    if not isinstance(summary["checks"], list) or not all(
            isinstance(c, dict) and {"name", "passed", "detail"} <= set(c)
            for c in summary["checks"]):
        return "its summary's checks are not a list of checks"
    N, n, d, m, nu = scn.agents, scn.order, scn.dim, len(scn.all_edges), scn.nu
    t = arrays["t"]
    if t.ndim != 1 or len(t) < 1:
        return f"t has shape {t.shape}, not (T,) with T >= 1"
    T = len(t)
    if t.dtype.kind not in "fiu" or not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        return "t is not a finite, non-decreasing time axis"
    shapes = {"x": (T, N, n, d), "theta_hat": (T, N, nu), "u": (T, N, d), "errors": (T, m, d),
              "lower": (T, m), "upper": (T, m), "agent_margin": (T, N), "normalized": (T, m, d)}
    for key, shape in shapes.items():
        a = arrays[key]
        if a.shape != shape or a.dtype.kind not in "fiu":
            return f"{key} has shape {a.shape} ({a.dtype}), the scenario needs {shape} numbers"
    return None


def json_safe(value):
    """JSON without NaN or infinities (RFC 8259): NaN -> null, +-inf -> "inf" / "-inf"."""
    if isinstance(value, float) and not np.isfinite(value):
        return None if np.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.floating | np.integer):
        return json_safe(value.item())
    return value


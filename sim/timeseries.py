"""The time series of one run, as the figures draw them and as ``timeseries.npz`` keeps them.

``results/<name>/timeseries.npz`` holds the arrays below plus the scenario (as TOML text) and
the report's summary (as JSON), so ``python -m sim.plot results/<name>`` redraws every figure
without simulating again.
"""

from __future__ import annotations

import json
import tomllib
import zipfile
from collections.abc import Callable, Iterator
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
#: the arrays computed from the recorded states (a lazy series derives them on demand)
DERIVED = ("u", "errors", "lower", "upper", "agent_margin", "normalized")
# a chunked pass (save, the large figures, the extremes) derives at most this many bytes of
# rows at a time: the memory of a lazy series is its recorded states plus this
CHUNK_BYTES = 16 << 20
ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # every member's date: the same run gives the same bytes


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
    # a lazy series (a large run, sim.simulate.record_points): the derived arrays above are
    # None and derive(t, y, names) computes them for rows of the recorded states y (T, ny)
    derive: Callable[[np.ndarray, np.ndarray, tuple[str, ...]], dict] | None = None
    y: np.ndarray | None = None
    # the time indices save keeps (default: kept()'s rule); a lazy run's record is already
    # the saved resolution (SAVED_POINTS and the extremes, sim.simulate.record_plan)
    keep: np.ndarray | None = None

    @property
    def lazy(self) -> bool:
        return self.derive is not None

    def _row_bytes(self) -> int:
        scn = self.scenario
        m = len(scn.all_edges)
        # u, margins, errors, gap and normalized, bounds, in double (and a temporary each)
        return 16 * (scn.agents * (scn.dim + 1) + 3 * m * scn.dim + 2 * m) + 1

    def chunk_rows(self) -> int:
        """Rows a chunked pass derives at a time (CHUNK_BYTES)."""
        return max(1, CHUNK_BYTES // self._row_bytes())

    def block(self, rows: np.ndarray, names: tuple[str, ...] = DERIVED
              ) -> dict[str, np.ndarray]:
        """The derived arrays ``names`` at time indices ``rows`` (stored, or derived)."""
        if self.derive is None:
            return {k: getattr(self, k)[rows] for k in names}
        assert self.y is not None
        return self.derive(self.t[rows], self.y[rows], tuple(names))

    def blocks(self, rows: np.ndarray | None = None, names: tuple[str, ...] = DERIVED,
               chunk: int | None = None) -> Iterator[tuple[np.ndarray, dict]]:
        """(row indices, :meth:`block`) over ``rows`` (default all), ``chunk`` at a time."""
        rows = np.arange(len(self.t)) if rows is None else np.asarray(rows)
        step = max(1, chunk or self.chunk_rows())
        for start in range(0, len(rows), step):
            part = rows[start:start + step]
            yield part, self.block(part, names)

    def materialized(self) -> TimeSeries:
        """This series with every derived array in memory (itself if it is not lazy)."""
        if self.derive is None:
            return self
        every = self.block(np.arange(len(self.t)))
        return TimeSeries(self.scenario, self.summary, self.t, self.x, self.theta_hat,
                          **every, keep=self.keep)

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
        cached = self.__dict__.get("_kept", self.keep)
        if cached is not None:
            return cached
        n = len(self.t)
        if n <= SAVED_POINTS:
            keep = np.arange(n)
        else:
            even = np.searchsorted(self.t, np.linspace(self.t[0], self.t[-1], SAVED_POINTS))
            keep = np.unique(np.concatenate([even, [0, n - 1], *self._extremes()]).clip(
                0, n - 1))
        object.__setattr__(self, "_kept", keep)
        return keep

    def _extremes(self) -> list[np.ndarray]:
        """The time indices of kept()'s extremes, in one chunked pass (each the first index
        where its minimum or maximum is reached, as np.nanargmin over the whole series)."""
        best: list = [None] * 4  # (value, index) per quantity, each of shape (component,)
        nan_only = [True] * 3
        for rows, b in self.blocks():
            with np.errstate(invalid="ignore"):
                gap = np.minimum(b["errors"] - b["lower"][..., None], b["upper"][..., None]
                                 - b["errors"])
            values = [b["normalized"], gap, b["agent_margin"]]
            for q, a in enumerate(values):
                a = a.reshape(len(rows), -1)
                nan_only[q] = nan_only[q] and bool(np.all(np.isnan(a)))
                best[q] = _running(best[q], np.where(np.isnan(a), -np.inf, a), rows, min)
            u = np.abs(np.nan_to_num(b["u"], nan=np.inf)).reshape(len(rows), -1)
            best[3] = _running(best[3], u, rows, max)
        extremes = [best[q][1] for q in range(3)
                    if best[q] is not None and best[q][1].size and not nan_only[q]]
        if best[3] is not None and best[3][1].size:
            extremes.append(best[3][1])
        return extremes

    def save(self, path: Path, full: bool = False, chunk: int | None = None) -> None:
        """Write the npz, uncompressed (zlib took 53 of a 66 s run at N = 50; stored, the
        file is a third larger and written 15-30x faster, docs/outputs.md): every recorded
        point in double with ``full``, else :meth:`kept`'s in single precision (time stays
        double). Each member is streamed into the archive ``chunk`` rows at a time (default
        :meth:`chunk_rows`), so that a lazy series never holds a whole derived array; the
        file is the same for every chunk size (np.load reads it as np.savez's)."""
        keep = np.arange(len(self.t)) if full else self.kept()
        real = np.float64 if full else np.float32
        step = max(1, chunk or self.chunk_rows())
        with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            _member(zf, "t", self.t[keep])
            for name in ("x", "theta_hat"):
                full_rows = getattr(self, name)
                _stream(zf, name, (len(keep), *full_rows.shape[1:]), real,
                        (full_rows[keep[i:i + step]] for i in range(0, len(keep), step)))
            margins: list = []  # computed with u (one controls call a row), written after

            def u_parts() -> Iterator[np.ndarray]:
                for _, b in self.blocks(keep, ("u", "agent_margin"), step):
                    margins.append(b["agent_margin"].astype(real))
                    yield b["u"]

            for name in DERIVED:
                shape = (len(keep), *self._derived_shape(name))
                parts = (u_parts() if name == "u" else margins if name == "agent_margin" else
                         (b[name] for _, b in self.blocks(keep, (name,), step)))
                _stream(zf, name, shape, real, parts)
            margins.clear()
            _member(zf, "scenario", np.array(self.scenario.to_toml()))
            _member(zf, "summary", np.array(json.dumps(json_safe(self.summary))))

    def _derived_shape(self, name: str) -> tuple[int, ...]:
        scn = self.scenario
        m = len(scn.all_edges)
        return {"u": (scn.agents, scn.dim), "errors": (m, scn.dim), "lower": (m,),
                "upper": (m,), "agent_margin": (scn.agents,),
                "normalized": (m, scn.dim)}[name]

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


def _running(best: tuple | None, values: np.ndarray, rows: np.ndarray, pick) -> tuple:
    """Fold one chunk (rows, components) into the running (value, index) of the first
    minimum (pick=min) or maximum (pick=max) over rows, per component."""
    if values.shape[1] == 0:
        return (np.zeros(0), np.zeros(0, dtype=int))
    k = (np.argmin if pick is min else np.argmax)(values, axis=0)
    v = values[k, np.arange(values.shape[1])]
    if best is None:
        return v, rows[k]
    better = v < best[0] if pick is min else v > best[0]  # strictly: the first one stays
    return np.where(better, v, best[0]), np.where(better, rows[k], best[1])


def _info(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name + ".npy", date_time=ZIP_DATE)
    info.compress_type = zipfile.ZIP_STORED
    return info


def _member(zf: zipfile.ZipFile, name: str, array: np.ndarray) -> None:
    """One .npy member written whole (small arrays and the text members)."""
    with zf.open(_info(name), "w", force_zip64=True) as f:
        np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)


def _stream(zf: zipfile.ZipFile, name: str, shape: tuple[int, ...], dtype, parts) -> None:
    """One .npy member of ``shape`` and ``dtype`` written from C-ordered row blocks."""
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False,
              "shape": tuple(int(v) for v in shape)}
    with zf.open(_info(name), "w", force_zip64=True) as f:
        np.lib.format.write_array_header_2_0(f, header) if _needs_v2(header) else \
            np.lib.format.write_array_header_1_0(f, header)
        written = 0
        for part in parts:
            block = np.ascontiguousarray(part, dtype=dtype)
            f.write(block.data if block.size else b"")
            written += len(block)
        assert written == shape[0], f"{name}: {written} rows written of {shape[0]}"


def _needs_v2(header: dict) -> bool:
    """np.lib.format's rule: a header longer than 65,535 bytes needs format 2.0."""
    return len(repr(header)) > 60_000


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


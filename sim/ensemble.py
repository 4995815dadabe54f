"""``--find-rate --campaign``: the smallest sample rate at which a campaign's starts pass.

The same geometric search as :mod:`sim.rate` (10 Hz, then 1 kHz, 10 kHz, 100 kHz until one
holds, then bisection to a 5% bracket), where every step is one campaign on the Dask engine
(:mod:`sim.campaign.engine`): the campaign's drawn starts (and theta, velocities) with the
scenario's deployment at that rate. A rate holds when every simulated run passes every check
(its own steady-state certificate included), or, with ``fraction`` < 1, when the 95% Wilson
lower bound of the pass fraction is at least ``fraction``. Starts drawn outside the initial
bounds are not simulated at any rate (no rate can fix them) and are counted apart. Run k of
every step is the same start (drawn from (seed, k)), so the steps differ only in the rate.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from codegen.scenario import Deployment

from .campaign.spec import Campaign
from .campaign.summary import wilson
from .rate import bracket_search
from .simulate import Settings


@dataclass(frozen=True)
class Step:
    """One rate of the search: one campaign's outcome."""

    rate_hz: float
    holds: bool
    runs: int  # simulated (feasible starts)
    infeasible: int
    passed: int
    passed_fraction: float
    wilson_lower: float
    failed_runs: tuple[int, ...]  # run indices that failed (at most 20)
    min_normalized_margin: float | None
    wall_time_s: float


@dataclass(frozen=True)
class EnsembleSearch:
    """The ensemble rate, its bracket and every campaign run."""

    campaign: str
    path: str
    runs: int
    fraction: float
    rate_hz: float | None  # None: not even 100 kHz holds
    bracket: tuple[float | None, float | None]
    steps: tuple[Step, ...]

    def to_dict(self) -> dict:
        """rate.json's ``ensemble``."""
        at = next((s for s in self.steps if s.rate_hz == self.rate_hz), None)
        return {"campaign": self.campaign, "path": self.path, "runs": self.runs,
                "fraction": self.fraction, "rate_hz": self.rate_hz,
                "bracket": list(self.bracket),
                "passed_fraction": at.passed_fraction if at else None,
                "wilson_lower": at.wilson_lower if at else None,
                "infeasible": at.infeasible if at else None,
                "tried": [dataclasses.asdict(s) for s in sorted(self.steps,
                                                                key=lambda s: s.rate_hz)]}


def holds(passed: int, runs: int, fraction: float) -> bool:
    """Every run passed (fraction 1), or the Wilson lower bound reaches the fraction."""
    if runs == 0:
        return False
    return passed == runs if fraction >= 1.0 else wilson(passed, runs)[0] >= fraction


def campaign_point(cl, c: Campaign, deployment: Deployment, settings: Settings,
                   fraction: float, libs: dict, build: Path, size: int) -> Step:
    """Every start of campaign ``c`` at one deployment on the cluster ``cl`` (libraries
    ``libs`` of :func:`sim.campaign.__main__.libraries`, ``size`` runs per batch): how many
    pass, and whether that holds at ``fraction``."""
    from .campaign.__main__ import batches
    from .campaign.engine import execute

    start = time.perf_counter()
    point = dataclasses.replace(c, grid=(deployment,))
    rows: list[dict] = []
    execute(cl, batches(point, [(0, k) for k in range(c.runs)], size, libs,
                        str(build) if cl.local else None, settings), rows.extend)
    simulated = [r for r in rows if r["outcome"] != "infeasible"]
    passed = sum(bool(r["passed"]) for r in simulated)
    n = len(simulated)
    margins = [r["min_normalized_margin"] for r in simulated
               if r.get("min_normalized_margin") is not None]
    failed = tuple(sorted(r["run"] for r in simulated if not r["passed"]))[:20]
    return Step(deployment.rate, holds(passed, n, fraction), n, len(rows) - n, passed,
                passed / n if n else 0.0, wilson(passed, n)[0] if n else 0.0, failed,
                min(margins) if margins else None, time.perf_counter() - start)


def find_ensemble_rate(c: Campaign, deployment: Deployment, settings: Settings,
                       fraction: float, generated: Path, build: Path,
                       workers: int | None = None, scheduler: str | None = None,
                       progress: Callable[[Step], None] | None = None) -> EnsembleSearch:
    """The search; ``deployment`` gives every setting but the rate (the campaign's own grid
    is replaced by it)."""
    from .campaign.__main__ import batch_size, libraries
    from .campaign.engine import cluster

    template = dataclasses.replace(c, grid=(deployment,))
    libs = libraries(template, generated, build, compile_here=scheduler is None)
    steps: dict[float, Step] = {}
    with cluster(workers, scheduler) as cl:
        size = batch_size(None, c.runs, 1, cl.workers)

        def attempt(rate: float) -> bool:
            rate = float(f"{rate:.6g}")
            if rate not in steps:
                steps[rate] = campaign_point(cl, c, dataclasses.replace(deployment, rate=rate),
                                             settings, fraction, libs, build, size)
                if progress is not None:
                    progress(steps[rate])
            return steps[rate].holds

        low, high = bracket_search(attempt)
    return EnsembleSearch(c.name, c.path, c.runs, fraction, high, (low, high),
                          tuple(steps.values()))

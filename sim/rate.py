"""``--find-rate``: the smallest sample rate at which every check of a sampled run passes.

Geometric bisection on [10 Hz, 100 kHz] to a 5% bracket: first 10 Hz (passing there ends the
search), then 1 kHz, 10 kHz, 100 kHz until one passes; then bisection between the highest
failing and the lowest passing rate. Pass/fail need not be monotone in the rate (a run can
fail at a higher rate for other reasons: noise drawn at other times, saturation), so 1.5x and
2x the found rate are run too, and a failure there is reported. Every run is the same sampled
loop as ``python -m sim --rate``, with the scenario's other deployment settings.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from codegen.scenario import Deployment, Scenario

from .harness import Harness
from .simulate import Result, Settings, run

LOWEST_HZ = 10.0
HIGHEST_HZ = 100_000.0
BRACKET = 1.05  # stop when highest passing / lowest failing <= this
PROBES = (1_000.0, 10_000.0, HIGHEST_HZ)
CONFIRM = (1.5, 2.0)


@dataclass(frozen=True)
class Trial:
    """One run of the search, as rate.json lists it."""

    rate_hz: float
    passed: bool
    outcome: str
    min_margin: float
    min_normalized_margin: float
    max_abs_u: float
    failed_check: dict | None  # {name, t, edge, axis} (edge/axis/agent where they apply)
    wall_time_s: float


@dataclass(frozen=True)
class RateSearch:
    """The outcome of --find-rate: the rate found, the bracket and every run tried."""
    scenario: str
    min_rate_hz: float | None  # None: even 100 kHz fails
    bracket: tuple[float | None, float | None]  # (highest failing, lowest passing)
    tried: tuple[Trial, ...]
    non_monotone: tuple[float, ...]  # confirmation rates above min_rate_hz that failed

    def as_dict(self, deployment: Deployment) -> dict:
        """rate.json (SPEC section 3)."""
        return {"scenario": self.scenario, "min_rate_hz": self.min_rate_hz,
                "bracket": list(self.bracket), "non_monotone": list(self.non_monotone),
                "deployment": {k: v for k, v in deployment.as_dict().items() if k != "rate"},
                "tried": [dataclasses.asdict(t) for t in sorted(self.tried,
                                                                  key=lambda t: t.rate_hz)]}


def failed_check(result: Result) -> dict | None:
    """The first failed check of a run with where it failed."""
    s = result.summary
    order = ("bounds", "measured_margin", "integration", "convergence", "boundedness")
    for c in sorted(result.checks, key=lambda c: order.index(c.name)
                    if c.name in order else len(order)):
        if c.passed:
            continue
        entry: dict = {"name": c.name}
        if c.name in ("bounds", "integration") and s.get("first_violation"):
            entry |= s["first_violation"]
        elif c.name == "integration":
            entry |= {"t": s["t_end"]}
        elif c.name == "measured_margin":
            entry |= s["min_measured_at"]
        elif c.name == "convergence":
            entry |= {"t": s["t_end"]}
        return entry
    return None


def find_rate(scn: Scenario, deployment: Deployment, settings: Settings, harness: Harness,
              progress: Callable[[Trial], None] | None = None) -> RateSearch:
    """The search; ``deployment`` gives every setting but the rate."""
    trials: dict[float, Trial] = {}

    def attempt(rate: float) -> bool:
        rate = float(f"{rate:.6g}")
        if rate not in trials:
            start = time.perf_counter()
            s = dataclasses.replace(scn, deployment=dataclasses.replace(deployment, rate=rate))
            result = run(s, settings, harness=harness, record=False)
            r = result.summary
            trial = Trial(rate, result.passed, r["outcome"], r["min_margin"],
                          r["min_normalized_margin"], r["max_abs_u"], failed_check(result),
                          time.perf_counter() - start)
            trials[rate] = trial
            if progress is not None:
                progress(trial)
        return trials[rate].passed

    low: float | None = None  # highest failing
    high: float | None = None  # lowest passing
    if attempt(LOWEST_HZ):
        high = LOWEST_HZ
    else:
        low = LOWEST_HZ
        for probe in PROBES:
            if attempt(probe):
                high = probe
                break
            low = probe
    if high is None:
        return RateSearch(scn.name, None, (low, None), tuple(trials.values()), ())
    while low is not None and high / low > BRACKET:
        mid = math.sqrt(low * high)
        if attempt(mid):
            high = float(f"{mid:.6g}")
        else:
            low = float(f"{mid:.6g}")
    failing = tuple(float(f"{high * f:.6g}") for f in CONFIRM if not attempt(high * f))
    return RateSearch(scn.name, high, (low, high), tuple(trials.values()), failing)


def rate_figure(search: RateSearch):
    """Normalized margin and peak |u| against the rate (log rate axis), pass/fail marked."""
    import matplotlib.pyplot as plt

    tried = sorted(search.tried, key=lambda t: t.rate_hz)
    rates = [t.rate_hz for t in tried]
    fig, axes = plt.subplots(2, 1, figsize=(7, 5.6), sharex=True)
    for ax, key, label in ((axes[0], "min_normalized_margin", "min normalized margin"),
                           (axes[1], "max_abs_u", "peak |u|")):
        values = [getattr(t, key) for t in tried]
        ax.plot(rates, values, "-", color="0.6", lw=0.8)
        for passed, marker, colour, name in ((True, "o", "tab:green", "passed"),
                                             (False, "x", "tab:red", "failed")):
            pts = [(r, v) for r, v, t in zip(rates, values, tried, strict=True)
                   if t.passed == passed]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker, color=colour, ls="none", label=name)
        if search.min_rate_hz is not None:
            ax.axvline(search.min_rate_hz, color="k", ls="--", lw=0.8,
                       label=f"min rate {search.min_rate_hz:.4g} Hz")
        ax.set_ylabel(label)
        ax.set_xscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].axhline(0.0, color="r", lw=0.8)
    if all(t.max_abs_u > 0 for t in tried):
        axes[1].set_yscale("log")
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("sample rate [Hz]")
    fig.suptitle(f"{search.scenario}: the sampled loop against its rate", fontsize=10)
    fig.tight_layout()
    return fig

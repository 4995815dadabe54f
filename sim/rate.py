"""``--find-rate``: the smallest sample rate at which the sampled loop holds, for the
simulated window and for ever.

Two rates, and the larger is reported (``decided_by`` says which):

* the transient rate: geometric bisection on [10 Hz, 100 kHz] to a 5% bracket on the
  simulated run's checks other than ``steady_state`` (funnels, convergence, boundedness
  with its growth test): first 10 Hz (passing there ends the search), then 1 kHz, 10 kHz,
  100 kHz until one passes; then bisection between the highest failing and the lowest
  passing rate;
* the steady-state rate (:mod:`sim.steady`): the smallest rate at which the loop
  linearized at the converged formation is stable, over the estimate the run at the
  transient rate ends with and the true theta -- exact, no simulation.

Rates between the two hold the transient but not the steady state, and never pass. The
reported rate is run as well; pass/fail need not be monotone in the rate (noise drawn at other
times, saturation), so 1.5x and 2x it are run too, and a failure there is reported. Every run
is the same sampled loop as ``python -m sim --rate``, with the scenario's other deployment
settings.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from codegen.scenario import Deployment, Scenario

from .harness import Harness
from .simulate import Result, Settings, run
from .steady import certificate, radius_curves
from .timeseries import json_safe

LOWEST_HZ = 10.0
HIGHEST_HZ = 100_000.0
BRACKET = 1.05  # stop when highest passing / lowest failing <= this
PROBES = (1_000.0, 10_000.0, HIGHEST_HZ)
CONFIRM = (1.5, 2.0)
CURVE_POINTS = 61  # rates of the spectral-radius curve of rate.png
STEADY_ITERATIONS = 5  # certificate -> run at its rate -> certificate ... at most this often
RAISE_STEPS = 10  # bracket steps above a reported rate whose own run failed, at most


@dataclass(frozen=True)
class Trial:
    """One run of the search, as rate.json lists it."""

    rate_hz: float
    passed: bool  # every check, the steady state's too
    transient_passed: bool  # every check but steady_state
    spectral_radius: float  # of the loop linearized at the converged formation, at this rate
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
    min_rate_hz: float | None  # None: even 100 kHz fails (or the steady state never holds)
    bracket: tuple[float | None, float | None]  # (highest failing, lowest passing)
    tried: tuple[Trial, ...]
    non_monotone: tuple[float, ...]  # confirmation rates above min_rate_hz that failed
    transient_rate_hz: float | None = None
    steady_state_rate_hz: float | None = None
    decided_by: str | None = None  # "transient" or "steady_state"
    steady_state: dict | None = None  # the certificate (report.json's steady_state)
    controller_sha256: str = ""
    radius: dict | None = None  # {"rates": [...], estimate label: spectral radii} (figure)

    def as_dict(self, deployment: Deployment) -> dict:
        """rate.json (SPEC section 3), without infinities (:func:`sim.timeseries.json_safe`)."""
        return json_safe({"scenario": self.scenario, "min_rate_hz": self.min_rate_hz,
                "transient_rate_hz": self.transient_rate_hz,
                "steady_state_rate_hz": self.steady_state_rate_hz,
                "decided_by": self.decided_by,
                "bracket": list(self.bracket), "non_monotone": list(self.non_monotone),
                "controller_sha256": self.controller_sha256,
                "deployment": {k: v for k, v in deployment.as_dict().items() if k != "rate"},
                "steady_state": self.steady_state,
                "tried": [dataclasses.asdict(t) for t in sorted(self.tried,
                                                                  key=lambda t: t.rate_hz)]})


def failed_check(result: Result) -> dict | None:
    """The first failed check of a run with where it failed."""
    s = result.summary
    order = ("bounds", "measured_margin", "integration", "convergence", "boundedness",
             "steady_state")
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
        elif c.name == "steady_state":
            entry |= {"spectral_radius": s["steady_state"].get("spectral_radius")}
        return entry
    return None


def bracket_search(attempt: Callable[[float], bool]) -> tuple[float | None, float | None]:
    """(highest failing, lowest passing) rate of the geometric search: LOWEST_HZ (holding
    there ends it), then PROBES until one holds, then bisection to a BRACKET ratio; rates
    are rounded to 6 significant digits."""
    low: float | None = None
    high: float | None = None
    if attempt(LOWEST_HZ):
        return None, LOWEST_HZ
    low = LOWEST_HZ
    for probe in PROBES:
        if attempt(probe):
            high = probe
            break
        low = probe
    while high is not None and high / low > BRACKET:
        mid = float(f"{math.sqrt(low * high):.6g}")
        if attempt(mid):
            high = mid
        else:
            low = mid
    return low, high


def find_rate(scn: Scenario, deployment: Deployment, settings: Settings, harness: Harness,
              progress: Callable[[Trial], None] | None = None) -> RateSearch:
    """The search; ``deployment`` gives every setting but the rate."""
    trials: dict[float, Trial] = {}
    results: dict[float, Result] = {}

    def attempt(rate: float) -> bool:
        """Whether the transient holds at rate (the run's checks but steady_state)."""
        rate = float(f"{rate:.6g}")
        if rate not in trials:
            start = time.perf_counter()
            s = dataclasses.replace(scn, deployment=dataclasses.replace(deployment, rate=rate))
            result = run(s, settings, harness=harness, record=False)
            r = result.summary
            trial = Trial(rate, result.passed,
                          all(c.passed for c in result.checks if c.name != "steady_state"),
                          r["steady_state"].get("spectral_radius"), r["outcome"], r["min_margin"],
                          r["min_normalized_margin"], r["max_abs_u"], failed_check(result),
                          time.perf_counter() - start)
            trials[rate] = trial
            results[rate] = result
            if progress is not None:
                progress(trial)
        return trials[rate].transient_passed

    low, high = bracket_search(attempt)
    key = harness.key
    if high is None:
        return RateSearch(scn.name, None, (low, None), tuple(trials.values()), (),
                          controller_sha256=key)
    transient = high
    # the steady-state rate depends on the estimate the run ends with, which depends on the
    # rate: certify at the run of the transient rate, then again at the run of each rate it
    # moves to, until the chosen rate's own run is certified (a fixed point in a few steps)
    chosen, at_rate = transient, transient
    for _ in range(STEADY_ITERATIONS):
        at = results[float(f"{at_rate:.6g}")]
        s = dataclasses.replace(scn, deployment=dataclasses.replace(deployment, rate=at_rate))
        final = harness.theta_hat(at.states[-1])
        cert = certificate(harness, s, final, find_rate=True, periodic_search=True)
        steady_hz = cert.rate_hz
        if steady_hz is None or steady_hz <= chosen:
            break
        chosen = float(f"{steady_hz * (1 + 1e-5):.6g}")
        attempt(chosen)  # the reported rate is run too
        at_rate = chosen
    if not getattr(cert, "applies", True):  # sim.steady.NotApplicable: the transient decides
        return RateSearch(scn.name, transient, (low, high), tuple(trials.values()),
                          _unconfirmed(attempt, trials, transient), transient, None,
                          "transient", cert.to_dict(), key, None)
    rates = np.geomspace(LOWEST_HZ, HIGHEST_HZ, CURVE_POINTS)
    curves = ({"rates": rates.tolist(), **radius_curves(harness, s, final, rates)}
              if getattr(cert, "periodic", None) is None else None)  # a monodromy costs T f
    if steady_hz is None:  # unstable at every rate: nothing is safe for ever
        return RateSearch(scn.name, None, (low, None), tuple(trials.values()), (), transient,
                          None, "steady_state", cert.to_dict(), key, curves)
    # the reported rate's own run must pass (under noise an estimate that drifts can fail
    # boundedness just above the stability threshold): move up a bracket step at a time
    failed_below = None
    for _ in range(RAISE_STEPS):
        if trials[float(f"{chosen:.6g}")].passed:
            break
        failed_below, chosen = chosen, float(f"{chosen * BRACKET:.6g}")
        attempt(chosen)
    if failed_below is not None:  # a simulated run decided above the certified rate
        decided, bracket, transient = "transient", (failed_below, chosen), chosen
    elif chosen > transient:  # [the certificate's unstable end, the rate reported]
        decided = "steady_state"
        bracket = (cert.rate_bound.unstable_hz, chosen)
    else:
        decided, bracket = "transient", (low, high)
    failing = _unconfirmed(attempt, trials, chosen)
    return RateSearch(scn.name, chosen, bracket, tuple(trials.values()), failing, transient,
                      steady_hz, decided, cert.to_dict(), key, curves)


def _unconfirmed(attempt, trials: dict, chosen: float) -> tuple[float, ...]:
    """The confirmation rates at and above ``chosen`` whose runs fail."""
    return tuple(float(f"{chosen * f:.6g}") for f in (1.0, *CONFIRM)
                 if not (attempt(chosen * f) and trials[float(f"{chosen * f:.6g}")].passed))


def rate_figure(search: RateSearch):
    """Normalized margin, peak |u| and the steady state's spectral radius against the rate
    (log rate axis), pass/fail marked, the transient and steady-state rates drawn."""
    import matplotlib.pyplot as plt

    tried = sorted(search.tried, key=lambda t: t.rate_hz)
    rates = [t.rate_hz for t in tried]
    fig, axes = plt.subplots(3, 1, figsize=(7, 7.6), sharex=True)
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
    ax = axes[2]
    if search.radius is not None:
        for (label, values), style in zip(((k, v) for k, v in search.radius.items()
                                           if k != "rates"), ("-", "--", ":"), strict=False):
            ax.plot(search.radius["rates"], values, style, lw=1.2,
                    label=f"theta_hat = {label}")
    ax.axhline(1.0, color="r", lw=0.8)
    for rate, style, name in ((search.transient_rate_hz, "-.", "transient"),
                              (search.steady_state_rate_hz, ":", "steady state")):
        if rate is not None:
            ax.axvline(rate, color="0.3", ls=style, lw=0.9, label=f"{name} {rate:.4g} Hz")
    ax.set_yscale("log")
    ax.set_ylabel("spectral radius")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    axes[0].legend(fontsize=7)
    axes[2].set_xlabel("sample rate [Hz]")
    fig.suptitle(f"{search.scenario}: the sampled loop against its rate", fontsize=10)
    fig.tight_layout()
    return fig

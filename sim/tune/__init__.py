"""``python -m sim.tune``: choose the controller's free design parameters for one deployment.

The searched parameters (:class:`Space`, from the scenario's ``[tune]`` table, see
docs/tuning.md): the gains c_1..c_n (one set for every agent), the adaptation gain
(Gamma = gamma I) and, only where the file gives a range, the funnel's decay and beta_inf
(every edge); each on a log scale inside its box. The optimizer is CMA-ES (the ``cma``
package): a few continuous parameters in a box, a seeded random stream, and ask/tell, so
that a whole generation is judged in parallel and an interrupt between two generations
keeps everything judged so far.

Every candidate is judged by the real checks, cheapest first, and stops at the first that
fails (:data:`STAGES`):

1. ``gain_condition``: the paper's sufficient gain condition (``python -m codegen --check``);
2. ``spectral_radius``: the steady-state sampled loop (:mod:`sim.steady`) at the target rate,
   at the true theta (and the projection's corners), below ``tune.spectral_radius``;
3. ``noise`` (with measurement noise): the stationary prediction keeps at least
   :data:`sim.steady.NOISE_SIGMAS` standard deviations of final margin;
4. ``run``: the compiled C in the sampled loop at the target deployment, every check of
   ``python -m sim`` (the steady state at the run's final estimate below the margin too),
   and again at 1.5 and 2 times the rate (as ``--find-rate`` confirms a rate);
5. ``campaign`` (with ``--campaign``): every start of the campaign passes, on Dask.

Stages 1-3 run in this process (a tenth of a second); stage 4 generates and compiles the
candidate's C in a worker thread (:mod:`sim.harness`, content-keyed: seconds, the cost of a
candidate). The objective of a candidate that passes every stage (to maximise):
``min_normalized_margin - U_WEIGHT * log10(peak |u|)``: the largest guaranteed normalized
margin, then (margins within about U_WEIGHT counting as equal) the smallest peak |u|. CMA-ES
minimises a fitness that orders every failure after every success and, among failures, the
later stage and the smaller shortfall first.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen import export
from codegen.atomic import private_cache, temporary
from codegen.design import design_report
from codegen.scenario import Deployment, Scenario, Tune
from codegen.signals import Terminated, deferred

from .. import steady
from ..simulate import Settings

STAGES = ("gain_condition", "spectral_radius", "noise", "run", "campaign")
U_WEIGHT = 1e-3  # objective: normalized margin lost per decade of peak |u|
SIGMA0 = 0.2  # CMA-ES's initial step, in the unit box (a fifth of every log range)
# the budget counts the candidates that reach the compiled run (each costs seconds); those
# the cheap checks stop (a twentieth of a second) count up to this many times the budget
CANDIDATES_PER_BUDGET = 25
CMA_SEED_SPACE = 2**32 - 1  # numpy's legacy seeds; cma takes 0 for "from the clock"


@dataclass(frozen=True)
class Space:
    """The searched parameters: names, and per name a log-scale box [low, high]; a box of
    zero width is a fixed value (not searched)."""

    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]

    @classmethod
    def of(cls, scn: Scenario) -> Space:
        """From the scenario's [tune] table (or its defaults)."""
        t = scn.tune or Tune.defaults(scn.order)
        names = [f"c_{q}" for q in range(1, scn.order + 1)]
        boxes = list(t.gains)
        if scn.nu:
            names.append("adaptation")
            boxes.append(t.adaptation)
        for key in ("decay", "beta_inf"):
            if getattr(t, key) is not None:
                names.append(key)
                boxes.append(getattr(t, key))
        return cls(tuple(names), tuple(b[0] for b in boxes), tuple(b[1] for b in boxes))

    @property
    def free(self) -> list[int]:
        """The indices of the searched (not fixed) parameters."""
        return [k for k in range(len(self.names)) if self.high[k] > self.low[k]]

    def decode(self, x: Sequence[float]) -> np.ndarray:
        """Parameter values of a point x of the unit box (one coordinate per free name)."""
        lo, hi = np.log(self.low), np.log(self.high)
        v = lo.copy()
        for k, xi in zip(self.free, x, strict=False):
            v[k] = lo[k] + float(np.clip(xi, 0.0, 1.0)) * (hi[k] - lo[k])
        return np.array([float(f"{x:.12g}") for x in np.exp(v)])  # as written in tuned.toml

    def encode(self, values: Sequence[float]) -> np.ndarray:
        """The unit-box point of values (clipped into the box)."""
        lo, hi = np.log(self.low), np.log(self.high)
        v = np.log(np.clip(np.asarray(values, dtype=float), self.low, self.high))
        return np.array([(v[k] - lo[k]) / (hi[k] - lo[k]) for k in self.free])

    def design(self, scn: Scenario) -> np.ndarray:
        """The scenario's own values of the parameters (gains and Gamma of agent 1; the
        funnel's of edge 1)."""
        out = []
        for name in self.names:
            if name.startswith("c_"):
                out.append(scn.gains_of(1)[int(name[2:]) - 1])
            elif name == "adaptation":
                out.append(float(np.mean(scn.adaptation_of(1))))
            else:
                out.append(getattr(scn.performance[0], name))
        return np.asarray(out, dtype=float)

    def apply(self, scn: Scenario, values: Sequence[float]) -> Scenario:
        """scn with these values: the same gains and Gamma for every agent, decay and beta_inf
        (when searched) on every edge; validated (Scenario.replace)."""
        v = dict(zip(self.names, (float(x) for x in values), strict=True))
        changes: dict = {"gains": tuple(v[f"c_{q}"] for q in range(1, scn.order + 1)),
                         "agent_gains": (), "agent_adaptation": ()}
        if scn.nu:
            changes["adaptation"] = (v["adaptation"],) * scn.nu
        funnel = {k: v[k] for k in ("decay", "beta_inf") if k in v}
        if funnel:
            changes["performance"] = tuple(dataclasses.replace(p, **funnel)
                                           for p in scn.performance)
        return scn.replace(**changes)


@dataclass(frozen=True)
class Trial:
    """One candidate: its parameters, each stage it reached (name -> passed and what was
    measured), the first stage it failed (None: every one passed), its objective (when it
    passed) and the fitness CMA-ES was told."""

    index: int
    generation: int
    values: dict[str, float]
    checks: dict[str, dict]
    failed: str | None
    objective: float | None
    fitness: float
    seconds: dict[str, float]
    controller_sha256: str = ""

    @property
    def passed(self) -> bool:
        return self.failed is None

    def to_dict(self) -> dict:
        """One row of tune.json's ``trials``."""
        return dataclasses.asdict(self) | {"passed": self.passed}


def _fitness(stage: str, shortfall: float) -> float:
    """Failures in order: a later stage first, then the smaller shortfall (in [0, 1])."""
    return float(len(STAGES) - STAGES.index(stage)) + float(np.clip(shortfall, 0.0, 1.0))


def objective(min_normalized_margin: float, max_abs_u: float) -> float:
    """The objective of a candidate that passed every check (module docstring)."""
    return float(min_normalized_margin - U_WEIGHT * math.log10(max(max_abs_u, 1e-300)))


def cheap_checks(cand: Scenario, dep: Deployment, radius: float) -> tuple[dict, str | None,
                                                                            float]:
    """Stages 1-3 in this process: (checks, first failed stage or None, its shortfall)."""
    checks: dict[str, dict] = {}
    report = design_report(cand)
    needed, _ = cand.graph.gain_condition(cand.gains[0])
    checks["gain_condition"] = {"passed": report.gain_condition_holds, "c_2": cand.gains[1],
                                "needed": needed}
    if not report.gain_condition_holds:
        short = 1.0 if not math.isfinite(needed) else 1.0 - cand.gains[1] / needed
        return checks, "gain_condition", short
    lin = steady.linearizer(cand)
    theta = np.asarray(cand.theta, dtype=float).reshape(cand.agents, cand.nu)
    noisy = any(dep.noise)
    cert = steady.certify(lin, theta, dep.rate, dep.delay, steady.estimates(cand, None, True),
                          find_rate=False, noise=dep.noise if noisy else None)
    ok = bool(cert.value < radius)
    checks["spectral_radius"] = {"passed": ok, "value": cert.value, "limit": radius,
                                 "theta_hat": cert.theta_hat_used}
    if not ok:
        return checks, "spectral_radius", 1.0 - radius / cert.value
    if noisy:
        margin = cert.noise.margin_in_std if cert.noise is not None else -math.inf
        ok = bool(margin >= steady.NOISE_SIGMAS)
        checks["noise"] = {"passed": ok, "margin_in_std": margin,
                           "needed": steady.NOISE_SIGMAS,
                           "expected_first_exit_s": (cert.noise.expected_first_exit_s
                                                     if cert.noise is not None else None),
                           "where": cert.noise.at if cert.noise is not None else None}
        if not ok:
            return checks, "noise", 1.0 - max(margin, 0.0) / steady.NOISE_SIGMAS
    return checks, None, 0.0


def run_check(cand: Scenario, settings: Settings, build_root: str, radius: float) -> dict:
    """Stage 4 (in a worker thread): generate and compile the candidate's C, run it in the
    sampled loop of its deployment, every check of python -m sim, then at the faster rates
    ``--find-rate`` confirms its rate with (:data:`sim.rate.CONFIRM`: a design that holds
    at its rate but not when sampled faster is fragile, and --find-rate would not certify
    it); what was measured and how long generating + compiling and running took."""
    from ..harness import build
    from ..rate import CONFIRM, failed_check
    from ..simulate import run

    start = time.perf_counter()
    root = Path(build_root)
    h = build(cand, root / "no-generated", root, export.ExportOptions(real=cand.real))
    built = time.perf_counter()
    result = run(cand, settings, harness=h, record=False, steady_rate=False)
    s = result.summary
    value = s["steady_state"].get("spectral_radius", math.inf)
    passed = bool(result.passed and value < radius)
    failed = failed_check(result)
    if result.passed and not passed:
        failed = {"name": "steady_state", "spectral_radius": value,
                  "note": f"at the run's final estimate above the margin {radius:g}"}
    confirmed = []
    for factor in CONFIRM if passed else ():
        rate = float(f"{cand.deployment.rate * factor:.6g}")
        faster = dataclasses.replace(cand, deployment=dataclasses.replace(cand.deployment,
                                                                          rate=rate))
        other = run(faster, settings, harness=h, record=False, steady_rate=False)
        confirmed.append({"rate_hz": rate, "passed": other.passed,
                          "failed_check": failed_check(other)})
        if not other.passed:
            passed, failed = False, dict(failed_check(other) or {}, rate_hz=rate)
            break
    return {"passed": passed, "min_normalized_margin": s["min_normalized_margin"],
            "min_margin": s["min_margin"], "max_abs_u": s["max_abs_u"],
            "saturated_fraction": s["saturated_fraction"], "spectral_radius": value,
            "outcome": s["outcome"], "failed_check": failed, "faster": confirmed,
            "controller_sha256": h.key, "build_s": built - start,
            "run_s": time.perf_counter() - built}


class _Inline:
    """The pool's interface, in this process (one worker)."""

    def submit(self, fn, *args):
        f: concurrent.futures.Future = concurrent.futures.Future()
        f.set_result(fn(*args))
        return f

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


@dataclass
class Search:
    """The state of one search (what an interrupt keeps): every trial so far and the best."""

    trials: list[Trial] = field(default_factory=list)
    best: int | None = None
    interrupted: bool = False
    signal: int = 0  # what interrupted it: SIGINT (2), SIGTERM, SIGHUP
    wall_time_s: float = 0.0

    def add(self, trial: Trial) -> None:
        """Record a judged candidate; the best is the passing one of largest objective."""
        self.trials.append(trial)
        if trial.passed and (self.best is None
                             or trial.objective > self.trials[self.best].objective):
            self.best = trial.index


def search(scn: Scenario, space: Space, budget: int, seed: int, workers: int,
           settings: Settings, build_root: Path, campaign_check=None,
           progress: Callable[[Trial, Search], None] | None = None) -> Search:
    """The CMA-ES search over ``space`` for scn (with its target deployment): at most
    ``budget`` candidates compiled and run (and CANDIDATES_PER_BUDGET times as many in
    all), the scenario's own design first, until CMA-ES has converged; ``workers`` threads
    compile and run candidates (1: in this thread); ``campaign_check(values) -> dict`` the
    optional stage 5. An interrupt (SIGINT, SIGTERM) ends it between two candidates with
    everything judged so far (``interrupted``)."""
    import cma

    dep = scn.deployment
    assert dep is not None
    radius = (scn.tune or Tune.defaults(scn.order)).spectral_radius
    state = Search()
    start = time.perf_counter()
    x0 = space.encode(space.design(scn))
    dims = max(len(x0), 1)
    options = {"bounds": [0.0, 1.0], "seed": seed % CMA_SEED_SPACE + 1, "verbose": -9}
    es = cma.CMAEvolutionStrategy(x0 if len(x0) else [0.5], SIGMA0, options)
    es.inject([x0 if len(x0) else np.array([0.5])], force=True)
    # threads, not processes: a candidate's cost is the C compiler (a subprocess) and the
    # sampled loop (one ctypes call, which releases the GIL), so threads run them in parallel
    # without a process's start-up and pickling, and a signal stays with this thread
    pool = (_Inline() if workers <= 1 else
            concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="tune"))
    generation = 0
    try:
        compiled = 0
        while (compiled < budget and len(state.trials) < CANDIDATES_PER_BUDGET * budget
               and not (generation and es.stop())):
            xs = es.ask()
            pending = []
            for x in xs:
                if (compiled >= budget
                        or len(state.trials) + len(pending) >= CANDIDATES_PER_BUDGET * budget):
                    break
                values = space.decode(np.asarray(x)[:dims] if len(x0) else [])
                index = len(state.trials) + len(pending)
                t0 = time.perf_counter()
                with deferred():  # CasADi's symbolic build: a signal waits for its end
                    cand = space.apply(scn, values)
                    checks, failed, short = cheap_checks(cand, dep, radius)
                seconds = {"checks_s": time.perf_counter() - t0}
                future = None
                if failed is None:
                    future = pool.submit(run_check, cand, settings, str(build_root), radius)
                    compiled += 1
                pending.append((index, values, checks, failed, short, seconds, future))
            take = xs[:len(pending)]
            fitness = []
            for index, values, checks, failed, short, seconds, future in pending:
                obj, key = None, ""
                if future is not None:
                    r = future.result()
                    seconds |= {"build_s": r.pop("build_s"), "run_s": r.pop("run_s")}
                    key = r.pop("controller_sha256")
                    checks["run"] = r
                    if not r["passed"]:
                        failed, short = "run", 0.5 - min(r["min_normalized_margin"], 0.5)
                    elif campaign_check is not None:
                        t0 = time.perf_counter()
                        checks["campaign"] = c = campaign_check(values)
                        seconds["campaign_s"] = time.perf_counter() - t0
                        if not c["passed"]:
                            failed, short = "campaign", 1.0 - c["passed_fraction"]
                    if failed is None:
                        obj = objective(r["min_normalized_margin"], r["max_abs_u"])
                fit = -obj if obj is not None else _fitness(failed, short)
                fitness.append(fit)
                trial = Trial(index, generation, dict(zip(space.names, map(float, values),
                                                          strict=True)),
                              checks, failed, obj, fit, seconds, key)
                state.add(trial)
                if progress is not None:
                    progress(trial, state)
            if len(take) == len(xs):
                es.tell(xs, fitness)
            generation += 1
    except (KeyboardInterrupt, Terminated) as exc:
        state.interrupted = True
        state.signal = getattr(exc, "signum", 2)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        state.wall_time_s = time.perf_counter() - start
    return state


@dataclass(frozen=True, eq=False)
class Assessment:
    """One design at the target deployment, for tune.md's before/after table: its recorded
    run (all checks), the certified minimum rate (``--find-rate``: the larger of the transient
    and the steady-state rate), the predicted noise margin and the campaign's pass rate."""

    passed: bool
    failed_check: dict | None
    min_normalized_margin: float
    max_abs_u: float
    certified_rate_hz: float | None
    rate_decided_by: str | None
    noise_margin_in_std: float | None
    campaign_pass_fraction: float | None
    controller_sha256: str
    series: object = field(repr=False, default=None)  # sim.timeseries.TimeSeries of the run

    def to_dict(self) -> dict:
        """tune.json's ``before`` / ``after``."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "series"}


def assess(scn: Scenario, settings: Settings, harness,
           campaign_check: Callable[[], dict] | None = None, rate: bool = True) -> Assessment:
    """The design scn at its deployment: a recorded run, the rate search (``rate``) and the
    campaign (``campaign_check()``)."""
    from ..rate import failed_check, find_rate
    from ..simulate import run

    dep = scn.deployment
    result = run(scn, settings, harness=harness)
    s = result.summary
    found = find_rate(scn, dep, settings, harness) if rate else None
    fraction = campaign_check()["passed_fraction"] if campaign_check is not None else None
    return Assessment(result.passed, failed_check(result), s["min_normalized_margin"],
                      s["max_abs_u"], found.min_rate_hz if found else None,
                      found.decided_by if found else None,
                      s["steady_state"].get("margin_in_std"), fraction, harness.key,
                      result.series())


def _where(entry: dict | None) -> str:
    """A failed check's place as a phrase (and the faster rate it failed at)."""
    from ..__main__ import failure_text
    rate = (entry or {}).get("rate_hz")
    return ((failure_text(entry) or "a check failed")
            + (f" when sampled faster, at {rate:g} Hz" if rate is not None else ""))


def binding_check(scn: Scenario, space: Space, trials: Sequence[Trial]) -> dict:
    """When no candidate passed: the check that stopped the candidates that got furthest, the
    closest of them, and a concrete suggestion (docs/tuning.md)."""
    dep = scn.deployment
    furthest = max(STAGES.index(t.failed) for t in trials)
    check = STAGES[furthest]
    closest = min((t for t in trials if t.failed == check), key=lambda t: t.fitness)
    c = closest.checks[check]
    values = ", ".join(f"{k} = {v:.4g}" for k, v in closest.values.items())
    tuned = set(space.names)
    funnel = [k for k in ("decay", "beta_inf") if k not in tuned]
    allow = (f" ({' and '.join(f'tune.{k}' for k in funnel)} = [low, high] let the tuning "
             "change the funnel)" if funnel else "")
    if check == "gain_condition":
        top = max(space.high[0], 1e-300)
        needed, _ = scn.graph.gain_condition(top)
        detail = (f"no candidate satisfies the sufficient gain condition (closest: {values}: "
                  f"c_2 = {c['c_2']:.4g}, needs > {c['needed']:.4g})")
        suggestion = (f"widen tune.gains so that c_2 can exceed {needed:.4g} (its bound at "
                      f"the largest c_1, {top:g})" if math.isfinite(needed) else
                      "the graph fails Lemma 1: no gains satisfy the proof's condition")
    elif check == "spectral_radius":
        cand = space.apply(scn, list(closest.values.values()))
        theta = np.asarray(cand.theta, dtype=float).reshape(cand.agents, cand.nu)
        cert = steady.certify(steady.linearizer(cand), theta, dep.rate, dep.delay,
                              steady.estimates(cand, None, True))
        detail = (f"at {dep.rate:g} Hz the steady-state sampled loop of every candidate has a "
                  f"spectral radius >= {c['limit']:g} (closest: {c['value']:.4g} with "
                  f"{values})")
        rate = cert.rate_hz
        suggestion = ((f"raise the rate to about {rate * 1.25:.4g} Hz (the closest candidate "
                       f"is stable from {rate:.4g} Hz), or lower the range of c_1 "
                       "(tune.gains)") if rate is not None else
                      "lower the range of c_1 (tune.gains)") + allow
    elif check == "noise":
        sigma = dep.noise[0]
        m = c["margin_in_std"]
        where = c.get("where") or {}
        sense = sigma * max(m, 0.0) / c["needed"]
        detail = (f"with noise {list(dep.noise)} the predicted spread of the converged edge "
                  f"errors leaves at best {m:.3g} standard deviations of final margin (needs "
                  f"{c['needed']:g}), on edge {where.get('edge', '?')} axis "
                  f"{where.get('axis', '?')} ({where.get('side', '?')} bound) with {values}")
        suggestion = ("allow a wider final funnel: a larger beta_inf, delta_lower or "
                      f"delta_upper{allow}; or sense to about {sense:.2g} std on x_1"
                      if sense > 0 else f"allow a wider final funnel{allow}, or sense better")
    elif check == "run":
        failed = c.get("failed_check") or {}
        detail = (f"every candidate the certificate passes fails the compiled-C run at "
                  f"{dep.rate:g} Hz: {_where(failed)} (closest: {values}; min normalized "
                  f"margin {c['min_normalized_margin']:.3g}, peak |u| {c['max_abs_u']:.4g})")
        name = failed.get("name")
        if dep.u_max is not None and c.get("saturated_fraction", 0.0) > 0:
            suggestion = (f"raise u_max (the closest candidate saturates "
                          f"{c['saturated_fraction']:.1%} of its control samples at "
                          f"{dep.u_max:g}), or allow a slower decay{allow}")
        elif name in ("bounds", "measured_margin", "integration"):
            suggestion = (f"allow a slower decay or a wider delta_lower / delta_upper{allow}, "
                          "or raise the rate")
        elif name == "convergence":
            suggestion = "a longer simulation.duration, or a faster decay"
        else:
            suggestion = "raise the rate, or lower the range of c_1 (tune.gains)"
    else:
        detail = (f"at best {c['passed_fraction']:.1%} of the campaign's starts pass (closest: "
                  f"{values})")
        suggestion = f"raise the rate, or allow a slower decay{allow}"
    counts = {s: sum(t.failed == s for t in trials) for s in STAGES}
    return {"check": check, "detail": detail, "suggestion": suggestion,
            "closest_trial": closest.index, "rejected_by": counts}


@dataclass(frozen=True, eq=False)
class Tuning:
    """The outcome of :func:`tune`: the user's scenario at the target deployment, the space
    searched, every trial, the tuned scenario (None: nothing passed, or interrupted before
    anything did), both assessments, and when nothing passed the binding check."""

    scenario: Scenario
    space: Space
    state: Search
    tuned: Scenario | None
    before: Assessment
    after: Assessment | None
    binding: dict | None
    seed: int
    budget: int
    workers: int
    campaign: str | None = None

    @property
    def passed(self) -> bool:
        return self.tuned is not None

    @property
    def interrupted(self) -> bool:
        return self.state.interrupted

    @property
    def trials(self) -> list[Trial]:
        return self.state.trials

    @property
    def best(self) -> Trial | None:
        return self.trials[self.state.best] if self.state.best is not None else None

    def cost(self) -> dict:
        """What a candidate cost (medians, seconds) and how many reached each stage."""
        def median(key: str) -> float | None:
            values = [t.seconds[key] for t in self.trials if key in t.seconds]
            return float(np.median(values)) if values else None
        compiled = sum("build_s" in t.seconds for t in self.trials)
        return {"trials": len(self.trials), "compiled": compiled,
                "checks_s": median("checks_s"), "build_s": median("build_s"),
                "run_s": median("run_s"), "campaign_s": median("campaign_s"),
                "wall_time_s": self.state.wall_time_s}

    def to_dict(self) -> dict:
        """tune.json (docs/tuning.md)."""
        dep = self.scenario.deployment
        best = self.best
        return {"scenario": self.scenario.name, "source": self.scenario.path,
                "deployment": dep.as_dict(), "controller_sha256": self.before.controller_sha256,
                "tuned_controller_sha256": (self.after.controller_sha256 if self.after
                                            else best.controller_sha256 if best else None),
                "passed": self.passed, "interrupted": self.interrupted,
                "optimizer": {"name": "CMA-ES", "package": "cma", "version": _cma_version(),
                              "seed": self.seed, "budget": self.budget,
                              "workers": self.workers, "sigma0": SIGMA0},
                "objective": {"maximised": "min_normalized_margin - U_WEIGHT * log10(peak "
                                           "|u|)", "U_WEIGHT": U_WEIGHT},
                "stages": list(STAGES), "campaign": self.campaign,
                "space": [{"name": n, "low": lo, "high": hi} for n, lo, hi in
                          zip(self.space.names, self.space.low, self.space.high, strict=True)],
                "start": dict(zip(self.space.names,
                                  map(float, self.space.design(self.scenario)), strict=True)),
                "best_trial": best.index if best else None,
                "best": best.values if best else None,
                "best_objective": best.objective if best else None,
                "binding": self.binding, "cost": self.cost(),
                "before": self.before.to_dict(),
                "after": self.after.to_dict() if self.after else None,
                "trials": [t.to_dict() for t in self.trials]}


def _cma_version() -> str:
    import cma
    return str(cma.__version__)


def campaign_checker(c, space: Space, settings: Settings, generated: Path, build: Path,
                     cl) -> Callable[[Sequence[float] | None], dict]:
    """Stage 5: every start of campaign ``c`` at the campaign scenario with these values
    (None: as it is) and the target deployment, on the open cluster ``cl``."""
    from ..campaign.__main__ import batch_size, libraries
    from ..ensemble import campaign_point

    def check(values: Sequence[float] | None, dep: Deployment, root: Path) -> dict:
        scn = c.scenario if values is None else space.apply(c.scenario, values)
        point = dataclasses.replace(c, scenario=scn, grid=(dep,))
        libs = libraries(point, generated, root, compile_here=True)
        step = campaign_point(cl, point, dep, settings, 1.0, libs, root,
                              batch_size(None, c.runs, 1, cl.workers))
        return {"passed": step.holds, "passed_fraction": step.passed_fraction,
                "runs": step.runs, "infeasible": step.infeasible,
                "wilson_lower": step.wilson_lower, "failed_runs": list(step.failed_runs)}
    return check


def tune(scn: Scenario, settings: Settings | None = None, *, budget: int | None = None,
         seed: int | None = None, workers: int | None = None, build: Path = Path("build"),
         generated: Path = Path("generated"), campaign=None,
         progress: Callable[[Trial, Search], None] | None = None,
         log: Callable[[str], None] = lambda _text: None) -> Tuning:
    """Tune scn (with its target [deployment]) within its [tune] ranges: the user's design
    assessed, the search, the best design assessed (skipped after an interrupt, which
    keeps the best so far). ``budget`` default tune.budget; ``seed`` default the
    deployment's; ``campaign``: a loaded :class:`sim.campaign.spec.Campaign` (stage 5)."""
    from ..harness import build as build_harness

    settings = settings or Settings()
    dep = scn.deployment
    assert dep is not None
    ranges = scn.tune or Tune.defaults(scn.order)
    budget = budget or ranges.budget
    seed = dep.seed if seed is None else seed
    workers = workers or default_workers()
    space = Space.of(scn)
    options = export.ExportOptions(real=dep.real)
    with contextlib.ExitStack() as stack:
        cl = None
        if campaign is not None:
            from ..campaign.engine import cluster
            cl = stack.enter_context(cluster(workers))
            checker = campaign_checker(campaign, space, settings, generated, build, cl)
        log("assessing the design as it is (a recorded run, the rate search"
            + (", the campaign" if cl else "") + ") ...")
        before = assess(scn, settings, build_harness(scn, generated, build, options),
                        (lambda: checker(None, dep, build)) if cl else None)
        root = stack.enter_context(candidate_root(build))
        log(f"searching: at most {budget} candidates, {workers} worker thread(s), seed "
            f"{seed}")
        state = search(scn, space, budget, seed, workers, settings, root,
                       campaign_check=(lambda v: checker(v, dep, root)) if cl else None,
                       progress=progress)
        best = state.trials[state.best] if state.best is not None else None
        tuned = space.apply(scn, list(best.values.values())) if best else None
        after = None
        if tuned is not None and not state.interrupted:
            log("assessing the tuned design ...")
            try:
                after = assess(tuned, settings, build_harness(tuned, generated, build, options),
                               (lambda: checker(list(best.values.values()), dep, build))
                               if cl else None)
            except (KeyboardInterrupt, Terminated) as exc:
                state.interrupted = True
                state.signal = getattr(exc, "signum", 2)
        binding = (binding_check(scn, space, state.trials)
                   if best is None and state.trials else None)
    return Tuning(scn, space, state, tuned, before, after, binding, seed, budget, workers,
                  campaign.path if campaign is not None else None)


def candidate_root(build: Path):
    """A private build cache for the candidates' C and libraries, removed (with every
    candidate's files) when the block ends: ``codegen.atomic.temporary`` in ``build``."""
    build = private_cache(Path(build))
    return temporary(build, ".tune-candidates-", mode=0o700)


def default_workers() -> int:
    """Worker threads by default: two, or one on a single core."""
    return min(2, os.cpu_count() or 1)


__all__ = ["STAGES", "Assessment", "Search", "Space", "Trial", "Tuning", "assess",
           "binding_check", "candidate_root", "cheap_checks", "default_workers", "objective",
           "run_check", "search", "tune"]

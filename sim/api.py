"""The Python API: everything the command lines do, for notebooks and scripts.

Every function validates like the command line: a bad value raises
:class:`~codegen.errors.ScenarioError` (a ``ValueError`` naming the file or ``<api>``, the key
and what is allowed), an infeasible start raises :class:`~sim.simulate.InfeasibleStart` unless
``force=True``. Outputs go where the command lines put them by default (``generated/``,
``results/`` and ``build/`` in the current working folder).

Example (see ``examples/quickstart.py``)::

    from sim import api

    scn = api.load("scenarios/paper_tree_global.toml")
    stiffer = scn.replace(gains=(3.0, 8.0))          # a validated copy
    print(api.check(stiffer).text)                   # the design report
    result = api.simulate(stiffer)                   # continuous time
    sampled = api.simulate(stiffer, rate=200, real="float", noise=(0.01, 0.01))
    print(sampled.passed, sampled.summary["min_normalized_margin"])
    series = sampled.series()                        # t, x, u, errors, bounds, margins
    search = api.find_rate(stiffer)                  # the smallest safe sample rate
    api.save(sampled)                                # results/<name>/ with figures
    api.save(search)                                 # results/<name>/rate.json, rate.png
    both = api.compare(stiffer, rate=500)            # both controllers, sampled
    api.save(both)                                   # both reports and comparison.*
    board = api.firmware(stiffer, real="float")      # the Cortex-M4F (Arm toolchain, QEMU)
    api.save(board)                                  # results/<name>/firmware.json, .md
    runs = api.campaign("campaigns/tree_global_anywhere.toml", runs=40)   # writes as it runs
    tuned = api.tune(stiffer, rate=200, budget=30)   # gains for 200 Hz (python -m sim.tune)
    api.save(tuned)                                  # results/<name>/tuned.toml, tune.md, ...
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from codegen import export
from codegen import scenario as _scenario_file
from codegen.atomic import check_writable
from codegen.cli import project_folder
from codegen.design import DesignReport, design_report
from codegen.errors import ScenarioError
from codegen.export import ExportOptions, Written
from codegen.scenario import Deployment, Scenario, parse, with_deployment

from .compare import Comparison
from .harness import Harness, build
from .rate import RateSearch
from .simulate import InfeasibleStart, Result, Settings
from .timeseries import TimeSeries

__all__ = ["CampaignRun", "Firmware", "InfeasibleStart", "RateResult", "Result", "Scenario",
           "Settings", "TimeSeries", "campaign", "check", "compare", "firmware", "from_dict",
           "find_rate", "generate", "harness", "load", "save", "simulate", "tune"]


@dataclass(frozen=True)
class RateResult(RateSearch):
    """:class:`~sim.rate.RateSearch` with the deployment it searched with (what rate.json
    records beside the rates), so that :func:`save` writes the same rate.json as the command."""

    deployment: Deployment | None = None


@dataclass(frozen=True)
class Firmware:
    """The Cortex-M4F measurement of one scenario (``python -m sim.firmware``): ``result``
    (per agent and precision), the tools used; :func:`save` writes firmware.json and .md."""

    result: Any  # sim.firmware.pil.ScenarioFirmware
    tools: Any  # sim.firmware.toolchain.Tools

    @property
    def passed(self) -> bool:
        return self.result.passed

    def table(self) -> str:
        """The per-agent table the command prints (firmware.md's)."""
        from .firmware.report import table
        return table(self.result)


@dataclass(frozen=True)
class CampaignRun:
    """A finished campaign (``python -m sim.campaign``): its folder (runs.csv, summary.json,
    summary.md, worst/, figures: written while it ran), the summary and the exit code the
    command would return (0 every run passed, 3 some did not)."""

    folder: Path
    summary: dict
    exit_code: int

    @property
    def passed(self) -> bool:
        return self.exit_code == 0


def load(path: str | Path) -> Scenario:
    """Read and validate one scenario file (``python -m codegen FILE`` reads it the same way)."""
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"load() takes the path of a scenario file, got {type(path).__name__}")
    return _scenario_file.load(path)


def _scenario(scn: Any, function: str) -> Scenario:
    """A Scenario, or the one a file path names; TypeError for anything else."""
    if isinstance(scn, Scenario):
        return _validated(scn)
    if isinstance(scn, str | os.PathLike):
        return load(scn)
    raise TypeError(f"{function}() takes a Scenario (api.load, api.from_dict) or a scenario "
                    f"file path, got {type(scn).__name__}")


def _validated(scn: Scenario) -> Scenario:
    """scn validated again as a loaded file is (a Scenario changed with dataclasses.replace
    skipped every check: a NaN duration, a wrong agent count, a name with a path in it);
    the copy that validation returns, equal to scn when scn was valid."""
    try:
        return scn.replace()
    except ScenarioError:
        raise
    except (ArithmeticError, AttributeError, LookupError, TypeError, ValueError) as exc:
        raise ScenarioError(scn.path, "<api>", f"not a valid Scenario ({type(exc).__name__}: "
                                               f"{exc}); change a Scenario with "
                                               "scn.replace(...), which validates, not "
                                               "dataclasses.replace") from None


def _settings(settings: Any, function: str) -> Settings:
    if settings is None:
        return Settings()
    if not isinstance(settings, Settings):
        raise TypeError(f"{function}(settings=...) takes api.Settings(rtol=..., ...), got "
                        f"{type(settings).__name__}")
    return settings


def from_dict(data: dict[str, Any], name: str = "<api>") -> Scenario:
    """A Scenario from a TOML-shaped dict (docs/scenario-file.md), validated like a file; ``name``
    stands in for the file name in errors."""
    if not isinstance(data, dict):
        raise TypeError(f"from_dict() takes a dict shaped like a scenario file, got "
                        f"{type(data).__name__}")
    return parse(data, name)


def check(scn: Scenario | str | Path) -> DesignReport:
    """The design report of ``python -m codegen --check`` of a Scenario (or a file path):
    constraint kinds, the initial constraint, the gain condition and Lemma 1 (``.text``,
    ``.feasible``, ``.warnings``)."""
    return design_report(_scenario(scn, "check"))


def generate(scn: Scenario, out: Path | None = None, *, real: str = "double",
             alpha_dot: str = "taylor", prefix: str = "", controller: str = "edge") -> Written:
    """Write the scenario's C into ``out/<name>/`` (default: generated/ in the working
    folder), as ``python -m codegen`` does; returns the folder and the files written."""
    options = ExportOptions(alpha_dot, real, prefix, controller)
    return export.write(export.generate(_scenario(scn, "generate"), options),
                        out or project_folder("generated"))


def harness(scn: Scenario, *, real: str = "double", controller: str = "edge",
            build_root: Path | None = None, generated_root: Path | None = None) -> Harness:
    """The compiled closed-loop library of the scenario's controllers (built once per
    controller set, content-keyed): pass it to :func:`simulate` to run many initial states,
    parameters or deployments without compiling again."""
    build_root = check_writable(build_root or project_folder("build"), "build_root=")
    return build(_scenario(scn, "harness"), generated_root or project_folder("generated"),
                 build_root, ExportOptions(real=real, controller=controller))


def _deployed(scn: Scenario, continuous: bool, **deployment: Any) -> Scenario:
    """scn with the deployment arguments applied as the command-line flags are."""
    noise = deployment.get("noise")
    if noise is not None:
        if isinstance(noise, str) or not hasattr(noise, "__iter__"):
            raise ScenarioError("<api>", "noise=", f"must be a sequence of {scn.order} "
                                f"standard deviations (x_1 .. x_n), got {noise!r}")
        deployment["noise"] = list(noise)
    return with_deployment(scn, deployment, continuous, api=True)


def simulate(scn: Scenario, *, rate: float | None = None, real: str | None = None,
             noise: tuple[float, ...] | None = None, delay: int | None = None,
             u_max: float | None = None, seed: int | None = None, continuous: bool = False,
             controller: str | None = None, force: bool = False,
             settings: Settings | None = None, compiled: Harness | None = None) -> Result:
    """One verified run (``python -m sim``): continuous time, or sampled when the scenario
    has a [deployment] table or ``rate`` is given (the other deployment arguments override
    the table, as the command-line flags do). Raises InfeasibleStart for an infeasible start
    unless ``force``. The Result has ``passed``, ``outcome``, ``checks``, ``summary`` (the
    report's keys) and ``series()`` (the time series)."""
    for name, flag in (("force", force), ("continuous", continuous)):
        if not isinstance(flag, bool):  # bool("no") is True
            raise TypeError(f"simulate({name}=...) takes True or False, got {flag!r}")
    if controller is not None and not isinstance(controller, str):
        raise TypeError(f"simulate(controller=...) takes 'edge' or 'consensus', got "
                        f"{controller!r}")
    scn = _deployed(_scenario(scn, "simulate"), continuous, rate=rate, real=real, noise=noise,
                    delay=delay, u_max=u_max, seed=seed)
    settings = _settings(settings, "simulate")
    settings = dataclasses.replace(settings, force=force or settings.force)
    if compiled is not None and not isinstance(compiled, Harness):
        raise TypeError(f"simulate(compiled=...) takes the Harness of api.harness(), got "
                        f"{type(compiled).__name__}")
    from .simulate import run

    if compiled is None:
        compiled = harness(scn, real=scn.real, controller=controller or "edge")
    elif controller is not None and controller != compiled.options.controller:
        raise ValueError(f"controller={controller!r}, but the compiled harness holds the "
                         f"{compiled.options.controller!r} controller")
    return run(scn, settings, harness=compiled)


def find_rate(scn: Scenario, *, real: str | None = None, noise: tuple[float, ...] | None = None,
              delay: int | None = None, u_max: float | None = None, seed: int | None = None,
              settings: Settings | None = None) -> RateSearch:
    """The smallest sample rate in 10 Hz..100 kHz at which every check passes
    (``python -m sim --find-rate``): ``.min_rate_hz``, ``.bracket``, ``.tried``."""
    from .rate import find_rate as search

    scn = _deployed(_scenario(scn, "find_rate"), False, rate=1.0, real=real, noise=noise,
                    delay=delay, u_max=u_max, seed=seed)
    assert scn.deployment is not None
    from .rate import HIGHEST_HZ

    for error in _scenario_file.search_errors(scn, HIGHEST_HZ, "find_rate()"):
        raise error
    settings = _settings(settings, "find_rate")
    from .simulate import infeasible_message

    if scn.initial_violations() and not settings.force:
        raise InfeasibleStart(scn.path, "initial.positions", infeasible_message(scn))
    compiled = harness(scn, real=scn.deployment.real)
    found = search(scn, scn.deployment, settings, compiled)
    return RateResult(**{f.name: getattr(found, f.name) for f in dataclasses.fields(found)},
                      deployment=scn.deployment)


def compare(scn: Scenario, *, rate: float | None = None, real: str | None = None,
            noise: tuple[float, ...] | None = None, delay: int | None = None,
            u_max: float | None = None, seed: int | None = None, continuous: bool = False,
            settings: Settings | None = None) -> Comparison:
    """Both controllers on the scenario (``python -m sim --compare``), in continuous time or
    sampled like :func:`simulate` (the scenario's [deployment], overridden by the deployment
    arguments); ``.as_dict()`` is comparison.json, :func:`save` writes both reports and the
    comparison."""
    from .compare import compare as both
    from .simulate import infeasible_message

    if not isinstance(continuous, bool):
        raise TypeError(f"compare(continuous=...) takes True or False, got {continuous!r}")
    scn = _deployed(_scenario(scn, "compare"), continuous, rate=rate, real=real, noise=noise,
                    delay=delay, u_max=u_max, seed=seed)
    settings = _settings(settings, "compare")
    if scn.initial_violations() and not settings.force:
        raise InfeasibleStart(scn.path, "initial.positions", infeasible_message(scn))
    return both(scn, settings, {c: harness(scn, real=scn.real, controller=c)
                                for c in ("edge", "consensus")})


def firmware(scn: Scenario, *, agents: list[int] | None = None, real: str | None = None,
             build_root: Path | None = None, generated_root: Path | None = None) -> Firmware:
    """Every agent (or ``agents``) cross-compiled for a Cortex-M4F, run on QEMU's emulated
    board, checked against the host and sized (``python -m sim.firmware``), in both precisions
    or in ``real``. Needs the GNU Arm toolchain and QEMU (RuntimeError saying which are
    missing, with the install command)."""
    from .firmware import pil, toolchain

    scn = _scenario(scn, "firmware")
    if real is not None and real not in pil.REALS:
        raise ScenarioError("<api>", "real=", f"must be one of {', '.join(pil.REALS)}, got "
                                             f"{real!r}")
    if agents is not None:
        if (not isinstance(agents, list | tuple)
                or not all(isinstance(a, int) and not isinstance(a, bool) for a in agents)):
            raise TypeError(f"firmware(agents=...) takes a list of agent numbers, got "
                            f"{agents!r}")
        wrong = [a for a in agents if not 1 <= a <= scn.agents]
        if wrong:
            raise ScenarioError(scn.path, "agents=", f"agent(s) {wrong} out of range; agents "
                                                     f"are 1..{scn.agents}")
        agents = sorted(set(agents))
    build_root = check_writable(build_root or project_folder("build"), "build_root=")
    generated_root = generated_root or project_folder("generated")
    try:
        tools = toolchain.ensure(log=lambda _message: None)
    except toolchain.ToolchainMissing as exc:
        raise RuntimeError(str(exc)) from None
    recording = pil.closed_loop(scn, generated_root, build_root)
    result = pil.measure(scn, tools, build_root, recording, agents,
                         (real,) if real else tuple(pil.REALS))
    return Firmware(result, tools)


def campaign(file: str | Path, *, runs: int | None = None, workers: int | None = None,
             scheduler: str | None = None, out: Path | None = None,
             generated_root: Path | None = None, build_root: Path | None = None,
             resume: bool = False) -> CampaignRun:
    """A Monte-Carlo campaign (``python -m sim.campaign``), run to its end: it writes
    ``out/<name>/`` as it runs (so that an interrupted one can ``resume``), exactly the files
    of the command. Bad input raises ScenarioError before anything runs; an interrupt
    KeyboardInterrupt (the rows done are kept)."""
    from .campaign.__main__ import main
    from .campaign.spec import load as load_campaign

    if not isinstance(file, str | os.PathLike):
        raise TypeError(f"campaign() takes the path of a campaign file, got "
                        f"{type(file).__name__}")
    argv = [str(file)]
    for flag, value in (("--runs", runs), ("--workers", workers), ("--scheduler", scheduler),
                        ("--out", out), ("--generated", generated_root),
                        ("--build", build_root)):
        if value is not None:
            argv += [flag, str(value)]
    if resume:
        argv.append("--resume")
    name = load_campaign(file).name  # validates the file first (ScenarioError)
    try:
        code = main(argv)
    except SystemExit as exc:  # an argument argparse refuses (e.g. runs=0)
        raise ScenarioError("<api>", "campaign()", f"a bad argument in {argv[1:]}") from exc
    if code == 130:
        raise KeyboardInterrupt
    folder = Path(out or project_folder("results")) / name
    if code not in (0, 3):
        raise RuntimeError(f"the campaign stopped (exit {code}); the rows done are in "
                           f"{folder / 'runs.csv'}")
    summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    return CampaignRun(folder, summary, code)


def tune(scn: Scenario, *, rate: float | None = None, real: str | None = None,
         noise: tuple[float, ...] | None = None, delay: int | None = None,
         u_max: float | None = None, seed: int | None = None, budget: int | None = None,
         workers: int | None = None, campaign: str | Path | None = None,
         settings: Settings | None = None, progress=None):
    """Choose the gains (and, where the scenario's [tune] table allows, the funnel) for one
    deployment (``python -m sim.tune``): the scenario's [deployment] overridden by the
    arguments as the flags do, ``budget`` candidates (default tune.budget), ``seed`` (default
    the deployment's), ``workers`` threads (default 2), ``campaign`` a campaign file whose
    starts must all pass, ``progress(trial, search)`` after every candidate. Returns a
    :class:`sim.tune.Tuning` (``.passed``, ``.tuned``, ``.before``, ``.after``, ``.binding``,
    ``.trials``); :func:`save` writes tuned.toml, tune.json, tune.md and the figures. An
    interrupt ends the search with the best design so far (``.interrupted``)."""
    from .simulate import infeasible_message
    from .tune import tune as search

    scn = _scenario(scn, "tune")
    if rate is None and scn.deployment is None:
        raise ScenarioError(scn.path, "rate=", "the target deployment needs a sample rate: "
                                               "give rate= (or a [deployment] table)")
    scn = _deployed(scn, False, rate=rate, real=real, noise=noise, delay=delay, u_max=u_max,
                    seed=seed)
    for name, value, low in (("budget", budget, 1), ("workers", workers, 1)):
        if value is not None and (not isinstance(value, int) or isinstance(value, bool)
                                  or value < low):
            raise ScenarioError("<api>", f"{name}=", f"must be an integer >= {low}, got "
                                                     f"{value!r}")
    why = infeasible_message(scn)
    if why:
        raise InfeasibleStart(scn.path, "initial.positions", why)
    spec = None
    if campaign is not None:
        from .campaign.spec import load as load_campaign

        spec = load_campaign(campaign)
    build_root = check_writable(project_folder("build"), "build_root=")
    return search(scn, _settings(settings, "tune"), budget=budget, seed=seed, workers=workers,
                  build=build_root, generated=project_folder("generated"), campaign=spec,
                  progress=progress)


def save(result: Result | Comparison | RateResult | Firmware | CampaignRun,
         out: Path | None = None, figures: bool = True, gif: bool = False,
         full_timeseries: bool = False) -> Path:
    """Write the run's report, time series and figures into ``out/<name>/`` (default: results/
    in the working folder), as ``python -m sim`` does: the formation GIF only with ``gif``,
    every point of the time series only with ``full_timeseries``; returns the folder."""
    from . import report

    out = Path(out or project_folder("results"))
    if isinstance(result, Result):
        return report.write(result, out, figures=figures, gif=gif,
                            full_timeseries=full_timeseries)
    if isinstance(result, Comparison):
        from . import compare as comparison

        for run in result.results.values():
            if run is not None:
                report.write(run, out, figures=figures, gif=gif,
                             full_timeseries=full_timeseries)
        return comparison.write(result, out, figures=figures)
    if isinstance(result, RateResult) and result.deployment is not None:
        return _save_rate(result, out, figures)
    if isinstance(result, Firmware):
        from .firmware import report as firmware_report

        return firmware_report.write(result.result, result.tools, out)
    if isinstance(result, CampaignRun):
        return result.folder  # written while it ran
    from .tune import Tuning

    if isinstance(result, Tuning):
        from .tune.report import write as write_tuning

        return write_tuning(result, out, figures=figures)
    raise TypeError(f"save() takes the Result of api.simulate(), or what api.compare, "
                    f"find_rate, firmware, campaign or tune returned, got "
                    f"{type(result).__name__}")


def _save_rate(search: RateResult, out: Path, figures: bool) -> Path:
    """rate.json (and rate.png) into out/<name>/, as ``python -m sim --find-rate`` does."""
    from codegen.atomic import RESULTS, check_output, write_file

    check_output(out, search.scenario, RESULTS)
    folder = out / search.scenario
    folder.mkdir(parents=True, exist_ok=True)
    write_file(folder / "rate.json", (json.dumps(search.as_dict(search.deployment), indent=2,
                                                 allow_nan=False) + "\n").encode())
    if figures:
        import matplotlib.pyplot as plt

        from .rate import rate_figure

        fig = rate_figure(search)
        fig.savefig(folder / ".rate.png.tmp", dpi=110, format="png")
        plt.close(fig)
        (folder / ".rate.png.tmp").replace(folder / "rate.png")
    return folder


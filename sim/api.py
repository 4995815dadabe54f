"""The Python API: everything the command lines do, for notebooks and scripts.

Every function validates like the command line: a bad value raises
:class:`~codegen.errors.ScenarioError` (a ``ValueError`` naming the file or ``<api>``, the key
and what is allowed), an infeasible start raises :class:`~sim.simulate.InfeasibleStart` unless
``force=True``. Outputs go where the command lines put them by default (the project's
``generated/``, ``results/``, ``build/`` when run from its checkout).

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
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from codegen import export
from codegen import scenario as _scenario_file
from codegen.atomic import check_writable
from codegen.cli import project_folder
from codegen.design import DesignReport, design_report
from codegen.errors import ScenarioError
from codegen.export import ExportOptions, Written
from codegen.scenario import Scenario, parse, with_deployment

from .compare import Comparison
from .harness import Harness, build
from .rate import RateSearch
from .simulate import InfeasibleStart, Result, Settings
from .timeseries import TimeSeries

__all__ = ["InfeasibleStart", "Result", "Scenario", "Settings", "TimeSeries", "check",
           "compare", "from_dict", "find_rate", "generate", "harness", "load", "save",
           "simulate"]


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
    """A Scenario from a TOML-shaped dict (SPEC section 1), validated like a file; ``name``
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
    """Write the scenario's C into ``out/<name>/`` (default: the project's generated/), as
    ``python -m codegen`` does; returns the folder and the files written."""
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
    return search(scn, scn.deployment, settings, compiled)


def compare(scn: Scenario, *, settings: Settings | None = None) -> Comparison:
    """Both controllers on the scenario (``python -m sim --compare``); ``.as_dict()`` is
    comparison.json."""
    from .compare import compare as both
    from .simulate import infeasible_message

    scn = _scenario(scn, "compare")
    settings = _settings(settings, "compare")
    if scn.initial_violations() and not settings.force:
        raise InfeasibleStart(scn.path, "initial.positions", infeasible_message(scn))
    return both(scn, settings, {c: harness(scn, real=scn.real, controller=c)
                                for c in ("edge", "consensus")})


def save(result: Result, out: Path | None = None, figures: bool = True) -> Path:
    """Write the run's report, time series and figures into ``out/<name>/`` (default: the
    project's results/); returns the folder."""
    from . import report

    if not isinstance(result, Result):
        raise TypeError(f"save() takes the Result of api.simulate(), got "
                        f"{type(result).__name__}")
    return report.write(result, out or project_folder("results"), figures=figures)


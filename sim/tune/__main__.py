"""python -m sim.tune: choose the gains (and, where allowed, the funnel) for one deployment.

Searches the ranges of the scenario's [tune] table with CMA-ES; every candidate is judged by
the real checks, cheapest first (the gain condition, the steady-state spectral radius at the
target rate, the predicted noise margin, the compiled C in the sampled loop, optionally a
campaign). Writes OUT/<name>/tuned.toml, tune.json, tune.md and figures. Exit codes: 0 a
design passed; 2 bad input, nothing written; 3 nothing in the ranges passes (the binding
check is named); 130 interrupted (the best design so far is kept in tuned.toml, or none;
SIGTERM and SIGHUP: 128 + the signal).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from codegen import export
from codegen.atomic import RESULTS, check_output, check_writable
from codegen.cli import (
    Parser,
    folder,
    folder_errors,
    integer,
    overlap_errors,
    print_errors,
    project_folder,
    run_main,
)
from codegen.errors import ScenarioError
from codegen.scenario import DEPLOYMENT_KEYS, MAX_TUNE_BUDGET, Scenario, load, with_deployment

from ..__main__ import _negative_noise, _workers, deployment_flags, failure_text
from ..simulate import Settings, infeasible_message


def parser() -> Parser:
    """The command line of python -m sim.tune."""
    p = Parser(prog="python -m sim.tune", description=__doc__.split("\n\n")[0],
               epilog="Exit codes: 0 a design passed; 2 bad input; 3 nothing in the ranges "
                      "passes; 130 interrupted (best so far kept). The [tune] table, the "
                      "objective and the outputs: docs/tuning.md (in the edgeform "
                      "repository).")
    p.add_argument("file", type=Path, metavar="FILE.toml")
    dep = p.add_argument_group("the target deployment (flags override the file's "
                               "[deployment] table; --rate or the table is needed)")
    deployment_flags(dep, seed="the noise stream of the target deployment and the "
                               "optimizer's (default: the deployment's seed)")
    s = p.add_argument_group("search")
    s.add_argument("--budget", type=integer("--budget", 1), metavar="N",
                   help="candidates to compile and run (default: tune.budget, else 20); "
                        "those the cheap checks stop count up to 25 times that")
    s.add_argument("--workers", type=_workers, metavar="K",
                   help="candidates compiled and run at once (default 2)")
    s.add_argument("--campaign", type=Path, metavar="CAMPAIGN.toml",
                   help="also require every start of this campaign to pass (on Dask; the "
                        "campaign's scenario must have FILE's controllers)")
    f = p.add_argument_group("folders")
    f.add_argument("--out", type=folder("--out"), default=None,
                   help="parent folder; writes OUT/<name>/ (default: results/)")
    f.add_argument("--generated", type=folder("--generated"), default=None,
                   help="generated C of the design as it is, when current (default: "
                        "generated/)")
    f.add_argument("--build", type=folder("--build"), default=None,
                   help="build cache (default: build/); the candidates' C is built in a "
                        "temporary folder inside it, removed at the end")
    f.add_argument("--no-figures", action="store_true", help="write no PNG figures")
    return p


def prepare(args: argparse.Namespace) -> tuple[Scenario, object]:
    """The scenario at its target deployment and the campaign, every input checked."""
    flags = {k: getattr(args, k) for k in DEPLOYMENT_KEYS}
    scn = load(args.file)
    if flags["rate"] is None and scn.deployment is None:
        raise ScenarioError(str(args.file), "--rate", "the target deployment needs a sample "
                                                      "rate: give --rate HZ (or a "
                                                      "[deployment] table)")
    scn = with_deployment(scn, flags)
    if scn.deployment is None:
        scn = with_deployment(scn, {"rate": flags["rate"]})
    if args.budget is not None and args.budget > MAX_TUNE_BUDGET:
        raise ScenarioError("command line", "--budget", f"must be <= {MAX_TUNE_BUDGET}, got "
                                                        f"{args.budget}")
    why = infeasible_message(scn)
    if why:
        raise ScenarioError(scn.path, "initial.positions", why.replace(" (or run with "
                                                                      "--force)", ""))
    campaign = None
    if args.campaign is not None:
        from ..campaign.spec import load as load_campaign

        campaign = load_campaign(args.campaign)
        mine = export.ExportOptions()
        if export.controller_key(campaign.scenario, mine) != export.controller_key(scn, mine):
            raise ScenarioError(str(args.campaign), "scenario",
                                f"its scenario {campaign.scenario.name!r} has other "
                                f"controllers than {scn.name!r}: a tuning's campaign starts "
                                "from FILE's design")
    errors = folder_errors(None, args.build) + overlap_errors(args.out, args.build, [scn.name])
    if errors:
        print_errors(errors[1:])
        raise errors[0]
    check_writable(args.out, "--out")
    check_output(args.out, scn.name, RESULTS)
    return scn, campaign


def _faster(check: dict) -> str:
    rate = (check.get("failed_check") or {}).get("rate_hz")
    return f" (sampled faster, at {rate:g} Hz)" if rate is not None else ""


def _values(values: dict) -> str:
    return " ".join(f"{k}={v:.4g}" for k, v in values.items())


def progress(trial, state) -> None:
    """One console line per candidate."""
    seconds = sum(trial.seconds.values())
    if trial.passed:
        what = (f"passed  margin {trial.checks['run']['min_normalized_margin']:.4g}  peak |u| "
                f"{trial.checks['run']['max_abs_u']:.4g}  objective {trial.objective:.5g}"
                + ("  (best)" if state.best == trial.index else ""))
    else:
        c = trial.checks[trial.failed]
        what = {"gain_condition": lambda: f"c_2 {c['c_2']:.4g} <= {c['needed']:.4g}",
                "spectral_radius": lambda: f"{c['value']:.4g} >= {c['limit']:g}",
                "noise": lambda: f"{c['margin_in_std']:.3g} std < {c['needed']:g}",
                "run": lambda: failure_text(c.get("failed_check")) + _faster(c),
                "campaign": lambda: f"{c['passed_fraction']:.1%} of the starts pass",
                }[trial.failed]()
        what = f"stopped by {trial.failed}: {what}"
    print(f"  {trial.index:4d}  {_values(trial.values)}  {what}  ({seconds:.2f} s)",
          flush=True)


def _row(label: str, a) -> str:
    if a is None:
        return f"  {label:7} -"
    rate = f"{a.certified_rate_hz:.5g} Hz" if a.certified_rate_hz else "none up to 100 kHz"
    noise = (f", noise margin {a.noise_margin_in_std:.3g} std"
             if a.noise_margin_in_std is not None else "")
    camp = (f", campaign {a.campaign_pass_fraction:.1%}"
            if a.campaign_pass_fraction is not None else "")
    return (f"  {label:7} {'passes' if a.passed else 'FAILS '} at the target; certified rate "
            f"{rate}; min normalized margin {a.min_normalized_margin:.4g}; peak |u| "
            f"{a.max_abs_u:.4g}{noise}{camp}")


def main(argv: list[str] | None = None) -> int:
    """Tune one scenario for one deployment; returns the exit code."""
    from . import tune
    from .report import write

    args = parser().parse_args(_negative_noise(sys.argv[1:] if argv is None else argv))
    args.out = args.out or project_folder("results")
    args.generated = args.generated or project_folder("generated")
    args.build = args.build or project_folder("build")
    try:
        scn, campaign = prepare(args)
    except ScenarioError as exc:
        print_errors([exc])
        return 2
    dep = scn.deployment
    print(f"sim.tune {scn.name}: for {dep.rate:g} Hz, {dep.real}, noise {list(dep.noise)}, "
          f"delay {dep.delay}, " + ("no saturation" if dep.u_max is None
                                    else f"u_max {dep.u_max:g}"), flush=True)
    start = time.perf_counter()
    tuning = tune(scn, Settings(), budget=args.budget, seed=args.seed, workers=args.workers,
                  build=args.build, generated=args.generated, campaign=campaign,
                  progress=progress, log=lambda text: print(f"  {text}", flush=True))
    folder = write(tuning, args.out, figures=not args.no_figures)
    print(_row("before", tuning.before))
    print(_row("after", tuning.after))
    cost = tuning.cost()
    print(f"  {cost['trials']} candidates in {cost['wall_time_s']:.1f} s ({cost['compiled']} "
          f"compiled and run: {cost['build_s'] or 0:.2f} s to generate and compile, "
          f"{cost['run_s'] or 0:.2f} s to run, median); all in {time.perf_counter() - start:.1f}"
          f" s; wrote {folder}/tune.md, tune.json"
          + (", tuned.toml" if tuning.passed else "")
          + ("" if args.no_figures else " and figures"))
    if tuning.interrupted:
        print("interrupted: " + (f"the best design so far is in {folder / 'tuned.toml'}"
                                 if tuning.passed else "no candidate had passed; no "
                                 "tuned.toml"), file=sys.stderr)
        return 128 + (tuning.state.signal or 2)  # 130 for SIGINT, as every command
    if not tuning.passed:
        b = tuning.binding
        print(f"  no candidate passed: binding check {b['check']}: {b['detail']}; "
              f"{b['suggestion']}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))

"""python -m sim: verified closed-loop simulation with the compiled C controllers in the loop.

Continuous time by default; sampled as a robot's firmware runs it (zero-order hold, float32,
noise, delay, saturation) with --rate or a [deployment] table; --find-rate searches the
smallest safe sample rate. Exit codes: 0 every check passed; 2 bad input (every bad file of a
batch is reported, and nothing is written); 3 a run failed a check (its report is written).
"""

from __future__ import annotations

import argparse
import io
import re
import sys
import time
from pathlib import Path

from codegen import export
from codegen.atomic import RESULTS, check_output, check_writable
from codegen.cli import (
    Parser,
    duplicate_names,
    folder,
    folder_errors,
    integer,
    number,
    overlap_errors,
    print_errors,
    project_folder,
    run_main,
)
from codegen.errors import ScenarioError
from codegen.scenario import (
    DEPLOYMENT_KEYS,
    REALS,
    Scenario,
    load,
    search_errors,
    with_deployment,
)

from .simulate import (
    ATOL_MIN,
    AUTO_PROBE_STEPS,
    INTEGRATORS,
    RTOL_RANGE,
    Settings,
    infeasible_message,
)
from .timeseries import SAVED_POINTS


def _noise(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--noise must be comma-separated numbers S1,..,Sn "
                                         f"(one std per order), got {text!r}") from None


def _hz(value: float | None) -> str:
    return "-" if value is None else f"{value:.6g}"


def _workers(text: str) -> int:
    from .campaign.__main__ import workers
    return workers(text)


_NUMBERS = re.compile(r"-[0-9.eE+-]*(?:,[0-9.eE+-]*)*")


def _negative_noise(argv: list[str]) -> list[str]:
    """``--noise -1,0`` read as ``--noise=-1,0`` (argparse would take -1,0 for an option and
    say only "expected one argument"); the value is then checked like any other."""
    out: list[str] = []
    for arg in argv:
        if out and out[-1] == "--noise" and _NUMBERS.fullmatch(arg):
            out[-1] = f"--noise={arg}"
        else:
            out.append(arg)
    return out


def deployment_flags(group, seed: str = "noise stream") -> None:
    """--rate, --real, --noise, --delay, --u-max and --seed (the keys of [deployment]), as
    python -m sim and python -m sim.tune read them."""
    group.add_argument("--rate", type=number("--rate"), metavar="HZ",
                       help="sample rate in Hz: each agent samples, computes u and holds it")
    group.add_argument("--real", choices=REALS, help="precision of the controllers in the loop")
    group.add_argument("--noise", type=_noise, metavar="S1,..,Sn",
                       help="std of Gaussian noise on every measured x_{j,q}, one per order q")
    group.add_argument("--delay", type=integer("--delay"), metavar="K",
                       help="neighbours' states arrive K samples late")
    group.add_argument("--u-max", type=number("--u-max"), metavar="U",
                       help="per-axis saturation |u| <= U")
    group.add_argument("--seed", type=integer("--seed"), metavar="S", help=seed)


def parser() -> Parser:
    """The command line of python -m sim."""
    p = Parser(prog="python -m sim", description=__doc__.split("\n\n")[0],
               epilog="Exit codes: 0 every check passed; 2 bad input, nothing written; 3 a "
                      "verification check failed, report written. The scenario file: "
                      "docs/scenario-file.md; the commands and outputs: docs/commands.md and "
                      "docs/outputs.md (in the edgeform repository).")
    p.add_argument("files", nargs="+", type=Path, metavar="FILE.toml")
    out = p.add_argument_group("folders")
    out.add_argument("--out", type=folder("--out"), default=None,
                     help="parent folder; writes OUT/<name>/ (default: results/ in the working "
                          "folder)")
    out.add_argument("--generated", type=folder("--generated"), default=None,
                     help="generated C to use when it is current for the scenario; given "
                          "explicitly, it must be (default: generated/ in the working folder, "
                          "else a fresh export)")
    out.add_argument("--build", type=folder("--build"), default=None,
                     help="cache of exported C and compiled closed-loop libraries, keyed by "
                          "content (default: build/ in the working folder)")
    dep = p.add_argument_group("deployment (sampled runs; flags override the file's "
                               "[deployment] table)")
    deployment_flags(dep)
    dep.add_argument("--continuous", action="store_true",
                     help="continuous time even if the file has a [deployment] table")
    dep.add_argument("--find-rate", action="store_true",
                     help="search the smallest rate in 10 Hz..100 kHz at which every check "
                          "passes, for the simulated window and for ever (the larger of the "
                          "transient and the steady-state rate); writes OUT/<name>/rate.json "
                          "and rate.png")
    ens = p.add_argument_group("ensemble rate (--find-rate --campaign)")
    ens.add_argument("--campaign", type=Path, metavar="CAMPAIGN.toml",
                     help="also find the smallest rate at which every start of this "
                          "campaign passes (each search step one campaign on Dask; the "
                          "campaign's scenario must have FILE's controllers)")
    ens.add_argument("--fraction", type=number("--fraction", maximum=1.0), default=1.0,
                     metavar="F",
                     help="with --campaign: a rate holds when the 95%% Wilson lower bound of "
                          "its pass fraction is >= F (default 1: every run passes)")
    where = ens.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_workers, metavar="K",
                       help="with --campaign: local worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="with --campaign: an existing Dask scheduler")
    ver = p.add_argument_group("verification")
    ver.add_argument("--controller", choices=tuple(export.CONTROLLERS), default="edge",
                     help="edge: the paper's controller (default); consensus: the "
                          "consensus-error baseline (results in OUT/<name>_consensus/)")
    ver.add_argument("--compare", action="store_true",
                     help="run both controllers on the scenario; writes OUT/<name>/"
                          "comparison.md, .json and figures beside both reports")
    ver.add_argument("--no-figures", action="store_true",
                     help="write the report and timeseries.npz only (python -m sim.plot "
                          "draws the figures later)")
    ver.add_argument("--gif", action="store_true",
                     help="also draw formation.gif (slower than every other figure together)")
    ver.add_argument("--full-timeseries", action="store_true",
                     help="keep every recorded point in timeseries.npz (default: "
                          f"{SAVED_POINTS} evenly spaced points plus every extreme)")
    ver.add_argument("--skip-infeasible", action="store_true",
                     help="in a batch, list files whose initial state is infeasible as "
                          "refused and run the others (default: any bad file stops the batch "
                          "with exit 2 before anything runs)")
    ver.add_argument("--force", action="store_true",
                     help="simulate even if the initial state violates the initial "
                          "constraint, and go on past a left bound (exit 3)")
    ver.add_argument("--rtol", type=number("--rtol", minimum=RTOL_RANGE[0], maximum=RTOL_RANGE[1]),
                     default=Settings.rtol, help=f"relative tolerance (default {Settings.rtol:g})")
    ver.add_argument("--atol", type=number("--atol", minimum=ATOL_MIN),
                     default=Settings.atol, help=f"absolute tolerance (default {Settings.atol:g})")
    ver.add_argument("--max-steps", type=integer("--max-steps", 1), default=Settings.max_steps,
                     help="integrator step attempts before a run is given up as undecided "
                          f"(default {Settings.max_steps})")
    ver.add_argument("--integrator", choices=INTEGRATORS, default=Settings.integrator,
                     help="continuous runs: dopri5 (explicit), cvodes (SUNDIALS BDF, for stiff "
                          "loops; needs libsundials-dev) or auto (cvodes when DOPRI5 would "
                          f"take over {AUTO_PROBE_STEPS} steps; default "
                          f"{Settings.integrator})")
    ver.add_argument("--bound-limit", type=number("--bound-limit"), default=None, metavar="L",
                     help="also fail boundedness when |x|, |u| or |theta_hat| reaches L "
                          "(default: no absolute limit; boundedness means finite and not "
                          "growing)")
    return p


def _row(cells: list[str], widths: list[int]) -> str:
    return "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()


def table(head: list[str], rows: list[list[str]]) -> str:
    """A plain-text table with a rule under the head."""
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    return "\n".join(_row(r, widths) for r in [head, ["-" * w for w in widths], *rows])


def prepare(args: argparse.Namespace) -> tuple[list[Scenario], list[ScenarioError]]:
    """Every file loaded, deployment flags applied, names, starts and outputs checked; all
    errors collected (a batch reports every bad file). With --skip-infeasible an infeasible
    start is printed and listed as refused instead."""
    flags = {k: getattr(args, k) for k in DEPLOYMENT_KEYS}
    if args.compare and args.find_rate:
        return [], [ScenarioError("command line", "--compare", "compares two runs, --find-rate "
                                                               "searches a rate: give one")]
    if args.compare and args.controller != "edge":
        return [], [ScenarioError("command line", "--compare", "runs both controllers; leave "
                                                               "out --controller")]
    if args.find_rate:
        if args.continuous:
            return [], [ScenarioError("command line", "--continuous", "--find-rate searches "
                                                                     "the rate of sampled runs; "
                                                                     "leave out --continuous")]
        if flags["rate"] is not None:
            return [], [ScenarioError("command line", "--rate", "--find-rate searches the rate; "
                                                               "leave out --rate")]
        flags["rate"] = 1.0  # validated now, replaced by every rate the search tries
    ensemble = (args.campaign, args.workers, args.scheduler, args.fraction != 1.0)
    if any(v not in (None, False) for v in ensemble) and not (args.find_rate and args.campaign):
        return [], [ScenarioError("command line", "--campaign", "--campaign, --fraction, "
                                  "--workers and --scheduler go with --find-rate --campaign "
                                  "CAMPAIGN.toml")]
    if args.campaign is not None and len(args.files) != 1:
        return [], [ScenarioError("command line", "--campaign", "the ensemble rate is searched "
                                  "for one scenario: give one FILE.toml")]
    scenarios: list[Scenario] = []
    errors: list[ScenarioError] = []
    errors += folder_errors(args.generated if args.explicit_generated else None, args.build)
    for f in args.files:
        try:
            scn = with_deployment(load(f), flags, args.continuous)
            if args.find_rate:
                from .rate import HIGHEST_HZ

                errors += search_errors(scn, HIGHEST_HZ)
            why = infeasible_message(scn, "edge" if args.compare else args.controller)
            if why and not args.force:
                refusal = ScenarioError(scn.path, "initial.positions", why)
                if not args.skip_infeasible:
                    raise refusal
                # refused on purpose: not an error (the batch exits 0 if the rest pass)
                print(f"refused: {refusal}", file=sys.stderr)
                args.refused.append(scn.name)
                continue
            scenarios.append(scn)
        except ScenarioError as exc:
            errors.append(exc)
    errors += duplicate_names(scenarios)
    args.campaign_spec = None
    if args.campaign is not None and scenarios:
        from .campaign.spec import load as load_campaign
        try:
            c = load_campaign(args.campaign)
            mine = export.ExportOptions(controller=args.controller)
            if export.controller_key(c.scenario, mine) != export.controller_key(scenarios[0],
                                                                              mine):
                raise ScenarioError(str(args.campaign), "scenario",
                                    f"its scenario {c.scenario.name!r} ({c.scenario.path}) has "
                                    f"other controllers than {scenarios[0].name!r}: the "
                                    "ensemble rate is searched for the controllers of FILE")
            args.campaign_spec = c
        except ScenarioError as exc:
            errors.append(exc)
    errors += overlap_errors(args.out, args.build, [
        export.ExportOptions(controller=c).folder(scn) for scn in scenarios
        for c in (["edge", "consensus"] if args.compare else [args.controller])])
    try:  # --out once: --compare writes two folders into it
        check_writable(args.out, "--out")
    except ScenarioError as exc:
        return scenarios, [*errors, exc]
    folders = ["edge", "consensus"] if args.compare else [args.controller]
    writers: dict[str, Scenario] = {}  # output folder -> the scenario writing it
    for scn in scenarios:
        for controller in folders:
            name = export.ExportOptions(controller=controller).folder(scn)
            if name in writers and writers[name].name != scn.name:  # same name: said above
                errors.append(ScenarioError(scn.path, "name", f"its results go to "
                                            f"{Path(args.out) / name}, which "
                                            f"{writers[name].path} writes too (--compare "
                                            f"puts the baseline's in <name>_consensus/); "
                                            f"rename one scenario"))
            writers.setdefault(name, scn)
            try:
                check_output(args.out, name, RESULTS)
            except ScenarioError as exc:
                errors.append(exc)
    return scenarios, errors


def _compare(scn: Scenario, args: argparse.Namespace, settings: Settings, harness) -> int:
    from . import compare, report
    from .harness import build

    harnesses = {"edge": harness, "consensus": build(
        scn, args.generated, args.build, export.ExportOptions(
            real=harness.options.real, controller="consensus"))}
    print(f"  integrating both controllers over {scn.duration:g} s ...", end="", flush=True)
    c = compare.compare(scn, settings, harnesses)
    print(" writing the reports and the comparison ...", flush=True)
    for result in c.results.values():
        if result is not None:
            written = report.write(result, args.out, figures=not args.no_figures,
                                   gif=args.gif, full_timeseries=args.full_timeseries)
            print(f"  {written}")
    folder = compare.write(c, args.out, figures=not args.no_figures)
    for row in (c.row(k) for k in compare.CONTROLLERS):
        if not row["simulated"]:
            print(f"  {row['controller']:9}: not simulated ({row['reason']})")
            continue
        left = row["edge_funnel_violations"]
        print(f"  {row['controller']:9}: edge funnels "
              + ("held" if not left else f"LEFT on {len(left)} edge/axis pair(s), first edge "
                 f"{left[0]['edge']} axis {left[0]['axis']} at t = {left[0]['first_t']:.4g} s")
              + (f"; own consensus funnels {'held' if row['consensus_funnels_held'] else 'LEFT'}"
                 if row["consensus_funnels_held"] is not None else "")
              + f"; max |u| {row['max_abs_u']:.4g}, final error "
                f"{row['final_max_abs_error']:.3g}")
    print(f"  wrote {folder / 'comparison.md'}, comparison.json"
          + ("" if args.no_figures else " and figures"))
    edge = c.results["edge"]
    args.rows.append([scn.name, "yes", "yes" if edge.passed else "NO",
                      f"{edge.summary['min_margin']:.4g}",
                      f"{edge.summary['min_normalized_margin']:.3g}",
                      f"{edge.summary['final_max_abs_error']:.3g}",
                      f"{edge.summary['max_abs_u']:.4g}",
                      f"{edge.summary['wall_time_s'] * 1e3:.1f}"])
    return 0 if edge.passed else 3


def _simulate(scn: Scenario, args: argparse.Namespace, settings: Settings, harness) -> int:
    from . import report
    from .simulate import run

    print(f"  integrating {scn.duration:g} s ...", end="", flush=True)
    result = run(scn, settings, harness=harness)
    s = result.summary
    print(f" {s['wall_time_s'] * 1e3:.1f} ms, {s['rhs_evals']} rhs; writing the report"
          f"{'' if args.no_figures else ' and figures'} ...", end="", flush=True)
    folder = report.write(result, args.out, figures=not args.no_figures, gif=args.gif,
                              full_timeseries=args.full_timeseries)
    print(f" {folder}  {'PASSED' if result.passed else 'FAILED'} ({s['outcome']})")
    for c in result.checks:
        print(f"  {'ok  ' if c.passed else 'FAIL'} {c.name}: {c.detail}")
    reduced = report.reduced_note(s, len(result.times), args.full_timeseries)
    if reduced:
        print(f"  note: timeseries.npz keeps {reduced}")
    if scn.deployment is not None and scn.deployment.u_max is not None:
        print(f"  saturated fraction {s['saturated_fraction']:.3g} (share of control samples "
              f"where |u| <= {scn.deployment.u_max:g} clipped an axis)")
    args.rows.append([scn.name, "yes" if s["feasible"] else "no (forced)",
                      "yes" if result.passed else "NO", f"{s['min_margin']:.4g}",
                      f"{s['min_normalized_margin']:.3g}", f"{s['final_max_abs_error']:.3g}",
                      f"{s['max_abs_u']:.4g}", f"{s['wall_time_s'] * 1e3:.1f}"])
    return 0 if result.passed else 3


def failure_text(where: dict | None) -> str:
    """A failed check as a phrase: "bounds failed at t = 4.987 s, edge 1 axis 2" ("" if none)."""
    if not where:
        return ""
    text = f"{where.get('name', 'a check')} failed"
    if isinstance(where.get("t"), float | int):
        text += f" at t = {where['t']:.4g} s"
    place = " ".join(f"{k} {where[k]}" for k in ("agent", "edge", "axis") if k in where)
    return text + (f", {place}" if place else "")


def _find_rate(scn: Scenario, args: argparse.Namespace, settings: Settings, harness) -> int:
    import matplotlib.pyplot as plt

    from .rate import find_rate, rate_figure

    assert scn.deployment is not None
    u_max = scn.deployment.u_max
    print(f"  searching the smallest safe rate in 10 Hz..100 kHz ({scn.deployment.real}, "
          f"noise {list(scn.deployment.noise)}, delay {scn.deployment.delay}, "
          f"{'no saturation' if u_max is None else f'u_max {u_max:g}'}):")

    def progress(t) -> None:
        detail = failure_text(t.failed_check)
        print(f"    {t.rate_hz:>10.5g} Hz  {'passed' if t.passed else 'FAILED':7}  min "
              f"normalized margin {t.min_normalized_margin:9.4g}  max |u| {t.max_abs_u:9.4g}"
              f"  {detail}  ({t.wall_time_s * 1e3:.0f} ms)", flush=True)

    search = find_rate(scn, scn.deployment, settings, harness, progress)
    record = search.as_dict(scn.deployment)
    if args.campaign_spec is not None:
        record = _ensemble(scn, args, settings, search, record)
    from .report import write_rate

    png = None
    if not args.no_figures:  # drawn first: an interrupt while drawing leaves nothing new
        fig = rate_figure(search)
        buf = io.BytesIO()
        fig.savefig(buf, dpi=110, format="png")
        plt.close(fig)
        png = buf.getvalue()
    folder = write_rate(args.out, scn.name, record, harness.key, png)
    if args.campaign_spec is not None:
        ens = record["ensemble"]
        print(f"  ensemble rate ({args.campaign_spec.name}, {args.campaign_spec.runs} starts, "
              f"fraction {args.fraction:g}): "
              + (f"{ens['rate_hz']:.4g} Hz" if ens["rate_hz"] else "none up to 100 kHz")
              + f"; minimum safe rate {_hz(record['min_rate_hz'])} Hz, decided by "
              f"{record['decided_by']}")
        if record["min_rate_hz"] is None:
            return 3
    tried = sorted(search.tried, key=lambda t: t.rate_hz)
    print(table(["rate [Hz]", "passed", "min margin", "min normalized", "max |u|",
                 "failed check"],
                [[f"{t.rate_hz:.5g}", "yes" if t.passed else "no", f"{t.min_margin:.4g}",
                  f"{t.min_normalized_margin:.4g}", f"{t.max_abs_u:.4g}",
                  (t.failed_check or {}).get("name", "-")] for t in tried]))
    if search.min_rate_hz is None and search.transient_rate_hz is not None:
        print(f"  the transient holds from {search.transient_rate_hz:.4g} Hz, but the loop "
              "linearized at the converged formation is unstable at every rate up to 100 kHz "
              f"({search.steady_state['dominant_mode']}); wrote {folder / 'rate.json'}")
        return 3
    if search.min_rate_hz is None:
        undecided = [t for t in tried if t.outcome == "undecided"]
        print(f"  no rate up to 100 kHz passes every check; wrote {folder / 'rate.json'}")
        if undecided:
            print(f"  note: {len(undecided)} of {len(tried)} rates were undecided, not failed "
                  "(the integrator gave up or the step budget ran out: raise --max-steps)",
                  file=sys.stderr)
        return 3
    print(f"  minimum safe rate {search.min_rate_hz:.4g} Hz, decided by the "
          f"{search.decided_by.replace('_', ' ')} (transient {search.transient_rate_hz:.4g} Hz, "
          + (f"steady state {search.steady_state_rate_hz:.4g} Hz; " if
             search.steady_state_rate_hz is not None else
             "no steady-state certificate: the formation moves without settling; ") + "bracket "
          f"{_hz(search.bracket[0])} .. {_hz(search.bracket[1])} Hz); wrote "
          f"{folder / 'rate.json'}"
          + ("" if args.no_figures else " and rate.png"))
    if search.steady_state_rate_hz is None:
        print("  note: without a steady-state certificate this rate holds for the simulated "
              f"{scn.duration:g} s only; a longer mission can need more (a sampled loop that "
              "is unstable below some rate diverges slowly: docs/moving-formations.md)")
    if (search.steady_state_rate_hz is not None
            and search.steady_state_rate_hz > search.transient_rate_hz):
        print(f"  between {search.transient_rate_hz:.4g} and {search.steady_state_rate_hz:.4g} "
              "Hz the transient holds but the steady state is unstable: a longer run leaves "
              "its funnel")
    if search.non_monotone:
        print(f"  warning: pass/fail is not monotone in the rate here: "
              f"{', '.join(f'{r:g} Hz' for r in search.non_monotone)} failed above the found "
              "rate", file=sys.stderr)
        return 3
    args.rows.append([scn.name, f"{search.min_rate_hz:.4g}", f"{search.bracket[0]}",
                      f"{len(search.tried)}"])
    return 0


def _ensemble(scn: Scenario, args: argparse.Namespace, settings: Settings, search,
              record: dict) -> dict:
    """The ensemble search (sim.ensemble) after the single-start one: rate.json's
    ``ensemble``, and the reported rate the largest of the three."""
    from .ensemble import find_ensemble_rate

    c = args.campaign_spec
    print(f"  ensemble: {c.runs} starts of campaign {c.name} per rate, on Dask:", flush=True)

    def progress(step) -> None:
        print(f"    {step.rate_hz:>10.5g} Hz  {'holds' if step.holds else 'FAILS':6} "
              f"{step.passed}/{step.runs} passed (Wilson lower {step.wilson_lower:.3f}"
              + (f", {step.infeasible} infeasible starts" if step.infeasible else "")
              + (f", failed runs {list(step.failed_runs)[:8]}" if step.failed_runs else "")
              + f")  ({step.wall_time_s:.1f} s)", flush=True)

    ens = find_ensemble_rate(c, scn.deployment, settings, args.fraction, args.generated,
                             args.build, args.workers, args.scheduler, progress)
    record["ensemble"] = ens.to_dict()
    rates = {"transient": search.transient_rate_hz, "steady_state": search.steady_state_rate_hz,
             "ensemble": ens.rate_hz}
    if search.min_rate_hz is None or ens.rate_hz is None:
        record["min_rate_hz"] = None
        record["decided_by"] = "ensemble" if ens.rate_hz is None else search.decided_by
    else:
        record["decided_by"] = max(rates, key=lambda k: rates[k] or 0.0)
        record["min_rate_hz"] = max(search.min_rate_hz, ens.rate_hz)
    return record


def main(argv: list[str] | None = None) -> int:
    """Simulate, search rates or compare for every given scenario; returns the exit code."""
    args = parser().parse_args(_negative_noise(sys.argv[1:] if argv is None else argv))
    explicit_generated = args.explicit_generated = args.generated is not None
    args.refused = []
    args.out = args.out or project_folder("results")
    args.generated = args.generated or project_folder("generated")
    args.build = args.build or project_folder("build")
    scenarios, errors = prepare(args)
    if errors:
        print_errors(errors)
        return 2
    from .harness import build

    settings = Settings(rtol=args.rtol, atol=args.atol, force=args.force,
                        max_steps=args.max_steps, bound_limit=args.bound_limit,
                        integrator=args.integrator)
    options = export.ExportOptions(controller=args.controller)
    codes = []
    args.rows = []
    for scn in scenarios:
        real = scn.real
        opts = export.ExportOptions(options.alpha_dot, real, options.prefix, options.controller)
        start = time.perf_counter()
        mode = ("continuous time" if scn.deployment is None else
                f"sampled at {scn.deployment.rate:g} Hz ({real})" if not args.find_rate else
                f"sampled ({real})")
        if scn.plant is not None:
            mode += f"; the plant adds {scn.plant.describe()}"
        print(f"sim {scn.name}: {mode}; compiling {scn.agents} controllers ...", end="",
              flush=True)
        harness = build(scn, args.generated, args.build, opts, explicit_generated)
        print(f" {time.perf_counter() - start:.2f} s ({harness.note})", flush=True)
        run_one = _find_rate if args.find_rate else _compare if args.compare else _simulate
        codes.append(run_one(scn, args, settings, harness))
    if len(scenarios) + len(args.refused) > 1 and (args.rows or args.refused):
        print()
        if args.find_rate:
            rows = args.rows + [[n, "refused", "-", "-"] for n in args.refused]
            print(table(["scenario", "min rate [Hz]", "highest failing [Hz]", "runs"],
                        sorted(rows)))
        else:
            rows = args.rows + [[n, "no", "refused", *["-"] * 5] for n in args.refused]
            print(table(["scenario", "feasible", "passed", "min margin", "min normalized",
                         "final error", "max |u|", "wall [ms]"], sorted(rows)))
    if not scenarios:  # --skip-infeasible refused every file
        return 2
    return 3 if 3 in codes else 0


if __name__ == "__main__":
    sys.exit(run_main(main))

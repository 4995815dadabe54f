"""python -m sim.tune (issue 18): a tuned design passes python -m sim from its own tuned.toml
at the target deployment; the gain condition and the [tune] ranges hold for every candidate
and the returned design; the funnel changes only where [tune] allows it and within its
bounds; the same seed gives the same search; an interrupt keeps a valid tuned.toml of the
best so far or none; a deployment nothing in the ranges meets exits 3 naming the binding
check.

The case is small (three agents on a line, a directed cycle, no regressor, 4 s) and the
budgets are one or two compiled candidates, so each search costs seconds; every search shares
one build cache, so a candidate compiled once is loaded again from it.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest

import sim.tune.__main__ as cli
from codegen import export
from codegen.design import design_report
from codegen.scenario import load, with_deployment
from sim.__main__ import main as sim_main
from sim.simulate import Settings
from sim.tune import STAGES, Space, search

RATE = "400"  # the paper's gains (1, 5) need about 1.7 kHz here; c_1 near 0.1 holds at 400 Hz
CASE = """\
name = "tune_triangle"
description = "three robots on a line, a directed cycle: the tuning tests' small case"

[system]
agents = 3
order = 2
dim = 1

[graph]
directed = true
edges = [[2, 1], [3, 2], [1, 3]]

[formation]
positions = [[0.0], [1.0], [2.0]]

[performance]
function = "sqrt"
delta_lower = 0.3
delta_upper = 0.8
beta0 = 0.8
beta_inf = 0.1
decay = 1.0

[control]
gains = [1.0, 5.0]  # the paper's

[model]
regressor = "none"

[initial]
positions = [[0.1], [1.15], [2.0]]

[simulation]
duration = 4.0

[tune]
gains = [0.05, 50.0]
budget = 2
{extra}"""


def _case(folder: Path, extra: str = "", name: str = "case.toml") -> Path:
    path = folder / name
    path.write_text(CASE.format(extra=extra), encoding="utf-8")
    return path


def _tune(tmp: Path, case: Path, *flags: str) -> int:
    return cli.main([str(case), "--rate", RATE, "--out", str(tmp / "out"), "--build",
                     str(tmp / "build"), "--generated", str(tmp / "none"), *flags])


@pytest.fixture(scope="module")
def tuned(tmp_path_factory) -> tuple[Path, Path, int]:
    """One tuning of the case at 400 Hz: (its folder, the temporary root, exit code)."""
    tmp = tmp_path_factory.mktemp("tune")
    code = _tune(tmp, _case(tmp))  # with the figures
    return tmp / "out" / "tune_triangle", tmp, code


def _record(folder: Path) -> dict:
    return json.loads((folder / "tune.json").read_text(encoding="utf-8"))


def test_a_tuned_design_passes_python_m_sim_from_its_tuned_toml(tuned) -> None:
    folder, tmp, code = tuned
    assert code == 0
    record = _record(folder)
    assert record["passed"] and record["before"]["passed"] is False
    scn = load(folder / "tuned.toml")  # the file is the truth, not the optimizer's memory
    key = export.controller_key(scn, export.ExportOptions())
    assert key == record["tuned_controller_sha256"] != record["controller_sha256"]
    assert scn.deployment is not None and scn.deployment.rate == float(RATE)
    assert sim_main([str(folder / "tuned.toml"), "--rate", RATE, "--out", str(tmp / "rerun"),
                     "--build", str(tmp / "build"), "--no-figures"]) == 0
    report = json.loads((tmp / "rerun" / "tune_triangle" / "report.json").read_text())
    assert report["passed"] and report["controller_sha256"] == key
    assert set(record["files"]) == {"tuned.toml", "tune_history.png", "tune_before_after.png"}
    assert all((folder / f).stat().st_size > 0 for f in record["files"])


def test_the_gain_condition_and_the_ranges_hold_and_the_funnel_is_kept(tuned) -> None:
    folder, tmp, _ = tuned
    record = _record(folder)
    scn = load(folder / "tuned.toml")
    assert design_report(scn).gain_condition_holds
    user = load(_case(tmp, name="again.toml"))
    assert scn.performance == user.performance  # [tune] allows no funnel change here
    for trial in record["trials"]:
        for name, value in trial["values"].items():
            assert 0.05 <= value <= 50.0, (trial["index"], name, value)
        if trial["failed"] != "gain_condition":  # every candidate judged further met it
            assert trial["checks"]["gain_condition"]["passed"]
    assert record["best"] == {k: pytest.approx(v) for k, v in
                              zip(("c_1", "c_2"), scn.gains, strict=True)}
    text = (folder / "tuned.toml").read_text(encoding="utf-8")
    assert text.startswith("# tuned by python -m sim.tune") and "# the paper's" in text
    assert "[tune]" in text and text.splitlines().count("[deployment]") == 1


def test_the_funnel_changes_only_within_the_bounds_it_is_allowed(tmp_path: Path) -> None:
    case = _case(tmp_path, "decay = [0.5, 0.8]\n")  # the user's decay 1.0 lies outside
    scn = with_deployment(load(case), {"rate": float(RATE)})
    space = Space.of(scn)
    assert space.names == ("c_1", "c_2", "decay")
    state = search(scn, space, 1, 0, 1, Settings(), tmp_path / "build")
    for trial in state.trials:
        assert 0.5 <= trial.values["decay"] <= 0.8
        cand = space.apply(scn, list(trial.values.values()))
        assert all(p.decay == trial.values["decay"] for p in cand.performance)
        assert all(p.beta_inf == 0.1 for p in cand.performance)  # not allowed: kept


def test_the_same_seed_gives_the_same_search(tuned) -> None:
    folder, tmp, _ = tuned
    record = _record(folder)
    scn = with_deployment(load(_case(tmp, name="same.toml")), {"rate": float(RATE)})
    again = search(scn, Space.of(scn), 2, 0, 1, Settings(), tmp / "build")  # one worker
    assert [t.values for t in again.trials] == [t["values"] for t in record["trials"]]
    assert [t.failed for t in again.trials] == [t["failed"] for t in record["trials"]]
    assert [t.objective for t in again.trials] == [t["objective"] for t in record["trials"]]
    other = search(scn, Space.of(scn), 1, 7, 1, Settings(), tmp / "build")
    assert [t.values for t in other.trials[1:3]] != [t.values for t in again.trials[1:3]]


def _interrupt_after(monkeypatch, count: int) -> None:
    """Ctrl-C as the search sees it, after ``count`` candidates were judged."""
    seen: list[int] = []
    real = cli.progress

    def progress(trial, state) -> None:
        real(trial, state)
        seen.append(trial.index)
        if len(seen) >= count:
            raise KeyboardInterrupt

    monkeypatch.setattr(cli, "progress", progress)


def test_an_interrupt_keeps_the_best_so_far_in_a_valid_tuned_toml(tuned, tmp_path, monkeypatch
                                                                  ) -> None:
    folder, tmp, _ = tuned
    first = next(t["index"] for t in _record(folder)["trials"] if t["passed"])
    case = _case(tmp_path)
    _interrupt_after(monkeypatch, first + 1)
    out = tmp_path / "out" / "tune_triangle"
    assert cli.main([str(case), "--rate", RATE, "--out", str(tmp_path / "out"), "--build",
                     str(tmp / "build"), "--generated", str(tmp / "none"),
                     "--no-figures"]) == 130
    record = _record(out)
    assert record["interrupted"] and record["best_trial"] == first
    assert len(record["trials"]) == first + 1
    scn = load(out / "tuned.toml")
    assert export.controller_key(scn, export.ExportOptions()) == record[
        "tuned_controller_sha256"]
    # interrupted before anything passed: no tuned.toml, not even the previous one
    _interrupt_after(monkeypatch, 1)
    assert cli.main([str(case), "--rate", RATE, "--out", str(tmp_path / "out"), "--build",
                     str(tmp / "build"), "--generated", str(tmp / "none"),
                     "--no-figures"]) == 130
    assert not (out / "tuned.toml").exists()
    assert _record(out)["interrupted"] and _record(out)["best_trial"] is None


def test_a_deployment_nothing_in_the_ranges_meets_exits_3_naming_the_binding_check(
        tmp_path: Path, capsys) -> None:
    # gains where the loop is stable at 400 Hz; 2 cm of position noise against a final
    # funnel of -0.03 .. +0.08: no gain keeps five standard deviations of margin
    case = _case(tmp_path, "").read_text().replace("gains = [0.05, 50.0]",
                                                   "gains = [[0.06, 0.15], [30.0, 50.0]]")
    (tmp_path / "case.toml").write_text(case)
    code = _tune(tmp_path, tmp_path / "case.toml", "--noise", "0.02,0", "--no-figures")
    err = capsys.readouterr().err
    assert code == 3
    assert "binding check noise" in err and re.search(r"sense to about [0-9.e-]+ std", err)
    record = _record(tmp_path / "out" / "tune_triangle")
    assert record["binding"]["check"] == "noise" and not record["passed"]
    assert not (tmp_path / "out" / "tune_triangle" / "tuned.toml").exists()
    assert all(t["failed"] in STAGES[:3] for t in record["trials"])
    assert tomllib.loads(case)["tune"]["budget"] == 2


@pytest.mark.parametrize(("table", "key", "message"), [
    ("gains = [2.0, 1.0]", "tune.gains", "low <= high"),
    ("gains = [[0.1, 1.0]]", "tune.gains", "n = 2 ranges"),
    ("beta_inf = [0.05, 0.9]", "tune.beta_inf[2]", "smallest beta0"),
    ("decay = [0.0, 1.0]", "tune.decay[1]", "must be > 0"),
    ("spectral_radius = 1.5", "tune.spectral_radius", "(0, 1]"),
    ("budget = 0", "tune.budget", ">= 1"),
    ("rate = 100.0", "tune.rate", "unknown key"),
])
def test_a_bad_tune_table_is_refused_naming_its_key(tmp_path: Path, table: str, key: str,
                                                    message: str) -> None:
    from codegen.errors import ScenarioError

    text = CASE.format(extra="").replace("gains = [0.05, 50.0]\nbudget = 2", table)
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(ScenarioError) as info:
        load(tmp_path / "bad.toml")
    assert f": {key}: " in str(info.value) and message in str(info.value)


def test_the_api_needs_a_rate_and_keeps_the_tune_table(tmp_path: Path) -> None:
    from codegen.errors import ScenarioError
    from sim import api

    scn = load(_case(tmp_path))
    with pytest.raises(ScenarioError, match="rate="):
        api.tune(scn)
    assert scn.replace(gains=(0.5, 9.0)).tune == scn.tune  # a validated copy keeps [tune]

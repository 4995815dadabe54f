"""Issue 20: lighter outputs (the GIF only when asked, a decimated timeseries.npz that keeps
every extreme, the full one on request), outputs in the working folder, make targets that take
paths, the smaller friction a new user hit, and an API function for every command."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from codegen.errors import ScenarioError  # noqa: E402
from codegen.scenario import load  # noqa: E402
from sim import api, figures  # noqa: E402
from sim.__main__ import failure_text  # noqa: E402
from sim.timeseries import SAVED_POINTS, TimeSeries  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
# the decimated series is single precision: its minima equal the report's to float32 rounding
FLOAT32_RTOL = 1e-6
# points kept beyond the evenly spaced ones: the extremes, at most (2 per edge and axis, one
# per agent, one per agent and axis) of octahedron_3d (9 edges, 6 agents, 3 axes) plus 2
OCTAHEDRON_EXTRA = 2 * 9 * 3 + 6 + 6 * 3 + 2


def cli(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True,
                          text=True, check=False, cwd=cwd)


@pytest.fixture(scope="module")
def octahedron(tmp_path_factory: pytest.TempPathFactory):
    """A continuous octahedron_3d run (50,000 checked points, 8,000 recorded) and the harness
    it ran on."""
    build = tmp_path_factory.mktemp("build")
    scn = load(SCENARIOS / "octahedron_3d.toml")
    h = api.harness(scn, build_root=build, generated_root=ROOT / "generated")
    return api.simulate(scn, compiled=h), build


# ---------------------------------------------------------------------- timeseries.npz
def test_the_series_is_written_uncompressed(octahedron, tmp_path: Path) -> None:
    """zlib was most of a large run's time (issue 21): the npz members are stored."""
    result, _ = octahedron
    result.series().save(tmp_path / "ts.npz")
    with zipfile.ZipFile(tmp_path / "ts.npz") as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}


def test_the_saved_series_is_decimated_and_keeps_every_extreme(octahedron, tmp_path: Path
                                                                ) -> None:
    result, _ = octahedron
    series = result.series()
    assert len(series.t) > 3 * SAVED_POINTS  # the run recorded far more points than are kept
    assert result.summary["steps"] * 8 > 5 * len(series.t)  # and checked more still
    series.save(tmp_path / "light.npz")
    series.save(tmp_path / "full.npz", full=True)
    light, full = TimeSeries.load(tmp_path / "light.npz"), TimeSeries.load(tmp_path / "full.npz")
    assert SAVED_POINTS <= len(light.t) <= SAVED_POINTS + OCTAHEDRON_EXTRA
    assert light.x.dtype == np.float32 and light.t.dtype == np.float64
    # 4x fewer points in half the bytes each
    assert (tmp_path / "light.npz").stat().st_size < (tmp_path / "full.npz").stat().st_size / 6
    np.testing.assert_array_equal(full.t, series.t)  # full: every point, in double
    np.testing.assert_array_equal(full.x, series.x)
    s = result.summary
    assert float(np.nanmin(light.normalized)) == pytest.approx(s["min_normalized_margin"],
                                                               rel=FLOAT32_RTOL)
    assert float(np.max(np.abs(light.u))) == pytest.approx(s["max_abs_u"], rel=FLOAT32_RTOL)
    assert light.t[0] == 0.0 and light.t[-1] == series.t[-1]
    assert np.all(np.diff(light.t) > 0)


def test_sim_keeps_the_full_series_only_when_asked(tmp_path: Path) -> None:
    file = SCENARIOS / "octahedron_3d.toml"
    for label, extra in (("light", []), ("full", ["--full-timeseries"])):
        proc = cli("sim", file, "--out", tmp_path / label, "--build", tmp_path / "b",
                   "--no-figures", *extra, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "light" / "octahedron_3d" / "timeseries.npz") as light, \
            np.load(tmp_path / "full" / "octahedron_3d" / "timeseries.npz") as full:
        # the full series: the recorded grid of 8,000 points (4x the default) and the extremes
        assert len(light["t"]) < len(full["t"]) / 3 and full["x"].dtype == np.float64


# ---------------------------------------------------------------------- the GIF, figures
def test_the_gif_only_when_asked(octahedron, tmp_path: Path) -> None:
    result, _ = octahedron
    written = [p.name for p in figures.make_figures(result.series(), tmp_path)]
    assert "formation.gif" not in written and "edge_errors.png" in written
    folder = api.save(result, tmp_path / "r", figures=False)
    proc = cli("sim.plot", folder, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert not (folder / "formation.gif").exists()
    assert "--gif" in cli("sim.plot", "--help", cwd=tmp_path).stdout
    assert "--no-gif" not in cli("sim.plot", "--help", cwd=tmp_path).stdout


def test_a_three_dimensional_gif_shows_the_three_planes(octahedron) -> None:
    result, _ = octahedron
    fig, draw, frames = figures.animation_figure(result.series())
    assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes] == [("x", "y"), ("x", "z"),
                                                                       ("y", "z")]
    for ax in fig.axes:
        assert [t.get_text() for t in ax.texts] == [str(i) for i in range(1, 7)]
    draw(int(frames[-1]))
    plt.close(fig)


def test_theta_hat_and_control_panels_are_labelled_readably(octahedron) -> None:
    series = octahedron[0].series()
    fig = figures.theta_hat_figure(series)
    assert [ax.get_ylabel() for ax in fig.axes] == ["theta_hat[1]", "theta_hat[2]",
                                                    "theta_hat[3]"]
    plt.close(fig)
    fig = figures.controls_figure(series)
    assert [ax.get_ylabel().split(" ")[0] for ax in fig.axes] == ["u_x", "u_y", "u_z"]
    plt.close(fig)


def test_agents_with_equal_margins_stay_visible(octahedron) -> None:
    """Symmetric agents have equal margin curves: each agent gets its own line style and
    width, so a curve drawn later never hides one drawn before."""
    fig = figures.margin_figure(octahedron[0].series())
    lines = [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith("agent")]
    assert len(lines) == 6
    looks = {(str(ln.get_linestyle()), ln.get_linewidth()) for ln in lines}
    assert len(looks) == min(len(lines), len(figures.MARGIN_STYLES))
    widths = [ln.get_linewidth() for ln in lines[:len(figures.MARGIN_WIDTHS)]]
    assert widths == sorted(widths, reverse=True)  # the wide ones underneath
    plt.close(fig)


# ---------------------------------------------------------------------- where outputs go
def test_every_command_writes_into_the_working_folder(tmp_path: Path) -> None:
    """Run from another folder, outputs land in that folder, not in the checkout."""
    file = SCENARIOS / "path4_cancellation.toml"
    assert cli("codegen", file, cwd=tmp_path).returncode == 0
    proc = cli("sim", file, "--no-figures", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "generated" / "path4_cancellation" / "manifest.json").is_file()
    assert (tmp_path / "results" / "path4_cancellation" / "report.json").is_file()
    assert (tmp_path / "build").is_dir()
    assert str(tmp_path / "results" / "path4_cancellation") in proc.stdout or \
        "results/path4_cancellation" in proc.stdout


def test_the_api_writes_into_the_working_folder(octahedron, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    folder = api.save(octahedron[0], figures=False)
    assert folder == Path("results") / "octahedron_3d"
    assert (tmp_path / "results" / "octahedron_3d" / "report.json").is_file()


def test_make_targets_take_a_preset_name_or_a_path(tmp_path: Path) -> None:
    mine = tmp_path / "mine.toml"
    for target in ("sim", "firmware", "codegen"):
        for value, expected in ((str(mine), str(mine)),
                                ("paper_tree_global", "scenarios/paper_tree_global.toml")):
            proc = subprocess.run(["make", "-n", "-C", str(ROOT), target, f"SCENARIO={value}"],
                                  capture_output=True, text=True, check=False)
            assert proc.returncode == 0, proc.stderr
            assert expected in proc.stdout and "scenarios//" not in proc.stdout
            assert ".toml.toml" not in proc.stdout
            assert f"--out {ROOT}/" in proc.stdout  # the checkout's folders, named


# ---------------------------------------------------------------------- console text
def test_a_failed_check_reads_as_a_phrase() -> None:
    assert failure_text({"name": "bounds", "t": 4.987, "edge": 1, "axis": 2}) == \
        "bounds failed at t = 4.987 s, edge 1 axis 2"
    assert failure_text({"name": "measured_margin", "t": 0.5, "agent": 3}) == \
        "measured_margin failed at t = 0.5 s, agent 3"
    assert failure_text(None) == ""


def test_find_rate_header_and_saturated_fraction_on_the_console(tmp_path: Path) -> None:
    file = SCENARIOS / "path4_cancellation.toml"
    proc = cli("sim", file, "--find-rate", "--out", tmp_path, "--build", tmp_path / "b",
               "--no-figures", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "no saturation" in proc.stdout and "None" not in proc.stdout
    assert "name bounds" not in proc.stdout
    proc = cli("sim", file, "--rate", "200", "--u-max", "5", "--out", tmp_path / "s",
               "--build", tmp_path / "b", "--no-figures", cwd=tmp_path)
    assert proc.returncode in (0, 3), proc.stderr
    report = json.loads((tmp_path / "s" / "path4_cancellation" / "report.json").read_text())
    assert f"saturated fraction {report['saturated_fraction']:.3g}" in proc.stdout
    assert report["saturated_fraction"] > 0


# ---------------------------------------------------------------------- API parity
def test_api_compare_takes_the_deployment_and_save_writes_what_the_command_does(
        tmp_path: Path) -> None:
    scn = load(SCENARIOS / "path4_cancellation.toml")
    both = api.compare(scn, rate=400, real="float", noise=(0.001, 0.001), delay=1)
    assert all(r is None or r.scenario.deployment.rate == 400 for r in both.results.values())
    folder = api.save(both, tmp_path, figures=False)
    text = (folder / "comparison.md").read_text()
    assert "sampled at 400 Hz in float" in text and "1 sample(s) late" in text
    assert "no saturation" in text
    assert (tmp_path / "path4_cancellation" / "report.json").is_file()
    assert (tmp_path / "path4_cancellation_consensus" / "report.json").is_file()
    json.loads((folder / "comparison.json").read_text())


def test_api_find_rate_saves_the_rate_json_of_the_command(tmp_path: Path) -> None:
    file = SCENARIOS / "path4_cancellation.toml"
    search = api.find_rate(load(file), real="float")
    folder = api.save(search, tmp_path / "api")
    proc = cli("sim", file, "--find-rate", "--real", "float", "--out", tmp_path / "cli",
               "--build", tmp_path / "b", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr

    def without_times(path: Path) -> dict:
        data = json.loads(path.read_text())
        for t in data["tried"]:
            t.pop("wall_time_s")
        return data
    assert without_times(folder / "rate.json") == without_times(
        tmp_path / "cli" / "path4_cancellation" / "rate.json")
    assert (folder / "rate.png").is_file()


def test_api_firmware_validates_before_it_needs_the_toolchain(tmp_path: Path) -> None:
    scn = load(SCENARIOS / "line4_order4.toml")
    with pytest.raises(ScenarioError, match="agents="):
        api.firmware(scn, agents=[9], build_root=tmp_path)
    with pytest.raises(ScenarioError, match="real="):
        api.firmware(scn, real="half", build_root=tmp_path)
    with pytest.raises(TypeError):
        api.firmware(scn, agents="1,2", build_root=tmp_path)
    with pytest.raises(TypeError):
        api.save(object())


@pytest.mark.skipif(not (shutil.which("arm-none-eabi-gcc") and shutil.which("qemu-system-arm")),
                    reason="needs the GNU Arm toolchain and QEMU (see docs/firmware.md)")
def test_api_firmware_measures_and_saves(tmp_path: Path) -> None:
    scn = load(SCENARIOS / "line4_order4.toml")
    board = api.firmware(scn, agents=[1], real="float", build_root=tmp_path / "b",
                         generated_root=ROOT / "generated")
    assert board.passed and "max diff to host (u)" in board.table()
    folder = api.save(board, tmp_path)
    assert (folder / "firmware.json").is_file() and (folder / "firmware.md").is_file()


def test_api_campaign_runs_and_returns_its_summary(tmp_path: Path) -> None:
    scenario = tmp_path / "tree.toml"
    scenario.write_text((SCENARIOS / "paper_tree_global.toml").read_text())
    file = tmp_path / "small.toml"
    file.write_text('name = "small"\nscenario = "tree.toml"\nruns = 4\nseed = 1\n\n'
                    '[initial.positions]\nscale = 0.05\n')
    run = api.campaign(file, workers=1, out=tmp_path / "r", build_root=tmp_path / "b")
    assert run.folder == tmp_path / "r" / "small"
    assert run.summary == json.loads((run.folder / "summary.json").read_text())
    assert run.passed and run.exit_code == 0
    assert len((run.folder / "runs.csv").read_text().splitlines()) == 1 + 4
    assert api.save(run) == run.folder
    with pytest.raises(ScenarioError):
        api.campaign(tmp_path / "missing.toml", out=tmp_path / "r")


def test_a_campaign_histogram_has_no_negative_zero_tick() -> None:
    """A tick a rounding below zero read "-0.00" under the histogram's zero line."""
    from sim.campaign.figures import SignedZeroFormatter

    fig, ax = plt.subplots()
    ax.set_xlim(-0.01, 0.19)
    plain, fixed = ax.xaxis.get_major_formatter(), SignedZeroFormatter()
    fixed.set_axis(ax.xaxis)
    for f in (plain, fixed):
        f.set_locs([0.0, 0.06, 0.12, 0.18])
    assert plain(-0.001) == "\u22120.00"  # what the figure showed
    assert fixed(-0.001) == "0.00" and fixed(-0.06) == "\u22120.06" and fixed(0.12) == "0.12"
    plt.close(fig)


def test_a_written_scenario_keeps_the_formation_as_the_user_gave_it() -> None:
    """worst/*.toml and Scenario.to_toml wrote a file's formation.positions as offsets; they
    keep the positions, and write offsets once the offsets no longer derive from them."""
    import dataclasses
    import tomllib

    from codegen.scenario import parse

    scn = load(SCENARIOS / "paper_cycle_global.toml")
    data = tomllib.loads(scn.to_toml())
    assert list(data["formation"]) == ["positions"]
    assert data["formation"]["positions"] == tomllib.loads(
        (SCENARIOS / "paper_cycle_global.toml").read_text())["formation"]["positions"]
    assert parse(data, scn.path) == scn
    moved = dataclasses.replace(scn, initial_positions=tuple((x + 0.01, y)
                                                             for x, y in scn.initial_positions))
    assert "positions" in tomllib.loads(moved.to_toml())["formation"]  # as a worst/ file
    other = dataclasses.replace(scn, offsets=tuple((a * 2, b * 2) for a, b in scn.offsets))
    assert list(tomllib.loads(other.to_toml())["formation"]) == ["offsets"]
    given = load(SCENARIOS / "path4_cancellation.toml")
    written = tomllib.loads(given.to_toml())["formation"]
    source = tomllib.loads((SCENARIOS / "path4_cancellation.toml").read_text())["formation"]
    assert list(written) == list(source)

"""Issue 13: the Python API and its example, figures that read at a glance (their artists,
not their pixels), a command line that explains itself, messages that point at the fix."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from codegen.design import design_report  # noqa: E402
from codegen.errors import ScenarioError  # noqa: E402
from codegen.scenario import load, parse  # noqa: E402
from sim import api, figures  # noqa: E402
from sim.__main__ import parser as sim_parser  # noqa: E402
from sim.simulate import InfeasibleStart, Settings, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


@pytest.fixture(scope="module")
def series_of(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("usability")
    cache = {}

    def get(name: str, **deployment):
        key = (name, tuple(sorted(deployment.items())))
        if key not in cache:
            scn = load(SCENARIOS / f"{name}.toml")
            if deployment:
                scn = api._deployed(scn, False, **deployment)
            cache[key] = run(scn, Settings(), generated_root=ROOT / "generated",
                             build_root=root).series()
        return cache[key]
    return get


def drawn(fig):
    fig.canvas.draw()
    return fig.canvas.get_renderer()


# ---------------------------------------------------------------------- API
def test_the_example_script_runs(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py"),
                           str(tmp_path)], capture_output=True, text=True, timeout=300,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    assert "minimum safe rate" in proc.stdout and "continuous: passed" in proc.stdout
    assert (tmp_path / "square_cycle" / "report.json").exists()
    assert proc.stderr == ""  # no warnings


def test_the_api_validates_like_the_command_line() -> None:
    scn = api.load(SCENARIOS / "paper_tree_asymmetric.toml")
    with pytest.raises(InfeasibleStart, match="edge 3 axis 1"):
        api.simulate(scn)
    good = api.load(SCENARIOS / "paper_tree_global.toml")
    with pytest.raises(ScenarioError) as info:
        api.simulate(good, rate=100.0, noise=(0.01,))
    assert info.value.key == "noise="
    with pytest.raises(ScenarioError) as info:
        good.replace(gains=(-1.0, 5.0))
    assert info.value.key == "control.gains[1]"
    with pytest.raises(ScenarioError) as info:
        api.from_dict({"name": "x"})
    assert info.value.file == "<api>"


def test_public_functions_have_docstrings() -> None:
    """Every public function and class of codegen/ and sim/ says what it does."""
    missing = []
    for path in sorted([*(ROOT / "codegen").rglob("*.py"), *(ROOT / "sim").rglob("*.py")]):
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, ast.FunctionDef | ast.ClassDef) and not node.name.startswith(
                    "_") and ast.get_docstring(node) is None:
                missing.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                for item in node.body:
                    if (isinstance(item, ast.FunctionDef) and not item.name.startswith("_")
                            and ast.get_docstring(item) is None
                            and not any(isinstance(d, ast.Name) and d.id == "property"
                                        for d in item.decorator_list)):
                        missing.append(f"{path.relative_to(ROOT)}:{item.lineno} "
                                       f"{node.name}.{item.name}")
    assert not missing, "\n".join(missing)


# ---------------------------------------------------------------------- figures
def test_one_dimensional_trajectories_against_time(series_of) -> None:
    series = series_of("path4_cancellation")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "No artists with labels" was a UserWarning
        fig = figures.trajectories_figure(series)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "t [s]"
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[:4] == [f"agent {i}" for i in range(1, 5)] and {"start", "end"} <= set(labels)
    markers = {line.get_label(): line.get_marker() for line in ax.get_lines()}
    assert markers["start"] == "o" and markers["end"] == "s"
    plt.close(fig)


def test_three_dimensional_trajectories_in_three_labelled_projections(series_of) -> None:
    fig = figures.trajectories_figure(series_of("octahedron_3d"))
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == ["x-y projection", "x-z projection", "y-z projection"]
    assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes] == [("x", "y"), ("x", "z"),
                                                                       ("y", "z")]
    assert "3-D" in fig._suptitle.get_text()
    plt.close(fig)


def test_edge_panels_show_the_initial_bound_and_nothing_is_cut(series_of) -> None:
    series = series_of("paper_cycle_asymmetric")
    fig = figures.edge_errors_figure(series)
    lower0 = float(series.lower[0, 0])
    assert lower0 == pytest.approx(-0.2472, abs=1e-4)
    for ax in fig.axes:
        bottom, top = ax.get_ylim()
        assert bottom < lower0 and top > float(series.upper[0, 0])
    renderer = drawn(fig)
    title = fig._suptitle.get_window_extent(renderer)
    top_row = max(ax.get_window_extent(renderer).y1 for ax in fig.axes)
    assert title.y0 >= top_row, "the title overlaps the top row"
    for ax in fig.axes:
        label = ax.yaxis.label.get_window_extent(renderer)
        assert label.x0 >= 0 and label.y0 >= 0, "a y label is cut off"
    plt.close(fig)


def test_theta_hat_shows_the_true_theta_and_a_legend_beside_the_curves(series_of) -> None:
    series = series_of("paper_tree_global")
    fig = figures.theta_hat_figure(series)
    true = {round(line.get_ydata()[0], 12) for ax in fig.axes for line in ax.get_lines()
            if line.get_linestyle() == "--"}
    assert true == {0.25}
    renderer = drawn(fig)
    legend = fig.axes[0].get_legend()
    assert legend is not None and "true theta" in [t.get_text() for t in legend.get_texts()]
    box = legend.get_window_extent(renderer)
    for ax in fig.axes:
        assert box.x0 >= ax.get_window_extent(renderer).x1, "the legend covers a curve"
    plt.close(fig)


def test_sampled_controls_are_stairs(series_of) -> None:
    fig = figures.controls_figure(series_of("paper_tree_global", rate=200.0))
    styles = {line.get_drawstyle() for ax in fig.axes for line in ax.get_lines()}
    assert styles == {"steps-post"}
    assert "held between samples" in fig._suptitle.get_text()
    plt.close(fig)


def test_the_gif_labels_agents_in_the_trajectory_colours(series_of) -> None:
    series = series_of("paper_cycle_global")
    fig, draw, frames = figures.animation_figure(series)
    ax = fig.axes[0]
    texts = [t.get_text() for t in ax.texts]
    assert texts == [str(i) for i in range(1, 6)]
    colours = figures.agent_colours(5)
    assert [t.get_color() for t in ax.texts] == colours
    assert np.allclose(ax.collections[0].get_facecolors(), np.array(colours))
    assert len(frames) > 10
    plt.close(fig)


def test_margin_figure_per_agent_on_the_normalized_scale(series_of) -> None:
    series = series_of("paper_tree_global")
    fig = figures.margin_figure(series)
    ax = fig.axes[0]
    labels = [line.get_label() for line in ax.get_lines()]
    # agent 5 is the tree's root: it uses no edge, so it has no margin to draw
    assert [f"agent {i}" for i in range(1, 5)] == labels[:4] and "agent 5" not in labels
    assert "bound" in labels and ax.get_ylabel() == "normalized margin"
    plt.close(fig)


# ---------------------------------------------------------------------- command line
def test_sim_help_ends_with_a_sentence_and_lists_every_flag() -> None:
    proc = subprocess.run([sys.executable, "-m", "sim", "--help"], capture_output=True,
                          text=True, check=False)
    assert proc.returncode == 0
    assert proc.stdout.rstrip().endswith(".")
    readme = (ROOT / "docs" / "commands.md").read_text()
    for action in sim_parser()._actions:
        for flag in action.option_strings:
            if flag.startswith("--") and flag != "--help":
                assert flag in proc.stdout, flag
                assert flag in readme, f"{flag} is not in docs/commands.md"


def test_codegen_help_lists_every_flag() -> None:
    proc = subprocess.run([sys.executable, "-m", "codegen", "--help"], capture_output=True,
                          text=True, check=False)
    assert proc.returncode == 0 and proc.stdout.rstrip().endswith(".")
    readme = (ROOT / "docs" / "commands.md").read_text()
    for flag in re.findall(r"(--[a-z][a-z-]+)", proc.stdout):
        if flag != "--help":
            assert flag in readme, f"{flag} is not in docs/commands.md"


# ---------------------------------------------------------------------- messages
def test_overrides_are_numbered_from_one() -> None:
    raw = tomllib.loads((SCENARIOS / "paper_tree_global.toml").read_text())
    raw["performance"]["edges"] = [{"edge": 1, "decay": 2.0}, {"edge": 2, "decay": -1.0}]
    with pytest.raises(ScenarioError) as info:
        parse(raw, "<x>")
    assert info.value.key == "performance.edges[2].decay"  # the second override


def test_the_feasibility_fix_names_the_override_it_changes() -> None:
    raw = tomllib.loads((SCENARIOS / "paper_tree_asymmetric.toml").read_text())
    raw["performance"]["edges"] = [{"edge": 3, "delta_lower": 0.3}]
    text = design_report(parse(raw, "<x>")).text
    assert "delta_lower > 0.64312 (set performance.delta_lower and " \
           "performance.edges[1].delta_lower)" in text


def test_check_calls_equal_deltas_symmetric() -> None:
    raw = tomllib.loads((SCENARIOS / "paper_tree_global.toml").read_text())
    raw["performance"] |= {"delta_lower": 0.5, "delta_upper": 0.5}
    text = design_report(parse(raw, "<x>")).text
    assert "symmetric" in text and "asymmetric" not in text


def test_pip_builds_without_packaging_warnings(tmp_path: Path) -> None:
    """The C sources and templates are package data that setuptools knows about (a wheel
    built from the checkout: no "absent from the packages configuration" warning)."""
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-cache-dir",
                           "-v", str(ROOT), "-w", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "absent from the `packages` configuration" not in proc.stdout + proc.stderr
    import zipfile

    names = zipfile.ZipFile(next(tmp_path.glob("*.whl"))).namelist()
    for needed in ("sim/csrc/loop.c", "sim/csrc/dopri5.h", "codegen/templates/Makefile.in",
                   "sim/firmware/templates/startup.S"):
        assert needed in names, needed


@pytest.mark.parametrize("source", ["presets", "random"])
def test_a_scenario_as_toml_reads_back_equal_and_as_the_presets_are_laid_out(
        source: str) -> None:
    """Scenario.to_toml (the campaign's worst/ files, the API's saved scenarios): tomllib
    reads back the same dict, parse the same scenario; a vector or a matrix row is one line
    (tomli_w alone writes one number per line: 164 lines for the paper's pentagon)."""
    from factory import make_scenario

    from codegen.scenario import Deployment

    if source == "presets":
        scenarios = [load(f) for f in sorted(SCENARIOS.glob("*.toml"))]
    else:
        rng = np.random.default_rng(7)
        scenarios = [make_scenario(rng, kind=kind, order=order, dim=dim, function=fn)
                     for kind, order, dim, fn in [("tree", 2, 1, "sqrt"), ("cycle", 3, 3, "tan"),
                                                  ("undirected", 4, 2, "sqrt")]]
        scenarios.append(scenarios[0].replace(
            name="quoted", description='a "quoted" \\ description\nover two lines',
            deployment=Deployment(250.0, "float", (0.01, 0.0), 1, 3.5, 2**63)))
    for scn in scenarios:
        text = scn.to_toml()
        assert tomllib.loads(text) == scn.to_dict(), scn.name
        assert parse(tomllib.loads(text), scn.name).to_dict() == scn.to_dict()
        for line in text.splitlines():  # no lone number or bracket-comma lines
            assert not re.fullmatch(r"\s+(-?[0-9][0-9.e+-]*|true|false|\[|\]),?", line), line
        rows = 4 * scn.agents + len(scn.edges) + 60  # a line per matrix row, and the rest
        assert len(text.splitlines()) <= rows, (scn.name, len(text.splitlines()))


def test_the_api_refuses_what_it_would_report_untruly_and_names_wrong_types(
        tmp_path: Path) -> None:
    """A harness of other precision or controller than the run's is refused (the report
    would state the run's settings over another controller's numbers); wrong argument
    types are a TypeError saying what is taken, bad settings a ScenarioError naming them."""
    from sim.simulate import Settings as S

    scn = api.load(SCENARIOS / "paper_tree_global.toml")
    h = api.harness(scn, build_root=tmp_path / "b", generated_root=tmp_path / "g")
    with pytest.raises(ValueError, match="holds double C, but this run is float"):
        api.simulate(scn, rate=100.0, real="float", compiled=h)
    with pytest.raises(ValueError, match="holds the 'edge' controller"):
        api.simulate(scn, controller="consensus", compiled=h)
    short = scn.replace(duration=0.2)
    assert api.simulate(short, rate=100.0, compiled=h).summary["deployment"]["real"] == "double"
    for call, taken in [(lambda: api.simulate({"name": "x"}), "takes a Scenario"),
                        (lambda: api.compare(3), "takes a Scenario"),
                        (lambda: api.save(scn), "takes the Result"),
                        (lambda: api.simulate(short, settings={"rtol": 1e-6}), "api.Settings"),
                        (lambda: api.simulate(short, compiled="lib.so"), "the Harness"),
                        (lambda: api.load(0), "path of a scenario file"),
                        (lambda: api.from_dict(None), "dict shaped like"),
                        (lambda: api.simulate(short, force="no"), "takes True or False"),
                        (lambda: api.simulate(short, continuous="yes"), "takes True or False"),
                        (lambda: api.simulate(short, controller=3), "'edge' or 'consensus'")]:
        with pytest.raises(TypeError, match=taken):
            call()
    with pytest.raises(ScenarioError) as info:
        api.simulate(short, rate=100.0, noise=0.01)
    assert info.value.key == "noise="
    for field, value in [("max_steps", 0), ("rtol", "1e-6"), ("rtol", -1.0),
                         ("atol", float("nan")), ("force", 1)]:
        with pytest.raises(ScenarioError) as info:
            S(**{field: value})
        assert info.value.key == f"Settings.{field}"
    assert api.check(str(SCENARIOS / "paper_tree_global.toml")).feasible
    table = short.replace(deployment={"rate": 100.0, "noise": [0.01, 0.0]})  # as in a file
    assert (table.deployment.rate, table.deployment.noise) == (100.0, (0.01, 0.0))
    with pytest.raises(ScenarioError) as info:
        short.replace(deployment={"rate": -1.0})
    assert info.value.key == "deployment.rate"
    with pytest.raises(ScenarioError, match="must be a Deployment"):
        short.replace(deployment=100.0)

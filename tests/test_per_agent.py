"""Per-agent design: gains c_{q,i} and adaptation rates Gamma_i per agent.

1. the loader reads N lists, collapses equal rows to the uniform design (whose content is
   unchanged) and names the row of a bad entry;
2. agent i of a heterogeneous team is exactly agent i of a uniform team with its gains;
3. the design report's per-agent gain condition reduces to the paper's for equal c_1 and
   refuses what the proof does not cover (unequal c_1 on a directed cycle).
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import numpy as np
import pytest

from codegen import backstepping
from codegen.backstepping import build_agent
from codegen.design import design_report, per_agent_gain_condition
from codegen.errors import ScenarioError
from codegen.scenario import Scenario, parse

ROOT = Path(__file__).resolve().parents[1]
GAINS = [[2.0, 5.0], [1.0, 6.0], [3.0, 4.0], [2.5, 5.5], [1.5, 7.0]]
RATES = [[1.0, 2.0], [0.5, 0.5], [1.0, 1.0], [2.0, 1.0], [3.0, 0.2]]


def _scenario(name: str, **control) -> Scenario:
    with open(ROOT / "scenarios" / f"{name}.toml", "rb") as fh:
        data = tomllib.load(fh)
    data = copy.deepcopy(data)
    data["control"] |= control
    return parse(data, f"<{name}>")


def test_rows_are_read_and_equal_rows_collapse():
    scn = _scenario("paper_tree_global", gains=GAINS, adaptation=RATES)
    assert [list(scn.gains_of(i)) for i in range(1, 6)] == GAINS
    assert [list(scn.adaptation_of(i)) for i in range(1, 6)] == RATES
    assert parse(scn.to_dict(), scn.path) == scn
    assert scn.controller_content()["agent_gains"] == GAINS
    uniform = _scenario("paper_tree_global", gains=[[2.0, 5.0]] * 5, adaptation=[[1.0, 1.0]] * 5)
    paper = _scenario("paper_tree_global")
    assert uniform.controller_content() == paper.controller_content()
    assert uniform.sha256 == paper.sha256


@pytest.mark.parametrize("control, key, words", [
    ({"gains": GAINS[:4]}, "control.gains", "need N = 5 lists"),
    ({"gains": [*GAINS[:4], [1.0]]}, "control.gains[5]", "exactly n = 2 gains"),
    ({"gains": [*GAINS[:4], [1.0, 0.0]]}, "control.gains[5][2]", "must be > 0"),
    ({"adaptation": RATES[:2]}, "control.adaptation", "need N = 5 lists"),
    ({"adaptation": [*RATES[:4], [1.0, -1.0]]}, "control.adaptation[5][2]", "must be > 0"),
])
def test_row_errors(control, key, words):
    with pytest.raises(ScenarioError) as info:
        _scenario("paper_tree_global", **control)
    assert info.value.key == key and words in str(info.value)


@pytest.mark.parametrize("kernel", [False, True])
@pytest.mark.parametrize("name", ["paper_tree_global", "paper_undirected_asymmetric"])
def test_each_agent_is_the_uniform_design_with_its_gains(name, kernel, monkeypatch):
    if kernel:  # the Taylor-kernel layout of large agents carries c_1 separately
        monkeypatch.setattr(backstepping, "KERNEL_THRESHOLD_OPS", 0)
    team = _scenario(name, gains=GAINS, adaptation=RATES)
    rng = np.random.default_rng(11)
    for agent in (1, 3, 5):
        alone = _scenario(name, gains=GAINS[agent - 1], adaptation=RATES[agent - 1])
        a, b = build_agent(team, agent), build_agent(alone, agent)
        nx = team.order * team.dim
        for _ in range(10):
            args = (0.2, rng.uniform(-0.2, 0.2, nx) + 1.0,
                    rng.uniform(-0.2, 0.2, len(a.neighbours) * nx), rng.uniform(-1, 1, team.nu))
            for x, y in zip(a.function(*args), b.function(*args), strict=True):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_gain_condition_per_agent():
    # equal c_1, unequal c_2: the paper's condition with min_i c_{2,i}
    for name in ("paper_tree_global", "paper_cycle_global", "paper_undirected_global"):
        scn = _scenario(name, gains=[[2.0, c2] for c2 in (5.0, 6.0, 0.1, 7.0, 8.0)])
        needed, _, c2, _ = per_agent_gain_condition(scn)
        assert needed == pytest.approx(scn.graph.gain_condition(2.0)[0], rel=1e-12)
        assert c2 == 0.1
        assert not design_report(scn).gain_condition_holds
    # unequal c_1 on a tree: lambda_min of sym(E' C_1 E_odot), at least the condition of
    # the largest c_1 and at most that of the smallest (C_1 between c_min I and c_max I
    # does not order the non-symmetric products, so only the finite value is checked)
    near = [[c1, 6.0] for c1 in (2.0, 1.8, 2.2, 2.0, 1.9)]
    tree = _scenario("paper_tree_global", gains=near)
    needed, _, _, _ = per_agent_gain_condition(tree)
    assert np.isfinite(needed)
    assert needed >= tree.graph.gain_condition(2.2)[0]
    assert design_report(tree).gain_condition_holds == (6.0 > needed)
    # c_1 = 2, 1, 3, 2.5 at the heads of the path's edges: the weighted L_e^s is indefinite
    # (leading minors 2, 1.75, 0.75, -0.86), so Lemma 1 and the proof fail
    spread = _scenario("paper_tree_global", gains=GAINS)
    needed, formula, _, _ = per_agent_gain_condition(spread)
    assert needed == float("inf") and "Lemma 1 fails" in formula
    cycle = _scenario("paper_cycle_global", gains=GAINS)
    needed, formula, _, _ = per_agent_gain_condition(cycle)
    assert needed == float("inf") and "not covered" in formula
    assert not design_report(cycle).gain_condition_holds

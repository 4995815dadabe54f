"""Issue 12: nothing lost, nothing wrong. Each test reproduces one failure of the hostile
trial (data loss, a report that is not true, a traceback) and shows it fixed."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import casadi as ca
import pytest

from codegen import export
from codegen.scenario import load

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


# ---------------------------------------------------------------------- 4. margin
@pytest.fixture(scope="module")
def tree_library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """paper_tree_global's agents compiled from a fresh export into one shared library."""
    folder = export.write(export.generate(load(SCENARIOS / "paper_tree_global.toml")),
                          tmp_path_factory.mktemp("tree")).directory
    lib = folder / "libtree.so"
    subprocess.run(["cc", *export.CFLAGS.split(), "-fPIC", "-shared", "-o", str(lib),
                    *map(str, sorted(folder.glob("agent_*.c"))), "-lm"], check=True)
    return lib


NAN, INF = math.nan, math.inf
#: (agent, t, x, x_nbr, theta_hat) that the hostile trial found reported as "fine"
NOT_FINE = [
    (2, 1.0, [1.2, -0.1, NAN, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # NaN velocity
    (2, 1.0, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [NAN, 0.0]),  # NaN theta_hat
    (2, -INF, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # t = -inf
    (2, -0.5, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # t < 0
    (2, NAN, [1.2, -0.1, 0.0, 0.0], [1.75, 0.0, 0.0, 0.0], [0.0, 0.0]),  # t NaN
    (5, 1.0, [1.5, -0.1, INF, 0.0], [], [0.0, 0.0]),  # the root (no edge) with an inf input
]


@pytest.mark.parametrize(("agent", "t", "x", "x_nbr", "theta_hat"), NOT_FINE)
def test_margin_never_says_fine_with_a_non_finite_output(tree_library: Path, agent: int,
                                                         t: float, x: list, x_nbr: list,
                                                         theta_hat: list) -> None:
    f = ca.external(f"agent_{agent}", str(tree_library))
    u, theta_hat_dot, margin = (float(v) if v.numel() == 1 else v.full().ravel()
                                for v in f(t, x, x_nbr, theta_hat))
    assert not margin > 0, (u, theta_hat_dot, margin)


def test_margin_is_unchanged_for_finite_inputs(tree_library: Path) -> None:
    """The guard changes nothing inside the domain: a finite input inside the funnel keeps its
    positive margin, and the root keeps +inf."""
    inside = ca.external("agent_2", str(tree_library))(0.0, [1.2, -0.1, 0.1, 0.0],
                                                        [1.75, 0.0, 0.0, 0.0], [0.1, 0.0])
    assert 0 < float(inside[2]) < 2
    root = ca.external("agent_5", str(tree_library))(0.0, [1.5, -0.1, 0.0, 0.0], [], [0.0, 0.0])
    assert float(root[2]) == math.inf

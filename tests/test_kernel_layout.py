"""The kernel layout of the taylor method (one Taylor kernel per performance function, mapped
over the edges; used above codegen.backstepping.KERNEL_THRESHOLD_OPS) computes the same
controller as the straight-line layout and exports embedded-clean C."""

from __future__ import annotations

import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from factory import KINDS, make_scenario

import codegen.backstepping as backstepping
from codegen import export
from codegen.scenario import Scenario

# Same arithmetic per edge and axis in a different order and grouping: rounding only.
LAYOUT_RTOL = 1e-12


def random_inputs(scn: Scenario, ctrl: backstepping.AgentController, rng: np.random.Generator,
                  count: int) -> list[tuple]:
    """States near the formation (small edge errors, so inside every funnel)."""
    n, d = scn.order, scn.dim
    p = np.linalg.lstsq(scn.graph.incidence.T, np.asarray(scn.offsets), rcond=None)[0]
    out = []
    for _ in range(count):
        x = rng.normal(0.0, 0.005, (scn.agents, n, d))
        x[:, 0, :] += p
        nbr = np.concatenate([x[j - 1].ravel() for j in ctrl.neighbours]) if ctrl.neighbours \
            else np.zeros(0)
        out.append((float(rng.uniform(0, 0.5)), x[ctrl.agent - 1].ravel(), nbr,
                    rng.normal(0, 0.1, scn.nu)))
    return out


def evaluate(f: ca.Function, args: tuple) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=float).ravel() for v in f(*args)])


def close(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal (the +inf margin of an agent without edges) or within LAYOUT_RTOL."""
    with np.errstate(invalid="ignore"):
        return bool(np.all((a == b) | (np.abs(a - b) <= LAYOUT_RTOL * np.maximum(1.0, np.abs(a)))))


@pytest.mark.parametrize("order", [2, 3, 5])
@pytest.mark.parametrize("kind", KINDS)
def test_kernel_layout_equals_straight_line(order: int, kind: str,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(order * 10 + KINDS.index(kind))
    scn = make_scenario(rng, agents=4, order=order, dim=1 + order % 3, kind=kind,
                        function="tan" if order == 3 else "sqrt")
    straight = backstepping.build_all(scn, "taylor")
    monkeypatch.setattr(backstepping, "KERNEL_THRESHOLD_OPS", 0)
    kernel = backstepping.build_all(scn, "taylor")
    for s, k in zip(straight, kernel, strict=True):
        assert k.function.is_a("MXFunction") == bool(k.edges)
        for args in random_inputs(scn, s, rng, 20):
            a, b = evaluate(s.function, args), evaluate(k.function, args)
            assert np.all(np.isfinite(a[:-1])) and a[-1] > 0  # inside every funnel
            assert close(a, b), (a, b)


def test_kernel_layout_exports_clean_c(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Strict flags, a per-edge performance function override (two kernels), C = CasADi."""
    rng = np.random.default_rng(3)
    from factory import scenario_dict

    from codegen.scenario import parse
    raw = scenario_dict(rng, agents=4, order=3, dim=2, kind="undirected")
    raw["performance"]["edges"] = [{"edge": 1, "function": "tan", "beta0": 1.2}]
    scn = parse(raw, "<mixed>")
    monkeypatch.setattr(backstepping, "KERNEL_THRESHOLD_OPS", 0)
    written = export.write(export.generate(scn), tmp_path)
    sources = sorted(written.directory.glob("agent_*.c"))
    for src in sources:
        subprocess.run(["gcc", *export.CFLAGS.split(), "-c", str(src), "-o",
                        str(src.with_suffix(".o"))], check=True, capture_output=True)
    lib = tmp_path / "lib.so"
    subprocess.run(["gcc", "-O2", "-fPIC", "-shared", "-o", str(lib), *map(str, sources), "-lm"],
                   check=True, capture_output=True)
    for ctrl in export.generate(scn).controllers:
        c = ca.external(ctrl.function.name(), str(lib))
        for args in random_inputs(scn, ctrl, rng, 20):
            a, b = evaluate(ctrl.function, args), evaluate(c, args)
            assert close(a, b), (a, b)

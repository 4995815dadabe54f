"""The sampled loop's plant (issue 21): the friction of every agent and axis in one call with
one exp per axis when one rate is an integer multiple of the other (the paper's k1 = 10,
k2 = 100), both tanh differences over one division. Its terms equal the reference plant
(sim.harness.plant_function: the regressor's own formula, as the continuous loop and the
tests' Python loop evaluate it) to a few ulp, and the rates' other cases (a ratio that is no
integer, k1 > k2) and the other regressors keep their formula."""

from __future__ import annotations

import copy
import ctypes
import tomllib
from pathlib import Path

import numpy as np
import pytest

from codegen.scenario import Scenario, parse
from sim.harness import FRICTION_MAX_POWER, build, friction_exp_rate, plant_function

ROOT = Path(__file__).resolve().parents[1]

#: |w_sampled - w_reference| per axis, in units of eps * |theta|: each term is at most 1 in
#: size; the m-th power of q = exp(-2 k_lo |v|) carries m times q's relative error (m = 10:
#: ~10 ulp of q_hi <= 1, which enters the term with a slope <= 2), the reference's literal
#: form its own few ulp; measured 0.5 eps against the exact value (mpmath), 64 leaves room
PLANT_EPS = 64.0
#: glibc documents libmvec's exp to <= 4 ulp (the manual's "Known Maximum Errors in Math
#: Functions"; measured 3 ulp against glibc's exp over [-745, 0]). The plant's terms keep
#: PLANT_EPS with it (q's 4 ulp enter q^10 as 40 ulp of q_hi <= 1, slope <= 2): measured
#: 4.1 eps * |theta| from the reference at the paper's rates, against 2.5 with glibc's exp
EXP_ULP = 4.0


def _preset(name: str = "paper_tree_global") -> dict:
    with open(ROOT / "scenarios" / f"{name}.toml", "rb") as fh:
        return tomllib.load(fh)


def _scenario(model: dict | None = None) -> Scenario:
    data = copy.deepcopy(_preset())
    if model is not None:
        data["model"] = model
    return parse(data, "<plant>")


def _velocities() -> np.ndarray:
    """Both signs, zero, tiny, the knee of the friction (|v| ~ 1 / k) and saturation."""
    rng = np.random.default_rng(7)
    tiny = 10.0 ** rng.uniform(-12, 1.5, 600) * rng.choice([-1.0, 1.0], 600)
    return np.concatenate([np.linspace(-3, 3, 601), tiny, [0.0, -0.0, 1e-300, 40.0, -400.0]])


def _sampled_terms(scn: Scenario, build_root: Path, v: np.ndarray, theta: np.ndarray
                   ) -> np.ndarray:
    """edgeform_plant_terms (what edgeform_plant_rhs adds) at velocities v on every axis of
    every agent, positions and higher orders 0, in chunks of N d."""
    h = build(scn, build_root / "no-generated", build_root)
    fn = h.library.edgeform_plant_terms
    fn.argtypes = [ctypes.c_void_p] * 3
    fn.restype = ctypes.c_int
    N, n, d = scn.agents, scn.order, scn.dim
    out = []
    for start in range(0, len(v), N * d):
        chunk = np.zeros(N * d)
        part = v[start:start + N * d]
        chunk[:len(part)] = part
        y = np.zeros(n * N * d)
        y[N * d:2 * N * d] = chunk
        w = np.empty(N * d)
        assert fn(y.ctypes.data, theta.ctypes.data, w.ctypes.data) == 0
        out.append(w[:len(part)])
    return np.concatenate(out)


def _reference_terms(scn: Scenario, v: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """plant_function per agent at the same states (agent i, axis a of the chunk layout)."""
    f = plant_function(scn)
    N, n, d, nu = scn.agents, scn.order, scn.dim, scn.nu
    out = np.empty(len(v))
    for k, vk in enumerate(v):
        i, a = (k % (N * d)) // d, k % d
        x = np.zeros(n * d)
        x[d + a] = vk
        out[k] = float(np.asarray(f(x, theta[i * nu:(i + 1) * nu])).ravel()[a])
    return out


@pytest.mark.parametrize("rates", [(10.0, 100.0), (10.0, 33.3), (100.0, 10.0), (2.0, 7.0)])
def test_sampled_friction_equals_the_reference_plant(rates, tmp_path: Path) -> None:
    k1, k2 = rates
    scn = _scenario({"regressor": "friction", "k1": k1, "k2": k2, "theta": [0.25, -0.4]})
    theta = np.tile(np.array([0.25, -0.4]), scn.agents)
    v = _velocities()
    got = _sampled_terms(scn, tmp_path, v, theta)
    ref = _reference_terms(scn, v, theta)
    scale = np.abs(np.tile(theta[:scn.dim], len(v) // scn.dim + 1)[:len(v)])
    assert np.all(np.abs(got - ref) <= PLANT_EPS * np.finfo(float).eps * scale)
    assert got[np.flatnonzero(v == 0.0)].tolist() == [0.0] * int(np.sum(v == 0.0))


def test_one_exp_per_axis_for_the_papers_rates(tmp_path: Path) -> None:
    """k2 = 10 k1: one exp per agent and axis (it was twice), all of them in one call of
    edgeform_exp_scaled before the plant block, which takes them as its input q."""
    scn = _scenario()
    assert 100.0 / 10.0 <= FRICTION_MAX_POWER
    assert friction_exp_rate(scn) == -20.0
    h = build(scn, tmp_path / "no-generated", tmp_path)
    code = (h.path.parent / "edgeform_plant_block.c").read_text()
    assert code.count("exp(") == 0
    loop = (h.path.parent / "closed_loop.c").read_text()
    assert f"edgeform_exp_scaled({scn.agents * scn.dim}, -20.0, " in loop


def test_the_exps_two_at_a_time_are_within_libmvecs_accuracy(tmp_path: Path) -> None:
    """edgeform_exp_scaled (libmvec's SSE2 exp on x86-64 glibc, else exp) against numpy's
    exp of the same arguments, over the friction's range (the knee, saturation, underflow),
    an odd count (the last one by exp) and zero."""
    h = build(_scenario(), tmp_path / "no-generated", tmp_path)
    fn = h.library.edgeform_exp_scaled
    fn.argtypes = [ctypes.c_long, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p]
    fn.restype = None
    v = np.concatenate([_velocities(), [0.01]])
    assert len(v) % 2 == 1
    q = np.empty_like(v)
    fn(len(v), -20.0, v.ctypes.data, q.ctypes.data)
    ref = np.exp(-20.0 * np.abs(v))
    ulp = np.spacing(ref)
    assert np.all(np.abs(q - ref) <= EXP_ULP * ulp)
    assert q[np.flatnonzero(v == 0.0)].tolist() == [1.0] * int(np.sum(v == 0.0))


def test_an_expression_regressor_keeps_its_formula(tmp_path: Path) -> None:
    """Not friction: the block is the regressor's own phi^T theta (a sum of two terms)."""
    model = {"regressor": "expr", "phi": ["-(tanh(k1*v) - tanh(k2*v))", "sin(v) + 1"],
             "k1": 3.0, "k2": 30.0, "theta": [0.25, 0.3, 0.1, -0.2]}
    scn = _scenario(model)
    theta = np.tile(np.array([0.25, 0.3, 0.1, -0.2]), scn.agents)
    v = _velocities()[::7]
    got = _sampled_terms(scn, tmp_path, v, theta)
    ref = _reference_terms(scn, v, theta)
    assert np.all(np.abs(got - ref) <= PLANT_EPS * np.finfo(float).eps * (1 + np.abs(ref)))

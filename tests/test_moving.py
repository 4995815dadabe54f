"""Moving formations (docs/moving-formations.md): time-varying offsets, a virtual leader and
time-varying funnels.

1. the error equation (E2) per edge with the explicit t terms, on random points;
2. the closed-loop form (E4): the velocity feedforward cancels W r(t) exactly;
3. alpha-dot: every jet entry against central differences along a trajectory, with t moving;
4. the constant case: constant formulas give the C of numbers;
5. the loader's checks over time: offsets closing around a cycle at every t (edge and time
   named), the leader's reachability, the beta schedule, the initial constraint at t = 0;
6. the closed-loop bound check in C against numpy at the same points, and a sampled run.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import ERROR_EQUATION_RTOL

from codegen import export, reference
from codegen.backstepping import build_agent
from codegen.errors import ScenarioError
from codegen.scenario import Scenario, load, parse
from sim.firmware.inputs import random_inside

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
MOVING = ("pentagon_rotating_circle", "line_to_wedge", "docking_funnel", "square_tour")
#: central-difference step (s) along a trajectory: truncation ~h^2 |s'''| ~ 1e-10 relative,
#: rounding ~1e-16 / h ~ 1e-11; a missing term (e^d', p_0', beta', the feedforward) is O(0.1).
STEP = 1e-5
#: the finite difference of one central step: ERROR_EQUATION_RTOL's budget (1e-6) holds it
#: with > 1000x margin; a wrong equation misses by orders of magnitude more.
RTOL = ERROR_EQUATION_RTOL
POINTS = 12  # random points per agent and preset
MOVING_SPEED = 1e-2  # |p^d'| above which the feedforward's mutant must miss
NOISE = 0.01  # position noise around the desired formation: |e~| <~ 0.04, well inside P(0.1) = 0.1


def raw(name: str) -> dict:
    return tomllib.loads((SCENARIOS / f"{name}.toml").read_text())


def with_order(name: str, order: int) -> Scenario:
    """A preset at a higher order (gains extended with 5.0): longer jets to test."""
    data = raw(name)
    data["system"]["order"] = order
    data["control"]["gains"] = list(data["control"]["gains"]) + [5.0] * (order - 2)
    return parse(data, name)


def network_state(scn: Scenario, t: float, rng: np.random.Generator) -> np.ndarray:
    """x (N, n, d) near the desired formation at t, random higher derivatives."""
    x = np.zeros((scn.agents, scn.order, scn.dim))
    for i, sig in enumerate(scn.desired_positions):
        x[i, 0] = sig.values(t) + rng.normal(scale=NOISE, size=scn.dim)
    x[:, 1:] = rng.uniform(-1.0, 1.0, (scn.agents, scn.order - 1, scn.dim))
    return x


def agent_args(scn: Scenario, agent: int, neighbours: tuple[int, ...], t: float,
               x: np.ndarray) -> list:
    """(t, x, x_nbr, theta_hat) of one agent from the network state (order-major rows)."""
    own = x[agent - 1].reshape(-1)
    nbr = np.concatenate([x[j - 1].reshape(-1) for j in neighbours]) if neighbours else []
    return [t, own, np.asarray(nbr), np.zeros(scn.nu)]


def internals_at(ctrl, scn: Scenario, t: float, x: np.ndarray) -> dict[str, np.ndarray]:
    out = ctrl.internals.call(dict(zip(("t", "x", "x_nbr", "theta_hat"),
                                       agent_args(scn, ctrl.agent, ctrl.neighbours, t, x),
                                       strict=True)))
    return {k: np.asarray(v, dtype=float).reshape(-1) for k, v in out.items()}


def advance(x: np.ndarray, h: float) -> np.ndarray:
    """The state a time h later along the chains (exact for the polynomial trajectory
    x_1(tau) = sum_q x_{q+1} tau^q / q!, x_n constant)."""
    n = x.shape[1]
    out = np.zeros_like(x)
    for q in range(n):
        out[:, q] = sum(x[:, q + p] * h ** p / np.prod(np.arange(1, p + 1))
                        for p in range(n - q))
    return out


def close(a: np.ndarray, b: np.ndarray, rtol: float = RTOL) -> bool:
    scale = max(float(np.max(np.abs(b))), 1e-3)
    return float(np.max(np.abs(a - b))) <= rtol * scale


# ====================================================================== 1. (E2) per edge
@pytest.mark.parametrize("name", MOVING)
def test_error_equation_per_edge_with_explicit_time_terms(name: str) -> None:
    """ds_k/dt = W_k (x_{tail,2} - x_{head,2} + [p_0'(t)] - e^d_k'(t)) + D_k at random points
    (the leader's tail velocity is p_0'(t)), against a central difference along the motion."""
    scn = load(SCENARIOS / f"{name}.toml")
    rng = np.random.default_rng(23)
    for agent in range(1, scn.agents + 1):
        ctrl = build_agent(scn, agent)
        if not ctrl.edges:
            continue
        for _ in range(POINTS):
            t = float(rng.uniform(0.1, scn.duration - 0.1))
            x = network_state(scn, t, rng)
            mid = internals_at(ctrl, scn, t, x)
            plus = internals_at(ctrl, scn, t + STEP, advance(x, STEP))
            minus = internals_at(ctrl, scn, t - STEP, advance(x, -STEP))
            s_dot = (plus["s"] - minus["s"]) / (2 * STEP)
            expected = []
            for k1 in ctrl.edges:
                tail, head = scn.all_edges[k1 - 1]
                v_tail = (reference.signal(scn.leader_trajectory).values(t, 1) if tail == 0
                          else x[tail - 1, 1])
                ed_dot = (reference.signal(scn.offset_terms[k1 - 1]).values(t, 1)
                          if scn.offset_terms else 0.0)
                expected.append(v_tail - x[head - 1, 1] - ed_dot)
            predicted = mid["W"] * np.concatenate(expected) + mid["D"]
            assert close(s_dot, predicted), (name, agent, t, s_dot, predicted)


# ====================================================================== 2. (E4) closed loop
@pytest.mark.parametrize("name", MOVING)
def test_feedforward_cancels_the_moving_terms_in_the_closed_loop(name: str) -> None:
    """dS/dt = W E_f^T (z_2 - c_1 M W S) + D (the paper's h_1 with the leader's row removed)
    at random network states: the p^d' feedforward cancels W (e_0 p_0' - e^d') exactly.
    Without it (the mutant) the equation misses."""
    scn = load(SCENARIOS / f"{name}.toml")
    rng = np.random.default_rng(7)
    ctrls = [build_agent(scn, i) for i in range(1, scn.agents + 1)]
    m_all = len(scn.all_edges)
    c1 = scn.gains[0]
    mutants = 0
    for _ in range(POINTS):
        t = float(rng.uniform(0.1, scn.duration - 0.1))
        x = network_state(scn, t, rng)
        s, w, dd, s_dot = (np.zeros((m_all, scn.dim)) for _ in range(4))
        z2 = np.zeros((scn.agents, scn.dim))
        for ctrl in ctrls:
            mid = internals_at(ctrl, scn, t, x)
            z2[ctrl.agent - 1] = mid["z"][:scn.dim]
            if not ctrl.edges:
                continue
            plus = internals_at(ctrl, scn, t + STEP, advance(x, STEP))
            minus = internals_at(ctrl, scn, t - STEP, advance(x, -STEP))
            rows = [k - 1 for k in ctrl.edges]
            s[rows] = mid["s"].reshape(-1, scn.dim)
            w[rows] = mid["W"].reshape(-1, scn.dim)
            dd[rows] = mid["D"].reshape(-1, scn.dim)
            s_dot[rows] = ((plus["s"] - minus["s"]) / (2 * STEP)).reshape(-1, scn.dim)
        mws = np.zeros((scn.agents, scn.dim))  # (M W S)_i over every edge agent i uses
        for ctrl in ctrls:
            for k1 in ctrl.edges:
                tail, head = scn.all_edges[k1 - 1]
                coefficient = (-1.0 if head == ctrl.agent else 1.0)  # E_odot / E entries
                mws[ctrl.agent - 1] += coefficient * w[k1 - 1] * s[k1 - 1]
        y = z2 - c1 * mws
        et_y = np.array([(y[i - 1] if i else 0.0) - y[j - 1] for i, j in scn.all_edges])
        assert close(s_dot, w * et_y + dd), (name, t)
        # the mutant: the same equation if alpha_1 had no feedforward (x_2 unchanged, so
        # z_2 would be larger by p^d'): must miss where the formation moves
        pd_dot = np.array([sig.values(t, 1) for sig in scn.desired_positions])
        if np.max(np.abs(pd_dot)) < MOVING_SPEED:
            continue
        mutants += 1
        y_mut = z2 + pd_dot - c1 * mws
        et_mut = np.array([(y_mut[i - 1] if i else 0.0) - y_mut[j - 1]
                           for i, j in scn.all_edges])
        assert not close(s_dot, w * et_mut + dd, 100 * RTOL)
    assert mutants > 0, "no random time where the formation moves"


# ====================================================================== 3. alpha-dot
@pytest.mark.parametrize("method", ["taylor", "forward"])
@pytest.mark.parametrize("name", MOVING)
def test_alpha_dot_against_differences_along_a_trajectory(name: str, method: str) -> None:
    """Each alpha_q^(p) of the jet (n = 3: alpha_1, alpha_1', alpha_1''; alpha_2, alpha_2')
    equals the central difference of alpha_q^(p-1) along (t + tau, x(tau)), the explicit
    t dependence of e^d, p_0, beta and the feedforward included."""
    scn = with_order(name, 3)
    rng = np.random.default_rng(5)
    d, n = scn.dim, scn.order
    for agent in range(1, scn.agents + 1):
        ctrl = build_agent(scn, agent, method)
        for _ in range(4):
            t = float(rng.uniform(0.1, scn.duration - 0.1))
            x = network_state(scn, t, rng)
            jets = [internals_at(ctrl, scn, t + h, advance(x, h))["alpha_jet"]
                    for h in (-STEP, 0.0, STEP)]
            start = 0
            for q in range(1, n):
                length = n - q + 1  # alpha_q and its derivatives up to order n - q
                block = [j[start:start + length * d].reshape(length, d) for j in jets]
                for p in range(1, length):
                    diff = (block[2][p - 1] - block[0][p - 1]) / (2 * STEP)
                    assert close(diff, block[1][p], 1e-5), (name, method, agent, q, p)
                start += length * d


# ====================================================================== 4. constant case
def test_constant_formulas_give_the_c_of_numbers() -> None:
    """positions written as formulas without t are numbers: the same scenario, the same C
    byte for byte (and the committed C of every fixed preset is regenerated byte for byte by
    tests/test_cexport.py's golden files)."""
    data = raw("paper_tree_asymmetric_feasible")
    written = copy.deepcopy(data)
    written["formation"]["positions"] = [[f"2*{v / 2!r}" for v in row]
                                         for row in data["formation"]["positions"]]
    a, b = parse(data, "a"), parse(written, "b")
    assert not b.moving and b.offsets == a.offsets
    fa, fb = export.generate(a).files, export.generate(b).files
    assert {k: v for k, v in fa.items() if k.endswith((".c", ".h"))} == \
        {k: v for k, v in fb.items() if k.endswith((".c", ".h"))}


def test_beta_formula_of_the_paper_gives_the_same_controller_values() -> None:
    """beta = the paper's exponential written as a formula: the same u at random inputs."""
    data = raw("paper_tree_asymmetric_feasible")
    p = data["performance"]
    formula = copy.deepcopy(data)
    formula["performance"] = {k: p[k] for k in ("function", "delta_lower", "delta_upper")} | {
        "beta": f"({p['beta0']} - {p['beta_inf']})*exp(-{p['decay']}*t) + {p['beta_inf']}"}
    a, b = parse(data, "a"), parse(formula, "b")
    assert b.moving and not b.offset_terms
    rng = np.random.default_rng(3)
    for agent in (2, 5):
        ca_, cb = build_agent(a, agent), build_agent(b, agent)
        inputs = random_inside(a, ca_, rng, count=20)
        for row in zip(*inputs.columns(), strict=True):
            ua, ub = (np.asarray(c.function(*row)[0]).ravel() for c in (ca_, cb))
            assert np.allclose(ua, ub, rtol=1e-12, atol=1e-12)


# ====================================================================== 5. loader over time
def cycle(offsets: list, **extra) -> dict:
    """An undirected triangle with the given offsets (formulas allowed)."""
    return {
        "name": "tri", "system": {"agents": 3, "order": 2, "dim": 1},
        "graph": {"directed": False, "edges": [[1, 2], [2, 3], [3, 1]]},
        "formation": {"offsets": offsets},
        "performance": {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                        "beta0": 1.0, "beta_inf": 0.1, "decay": 1.0},
        "control": {"gains": [2.0, 5.0]}, "model": {"regressor": "none"},
        "initial": {"positions": [[0.0], [-1.0], [-2.0]]},
        "simulation": {"duration": 5.0}, **extra}


def test_time_varying_offsets_that_close_at_every_t_load() -> None:
    scn = parse(cycle([["1 + 0.5*sin(t)"], [1.0], ["-2 - 0.5*sin(t)"]]), "tri")
    assert scn.moving
    for t in np.linspace(0, 5, 11):
        total = sum(reference.signal(row).values(t)[0] for row in scn.offset_terms)
        assert abs(total) < 1e-12


def test_offsets_that_stop_closing_name_the_edge_and_the_time() -> None:
    """The offsets close at t = 0 but not later: refused with the cycle, edge and time."""
    with pytest.raises(ScenarioError) as info:
        parse(cycle([["1 + 0.5*sin(t)"], [1.0], [-2.0]]), "tri")
    text = str(info.value)
    assert "formation.offsets" in text and "do not close around the cycle" in text
    assert "(edge " in text and "at t = 0.0125 s" in text  # the first grid time after 0


def test_leader_offsets_around_a_cycle_through_the_leader_are_checked() -> None:
    """Two followers of the leader with an edge between them close a cycle through agent 0
    (undirected: a directed agent 2 fed by the leader and agent 1 is refused, see
    tests/test_manoeuvres.py)."""
    data = cycle([[1.0], [1.0], [-2.0]])
    data["graph"] = {"directed": False, "edges": [[1, 2], [2, 3]]}
    data["formation"] = {"offsets": [[1.0], [1.0]]}
    data["leader"] = {"trajectory": ["0.1*t"], "followers": [1, 2], "offsets": [[0.0], [-1.0]]}
    parse(data, "ok")  # p_2 - p_0 = (p_1 - p_0) - e^d_1 = -1: consistent
    data["leader"]["offsets"] = [[0.0], ["-1 + 0.1*t"]]
    with pytest.raises(ScenarioError, match="agent 0 is the leader") as info:
        parse(data, "bad")
    assert "leader.offsets" not in str(info.value) or "at t = " in str(info.value)


def test_leader_must_reach_every_agent() -> None:
    data = cycle([[1.0], [1.0]])
    data["graph"] = {"directed": True, "edges": [[1, 2], [1, 3]]}
    data["leader"] = {"trajectory": ["0.1*t"], "followers": [2], "offsets": [[0.0]]}
    with pytest.raises(ScenarioError, match=r"leader\.followers.*\[1, 3\] are not reachable"):
        parse(data, "unreached")
    data["leader"]["followers"] = [1]
    scn = parse(data, "reached")
    assert scn.all_edges[-1] == (0, 1) and len(scn.performance) == 3


def test_beta_schedule_is_checked_over_the_duration() -> None:
    data = cycle([[1.0], [1.0], [-2.0]])
    perf = {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0}
    data["performance"] = perf | {"beta": "1.2 - 0.5*t"}
    with pytest.raises(ScenarioError, match=r"performance\.beta.*beta\(0\) = 1\.2 must be <= "
                                            r"iota"):
        parse(data, "wide")
    data["performance"] = perf | {"beta": "0.9 - 0.25*t"}  # crosses 0 at t = 3.6
    with pytest.raises(ScenarioError, match=r"beta\(t\) = .* at t = 5 s; a funnel must stay"):
        parse(data, "collapsing")
    data["performance"] = perf | {"beta": "0.9", "beta0": 0.9}
    with pytest.raises(ScenarioError, match="give one or the other"):
        parse(data, "both")
    data["performance"] = perf | {"beta": "0.5 + 0.4*sqrt(t)"}  # infinite derivative at 0
    with pytest.raises(ScenarioError, match="derivative of order 1 is not finite at t = 0"):
        parse(data, "sqrt")


def test_initial_constraint_uses_the_references_at_t0() -> None:
    """An initial error inside P(delta beta(0)) of the formula, measured from e^d(0)."""
    data = cycle([["1 + 0.5*sin(t)"], [1.0], ["-2 - 0.5*sin(t)"]])
    data["performance"] = {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                           "beta": "0.2 + 0.3*exp(-t)"}  # beta(0) = 0.5: |e~| < P(0.5)
    data["initial"]["positions"] = [[0.0], [-1.0], [-2.0]]
    assert parse(data, "ok").initial_violations() == ()
    data["initial"]["positions"] = [[0.0], [-1.7], [-2.0]]  # e~_1(0) = 0.7 > P(0.5) = 0.577
    found = parse(data, "bad").initial_violations()
    assert [(v.edge, v.axis) for v in found] == [(1, 1), (2, 1)]
    assert found[0].upper == pytest.approx(0.5 / np.sqrt(1 - 0.25))


def test_to_toml_round_trips_a_moving_scenario() -> None:
    for name in MOVING:
        scn = load(SCENARIOS / f"{name}.toml")
        again = parse(tomllib.loads(scn.to_toml()), scn.path)
        assert again == scn
        assert again.controller_content() == scn.controller_content()


# ====================================================================== 6. simulation
def test_the_c_bound_check_uses_the_references_at_t(tmp_path: Path) -> None:
    """loop.c's true-state check (gap per edge and axis) against numpy's e~(t) and bounds
    at random points of the pentagon (leader edge included)."""
    from sim.harness import build
    scn = load(SCENARIOS / "pentagon_rotating_circle.toml")
    h = build(scn, tmp_path / "none", tmp_path / "build")
    rng = np.random.default_rng(11)
    times = rng.uniform(0, scn.duration, 20)
    x = np.stack([network_state(scn, float(t), rng) for t in times])
    y = np.concatenate([x.reshape(len(times), -1),
                        np.zeros((len(times), scn.agents * scn.nu))], axis=1)
    gap, _ = h.edge_margins(times, y)
    errors = scn.edge_errors(x[:, :, 0], times)
    lower = np.stack([p.bounds(times)[0] for p in scn.performance], axis=1)[..., None]
    upper = np.stack([p.bounds(times)[1] for p in scn.performance], axis=1)[..., None]
    assert np.allclose(gap, np.minimum(errors - lower, upper - errors), rtol=0, atol=1e-12)


#: the presets' stated sample rates (docs/moving-formations.md section 6): each passes 60 s
#: runs in double and float (measured); --find-rate's transient rates over the presets' own
#: durations are lower (100, 392, 100 Hz) and fail over 60 s
STATED_RATES = {"pentagon_rotating_circle": 200.0, "line_to_wedge": 1000.0,
                "docking_funnel": 200.0, "square_tour": 200.0}


@pytest.mark.parametrize("name", MOVING)
def test_sampled_float_run_at_the_stated_rate_passes(name: str, tmp_path: Path) -> None:
    """Each moving preset sampled at its stated rate with the float controller: every check
    passes (the bounds against e^d(t), p_0(t) and beta(t) at the true state)."""
    from sim.simulate import Settings, run
    scn = load(SCENARIOS / f"{name}.toml").replace(
        deployment={"rate": STATED_RATES[name], "real": "float"})
    result = run(scn, Settings(), generated_root=tmp_path / "none",
                 build_root=tmp_path / "build")
    assert result.passed, [c for c in result.checks if not c.passed]
    steady = result.summary["steady_state"]
    if scn.period is not None:  # the circle never settles: the periodic certificate
        assert steady["stable"] and steady["periodic"]["period_s"] == scn.period
    elif scn.leader_trajectory:  # a waypoint leader: the certificate does not cover leaders
        assert steady["applies"] is False
    else:  # the manoeuvre ends: certified at its final formation, stable at this rate
        assert "applies" not in steady and steady["stable"]
    if name == "docking_funnel":
        upper = scn.performance[0].bounds(result.times)[1]
        assert upper[-1] < 0.11 < upper[0]  # the funnel tightened from ~P(0.9) to ~P(0.1)


# ====================================================================== 7. the C
#: double C vs CasADi at the same inputs: rounding only (test_cexport's 1e-12 normwise)
DOUBLE_RTOL = 1e-12
#: float C vs the double CasADi function at float-rounded inputs, frac 0.5 of the funnel:
#: float rounding (6e-8) amplified by the barrier and jets; measured ~1e-5
FLOAT_RTOL = 1e-3
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]


@pytest.mark.parametrize("real", ["double", "float"])
@pytest.mark.parametrize("name", MOVING)
def test_c_of_the_moving_presets_matches_casadi(name: str, real: str, tmp_path: Path) -> None:
    """Every agent's C (strict C99 flags) against its CasADi function at random inputs
    inside the funnels at random t (the leader's edge included)."""
    import subprocess

    scn = load(SCENARIOS / f"{name}.toml")
    gen = export.generate(scn, export.ExportOptions(real=real))
    for f, text in gen.files.items():
        (tmp_path / f).write_text(text)
    sources = sorted(str(p) for p in tmp_path.glob("agent_*.c"))
    lib = tmp_path / "libagents.so"
    extra = ["-Wdouble-promotion"] if real == "float" else []
    subprocess.run(["gcc", *STRICT, *extra, "-O1", "-shared", "-fPIC", *sources, "-o", str(lib),
                    "-lm"], check=True, capture_output=True)
    rng = np.random.default_rng(29)
    tol = DOUBLE_RTOL if real == "double" else FLOAT_RTOL
    for ctrl in gen.controllers:
        inputs = random_inside(scn, ctrl, rng, count=50, frac=0.5 if real == "float" else 0.8)
        inputs = inputs.rounded(real)
        py = [np.asarray(o).T for o in ctrl.function.map(len(inputs))(*inputs.casadi_args())]
        c = (c_double(lib, ctrl.function, inputs) if real == "double"
             else c_float(lib, ctrl.function, inputs))
        if not ctrl.edges:  # a root without edges: margin +inf (SPEC section 2)
            assert np.all(np.isposinf(py[2])) and np.all(np.isposinf(c[2]))
            py, c = py[:2], c[:2]
        for a, b in zip(py, c, strict=True):
            assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
            scale = np.maximum(np.max(np.abs(a), axis=1, initial=0.0), 1.0)
            assert np.all(np.max(np.abs(a - b), axis=1, initial=0.0) <= tol * scale), (
                name, ctrl.agent)
        if ctrl.edges:
            assert np.all(py[2] > 0), "inside the funnels the margin is positive"


def c_double(lib: Path, f, inputs) -> list[np.ndarray]:
    import casadi as ca
    out = ca.external(f.name(), str(lib)).map(len(inputs))(*inputs.casadi_args())
    return [np.asarray(o).T for o in out]


def c_float(lib: Path, f, inputs) -> list[np.ndarray]:
    """The float build through ctypes (casadi.external assumes casadi_real = double)."""
    import ctypes
    fn = getattr(ctypes.CDLL(str(lib)), f.name())
    fn.restype = ctypes.c_int
    fp = ctypes.POINTER(ctypes.c_float)
    ins = [np.ascontiguousarray(a, dtype=np.float32) for a in inputs.columns()]
    outs = [np.zeros((len(inputs), f.nnz_out(o)), np.float32) for o in range(3)]
    w = np.zeros(max(int(f.sz_w()), 1), np.float32)
    iw = np.zeros(max(int(f.sz_iw()), 1), np.int64)
    arg = (fp * max(int(f.sz_arg()), 4))()
    res = (fp * max(int(f.sz_res()), 3))()
    for row in range(len(inputs)):
        for j, a in enumerate(ins):
            arg[j] = a[row].ctypes.data_as(fp)
        for j, o in enumerate(outs):
            res[j] = o[row].ctypes.data_as(fp)
        assert fn(arg, res, iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)),
                  w.ctypes.data_as(fp), 0) == 0
    return [o.astype(float) for o in outs]


def test_fixes_of_an_infeasible_start_never_name_beta0_of_a_formula() -> None:
    """With a formula beta the file has no beta0 to raise: the fixes offer the deltas only."""
    data = cycle([["1 + 0.5*sin(t)"], [1.0], ["-2 - 0.5*sin(t)"]])
    data["performance"] = {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 0.5,
                           "beta": "0.2 + 0.3*exp(-t)"}
    data["initial"]["positions"] = [[0.0], [-1.4], [-2.2]]  # e~(0) = 0.4, -0.2, -0.2
    scn = parse(data, "bad")
    assert scn.initial_violations()
    fixes = scn.feasibility_fixes()
    assert "beta0" not in fixes and 0.74 < fixes["delta_upper"] < 0.75


def test_find_rate_of_a_moving_preset_reports_the_transient_rate(tmp_path: Path) -> None:
    """No certificate for a formation that never settles and states no period (the
    pentagon's leader circles; its [formation] period removed): --find-rate's rate is the
    transient one, and rate.json says why."""
    from codegen.scenario import Deployment
    from sim.harness import build
    from sim.rate import find_rate
    from sim.simulate import Settings
    scn = load(SCENARIOS / "pentagon_rotating_circle.toml").replace(period=None)
    h = build(scn, tmp_path / "none", tmp_path / "build")
    deployment = Deployment(100.0, noise=(0.0,) * scn.order)
    record = find_rate(scn, deployment, Settings(), h).as_dict(deployment)
    assert record["decided_by"] == "transient" and record["steady_state_rate_hz"] is None
    assert record["min_rate_hz"] == record["transient_rate_hz"] is not None
    assert record["steady_state"]["applies"] is False
    low, high = record["bracket"]
    assert low < high == record["min_rate_hz"]


#: around the certified rate: below it the 60 s run must leave a funnel, above it pass
CERTIFIED_FACTORS = (0.9, 1.1)
LONG_RUN = 60.0  # s: six times the docking preset, long enough for the slow divergence


def test_a_settled_manoeuvre_is_certified_and_the_long_runs_agree(tmp_path: Path) -> None:
    """The docking manoeuvre ends (its tanh steps are constant in double from t = 1e4 s), so
    the loop linearized at its final formation certifies a rate; 60 s runs fail 10% below it
    and pass 10% above it, while --find-rate's transient rate over the 10 s preset is lower."""
    from sim.harness import build
    from sim.simulate import Settings, run
    from sim.steady import certificate, settles
    scn = load(SCENARIOS / "docking_funnel.toml")
    assert settles(scn) and not settles(load(SCENARIOS / "pentagon_rotating_circle.toml"))
    h = build(scn, tmp_path / "none", tmp_path / "build")
    rate = certificate(h, scn.replace(deployment={"rate": 200.0}), None, True).rate_hz
    assert rate is not None and 100.0 < rate < 120.0  # the 60 s runs of docs: 100 fails
    outcomes = []
    for factor in CERTIFIED_FACTORS:
        s = scn.replace(duration=LONG_RUN, deployment={"rate": factor * rate})
        outcomes.append(run(s, Settings(), harness=h, record=False).passed)
    assert outcomes == [False, True]

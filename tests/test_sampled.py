"""Issue 8: the loop a robot runs. The sampled-data loop in C (zero-order hold, float agents,
noise, delay, saturation) against independent references, its generator, its determinism,
the reuse key of the compiled controllers, --find-rate and the new command-line rules."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from deployments import harness_of, preset, sampled
from scipy.integrate import solve_ivp

from codegen import export
from codegen.scenario import Deployment, Scenario, load, parse
from sim.harness import c_sources
from sim.sampled import normals, run_sampled
from sim.simulate import Settings, run

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"

#: a 20 kHz loop is the continuous one up to O(1/rate) hold errors: the issue's 1%.
HIGH_RATE_MARGIN_RTOL = 0.01
#: chains of integrators with u held are polynomials in t of degree <= n <= 5, which DOPRI5
#: integrates exactly up to rounding: the issue's 1e-10 (measured ~1e-13).
ZOH_TOL = 1e-10
#: C loop (DOPRI5, rtol 1e-11) vs the Python loop (DOP853, rtol 1e-12) at the samples of a
#: 1 s run: both integrate the same held-input plant between identical controller calls;
#: measured <= 1e-9 relative (double) -- float agents are the same float code on both sides.
LOOP_RTOL = 1e-7
#: standard errors allowed for the generator's mean and standard deviation (the issue's 4).
GENERATOR_SIGMAS = 4.0


# ---------------------------------------------------------------------- high rate
def test_high_rate_reproduces_the_continuous_run(build_root: Path) -> None:
    scn = preset("paper_cycle_asymmetric")
    h = harness_of(scn, build_root)
    continuous = run(scn, harness=h).summary
    fast = run(sampled(scn, rate=20_000.0), harness=h, record=False).summary
    assert fast["passed"] and continuous["passed"]
    for key in ("min_margin", "min_normalized_margin"):
        change = abs(fast[key] - continuous[key]) / abs(continuous[key])
        assert change < HIGH_RATE_MARGIN_RTOL, (key, fast[key], continuous[key])


# ---------------------------------------------------------------------- zero-order hold
def chain_scenario(order: int) -> Scenario:
    """A directed path of 3 agents with no regressor: x_{i,n}' = u_i exactly."""
    raw = tomllib.loads((SCENARIOS / "paper_tree_global.toml").read_text())
    raw |= {"name": f"chain_n{order}", "system": {"agents": 3, "order": order, "dim": 2}}
    raw["graph"] = {"directed": True, "edges": [[2, 1], [3, 2]]}
    raw["formation"] = {"positions": [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]}
    raw["control"] = {"gains": [2.0, 3.0, 4.0][:order]}
    raw["model"] = {"regressor": "none"}
    raw["initial"] = {"positions": [[1.3, 0.2], [0.1, 1.2], [-1.1, -0.3]],
                      "velocities": [[0.1, 0.0], [0.0, -0.1], [0.2, 0.1]]}
    raw["simulation"]["duration"] = 2.0
    return parse(raw, "<chain>")


@pytest.mark.parametrize("order", [2, 3])
def test_zero_order_hold_is_exact(build_root: Path, order: int) -> None:
    """With u held, x_{i,q}(t + h) = sum_j x_{i,q+j} h^j / j! + u h^(n-q+1) / (n-q+1)!:
    every sample of the C loop equals this exact discrete-time solution."""
    scn = chain_scenario(order)
    rate = 50.0
    h = harness_of(scn, build_root)
    r = run_sampled(h, scn, Deployment(rate, noise=(0.0,) * order), rtol=1e-8, atol=1e-10)
    assert r.stride == 1 and r.status.name == "OK"
    x = h.states(r.y)  # (K + 1, N, n, d)
    dt = 1.0 / rate
    worst = 0.0
    for k in range(len(r.t) - 2):
        exact = np.zeros_like(x[k])
        for q in range(order):
            exact[:, q] = sum(x[k][:, q + j] * dt**j / math.factorial(j)
                              for j in range(order - q))
            exact[:, q] += r.u[k] * dt ** (order - q) / math.factorial(order - q)
        worst = max(worst, float(np.max(np.abs(x[k + 1] - exact) / (1 + np.abs(exact)))))
    assert worst < ZOH_TOL, worst


# ---------------------------------------------------------------------- independent loop
class PythonLoop:
    """The sampled loop written again from its description, for comparison: each agent's
    generated C called one at a time (casadi.external in double; ctypes on the float
    objects), the plant integrated by scipy between samples (numpy friction), the noise
    values taken from the generator at the counters the contract defines."""

    def __init__(self, scn: Scenario, folder: Path, real: str, h) -> None:
        self.scn, self.real, self.h = scn, real, h
        manifest = json.loads((folder / "manifest.json").read_text())
        self.agents = manifest["agents"]
        lib = folder / "libagents.so"
        subprocess.run(["cc", *export.CFLAGS.split(), "-fPIC", "-shared", "-o", str(lib),
                        *[str(folder / f) for f in c_sources(manifest)], "-lm"], check=True)
        if real == "double":
            self.calls = [ca.external(a["function"], str(lib)) for a in self.agents]
        else:
            self.so = ctypes.CDLL(str(lib))
        self.max_nbr = max(len(a["neighbours"]) for a in self.agents)

    def agent(self, i: int, t: float, x: np.ndarray, nbr: np.ndarray, th: np.ndarray):
        if self.real == "double":
            u, thd, m = self.calls[i](t, x, nbr, th)
            return u.full().ravel(), thd.full().ravel(), float(m)
        a = self.agents[i]
        f32 = ctypes.POINTER(ctypes.c_float)
        ins = [np.array([t], np.float32), x.astype(np.float32), nbr.astype(np.float32),
               th.astype(np.float32)]
        outs = [np.zeros(self.scn.dim, np.float32), np.zeros(max(self.scn.nu, 1), np.float32),
                np.zeros(1, np.float32)]
        arg = (f32 * 4)(*[v.ctypes.data_as(f32) for v in ins])
        res = (f32 * 3)(*[v.ctypes.data_as(f32) for v in outs])
        iw = (ctypes.c_longlong * max(a["work"]["sz_iw"], 1))()
        w = (ctypes.c_float * max(a["work"]["sz_w"], 1))()
        fn = getattr(self.so, a["function"])
        assert fn(arg, res, iw, w, 0) == 0
        return (outs[0].astype(float), outs[1][: self.scn.nu].astype(float), float(outs[2][0]))

    def plant(self, i: int, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        scn = self.scn
        n, d = scn.order, scn.dim
        xs = x.reshape(n, d)
        accel = u.copy()
        if scn.regressor == "friction":
            p = scn.parameters
            v = xs[1]
            accel -= (np.tanh(p["k1"] * v) - np.tanh(p["k2"] * v)) * np.asarray(scn.theta[i])
        return np.concatenate([xs[1:].ravel(), accel])

    def run(self, dep: Deployment) -> dict:
        scn, h = self.scn, self.h
        N, n, d = scn.agents, scn.order, scn.dim
        nx = n * d
        x = scn.initial_state().reshape(N, nx)
        th = np.asarray(scn.initial_theta_hat, float).reshape(N, scn.nu)
        samples = int(math.ceil(scn.duration * dep.rate - 1e-9))
        history, out = [], {"x": [], "u": [], "theta_hat": [], "margin": []}
        sigma = np.repeat(np.asarray(dep.noise), d)
        for k in range(samples):
            tk, tk1 = k / dep.rate, min((k + 1) / dep.rate, scn.duration)
            history.append(x.copy())
            late = history[max(k - dep.delay, 0)]
            u = np.zeros((N, d))
            thd = np.zeros((N, scn.nu))
            margins = np.zeros(N)
            for i, a in enumerate(self.agents):
                base = (k * N + i) * (self.max_nbr + 1)
                own = x[i] + sigma * normals(h, dep.seed, base * nx, nx)
                nbr = [late[j - 1] + sigma * normals(h, dep.seed, (base + p + 1) * nx, nx)
                       for p, j in enumerate(a["neighbours"])]
                u[i], thd[i], margins[i] = self.agent(i, tk, own, np.concatenate(nbr)
                                                      if nbr else np.zeros(0), th[i])
            if dep.u_max is not None:
                u = np.clip(u, -dep.u_max, dep.u_max)
            for key, value in (("x", x), ("u", u), ("theta_hat", th), ("margin", margins)):
                out[key].append(value.copy())
            th = th + thd / dep.rate
            if self.real == "float":
                th = th.astype(np.float32).astype(float)
            sol = solve_ivp(lambda t, y, u=u: np.concatenate(
                [self.plant(i, y[i * nx:(i + 1) * nx], u[i]) for i in range(N)]),
                (tk, tk1), x.ravel(), method="DOP853", rtol=1e-12, atol=1e-14)
            x = sol.y[:, -1].reshape(N, nx)
        return {k: np.array(v) for k, v in out.items()}


MODES = {
    "double": dict(real="double"),
    "float": dict(real="float"),
    "noise": dict(real="double", noise=(0.01, 0.01), seed=7),
    "delay": dict(real="double", delay=3),
    "saturation": dict(real="double", u_max=40.0),
}


@pytest.mark.parametrize("mode", sorted(MODES))
def test_python_loop_agrees_with_the_c_loop(build_root: Path, tmp_path: Path, mode: str) -> None:
    settings = dict(MODES[mode])
    real = settings.pop("real")
    scn = dataclasses.replace(preset("paper_undirected_global"), duration=0.6)
    dep = Deployment(200.0, real=real, noise=settings.pop("noise", (0.0, 0.0)), **settings)
    h = harness_of(scn, build_root, real)
    c = run_sampled(h, scn, dep, rtol=1e-11, atol=1e-13)
    folder = export.write(export.generate(scn, export.ExportOptions(real=real)),
                          tmp_path).directory
    py = PythonLoop(scn, folder, real, h).run(dep)
    samples = len(py["u"])
    assert c.stride == 1 and len(c.t) == samples + 1
    x_c = h.states(c.y[:samples]).reshape(samples, scn.agents, -1)
    scale = 1.0 + np.abs(py["x"])
    assert np.max(np.abs(x_c - py["x"]) / scale) < LOOP_RTOL
    assert np.max(np.abs(c.u[:samples] - py["u"]) / (1 + np.abs(py["u"]))) < LOOP_RTOL
    assert np.max(np.abs(h.theta_hat(c.y[:samples]) - py["theta_hat"])) < LOOP_RTOL
    assert np.max(np.abs(c.margin[:samples] - py["margin"])) < LOOP_RTOL
    if mode == "saturation":
        assert np.max(np.abs(c.u)) <= 40.0
        assert np.any(np.abs(py["u"]) == 40.0)


# ---------------------------------------------------------------------- generator
def test_generator_statistics(build_root: Path) -> None:
    h = harness_of(preset("paper_tree_global"), build_root)
    draws = normals(h, 12345, 0, 1_000_000)
    n = draws.size
    assert abs(draws.mean()) < GENERATOR_SIGMAS / math.sqrt(n)
    assert abs(draws.std() - 1.0) < GENERATOR_SIGMAS / math.sqrt(2 * n)
    # counter-based: any window of the stream is the same numbers
    assert np.array_equal(normals(h, 12345, 500_000, 10), draws[500_000:500_010])
    assert not np.array_equal(normals(h, 12346, 0, 10), draws[:10])


def run_cli(tmp_path: Path, *args: str, build: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim", *args, "--build",
                           str(build or tmp_path / "build")], capture_output=True, text=True,
                          cwd=tmp_path, check=False)


def report_without_wall_time(folder: Path) -> dict:
    report = json.loads((folder / "report.json").read_text())
    report.pop("wall_time_s")
    return report


def test_same_seed_same_report_other_seed_another(tmp_path: Path, build_root: Path) -> None:
    file = str(SCENARIOS / "paper_cycle_global.toml")
    reports = {}
    for label, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        out = tmp_path / label
        proc = run_cli(tmp_path, file, "--rate", "300", "--noise", "0.01,0.01", "--seed", seed,
                       "--out", str(out), "--no-figures", build=build_root)
        assert proc.returncode in (0, 3), proc.stderr
        reports[label] = report_without_wall_time(out / "paper_cycle_global")
        with np.load(out / "paper_cycle_global" / "timeseries.npz") as data:
            reports[label]["x"] = data["x"].tobytes()
    assert reports["a"] == reports["b"]  # bit for bit
    assert reports["a"]["x"] != reports["c"]["x"]
    assert reports["a"]["min_margin"] != reports["c"]["min_margin"]


# ---------------------------------------------------------------------- saturation
def test_saturation_bounds_u_and_counts_clipped_samples(build_root: Path) -> None:
    scn = preset("paper_tree_global")
    h = harness_of(scn, build_root)
    r = run(sampled(scn, rate=500.0, u_max=60.0), harness=h)
    s = r.summary
    assert np.max(np.abs(r.u)) <= 60.0
    assert s["max_abs_u"] <= 60.0
    clipped = np.any(np.abs(r.u) == 60.0, axis=2)  # (samples + end, N)
    assert r.sampled is not None and r.sampled.stride == 1
    expected = float(np.mean(clipped[:-1]))  # the end record repeats the last sample's u
    assert s["saturated_fraction"] == pytest.approx(expected, abs=1e-12)
    assert 0 < s["saturated_fraction"] < 1


# ---------------------------------------------------------------------- reuse key
def test_changed_gains_get_their_own_controllers(build_root: Path) -> None:
    """dataclasses.replace(scn, gains=...) never reuses C built with the old gains; a
    scenario that differs only in run-time data runs on the same library."""
    scn = preset("paper_tree_global")
    h = harness_of(scn, build_root)
    stiff = dataclasses.replace(scn, gains=(99.0, 99.0))
    h2 = harness_of(stiff, build_root)
    assert h2.key != h.key and h2.path != h.path
    assert not h.accepts(stiff) and h2.accepts(stiff)
    y0 = h.initial_state()[None, :]
    u1, _ = h.controls(np.zeros(1), y0)
    u2, _ = h2.controls(np.zeros(1), y0)
    assert not np.allclose(u1, u2)
    moved = dataclasses.replace(scn, initial_positions=((0.0, 0.0),) * 5, theta=((0.3, 0.1),) * 5,
                                duration=3.0, deployment=Deployment(100.0, noise=(0.0, 0.0)))
    assert h.accepts(moved)
    assert harness_of(moved, build_root).path == h.path
    with pytest.raises(ValueError, match="other controllers"):
        run(stiff, harness=h)


def test_a_new_toolchain_never_loads_an_old_library(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The library's cache key covers the compiler and its flags as well as the sources:
    other flags compile their own library, the same ones reuse it."""
    from sim import integrate
    from sim.harness import compile_library

    files = {"f.c": b"int edgeform_key_probe(void) { return 1; }\n"}
    first = compile_library(files, ["f.c"], tmp_path)
    assert compile_library(files, ["f.c"], tmp_path) == first
    monkeypatch.setattr(integrate, "FLAGS", (*integrate.FLAGS, "-DEDGEFORM_KEY_PROBE"))
    integrate.toolchain.cache_clear()
    try:
        other = compile_library(files, ["f.c"], tmp_path)
    finally:
        integrate.toolchain.cache_clear()
    assert other != first and other.exists() and first.exists()


def test_generated_folder_with_float_c_is_not_replaced_by_double(tmp_path: Path) -> None:
    gen = tmp_path / "gen"
    file = str(SCENARIOS / "paper_tree_global.toml")
    proc = subprocess.run([sys.executable, "-m", "codegen", file, "--real", "float", "--out",
                           str(gen)], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    double = run_cli(tmp_path, file, "--generated", str(gen), "--out", str(tmp_path / "r"))
    assert double.returncode == 2
    lines = double.stderr.strip().splitlines()
    assert len(lines) == 1 and "--generated" in lines[0] and "real = 'float'" in lines[0], lines
    assert not (tmp_path / "r").exists()
    single = run_cli(tmp_path, file, "--generated", str(gen), "--rate", "300", "--real",
                     "float", "--out", str(tmp_path / "r"))
    assert single.returncode == 0, single.stderr
    assert f"generated C of {gen / 'paper_tree_global'} (current)" in single.stdout
    report = json.loads((tmp_path / "r" / "paper_tree_global" / "report.json").read_text())
    assert report["deployment"]["real"] == "float"
    assert report["controllers"] == str(gen / "paper_tree_global")


# ---------------------------------------------------------------------- --find-rate
def test_find_rate_says_when_no_rate_was_decided(tmp_path: Path, build_root: Path) -> None:
    """A step budget too small for any rate: every run is undecided, and the search says so
    rather than only that no rate passed."""
    proc = run_cli(tmp_path, str(SCENARIOS / "line4_order4.toml"), "--find-rate",
                   "--max-steps", "10", "--no-figures", "--out", str(tmp_path / "r"),
                   build=build_root)
    assert proc.returncode == 3, proc.stderr
    assert "no rate up to 100 kHz passes" in proc.stdout
    assert proc.stderr.strip() == ("note: 4 of 4 rates were undecided, not failed (the "
                                   "integrator gave up or the step budget ran out: raise "
                                   "--max-steps)"), proc.stderr
    tried = json.loads((tmp_path / "r" / "line4_order4" / "rate.json").read_text())["tried"]
    assert {t["outcome"] for t in tried} == {"undecided"}


def test_find_rate_brackets_the_minimum_safe_rate(tmp_path: Path, build_root: Path) -> None:
    file = str(SCENARIOS / "paper_tree_global.toml")
    out = tmp_path / "r"
    proc = run_cli(tmp_path, file, "--find-rate", "--out", str(out), build=build_root)
    assert proc.returncode == 0, proc.stderr
    rate = json.loads((out / "paper_tree_global" / "rate.json").read_text())
    assert (out / "paper_tree_global" / "rate.png").stat().st_size > 1000
    low, high = rate["bracket"]
    assert high == rate["min_rate_hz"] and high / low <= 1.05
    tried = {t["rate_hz"]: t for t in rate["tried"]}
    assert tried[high]["passed"]
    # the simulated search's own bracket: its lower end fails a check
    transient = rate["transient_rate_hz"]
    failed = max(t for t in tried if t < transient)
    assert {"rate_hz", "passed", "min_margin", "min_normalized_margin", "max_abs_u",
            "failed_check"} <= set(tried[failed])
    assert not tried[failed]["transient_passed"] and tried[failed]["failed_check"]["name"]
    if rate["decided_by"] == "steady_state":  # the bracket's lower end: the certificate's
        assert rate["steady_state"]["rate_bracket"][0] == low
    for factor in (1.5, 2.0):  # the non-monotonicity confirmations were run
        assert any(math.isclose(r, high * factor, rel_tol=1e-5) for r in tried)
    # the reported rate passes and the lower end of its bracket fails, as plain runs
    assert run_cli(tmp_path, file, "--rate", repr(high), "--out", str(tmp_path / "p"),
                   build=build_root).returncode == 0
    failing = run_cli(tmp_path, file, "--rate", repr(low), "--out", str(tmp_path / "f"),
                      build=build_root)
    assert failing.returncode == 3, failing.stderr


# ---------------------------------------------------------------------- bad input
FLAG_CASES = [
    (["--rate", "0"], "--rate", "must be > 0"),
    (["--rate", "inf"], "--rate", "finite"),
    (["--rate", "2e6"], "--rate", "must be <= 1e+06"),
    (["--rate", "100", "--real", "half"], "--real", "invalid choice"),
    (["--rate", "100", "--noise", "0.01"], "--noise", "must have 2 entries"),
    (["--rate", "100", "--noise", "0.01,-1"], "--noise[2]", "must be >= 0"),
    (["--rate", "100", "--noise", "a,b"], "--noise", "comma-separated numbers"),
    (["--rate", "100", "--delay", "-1"], "--delay", "must be >= 0"),
    (["--rate", "100", "--u-max", "0"], "--u-max", "must be > 0"),
    (["--rate", "100", "--seed", "-2"], "--seed", "must be >= 0"),
    (["--real", "float"], "--rate", "needs a sample rate"),
    (["--find-rate", "--rate", "100"], "--rate", "leave out --rate"),
    (["--find-rate", "--continuous"], "--continuous", "leave out --continuous"),
    (["--continuous", "--rate", "100"], "--rate", "continuous time ignores"),
    (["--rtol", "inf"], "--rtol", "finite"),
    (["--rtol", "1e-300"], "--rtol", "must be >= 1e-14"),
]


@pytest.mark.parametrize(("flags", "key", "fragment"), FLAG_CASES,
                         ids=[" ".join(c[0]) for c in FLAG_CASES])
def test_bad_flags_exit_2_with_one_line(tmp_path: Path, flags: list[str], key: str,
                                        fragment: str) -> None:
    proc = run_cli(tmp_path, str(SCENARIOS / "paper_tree_global.toml"), *flags, "--out",
                   str(tmp_path / "r"))
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in proc.stderr
    assert key in lines[0] and fragment in lines[0], lines[0]
    assert not (tmp_path / "r").exists()


def test_adaptation_is_optional_without_a_regressor(tmp_path: Path) -> None:
    raw = tomllib.loads((SCENARIOS / "line4_order4.toml").read_text())
    raw["control"].pop("adaptation", None)
    assert raw["model"]["regressor"] == "none"
    assert load_dict(raw, tmp_path).adaptation == ()
    raw["control"]["adaptation"] = 5.0  # given anyway: ignored, not an error
    assert load_dict(raw, tmp_path).adaptation == ()


def load_dict(raw: dict, tmp_path: Path) -> Scenario:
    import tomli_w

    path = tmp_path / "case.toml"
    path.write_text(tomli_w.dumps(raw))
    return load(path)


def test_settings_defaults_are_what_the_docs_say() -> None:
    assert Settings().bound_limit is None and Settings().growth_factor == 2.0

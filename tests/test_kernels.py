"""Structure-shared kernels (codegen.kernels, layout "shared"): the same bits as the per-agent
C on every preset and on random heterogeneous graphs, in double and float; the structure key
separates what changes the expression graph; the shared files keep SPEC section 2's
interface (casadi.external loads agent_<i>)."""

from __future__ import annotations

import ctypes
import json
import subprocess
from pathlib import Path

import casadi as ca
import factory
import numpy as np
import pytest

from codegen import export, kernels
from codegen.scenario import Scenario, load, parse

PRESETS = sorted(p.stem for p in factory.SCENARIO_DIR.glob("*.toml"))
REALS = ("double", "float")
POINTS = 40  # random inputs per agent
SEED = 21


def heterogeneous(seed: int, kind: str, order: int, dim: int, agents: int) -> Scenario:
    """A random graph whose agents differ in every number a kernel takes as a parameter:
    per-agent gains and adaptation, per-edge bounds (some global, some tan), offsets."""
    rng = np.random.default_rng(seed)
    raw = factory.scenario_dict(rng, agents=agents, order=order, dim=dim, kind=kind)
    raw["name"] = f"hetero_{kind}"
    m = len(raw["graph"]["edges"])
    overrides = []
    for k in range(1, m + 1):
        choice = int(rng.integers(0, 3))
        if choice == 0:  # global
            overrides.append({"edge": k, "function": "tan", "delta_lower": 1.0,
                              "delta_upper": 1.0, "beta0": float(np.pi / 2),
                              "beta_inf": 0.2, "decay": float(rng.uniform(0.3, 2.0))})
        elif choice == 1:
            lo, hi = (float(v) for v in rng.uniform(0.3, 1.0, 2))
            overrides.append({"edge": k, "delta_lower": lo, "delta_upper": hi,
                              "beta0": float(rng.uniform(0.5, 0.9)),
                              "beta_inf": float(rng.uniform(0.05, 0.2))})
    raw["performance"]["edges"] = overrides
    raw["control"]["gains"] = rng.uniform(1.0, 4.0, (agents, order)).tolist()
    raw["control"]["adaptation"] = rng.uniform(0.5, 2.0, (agents, dim)).tolist()
    return parse(raw, f"<{raw['name']}>")


RANDOM = {"hetero_undirected": (3, "undirected", 2, 2, 9), "hetero_tree": (4, "tree", 3, 1, 7)}


def scenario(key: str) -> Scenario:
    if key in RANDOM:
        return heterogeneous(*RANDOM[key])
    return load(factory.SCENARIO_DIR / f"{key}.toml")


def compile_set(scn: Scenario, options: export.ExportOptions, root: Path,
                flags: tuple[str, ...] = ()) -> tuple[Path, dict]:
    """Write and compile one layout's C into a shared library: (library, manifest)."""
    gen = export.generate(scn, options)
    folder = export.write(gen, root / options.layout).directory
    sources = sorted(str(p) for p in folder.glob("*.c") if p.name != "firmware_example.c")
    lib = folder / f"lib{len(flags)}.so"
    subprocess.run(["cc", *export.CFLAGS.split(), "-O3", "-fPIC", "-shared", *flags, *sources,
                    "-o", str(lib), "-lm"], check=True, capture_output=True, text=True)
    return lib, json.loads((folder / "manifest.json").read_text())


def call(lib: ctypes.CDLL, entry: dict, real: str, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """agent_<i> of a compiled set at one point, in its own precision (ctypes)."""
    ctype, dtype = (ctypes.c_double, np.float64) if real == "double" else (ctypes.c_float,
                                                                           np.float32)
    ins = [np.ascontiguousarray(v, dtype=dtype) for v in inputs]
    outs = [np.full(max(o["size"], 1), np.nan, dtype) for o in entry["outputs"]]
    work = entry["work"]
    ptr = ctypes.POINTER(ctype)
    arg = (ptr * max(work["sz_arg"], 4))(*[a.ctypes.data_as(ptr) for a in ins])
    res = (ptr * max(work["sz_res"], 3))(*[o.ctypes.data_as(ptr) for o in outs])
    iw = (ctypes.c_longlong * max(work["sz_iw"], 1))()
    w = (ctype * max(work["sz_w"], 1))()
    fn = getattr(lib, entry["function"])
    assert fn(arg, res, iw, w, 0) == 0
    return [o[:spec["size"]] for o, spec in zip(outs, entry["outputs"], strict=True)]


def points(scn: Scenario, rng: np.random.Generator, count: int) -> list[tuple]:
    """(t, every agent's x, theta_hat) near the formation (mostly inside the funnels), some
    far from it."""
    n, d, N = scn.order, scn.dim, scn.agents
    x0 = scn.initial_state().reshape(N, n * d)
    out = []
    for j in range(count):
        spread = 0.05 if j % 4 else 2.0
        x = x0 + rng.normal(scale=spread, size=x0.shape)
        out.append((float(rng.uniform(0, scn.duration)), x,
                    rng.normal(scale=0.3, size=(N, scn.nu))))
    return out


def bits(values: list[np.ndarray]) -> list[bytes]:
    return [np.ascontiguousarray(v).tobytes() for v in values]


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("key", [*PRESETS, *RANDOM])
def test_shared_kernels_give_the_per_agent_bits(key: str, real: str, tmp_path: Path) -> None:
    scn = scenario(key)
    libs, manifests = {}, {}
    for layout in export.LAYOUTS:
        lib, manifests[layout] = compile_set(scn, export.ExportOptions(real=real,
                                                                       layout=layout),
                                             tmp_path)
        libs[layout] = ctypes.CDLL(str(lib))
    shared = manifests["shared"]
    assert shared["layout"] == "shared"
    assert shared["controller_sha256"] == manifests["agent"]["controller_sha256"]
    # every fixed preset's agents are straight-line: all shared; a moving formation's
    # formulas of t are part of its graph: exported per agent (codegen.kernels)
    assert sorted(i for k in shared["kernels"] for i in k["agents"]) == (
        [] if scn.moving else list(range(1, scn.agents + 1)))
    rng = np.random.default_rng(SEED)
    compared = 0
    for t, x, theta_hat in points(scn, rng, POINTS):
        for a_entry, s_entry in zip(manifests["agent"]["agents"], shared["agents"],
                                    strict=True):
            i = a_entry["id"]
            assert s_entry["neighbours"] == a_entry["neighbours"]
            assert {k: v for k, v in s_entry["work"].items() if k != "sz_arg"} == {
                k: v for k, v in a_entry["work"].items() if k != "sz_arg"}
            nbr = np.concatenate([x[j - 1] for j in a_entry["neighbours"]] or [np.zeros(0)])
            inputs = [np.array([t]), x[i - 1], nbr, theta_hat[i - 1]]
            want = call(libs["agent"], a_entry, real, inputs)
            got = call(libs["shared"], s_entry, real, inputs)
            assert bits(got) == bits(want), (f"agent {i} at t={t}: shared {got} vs per-agent "
                                              f"{want}")
            compared += 1
    assert compared == POINTS * scn.agents


def test_structure_key_separates_graph_changes() -> None:
    """Numbers that only scale are parameters; a constraint kind, a role or a function is
    structure (a global bound folds differently from an asymmetric one)."""
    scn = load(factory.SCENARIO_DIR / "paper_cycle_asymmetric.toml")
    keys = {kernels.structure(scn, i) for i in range(1, scn.agents + 1)}
    assert len(keys) == 1  # a directed cycle: every agent alike
    perf = list(scn.performance)
    perf[0] = perf[0].global_funnel()
    changed = scn.replace(performance=tuple(perf)) if hasattr(scn, "replace") else None
    assert changed is not None
    head = scn.edges[0][1]  # the agent that uses edge 1
    assert kernels.structure(changed, head) != kernels.structure(scn, head)
    others = [i for i in range(1, scn.agents + 1) if i != head]
    assert {kernels.structure(changed, i) for i in others} == keys


def test_ring_of_many_agents_has_one_kernel(tmp_path: Path) -> None:
    """A directed ring: one kernel for every agent, whatever N (build flat in N); the shared
    set still loads through casadi.external agent by agent, with the API functions as
    aliases (GCC on ELF) and as forwarders (EDGEFORM_NO_ALIAS, other compilers)."""
    N = 12
    rng = np.random.default_rng(0)
    angles = np.linspace(0, 2 * np.pi, N, endpoint=False)
    raw = {"name": "ring12", "system": {"agents": N, "order": 2, "dim": 2},
           "graph": {"directed": True, "edges": [[i, i % N + 1] for i in range(1, N + 1)]},
           "formation": {"positions": np.c_[np.cos(angles), np.sin(angles)].tolist()},
           "performance": {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                           "beta0": 1.0, "beta_inf": 0.1, "decay": 1.0},
           "control": {"gains": [2.0, 5.0], "adaptation": 1.0},
           "model": {"regressor": "friction", "theta": [0.25, 0.25]},
           "initial": {"positions": (np.c_[np.cos(angles), np.sin(angles)]
                                     + rng.normal(scale=0.01, size=(N, 2))).tolist()},
           "simulation": {"duration": 1.0}}
    scn = parse(raw, "<ring12>")
    gen = export.generate(scn, export.ExportOptions(layout="shared"))
    assert [k.agents for k in gen.kernels.kernels] == [tuple(range(1, N + 1))]
    assert sorted(f for f in gen.files if f.endswith(".c")) == [
        "firmware_example.c", "fleet.c", "kernel_1.c"]
    for flags in [(), ("-DEDGEFORM_NO_ALIAS",)]:
        lib, manifest = compile_set(scn, export.ExportOptions(layout="shared"),
                                    tmp_path / str(len(flags)), flags)
        check_external(scn, lib, manifest)


def check_external(scn: Scenario, lib: Path, manifest: dict) -> None:
    """agent_<i> through casadi.external: SPEC's names and sizes, the bits of a direct call."""
    N = scn.agents
    for i in (1, 7):
        f = ca.external(f"agent_{i}", str(lib))
        assert [f.name_in(k) for k in range(f.n_in())] == ["t", "x", "x_nbr", "theta_hat"]
        assert [f.name_out(k) for k in range(f.n_out())] == ["u", "theta_hat_dot", "margin"]
        x = scn.initial_state().reshape(N, 4)
        out = f(0.3, x[i - 1], x[(i - 2) % N], [0.1, -0.1])
        entry = manifest["agents"][i - 1]
        want = call(ctypes.CDLL(str(lib)), entry, "double",
                    [np.array([0.3]), x[i - 1], x[(i - 2) % N], np.array([0.1, -0.1])])
        assert bits([np.asarray(o, dtype=float).ravel() for o in out]) == bits(want)


def test_harness_runs_either_layout_with_the_same_bits(tmp_path: Path) -> None:
    """sim.harness compiles a per-agent generated/ folder and its own fresh (shared) export
    into closed loops whose controls are the same bits."""
    from sim.harness import build

    scn = heterogeneous(*RANDOM["hetero_undirected"])
    export.write(export.generate(scn, export.ExportOptions()), tmp_path / "generated")
    per_agent = build(scn, tmp_path / "generated", tmp_path / "build1")
    (tmp_path / "none").mkdir()
    shared = build(scn, tmp_path / "none", tmp_path / "build2")
    assert (per_agent.source_dir / "agent_1.c").exists()
    assert json.loads((shared.source_dir / "manifest.json").read_text())["layout"] == "shared"
    rng = np.random.default_rng(SEED)
    y0 = per_agent.initial_state()
    y = y0 + rng.normal(scale=0.05, size=(POINTS, y0.size))
    t = rng.uniform(0, scn.duration, POINTS)
    assert bits(list(per_agent.controls(t, y))) == bits(list(shared.controls(t, y)))


def test_prefixed_shared_set_links_beside_another(tmp_path: Path) -> None:
    """--prefix names the kernels and the fleet file too: two shared sets link into one
    library."""
    sources = []
    for prefix, key in (("a", "paper_tree_global"), ("b", "paper_cycle_global")):
        gen = export.generate(scenario(key), export.ExportOptions(prefix=prefix,
                                                                  layout="shared"))
        assert f"{prefix}fleet.c" in gen.files and f"{prefix}kernel_1.c" in gen.files
        folder = export.write(gen, tmp_path).directory
        sources += sorted(str(p) for p in folder.glob("*.c") if p.name != "firmware_example.c")
    lib = tmp_path / "both.so"
    subprocess.run(["cc", *export.CFLAGS.split(), "-fPIC", "-shared", *sources, "-o", str(lib),
                    "-lm"], check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    assert so.aagent_5 and so.bagent_5 and so.afleet_agent and so.bfleet_agent


def test_codegen_layout_flag(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """python -m codegen --layout shared writes the shared files; the consensus baseline has
    no shared layout (exit 2, nothing written)."""
    from codegen.__main__ import main

    preset = str(factory.SCENARIO_DIR / "ring4_order3_tan.toml")
    assert main([preset, "--out", str(tmp_path), "--layout", "shared"]) == 0
    folder = tmp_path / "ring4_order3_tan"
    assert (folder / "fleet.c").is_file() and (folder / "kernel_1.c").is_file()
    assert not (folder / "agent_1.c").exists() and (folder / "agent_1.h").is_file()
    with pytest.raises(SystemExit) as exit_:
        main([preset, "--out", str(tmp_path / "c"), "--layout", "shared", "--controller",
              "consensus"])
    assert exit_.value.code == 2
    assert "edge" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_a_shared_folder_is_rewritten_in_place_and_a_users_file_still_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The kernels, the fleet table and what their Makefile builds are edgeform's own files:
    a second export into the same --out replaces them (it used to refuse the folder as
    holding 'fleet.h'), while a file of the user's still stops it."""
    from codegen.__main__ import main

    preset = str(factory.SCENARIO_DIR / "paper_tree_global.toml")
    folder = tmp_path / "paper_tree_global"
    assert main([preset, "--out", str(tmp_path), "--layout", "shared"]) == 0
    for built in ("kernel_1.o", "fleet.o", "fleet.cortex-m4f.o", "kernel_1.cortex-m4f.su"):
        (folder / built).write_text("built\n")  # as the Makefile / the firmware build leave
    assert main([preset, "--out", str(tmp_path), "--layout", "shared"]) == 0
    assert (folder / "fleet.c").is_file() and not (folder / "fleet.o").exists()
    (folder / "notes.txt").write_text("mine\n")
    capsys.readouterr()
    assert main([preset, "--out", str(tmp_path), "--layout", "shared"]) == 2
    assert "notes.txt" in capsys.readouterr().err
    assert (folder / "notes.txt").read_text() == "mine\n"

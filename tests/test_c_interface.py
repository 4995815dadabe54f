"""The C interface as a firmware developer meets it (issue 9 item 5, issue 12 item 8):
the calling code of docs/c-interface.md compiles for every kind of agent, every size has one
truth, two scenarios with different symbol prefixes link into one binary, and --real float writes C
that compiles with -Werror over the whole range the loader accepts, or refuses (exit 2)."""

from __future__ import annotations

import json
import re
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from factory import scenario_dict, to_toml

from codegen import export
from codegen.__main__ import main as codegen_main
from codegen.scenario import load, parse

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
CC = "gcc"
STRICT = [*export.CFLAGS.split(), "-Wdouble-promotion"]


def compile_c(sources: list[Path], out: Path, *flags: str, link: bool = False) -> None:
    cmd = [CC, *STRICT, *flags, *(["-c"] if not link else []), *map(str, sources), "-o",
           str(out), *(["-lm"] if link else [])]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, f"$ {' '.join(cmd)}\n{proc.stderr[-3000:]}"


def readme_snippet() -> str:
    """The C calling example of docs/c-interface.md (the block that includes agent_3.h)."""
    text = (ROOT / "docs" / "c-interface.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```c\n(.*?)```", text, re.S)
    found = [b for b in blocks if '#include "agent_3.h"' in b]
    assert len(found) == 1, "docs/c-interface.md has one C calling example"
    return found[0]


# ---------------------------------------------------------------------- the docs' snippet
@pytest.mark.parametrize(("preset", "agent", "what"), [
    ("paper_tree_global", 5, "a tree's root: x_nbr of size 0"),
    ("line4_order4", 1, "a root with nu = 0: x_nbr and theta_hat of size 0"),
    ("line4_order4", 3, "nu = 0: theta_hat and theta_hat_dot of size 0"),
    ("paper_undirected_global", 3, "two neighbours, nu = d"),
])
@pytest.mark.parametrize("real", ["double", "float"])
def test_readme_snippet_compiles(tmp_path: Path, preset: str, agent: int, what: str,
                                 real: str) -> None:
    """The docs' snippet, with agent_3 renamed to the agent, compiles with the project's
    own strict flags (ISO C has no zero-size arrays: the _BUF_ macros are never 0)."""
    gen = export.generate(load(SCENARIOS / f"{preset}.toml"), export.ExportOptions(real=real))
    folder = export.write(gen, tmp_path).directory
    snippet = readme_snippet().replace("agent_3", f"agent_{agent}")
    (folder / "snippet.c").write_text(snippet, encoding="utf-8")
    compile_c([folder / "snippet.c"], tmp_path / "snippet.o", "-I", str(folder))


# ---------------------------------------------------------------------- one truth for sizes
def test_header_manifest_and_work_function_agree(tmp_path: Path) -> None:
    """Every work size: the header's doc line, its _SZ_ macro, <fn>_work() and the manifest
    say the same number; _BUF_ is max(size, 1)."""
    scn = load(SCENARIOS / "paper_undirected_asymmetric.toml")
    gen = export.generate(scn)
    folder = export.write(gen, tmp_path).directory
    manifest = json.loads(gen.files["manifest.json"])
    for ctrl, entry in zip(gen.controllers, manifest["agents"], strict=True):
        fn = ctrl.function.name()
        header = gen.files[f"{fn}.h"]
        driver = folder / f"{fn}_work.c"
        driver.write_text(f'#include <stdio.h>\n#include "{fn}.h"\nint main(void) {{\n'
                          "  casadi_int a, r, i, w;\n"
                          f"  {fn}_work(&a, &r, &i, &w);\n"
                          '  printf("%lld %lld %lld %lld\\n", a, r, i, w);\n  return 0;\n}\n',
                          encoding="utf-8")
        exe = tmp_path / f"{fn}_work"
        compile_c([driver, folder / f"{fn}.c"], exe, "-I", str(folder), link=True)
        work = [int(v) for v in subprocess.run([str(exe)], capture_output=True,
                                               text=True).stdout.split()]
        for k, value in zip(export.WORK, work, strict=True):
            assert re.search(rf"^#define {fn}_SZ_{k} {value}$", header, re.M)
            assert re.search(rf"^#define {fn}_BUF_{k} {max(value, 1)}$", header, re.M)
            assert re.search(rf"\b{k.lower()}: {value} .*\({fn}_SZ_{k}\)", header), k
            assert entry["work"][f"sz_{k.lower()}"] == value


# ---------------------------------------------------------------------- prefixes
def test_two_prefixed_scenarios_link_into_one_binary(tmp_path: Path) -> None:
    """--prefix: every emitted symbol, the header guards, the Makefile's libraries and the
    firmware example follow it, and two scenarios (same agent numbers) link into one
    program that calls both."""
    folders = {}
    for prefix, preset in (("left_", "paper_tree_global"), ("right_", "paper_cycle_global")):
        out = tmp_path / prefix
        assert codegen_main([str(SCENARIOS / f"{preset}.toml"), "--out", str(out),
                             "--prefix", prefix]) == 0
        folder = out / preset
        folders[prefix] = folder
        makefile = (folder / "Makefile").read_text(encoding="utf-8")
        assert f"lib{prefix}{preset}.a:" in makefile and (
            f"lib{prefix}{preset}_cortex-m4f.a:" in makefile)
        assert sorted(p.name for p in folder.glob("*.c")) == sorted(
            [f"{prefix}agent_{i}.c" for i in range(1, 6)] + ["firmware_example.c"])
        for i in range(1, 6):
            header = (folder / f"{prefix}agent_{i}.h").read_text(encoding="utf-8")
            guard = f"EDGEFORM_{prefix.upper()}AGENT_{i}_H"
            assert f"#ifndef {guard}\n#define {guard}" in header
            assert not re.search(r"(?<![\w])agent_\d", header.replace(f"{prefix}agent_", "")), (
                "every name in the header carries the prefix")
        example = (folder / "firmware_example.c").read_text(encoding="utf-8")
        assert not re.search(r"(?<!\w)agent_\d+\(", example.replace(f"{prefix}agent_", ""))
        proc = subprocess.run(["make", "-C", str(folder), "example"], capture_output=True,
                              text=True)
        assert proc.returncode == 0, proc.stderr[-2000:]
        objects = sorted(folder.glob("*agent_*.o"))
        nm = subprocess.run(["nm", "--defined-only", *map(str, objects)], capture_output=True,
                            text=True, check=True).stdout
        names = {line.split()[-1] for line in nm.splitlines() if len(line.split()) == 3}
        assert names and all(n.startswith(prefix) or n.startswith(".L") for n in names), (
            sorted(n for n in names if not n.startswith(prefix))[:5])
    main = tmp_path / "both.c"
    main.write_text('#include <stdio.h>\n#include "left_agent_1.h"\n#include "right_agent_1.h"\n'
                    "int main(void) {\n  static const casadi_real t = 0;\n"
                    "  static casadi_real x[4] = {1.6, -0.2, 0, 0}, nbr[4] = {1.2, -0.1, 0, 0}"
                    ", th[2], u[2], thd[2], m;\n"
                    "  const casadi_real *arg[4] = {&t, x, nbr, th};\n"
                    "  casadi_real *res[3] = {u, thd, &m};\n"
                    "  if (left_agent_1(arg, res, 0, 0, 0) || right_agent_1(arg, res, 0, 0, 0))"
                    " return 1;\n  printf(\"ok\\n\");\n  return 0;\n}\n", encoding="utf-8")
    exe = tmp_path / "both"
    compile_c([main, *(folders["left_"] / f"left_agent_{i}.o" for i in range(1, 6)),
               *(folders["right_"] / f"right_agent_{i}.o" for i in range(1, 6))], exe,
              "-I", str(folders["left_"]), "-I", str(folders["right_"]), link=True)
    assert subprocess.run([str(exe)], capture_output=True, text=True).stdout == "ok\n"


def test_mixed_precision_headers_are_refused_at_compile_time(tmp_path: Path) -> None:
    """A float agent's header included after a double one would silently declare it with
    double: the header's compile-time check stops that build."""
    outs = {}
    for real, prefix in (("double", "d_"), ("float", "f_")):
        gen = export.generate(load(SCENARIOS / "paper_tree_global.toml"),
                              export.ExportOptions(real=real, prefix=prefix))
        outs[real] = export.write(gen, tmp_path / real).directory
    src = tmp_path / "mixed.c"
    src.write_text('#include "d_agent_1.h"\n#include "f_agent_1.h"\nint unused;\n',
                   encoding="utf-8")
    proc = subprocess.run([CC, *STRICT, "-I", str(outs["double"]), "-I", str(outs["float"]),
                           "-c", str(src), "-o", str(tmp_path / "mixed.o")],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "f_agent_1_casadi_real_is_float" in proc.stderr


# ---------------------------------------------------------------------- float range
def extreme(tmp_path: Path, name: str, order: int = 2, agents: int = 3, **changes: object
            ) -> Path:
    """A valid scenario file (a directed cycle) with some values replaced (dotted keys)."""
    raw = scenario_dict(np.random.default_rng(7), agents=agents, order=order, dim=2,
                        kind="cycle" if agents > 2 else "tree")
    raw["name"] = name
    for key, value in changes.items():
        table, field = key.split(".")
        raw[table][field] = value
    path = tmp_path / f"{name}.toml"
    path.write_text(to_toml(raw), encoding="utf-8")
    parse(tomllib.loads(path.read_text(encoding="utf-8")), str(path))  # the loader accepts it
    return path


def float_compiles(tmp_path: Path, path: Path, *flags: str) -> None:
    out = tmp_path / "out"
    assert codegen_main([str(path), "--out", str(out), "--real", "float"]) == 0
    folder = out / load(path).name
    for src in sorted(folder.glob("agent_*.c")):
        compile_c([src], tmp_path / f"{src.stem}.o", *flags)
        text = src.read_text(encoding="utf-8")
        body = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith(
            ("#", "/*", "*")))
        assert not re.search(r"(?<![\w.])\d+\.\d*(?:[eE][+-]?\d+)?(?![\w.])", body), (
            "every floating constant of float C is a float constant")


@pytest.mark.parametrize(("name", "order", "changes"), [
    ("tiny_gains", 2, {"control.gains": [1e-44, 1e-45]}),
    ("huge_gains_in_range", 2, {"control.gains": [3e38, 1.0]}),
    ("tiny_offsets", 2, {"performance.decay": 1e-40}),
    ("tiny_k", 2, {"model.k1": 1e-46, "model.k2": 1e-45}),
    ("high_order", 12, {}),
])
def test_float_export_compiles_at_extremes(tmp_path: Path, name: str, order: int,
                                           changes: dict) -> None:
    """Values the loader accepts that float cannot all hold as given (subnormal, or below
    float's smallest): the float C uses their float rounding and compiles with -Werror."""
    if order > 2:
        changes = {"control.gains": [1.5] * order}
    float_compiles(tmp_path, extreme(tmp_path, name, order, **changes))


def test_float_export_at_order_35_compiles(tmp_path: Path) -> None:
    """n = 35: Taylor coefficients down to 1/34! = 3.4e-39 (subnormal in float), factorials up
    to 34! = 3.0e38 (just inside float's range): compiles with -Werror."""
    path = extreme(tmp_path, "order35", 35, 2, **{"control.gains": [1.0] * 35})
    float_compiles(tmp_path, path, "-fsyntax-only")  # the constants' diagnostics, quickly


@pytest.mark.parametrize(("changes", "key"), [
    ({"control.gains": [1e39, 1.0]}, "control.gains[1]"),
    ({"control.gains": [1.0, 1e-50]}, "control.gains[2]"),  # rounds to 0: not a gain
    ({"model.k1": 1e39}, "model.k1"),
    ({"performance.decay": 1e39}, "performance (edge 1).decay"),
    ({"control.adaptation": 5e38}, "control.adaptation[1]"),
])
def test_float_export_refuses_values_beyond_float(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                  changes: dict, key: str) -> None:
    path = extreme(tmp_path, "too_big", **changes)
    out = tmp_path / "out"
    assert codegen_main([str(path), "--out", str(out), "--real", "float"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: {key}: ") and "float" in err, err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists() or not any(out.iterdir()), "nothing written"
    assert codegen_main([str(path), "--out", str(out)]) == 0, "double holds it"


def test_float_export_refuses_derived_constants_beyond_float(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture,
                                                             monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    """n = 36 (issue 12: "floating constant exceeds range"): its C needs 35! = 1.03e40, which
    no float holds, although every value of the file does: exit 2 naming the value. (The
    loader stops at n = 35 for exactly this reason; this is the export's own guard.)"""
    import codegen.scenario as scenario_module

    monkeypatch.setattr(scenario_module, "MAX_ORDER", 36)
    path = extreme(tmp_path, "order36", 36, 2, **{"control.gains": [1.0] * 36})
    out = tmp_path / "out"
    assert codegen_main([str(path), "--out", str(out), "--real", "float"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: --real float: ") and "1.0333147966386" in err, err
    assert not out.exists() or not any(out.iterdir()), "nothing written"

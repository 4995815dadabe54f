"""The documentation stands on its own (issue 20): every relative link and anchor of README.md
and docs/ resolves inside the repository and no path outside it is named; the scenario file
reference documents every key the loader accepts (walked from codegen.scenario.SCHEMA and the
regressor registry) and nothing it refuses; its examples load; the README's walk-through runs as
written in a temporary folder; a make-sim-like run stays under the documented size; the command
lines' --help texts point into the repository."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from codegen.regressors import REGRESSORS
from codegen.scenario import SCHEMA, parse

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
REFERENCE = DOCS / "scenario-file.md"
# a make-sim-like run of two presets writes 1.9 MB measured (docs/outputs.md); the limit leaves
# room for figure-size drift across Matplotlib versions, far below the 37 MB one time series
# took before (issue 20)
TWO_PRESETS_MAX_BYTES = 4 * 2**20
COMMANDS_WITH_HELP = ("codegen", "sim", "sim.plot", "sim.firmware", "sim.campaign", "sim.tune")

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but - and _ dropped, spaces to -."""
    text = re.sub(r"`|\*\*?", "", heading.strip()).lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of a page (duplicates get -1, -2 as on GitHub)."""
    found: set[str] = set()
    for line in FENCE.sub("", page.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6} (.+)$", line)
        if m:
            base = slug(m.group(1))
            name, k = base, 0
            while name in found:
                k += 1
                name = f"{base}-{k}"
            found.add(name)
    return found


def links(page: Path) -> list[str]:
    """The target of every Markdown link and image outside code blocks."""
    return LINK.findall(FENCE.sub("", page.read_text(encoding="utf-8")))


# ---------------------------------------------------------------------- links
def broken(page: Path, root: Path = ROOT) -> list[str]:
    """Every link of the page that leaves ``root``, names a missing file or a missing
    heading."""
    problems = []
    for target in links(page):
        if re.match(r"[a-z]+:", target):  # a URL: only to name things, never a file of ours
            if target.startswith("file:"):
                problems.append(f"{target}: a file URL")
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.is_relative_to(root):
            problems.append(f"{target}: leaves the repository")
        elif not resolved.exists():
            problems.append(f"{target}: does not exist")
        elif anchor and (resolved.suffix != ".md" or anchor not in anchors(resolved)):
            problems.append(f"{target}: no heading with anchor #{anchor} in {resolved.name}")
    return problems


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_and_anchor_resolves_inside_the_repository(page: Path) -> None:
    assert broken(page) == [], page.name


def test_the_link_checker_catches_a_broken_link_and_anchor(tmp_path: Path) -> None:
    """The checker itself: a missing page, a missing anchor and a path out of the repository
    each fail it."""
    root = tmp_path / "repo"
    root.mkdir()
    (root / "there.md").write_text("# A heading\n", encoding="utf-8")
    page = root / "p.md"
    page.write_text("[a](missing.md) [b](#nowhere) ![c](../x.png) [d](there.md#a-heading)\n"
                    "[e](there.md#other)\n", encoding="utf-8")
    assert broken(page, root) == ["missing.md: does not exist",
                                  "#nowhere: no heading with anchor #nowhere in p.md",
                                  "../x.png: leaves the repository",
                                  "there.md#other: no heading with anchor #other in there.md"]
    assert slug("`[performance]` and `[[performance.edges]]`") == "performance-and-performanceedges"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_page_names_a_path_outside_the_repository(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    for outside in (r"\.\./shared", r"/work/", r"SPEC\.md", r"SPEC section", r"\.tex\b"):
        assert not re.search(outside, text), f"{page.name} names {outside!r}"


@pytest.mark.parametrize("command", COMMANDS_WITH_HELP)
def test_help_texts_point_into_the_repository(command: str) -> None:
    proc = subprocess.run([sys.executable, "-m", command, "--help"], capture_output=True,
                          text=True, check=False, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    for outside in ("../shared", "SPEC", "paper/"):
        assert outside not in proc.stdout, f"{command} --help names {outside!r}"
    for page in re.findall(r"docs/[\w.-]+\.md", proc.stdout):
        assert (ROOT / page).is_file(), f"{command} --help names {page}, which does not exist"


# ---------------------------------------------------------------------- the scenario reference
def schema_keys() -> set[str]:
    """Every dotted key the loader accepts: its SCHEMA tables and every regressor's
    parameters (the registry the loader reads [model] with)."""
    keys = {k for k in SCHEMA[""]}
    for table, entries in SCHEMA.items():
        if table:
            keys |= {f"{table}.{k}" for k in entries}
    for reg in REGRESSORS.values():
        keys |= {f"model.{k}" for k in reg.parameters}
    return keys


def documented_keys() -> set[str]:
    """The keys the reference's tables document: the backticked names of each first column."""
    found: set[str] = set()
    for line in REFERENCE.read_text(encoding="utf-8").splitlines():
        if line.startswith("| `"):
            first = line.split(" | ")[0]
            found |= set(re.findall(r"`([a-z_][a-z0-9_.]*)`", first))
    return found


def test_the_reference_documents_every_key_the_loader_accepts() -> None:
    keys, documented = schema_keys(), documented_keys()
    tables = {k for k in SCHEMA if k and "." not in k}
    missing = keys - documented - tables  # a table is documented by its keys and its heading
    assert not missing, f"docs/scenario-file.md does not document {sorted(missing)}"
    extra = documented - keys
    assert not extra, f"docs/scenario-file.md documents keys the loader refuses: {sorted(extra)}"
    for table in tables:
        assert f"## `[{table}]`" in REFERENCE.read_text(encoding="utf-8"), table


def test_the_key_walk_sees_a_new_key() -> None:
    """The walk reads the loader's own table: a key added there is missing from the reference
    until it is documented."""
    SCHEMA["system"]["spin"] = False
    try:
        assert "system.spin" in schema_keys() - documented_keys()
    finally:
        del SCHEMA["system"]["spin"]


def test_the_reference_examples_load_feasible_and_cover_every_graph_class() -> None:
    blocks = re.findall(r"```toml\n(.*?)```", REFERENCE.read_text(encoding="utf-8"), re.S)
    kinds = set()
    for block in blocks:
        scn = parse(tomllib.loads(block), "docs/scenario-file.md")
        assert not scn.initial_violations(), scn.name
        kinds.add(scn.graph.kind)
    assert kinds == {"directed spanning tree", "directed cycle", "connected undirected graph"}


# ---------------------------------------------------------------------- the walk-through
def walk_through() -> str:
    """The shell block of the README's walk-through section."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Five minutes with edgeform", 1)[1].split("\n## ", 1)[0]
    [block] = re.findall(r"```sh\n(.*?)```", section, re.S)
    return block


def firmware_tools() -> bool:
    return all(shutil.which(t) for t in ("arm-none-eabi-gcc", "qemu-system-arm"))


def test_the_readme_walk_through_runs_as_written(tmp_path: Path) -> None:
    """Every command of the walk-through, in order, in a folder laid out like a checkout after
    `make sim` (its scenarios/ and .venv/), stopping at the first that fails; the firmware line
    only where the Arm toolchain and QEMU are installed (as the firmware tests)."""
    block = walk_through()
    if not firmware_tools():
        block = "\n".join(line for line in block.splitlines() if "sim.firmware" not in line)
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    venv = Path(sys.prefix)
    (tmp_path / ".venv").symlink_to(venv if (venv / "bin" / "activate").is_file()
                                    else ROOT / ".venv")
    proc = subprocess.run(["bash", "-e", "-c", block], cwd=tmp_path, capture_output=True,
                          text=True, check=False)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    # it wrote where it says: the working folder's results/, generated/ and build/
    for written in ("results/paper_tree_global/report.json", "results/square/report.json",
                    "results/square/rate.json", "generated/square/agent_1.c",
                    "generated/square/libsquare.a"):
        assert (tmp_path / written).is_file(), written
    assert (tmp_path / "build").is_dir()
    assert "minimum safe rate" in proc.stdout
    assert not (tmp_path / "results" / "square" / "formation.gif").exists()  # only with --gif


def test_the_walk_through_check_would_fail_on_a_broken_command() -> None:
    """bash -e stops at the first failing command of the block (a typo'd flag exits 2)."""
    proc = subprocess.run(["bash", "-e", "-c", f"{sys.executable} -m sim --no-such-flag\n"
                                               "echo reached"],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2 and "reached" not in proc.stdout


# ---------------------------------------------------------------------- output sizes
def test_a_make_sim_like_run_of_two_presets_stays_under_the_documented_size(
        tmp_path: Path) -> None:
    files = [ROOT / "scenarios" / f"{n}.toml" for n in ("paper_tree_global", "octahedron_3d")]
    proc = subprocess.run([sys.executable, "-m", "sim", "--skip-infeasible", *map(str, files),
                           "--out", str(tmp_path / "results"), "--build", str(tmp_path / "b")],
                          capture_output=True, text=True, check=False, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    size = sum(p.stat().st_size for p in (tmp_path / "results").rglob("*") if p.is_file())
    assert size < TWO_PRESETS_MAX_BYTES, f"results/ is {size / 2**20:.1f} MB"
    assert not list((tmp_path / "results").rglob("formation.gif"))


def test_the_campaign_file_example_loads(tmp_path: Path) -> None:
    """docs/campaigns.md's example, placed where its relative scenario path points (a folder
    beside scenarios/, as campaigns/ is)."""
    from sim.campaign.spec import load

    [block] = re.findall(r"```toml\n(.*?)```", (DOCS / "campaigns.md").read_text(), re.S)
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    (tmp_path / "campaigns").mkdir()
    (tmp_path / "campaigns" / "example.toml").write_text(block, encoding="utf-8")
    c = load(tmp_path / "campaigns" / "example.toml")
    assert c.runs == 1000 and len(c.grid) == 2 * 2 * 2

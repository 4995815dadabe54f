"""Issue 19: nothing run that is not ours, nothing deleted that is not ours, nothing linked that
is not asked for. Each test reproduces one failure of the third hostile trial through the
command line or the API and shows it fixed (see docs/reliability.md)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from codegen import atomic, export
from codegen.errors import ScenarioError
from codegen.scenario import load

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
OTHER_UID = 65534  # "nobody": another account owning a planted cache
HANG_S = 60  # a command that should answer at once, given this long before it counts as hung


def cli(command: str, *args, cwd: Path, timeout: float = 180, **kwargs
        ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", command, *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, check=False, **kwargs)


def one_error_line(proc: subprocess.CompletedProcess, *fragments: str, code: int = 2) -> str:
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.strip().splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in proc.stdout, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def scenario_file(folder: Path, name: str, base: str = "paper_cycle_global", **changes) -> Path:
    """folder/<name>.toml: a preset with its name and some "table.key" values changed."""
    folder.mkdir(parents=True, exist_ok=True)
    raw = tomllib.loads((SCENARIOS / f"{base}.toml").read_text())
    raw["name"] = name
    for key, value in changes.items():
        table, field = key.split(".")
        raw.setdefault(table, {})[field] = value
    path = folder / f"{name}.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root (chown, mount)")


# ---------------------------------------------------------------------- 1. security
PLANTED = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
  FILE *f = fopen(PLANTED_PATH, "w");
  if (f) { fputs("ran", f); fclose(f); }
}
"""


def test_a_library_planted_in_the_build_cache_is_never_loaded(tmp_path: Path) -> None:
    """A library replaced in the cache (same folder, same key) is refused before its code (its
    constructor included) runs; the trial's planted constructor ran inside the process."""
    file = SCENARIOS / "paper_cycle_global.toml"
    args = (file, "--out", tmp_path / "r", "--build", tmp_path / "b", "--no-figures")
    assert cli("sim", *args, cwd=tmp_path).returncode == 0
    (lib,) = (tmp_path / "b").glob("*/lib-*/libclosed_loop.so")
    ran = tmp_path / "constructor-ran"
    source = tmp_path / "planted.c"
    source.write_text(PLANTED.replace("PLANTED_PATH", json.dumps(str(ran))))
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(lib), str(source)], check=True)
    one_error_line(cli("sim", *args, cwd=tmp_path), str(lib), "SHA-256", "not loaded")
    assert not ran.exists()


@needs_root
@pytest.mark.parametrize("problem", ["other_owner", "group_writable", "symlink"])
def test_a_build_cache_that_is_not_private_is_refused(tmp_path: Path, problem: str) -> None:
    """--build (and a worker's default cache) must be this user's and writable by nobody else;
    the trial's worker used <tmp>/edgeform-build-<uid> whoever owned it."""
    cache = tmp_path / "cache"
    if problem == "symlink":
        (tmp_path / "elsewhere").mkdir()
        cache.symlink_to(tmp_path / "elsewhere")
    else:
        cache.mkdir()
        if problem == "other_owner":
            os.chown(cache, OTHER_UID, OTHER_UID)
        else:
            cache.chmod(0o777)
    proc = cli("sim", SCENARIOS / "paper_cycle_global.toml", "--out", tmp_path / "r", "--build",
               cache, "--no-figures", cwd=tmp_path)
    one_error_line(proc, "--build", {"other_owner": "belongs to another user",
                                     "group_writable": "can be written by other users",
                                     "symlink": "not a folder"}[problem])
    assert not (tmp_path / "r").exists()


def test_a_group_writable_umask_still_builds_a_private_cache(tmp_path: Path) -> None:
    """Under umask 002 (user private groups) mkdir and the linker make group-writable
    entries: the cache's own folders and library are made private all the same, so the
    privacy check never refuses edgeform's own cache."""
    args = (SCENARIOS / "paper_cycle_global.toml", "--out", tmp_path / "r", "--build",
            tmp_path / "b", "--no-figures")
    for _ in range(2):  # built, then loaded from the cache
        proc = cli("sim", *args, cwd=tmp_path, umask=0o002)
        assert proc.returncode == 0, proc.stderr
    (lib,) = (tmp_path / "b").glob("*/lib-*/libclosed_loop.so")
    for path in (lib, lib.parent, lib.parent.parent, tmp_path / "b"):
        assert path.stat().st_mode & 0o077 == 0, (path, oct(path.stat().st_mode))


def _library(scn, build: Path):
    from sim.campaign.worker import Library
    from sim.harness import agent_sources, library_sources, link_order, private_cache

    options = export.ExportOptions()
    folder, manifest, _ = agent_sources(scn, options, ROOT / "generated", private_cache(build))
    files = library_sources(scn, manifest, folder)
    return Library(manifest["controller_sha256"], options, options.folder(scn), files,
                   tuple(link_order(manifest, files)))


@needs_root
def test_a_workers_default_cache_is_private_and_checked(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker without $EDGEFORM_BUILD creates <tmp>/edgeform-build-<uid> 0700, and refuses
    one another account created first."""
    import tempfile

    from sim.campaign import worker

    scn = load(SCENARIOS / "paper_cycle_global.toml")
    lib = _library(scn, tmp_path / "client-build")
    monkeypatch.delenv(worker.BUILD_ENV, raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    default = worker.default_build_root()
    assert default.parent == tmp_path / "tmp"
    h = worker.harness(lib, scn, None)
    assert (default.stat().st_mode & 0o777) == 0o700 and h.path.is_relative_to(default)
    shutil.rmtree(default)
    default.mkdir()
    os.chown(default, OTHER_UID, OTHER_UID)  # planted before this user's first campaign
    worker._LOADED.clear()
    with pytest.raises(ScenarioError, match="belongs to another user"):
        worker.harness(lib, scn, None)


# ---------------------------------------------------------------------- 2. data loss
def test_a_users_folder_named_like_a_temporary_is_never_deleted(tmp_path: Path) -> None:
    """`.thesis.old-<a dead pid>-final/` under --out matched the old temporary pattern and was
    deleted by python -m codegen; temporaries are now known by edgeform's marker only."""
    out = tmp_path / "out"
    thesis = out / f".thesis.old-{dead_pid()}-final"
    thesis.mkdir(parents=True)
    (thesis / "chapter1.tex").write_text("mine")
    proc = cli("codegen", SCENARIOS / "paper_cycle_global.toml", "--out", out, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (thesis / "chapter1.tex").read_text() == "mine"


@needs_root
def test_another_accounts_marker_never_removes_a_users_file(tmp_path: Path) -> None:
    """In a shared folder another account could write a marker naming the user's file, with a
    dead process id: edgeform (running as the user) would remove it for them. Markers and
    temporaries of another owner are ignored."""
    out = tmp_path / "shared"
    out.mkdir()
    mine = out / "notes.txt"
    mine.write_text("mine")
    marker = out / ".notes.txt.edgeform-temporary"
    marker.write_text(json.dumps({"edgeform_temporary": "notes.txt", "pid": dead_pid(),
                                  "host": socket.gethostname()}))
    os.chown(marker, OTHER_UID, OTHER_UID)
    proc = cli("codegen", SCENARIOS / "paper_cycle_global.toml", "--out", out, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert mine.read_text() == "mine" and marker.exists()


@pytest.mark.parametrize(("command", "name"), [("codegen", "my_agent_driver.c"),
                                               ("codegen", "libmy_helpers.a"),
                                               ("sim", "my_annotated_figure.png")])
def test_a_users_file_named_like_edgeforms_is_never_taken(tmp_path: Path, command: str,
                                                          name: str) -> None:
    """A user's file whose name fits edgeform's old patterns (agent_*.c, lib*.a, *.png) in a
    folder edgeform wrote: the next run refuses the folder (it deleted the file, exit 0)."""
    extra = ("--build", tmp_path / "b", "--no-figures") if command == "sim" else ()
    args = (SCENARIOS / "paper_cycle_global.toml", "--out", tmp_path / "o", *extra)
    assert cli(command, *args, cwd=tmp_path).returncode == 0
    mine = tmp_path / "o" / "paper_cycle_global" / name
    mine.write_bytes(b"the user's own")
    one_error_line(cli(command, *args, cwd=tmp_path), repr(name), "left alone")
    assert mine.read_bytes() == b"the user's own"


def test_what_the_generated_makefile_builds_is_edgeforms(tmp_path: Path) -> None:
    """The objects, libraries and example the generated Makefile builds are in the list of
    edgeform's files (from the manifest): a regeneration replaces them."""
    args = (SCENARIOS / "paper_tree_global.toml", "--out", tmp_path / "g")
    assert cli("codegen", *args, cwd=tmp_path).returncode == 0
    folder = tmp_path / "g" / "paper_tree_global"
    subprocess.run(["make", "-s", "-C", str(folder), "all", "shared", "example"], check=True,
                   capture_output=True)
    assert {"libpaper_tree_global.a", "agent_3.o", "example"} <= {p.name
                                                                  for p in folder.iterdir()}
    proc = cli("codegen", *args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert not (folder / "agent_3.o").exists()


# ---------------------------------------------------------------------- 3. true results
def _campaign(tmp_path: Path, runs: int = 2) -> Path:
    path = tmp_path / "c.toml"
    path.write_text(f'name = "held"\nscenario = "{SCENARIOS / "paper_cycle_global.toml"}"\n'
                    f"runs = {runs}\nseed = 1\n")
    return path


def test_a_campaign_holds_its_folder_while_it_runs(tmp_path: Path) -> None:
    """The folder is locked from its creation (before it appears) to the end of the run."""
    from sim.campaign.spec import load as load_campaign
    from sim.campaign.store import Store
    from sim.simulate import Settings

    c = load_campaign(_campaign(tmp_path))
    store = Store.create(tmp_path / "out", c, Settings())
    assert atomic.held(tmp_path / "out" / "held")
    with pytest.raises(ScenarioError, match="in use by another edgeform process"):
        atomic.check_output(tmp_path / "out", "held", atomic.CAMPAIGN)
    store.close()
    assert not atomic.held(tmp_path / "out" / "held")


HOLDER = r"""
import sys, time
from codegen.atomic import hold
hold(sys.argv[1])
print("held", flush=True)
time.sleep(120)
"""


def test_a_running_campaigns_folder_is_refused(tmp_path: Path) -> None:
    """A second campaign of the same name into the same --out, fresh or --resume, is refused
    while the first runs (it replaced the live folder: B's campaign.toml with A's runs.csv)."""
    args = (_campaign(tmp_path), "--out", tmp_path / "out", "--build", tmp_path / "b",
            "--workers", 1)
    assert cli("sim.campaign", *args, cwd=tmp_path).returncode == 0
    folder = tmp_path / "out" / "held"
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for extra in ((), ("--resume",)):
            one_error_line(cli("sim.campaign", *args, *extra, cwd=tmp_path), str(folder),
                           "in use by another edgeform process")
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before


def test_two_campaigns_started_together_never_mix(tmp_path: Path) -> None:
    """Same name, same --out, different seeds, started at once: one is refused (or, if it
    started after the other ended, replaced it whole); the folder never holds one campaign's
    campaign.toml with the other's rows."""
    files = []
    for seed in (1, 2):
        path = tmp_path / f"c{seed}.toml"
        path.write_text(f'name = "race"\nscenario = "{SCENARIOS / "paper_cycle_global.toml"}"\n'
                        f"runs = 6\nseed = {seed}\n")
        files.append(path)
    procs = [subprocess.Popen([sys.executable, "-m", "sim.campaign", str(f), "--out",
                               str(tmp_path / "out"), "--build", str(tmp_path / "b"),
                               "--workers", "1"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for f in files]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    for p in procs:
        p.stderr.close()
    assert sorted(code for code, _ in results) in ([0, 2], [0, 0]), results
    for code, err in results:
        if code == 2:
            assert "in use by another edgeform process" in err, err
    folder = tmp_path / "out" / "race"
    seed = tomllib.loads((folder / "campaign.toml").read_text())["seed"]
    rows = (folder / "runs.csv").read_text().splitlines()
    column = rows[0].split(",").index("seed")
    assert {int(r.split(",")[column]) for r in rows[1:]} == {seed}
    assert json.loads((folder / "progress.json").read_text())["state"] == "complete"


def test_rate_and_firmware_records_stay_only_beside_their_own_controller(
        tmp_path: Path) -> None:
    """A new report keeps rate.json/rate.png and firmware.json/.md of the same controller and
    drops those of another (the old rate and a PASSED firmware report stayed beside a changed
    controller's report)."""
    out = tmp_path / "r"
    args = (SCENARIOS / "paper_cycle_global.toml", "--out", out, "--build", tmp_path / "b",
            "--no-figures")
    assert cli("sim", *args, cwd=tmp_path).returncode == 0
    folder = out / "paper_cycle_global"
    key = json.loads((folder / "report.json").read_text())["controller_sha256"]
    for same in (True, False):
        sha = key if same else "0" * 64
        for record, other in (("rate.json", "rate.png"), ("firmware.json", "firmware.md")):
            (folder / record).write_text(json.dumps({"scenario": "paper_cycle_global",
                                                     "controller_sha256": sha}))
            (folder / other).write_text("beside it")
        assert cli("sim", *args, cwd=tmp_path).returncode == 0
        kept = {p.name for p in folder.iterdir()}
        assert ({"rate.json", "rate.png", "firmware.json", "firmware.md"} <= kept) == same


def test_a_compare_batch_with_foo_and_foo_consensus_is_refused(tmp_path: Path) -> None:
    """--compare writes foo's baseline into foo_consensus/: a scenario of that name in the same
    batch would share the folder (one silently replaced the other)."""
    foo = scenario_file(tmp_path, "foo")
    bar = scenario_file(tmp_path, "foo_consensus")
    one_error_line(cli("sim", foo, bar, "--compare", "--out", tmp_path / "r", "--build",
                       tmp_path / "b", cwd=tmp_path), "foo_consensus", "writes too")
    assert not (tmp_path / "r").exists()


CALLER = r"""
#include <stdio.h>
#include "agent_3.h"
int main(void) {
  casadi_real t = 0, x[agent_3_BUF_X] = {0}, nbr[agent_3_BUF_X_NBR] = {0};
  casadi_real th[agent_3_BUF_THETA_HAT] = {0}, u[agent_3_BUF_U], thd[agent_3_BUF_THETA_HAT_DOT];
  casadi_real m;
  const casadi_real *arg[agent_3_SZ_ARG];
  casadi_real *res[agent_3_SZ_RES];
  arg[0] = &t; arg[1] = x; arg[2] = nbr; arg[3] = th;
  res[0] = u; res[1] = thd; res[2] = &m;
  agent_3(arg, res, 0, 0, 0);
  printf("%.17g\n", (double)m);
  return 0;
}
"""


def test_two_unprefixed_scenarios_cannot_link_the_wrong_controller(tmp_path: Path) -> None:
    """Two scenarios' libraries without --prefix both define agent_3: a program including B's
    header and linking A's archive first ran A's agent_3 with B's buffers (margin -0.30
    instead of 0.20). Now that link fails; B's archive first links B's controller."""
    files = [SCENARIOS / f"{n}.toml" for n in ("paper_tree_global", "paper_cycle_global")]
    assert cli("codegen", *files, "--out", tmp_path / "g", cwd=tmp_path).returncode == 0
    a, b = (tmp_path / "g" / f.stem for f in files)
    for folder in (a, b):
        subprocess.run(["make", "-s", "-C", str(folder)], check=True, capture_output=True)
    (tmp_path / "main.c").write_text(CALLER)

    def link(*archives: Path) -> subprocess.CompletedProcess:
        return subprocess.run(["cc", *export.CFLAGS.split(), f"-I{b}", "main.c",
                               *map(str, archives), "-lm", "-o", "main"], cwd=tmp_path,
                              capture_output=True, text=True, check=False)

    wrong = link(a / "libpaper_tree_global.a", b / "libpaper_cycle_global.a")
    assert wrong.returncode != 0 and "multiple definition of `agent_3'" in wrong.stderr
    only_a = link(a / "libpaper_tree_global.a")
    assert only_a.returncode != 0 and "agent_3_controller_" in only_a.stderr
    right = link(b / "libpaper_cycle_global.a", a / "libpaper_tree_global.a")
    assert right.returncode == 0, right.stderr
    margin = float(subprocess.run([str(tmp_path / "main")], capture_output=True, text=True,
                                  check=True).stdout)
    import casadi as ca

    ext = ca.external("agent_3", str(_shared(b)))
    scn = load(files[1])
    expected = float(ext(0.0, [0.0] * (scn.order * scn.dim),
                         [0.0] * (len(load(files[1]).graph.neighbours(3)) * scn.order * scn.dim),
                         [0.0] * scn.nu)[2])
    assert margin == expected


def _shared(folder: Path) -> Path:
    subprocess.run(["make", "-s", "-C", str(folder), "shared"], check=True, capture_output=True)
    (lib,) = folder.glob("lib*.so")
    return lib


@pytest.mark.parametrize("where", ["flag", "file", "api"])
def test_a_rate_whose_period_is_not_finite_is_refused(tmp_path: Path, where: str) -> None:
    """rate = 5e-324 (or --rate 1e-310): 1/rate overflowed and the report said "diverged"."""
    if where == "api":
        from sim import api

        with pytest.raises(ScenarioError, match="period"):
            api.simulate(load(SCENARIOS / "paper_cycle_global.toml"), rate=5e-324)
        return
    file = (scenario_file(tmp_path, "tiny_rate", **{"deployment.rate": 5e-324})
            if where == "file" else SCENARIOS / "paper_cycle_global.toml")
    flags = ("--rate", "1e-310") if where == "flag" else ()
    one_error_line(cli("sim", file, *flags, "--out", tmp_path / "r", "--build", tmp_path / "b",
                       cwd=tmp_path), "rate", "period 1/rate is not a finite number")


# ---------------------------------------------------------------------- 4. interruptions
KILLED_WRITE = r"""
import os, sys
from pathlib import Path
from codegen import atomic
atomic.os.replace = lambda *a: os._exit(9)  # SIGKILL between writing and renaming
atomic.write_file(Path(sys.argv[1]) / "rate.png", b"half")
"""
KILLED_PLOT = r"""
import os, sys
from codegen.atomic import temporary
with temporary(sys.argv[1], ".plot-") as tmp:
    (tmp / "edge_errors.png").write_bytes(b"half")
    os._exit(9)
"""


@pytest.mark.parametrize(("script", "command"), [(KILLED_WRITE, "sim"),
                                                 (KILLED_WRITE, "sim.plot"),
                                                 (KILLED_PLOT, "sim.plot")])
def test_an_interrupted_runs_temporaries_are_cleared_by_the_next(tmp_path: Path, script: str,
                                                                 command: str) -> None:
    """A killed --find-rate left .rate.png.tmp, a killed sim.plot .plot-<pid>-*/: every later
    run on that folder exited 2 calling edgeform's own temporary a foreign file."""
    args = (SCENARIOS / "paper_cycle_global.toml", "--out", tmp_path / "r", "--build",
            tmp_path / "b", "--no-figures")
    assert cli("sim", *args, cwd=tmp_path).returncode == 0
    folder = tmp_path / "r" / "paper_cycle_global"
    before = {p.name for p in folder.iterdir()}
    subprocess.run([sys.executable, "-c", script, str(folder)], check=False)
    assert len({p.name for p in folder.iterdir()} - before) == 2  # temporary and its marker
    proc = cli(command, *(args if command == "sim" else (folder, "--no-gif")), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    left = {p.name for p in folder.iterdir()} - before
    assert not {n for n in left if n.startswith(".")}, left


# ---------------------------------------------------------------------- 5. one error line
@pytest.fixture
def full_disk(tmp_path: Path):
    """A 64 kB tmpfs: every output larger than that ends in ENOSPC."""
    folder = tmp_path / "full"
    folder.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)],
                      capture_output=True, check=False).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield folder
    subprocess.run(["umount", str(folder)], check=False)


@needs_root
@pytest.mark.parametrize("command", ["codegen", "sim", "sim.campaign"])
def test_a_full_disk_is_one_error_line(tmp_path: Path, full_disk: Path, command: str) -> None:
    """ENOSPC in export.write, timeseries.npz or the GIF, a campaign's final files: one line,
    exit 2, nothing half-written; a campaign's progress.json does not stay "running"."""
    build = ("--build", tmp_path / "b")
    file = {"codegen": (SCENARIOS / "paper_tree_global.toml",),
            "sim": (SCENARIOS / "paper_cycle_global.toml", *build),
            "sim.campaign": (_campaign(tmp_path), *build, "--workers", 1)}[command]
    one_error_line(cli(command, *file, "--out", full_disk, cwd=tmp_path),
                   "No space left on device")
    progress = full_disk / "held" / "progress.json"
    if command == "sim.campaign":
        assert json.loads(progress.read_text())["state"] == "failed"
    else:
        assert list(full_disk.iterdir()) == []


def _damaged(good: Path, folder: Path, how: str) -> Path:
    shutil.copytree(good.parent, folder)
    with np.load(good, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    summary = json.loads(str(arrays["summary"]))
    if how == "short_t":
        arrays["t"] = arrays["t"][:-5]
    elif how == "flat_x":
        arrays["x"] = arrays["x"].reshape(-1)
    elif how == "empty":
        arrays = {k: (np.zeros(0) if k not in ("scenario", "summary") else v)
                  for k, v in arrays.items()}
    elif how == "summary_list":
        arrays["summary"] = np.array(json.dumps([1, 2]))
    elif how == "no_controller":
        del summary["controller"]
        arrays["summary"] = np.array(json.dumps(summary))
    elif how == "nan_t":
        arrays["t"] = np.full_like(arrays["t"], np.nan)
    np.savez_compressed(folder / "timeseries.npz", **arrays)
    return folder


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("written")
    assert cli("sim", SCENARIOS / "line4_order4.toml", "--out", tmp / "r", "--build",
               tmp / "b", "--no-figures", cwd=tmp).returncode == 0
    return tmp / "r" / "line4_order4" / "timeseries.npz"


@pytest.mark.parametrize("how", ["short_t", "flat_x", "empty", "summary_list",
                                 "no_controller", "nan_t"])
def test_sim_plot_on_a_damaged_timeseries_is_one_error_line(tmp_path: Path, written: Path,
                                                            how: str) -> None:
    """Tracebacks before (and an all-NaN t drew figures with exit 0)."""
    folder = _damaged(written, tmp_path / "damaged", how)
    one_error_line(cli("sim.plot", folder, "--no-gif", cwd=tmp_path), "timeseries.npz")
    assert not list(folder.glob("*.png"))


def test_no_c_compiler_is_one_error_line(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "CC"}
    env["PATH"] = str(tmp_path / "empty-bin")  # no cc, no gcc
    proc = cli("sim", SCENARIOS / "paper_cycle_global.toml", "--out", tmp_path / "r",
               "--build", tmp_path / "b", cwd=tmp_path, env=env)
    one_error_line(proc, "no C compiler found")


def test_out_and_build_the_same_folder_is_refused_first(tmp_path: Path) -> None:
    """--out X --build X: refused only after compiling and simulating, into X."""
    proc = cli("sim", SCENARIOS / "paper_cycle_global.toml", "--out", tmp_path / "x",
               "--build", tmp_path / "x", cwd=tmp_path)
    one_error_line(proc, "--build", "the same folder as --out")
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())
    assert "compiling" not in proc.stdout


def test_a_campaign_tasks_own_error_is_one_line(tmp_path: Path) -> None:
    """An exception raised inside a task (here: C that does not compile on the worker)
    propagated raw out of the engine; it is a CampaignError of one line now."""
    from sim.campaign.engine import CampaignError, cluster, execute
    from sim.campaign.spec import load as load_campaign
    from sim.campaign.worker import Batch, Library

    c = load_campaign(_campaign(tmp_path))
    good = _library(c.scenario, tmp_path / "b")
    broken = Library(good.key, good.options, good.folder,
                     good.files | {good.sources[0]: b"this is not C\n"}, good.sources)
    with cluster(1) as cl, pytest.raises(CampaignError) as caught:
        execute(cl, iter([Batch(c, 0, (0,), broken, str(tmp_path / "b"))]), lambda rows: None)
    assert "\n" not in str(caught.value) and "a batch failed on a worker" in str(caught.value)


def test_api_scenarios_changed_with_dataclasses_replace_are_validated(tmp_path: Path) -> None:
    """duration=nan reached the C (ValueError), agents=4 gave a KeyError, name="../../x"
    reached the output path."""
    from sim import api

    scn = api.load(SCENARIOS / "paper_cycle_global.toml")
    for change, key in (({"duration": math.nan}, "duration"), ({"agents": 4}, "edges"),
                        ({"name": "../../x"}, "name")):
        bad = dataclasses.replace(scn, **change)
        for call in (api.simulate, lambda s: api.generate(s, tmp_path / "g"), api.check):
            with pytest.raises(ScenarioError, match=key):
                call(bad)
    assert not (tmp_path / "g").exists() and not (tmp_path.parent / "x").exists()


# ---------------------------------------------------------------------- 6. hangs, messages
SILENT_SCHEDULER = r"""
import sys
from codegen.cli import run_main
from sim.campaign import __main__ as campaign, engine
engine.CONNECT_TIMEOUT_S, engine.CONNECT_GRACE_S = 2.0, 1.0
sys.exit(run_main(campaign.main, sys.argv[1:]))
"""


def test_a_scheduler_address_that_is_not_dask_gives_up(tmp_path: Path) -> None:
    """An HTTP server (anything that accepts and never answers Dask's handshake) at
    --scheduler: no output for minutes before; now one line after the connect timeout."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    accepted = []
    threading.Thread(target=lambda: accepted.extend(server.accept() for _ in range(8)),
                     daemon=True).start()
    port = server.getsockname()[1]
    try:
        proc = subprocess.run([sys.executable, "-c", SILENT_SCHEDULER, str(_campaign(tmp_path)),
                               "--scheduler", f"tcp://127.0.0.1:{port}", "--out",
                               tmp_path / "r", "--build", tmp_path / "b"], cwd=tmp_path,
                              capture_output=True, text=True, timeout=HANG_S, check=False)
    finally:
        server.close()
    one_error_line(proc, "--scheduler", "no Dask scheduler answered")


def test_find_rate_keeps_the_sample_limit_of_rate(tmp_path: Path) -> None:
    """--find-rate tries up to 100 kHz: a 2000 s scenario is 2e8 samples there, refused as
    --rate 100000 is (the search ran past the limit)."""
    file = scenario_file(tmp_path, "long_run", **{"simulation.duration": 2000.0})
    one_error_line(cli("sim", file, "--find-rate", "--out", tmp_path / "r", "--build",
                       tmp_path / "b", cwd=tmp_path, timeout=HANG_S), "--find-rate",
                   "at most 1e+08")
    from sim import api

    with pytest.raises(ScenarioError, match="at most 1e\\+08"):
        api.find_rate(load(file))


def test_numpy_scalars_are_numbers_to_the_api(tmp_path: Path) -> None:
    from sim import api
    from sim.simulate import Settings

    scn = api.load(SCENARIOS / "paper_cycle_global.toml").replace(duration=np.float32(2.0))
    result = api.simulate(scn, rate=np.float32(100), delay=np.int64(1), seed=np.uint8(3),
                          noise=np.zeros(scn.order, dtype=np.float32),
                          settings=Settings(max_steps=np.int64(10**6), rtol=np.float32(1e-6)))
    dep = result.summary["deployment"]
    assert (dep["rate"], dep["delay"], dep["seed"]) == (100.0, 1, 3)
    assert type(dep["rate"]) is float and type(dep["delay"]) is int


def test_noise_with_a_negative_first_value(tmp_path: Path) -> None:
    """`--noise -1,0` gave argparse's "expected one argument": now it is read as a value
    (and refused for what it is)."""
    proc = cli("sim", SCENARIOS / "paper_cycle_global.toml", "--rate", 100, "--noise", "-1,0",
               "--out", tmp_path / "r", "--build", tmp_path / "b", cwd=tmp_path)
    one_error_line(proc, "--noise[1]", "must be >= 0")


# ---------------------------------------------------------------------- firmware tools
def _tool(folder: Path, name: str, body: str) -> str:
    """An executable shell script standing in for a firmware tool."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(f"#!/bin/sh\n{body}\n")
    path.chmod(0o755)
    return str(path)


def _tools(tmp_path: Path, **scripts: str):
    from sim.firmware.toolchain import Tools

    names = {k: _tool(tmp_path / "bin", k, v) for k, v in scripts.items()}
    return Tools(gcc=names.get("gcc", "false"), ar="false", nm="false", objdump="false",
                 qemu=names.get("qemu", "false"), libm=tmp_path / "libm.a")


@pytest.mark.parametrize(("qemu", "fragment"), [
    ("exec sleep 30", "did not finish within 1 s (it hung)"),
    ("echo 'hello from another program'", "not the test program's output"),
    ("printf 'PIL BEGIN agent_1 float\\nR 0 0 12 zz\\nPIL END\\n'", "unexpected line 2"),
])
def test_firmware_qemu_that_hangs_or_prints_garbage_is_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, qemu: str, fragment: str) -> None:
    """A QEMU that hangs was waited for 300 s per agent and precision, then a TimeoutExpired
    traceback; one that printed garbage, a RuntimeError with its output: now a ToolFailed of one
    line that names the agent and precision (the command prints it, exit 2)."""
    from sim.firmware import program
    from sim.firmware.toolchain import ToolFailed

    monkeypatch.setattr(program, "QEMU_TIMEOUT_S", 1)
    prog = program.Program("agent_1", "float", tmp_path, tmp_path / "pil.elf",
                           tmp_path / "pil.map", tmp_path / "lib.a", 1)
    with pytest.raises(ToolFailed) as caught:
        program.emulate(prog, _tools(tmp_path, qemu=qemu), (2, 0))
    assert "\n" not in str(caught.value) and fragment in str(caught.value)
    assert "agent_1 (float" in str(caught.value)


def test_firmware_link_overflow_names_the_region_and_sizes(tmp_path: Path) -> None:
    """A test program too large for the board: the linker's message named in one line, with
    the region's size from the linker script (a multi-line RuntimeError before)."""
    from sim.firmware import program
    from sim.firmware.inputs import Inputs
    from sim.firmware.toolchain import ToolFailed

    ld = ("echo \"ld: pil.elf section \\`.text' will not fit in region \\`FLASH'\" >&2; "
          "echo \"ld: region \\`FLASH' overflowed by 1234 bytes\" >&2; "
          "case \"$*\" in *pil.elf*) exit 1;; esac; exit 0")
    inputs = Inputs(np.zeros(1), np.zeros((1, 2)), np.zeros((1, 0)), np.zeros((1, 0)),
                    ("random",))
    with pytest.raises(ToolFailed) as caught:
        program.build_program(tmp_path / "p", tmp_path, tmp_path / "lib.a", "banner", "agent_1",
                              "float", inputs, _tools(tmp_path, gcc=ld))
    message = str(caught.value)
    assert "\n" not in message and "region FLASH overflowed by 1234 bytes" in message
    assert "FLASH is 4M bytes" in message


def test_a_build_cache_of_another_generator_is_not_taken(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The controller key names the scenario and the options, not the generator's code: a
    fresh export in build/ made by another version of codegen (which may write other C for
    the same scenario) must not be loaded as this one's; the generator's digest keys it."""
    from sim.harness import agent_sources, private_cache

    scn = load(ROOT / "scenarios" / "paper_tree_global.toml")
    options = export.ExportOptions()
    build = private_cache(tmp_path / "build")
    empty = tmp_path / "no-generated"
    first, manifest, _ = agent_sources(scn, options, empty, build)
    assert agent_sources(scn, options, empty, build)[0] == first  # reused by the same code
    monkeypatch.setattr(export, "generator_digest", lambda: "another generator")
    second, again, _ = agent_sources(scn, options, empty, build)
    assert second != first and second.is_dir()
    assert again["controller_sha256"] == manifest["controller_sha256"]


def test_the_generator_digest_covers_every_codegen_file(tmp_path: Path) -> None:
    """The digest is the codegen package's files: a copy has it, and an edit of a Python
    file or of a template anywhere in the copy changes it."""
    root = Path(export.__file__).resolve().parent
    copy = tmp_path / "codegen"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert export.source_digest(copy) == export.generator_digest()
    templates = [p for p in copy.rglob("*") if p.is_file() and p.suffix != ".py"]
    assert templates
    for edited in (copy / "backstepping.py", templates[0]):
        original = edited.read_bytes()
        edited.write_bytes(original + b"\n")
        assert export.source_digest(copy) != export.generator_digest(), edited
        edited.write_bytes(original)
    assert export.source_digest(copy) == export.generator_digest()


@pytest.mark.parametrize("what", ["write_file", "temporary"])
def test_an_interrupt_anywhere_in_a_write_leaves_nothing_unrecognised(
        what: str, tmp_path: Path) -> None:
    """A Ctrl-C is raised when the interpreter enters a Python function: raise one at each
    such entry of an atomic write in turn; afterwards every entry of the folder is the target
    as it was or as written, or a temporary or marker edgeform recognises (and removes)."""
    import sys

    target = tmp_path / "progress.json"
    target.write_bytes(b"old")
    entries, k = 0, 0
    while True:
        k += 1
        seen = 0

        def tracer(frame, event, arg, k=k):
            nonlocal seen
            if event == "call":
                seen += 1
                if seen == k:
                    raise KeyboardInterrupt
            return None

        sys.settrace(tracer)
        try:
            if what == "write_file":
                atomic.write_file(target, b"new")
            else:
                with atomic.temporary(tmp_path, ".folder.tmp-"):
                    pass
            finished = True
        except KeyboardInterrupt:
            finished = False
        finally:
            sys.settrace(None)
        known = set(atomic.temporaries(tmp_path))
        for entry in tmp_path.iterdir():
            assert entry.name == target.name or entry.name in known, (k, entry.name)
        atomic.remove_stale_temporaries(tmp_path)  # this process runs: removes nothing
        if finished:
            break
        entries += 1
    assert entries > 3  # the interrupt landed at several points

"""Output folders that never lose a user's file: checked before any work, written into a
temporary sibling, swapped into place atomically under a lock.

``OUT/<name>/`` is replaced only when everything in it is a file that edgeform's own records
say it wrote there (:class:`OutputKind`: the manifest's agent files and what its Makefile
builds, the report's figures, a campaign's tables), never judged by a name pattern; anything
else in it, or an ``OUT`` that is a file, lies under a file or cannot be written, is an
:class:`~codegen.errors.ScenarioError` naming the folder (exit 2), raised by
:func:`check_output` before the expensive work starts.

Concurrency: the final swap runs under an exclusive ``flock`` of ``OUT`` itself, and uses
Linux's ``renameat2(RENAME_EXCHANGE)`` where available, so the target is never absent and two
processes replacing the same folder both succeed (the last one wins, whole); a folder a
process holds (:func:`hold`, a running campaign) is never replaced. Every temporary file or
folder has a marker file beside it, written first and removed last, naming it and the process
that made it: temporaries are recognised by their marker only, and those of processes that no
longer run (a SIGKILL, a power cut) are removed by the next writer into the same folder.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import fnmatch
import json
import os
import secrets
import shutil
import socket
import stat
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .errors import ScenarioError

MARKER_SUFFIX = ".edgeform-temporary"  # the marker file beside each temporary
_MARKER_KEY = "edgeform_temporary"  # its JSON key: the name of the temporary it guards
_MARKER_MAX = 4096  # bytes: a marker is a few dozen; anything larger is not one


@dataclass(frozen=True)
class OutputKind:
    """What edgeform writes into one kind of output folder, from its own records: ``owned``
    gives the names (relative, "/"-separated) that the folder's records (a manifest, a report)
    say edgeform wrote there, or None when the folder holds no such record (it is not
    edgeform's). ``carry``: given the previous and the new folder, the previous files that a
    replacement carries over (e.g. a firmware.json of the same controller)."""

    name: str
    owned: Callable[[Path], set[str] | None]
    carry: Callable[[Path, Path], list[str]] | None = None


def _json(path: Path) -> dict | None:
    try:
        if path.is_symlink() or not path.is_file():
            return None
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _names(values: object) -> set[str]:
    """The plain file names of a record's list (anything else is not a name)."""
    if not isinstance(values, list):
        return set()
    return {v for v in values if isinstance(v, str) and v and "/" not in v and v not in (".", "..")}


def generated_files(manifest: dict) -> set[str]:
    """Every file of a generated folder that edgeform wrote (its manifest's agents, kernels
    and fleet table, the Makefile, the firmware example) or that the Makefile it wrote builds
    (objects, libraries, the example, the Arm objects' stack-usage files)."""
    out = {"manifest.json", "Makefile", "firmware_example.c", "example"}
    # the agents' files, and in the shared layout the kernels' and the fleet table's
    kernels = manifest.get("kernels")
    fleet = manifest.get("fleet")
    sources = [*(agents if isinstance(agents := manifest.get("agents"), list) else []),
               *(kernels if isinstance(kernels, list) else []),
               *([fleet] if isinstance(fleet, dict) else [])]
    for a in sources:
        if not isinstance(a, dict):
            continue
        names = _names([a.get("source"), a.get("header")])
        out |= names
        for source in names:
            if source.endswith(".c"):
                stem = source[:-2]
                out |= {f"{stem}.o", f"{stem}.cortex-m4f.o", f"{stem}.cortex-m4f.su"}
    options = manifest.get("options") if isinstance(manifest.get("options"), dict) else {}
    prefix, scenario = options.get("prefix", ""), manifest.get("scenario")
    if isinstance(prefix, str) and isinstance(scenario, str):
        lib = f"{prefix}{scenario}"
        out |= _names([f"lib{lib}.a", f"lib{lib}.so", f"lib{lib}_cortex-m4f.a"])
    return out


def _generated_owned(folder: Path) -> set[str] | None:
    manifest = _json(folder / "manifest.json")
    if manifest is None or not str(manifest.get("generator", "")).startswith("edgeform"):
        return None
    return generated_files(manifest)


#: the files each results record stands for besides itself: written with it, by name
RESULT_RECORDS = {
    "report.json": ("report.md", "timeseries.npz"),  # + its "figures"
    "rate.json": ("rate.png",),
    "firmware.json": ("firmware.md",),
    "comparison.json": ("comparison.md", "comparison_edges.png", "comparison_consensus.png"),
    "tune.json": ("tune.md", "tuned.toml", "tune_history.png", "tune_before_after.png"),
}


def _results_owned(folder: Path) -> set[str] | None:
    owned: set[str] | None = None
    for record, companions in RESULT_RECORDS.items():
        data = _json(folder / record)
        if data is None or "scenario" not in data:
            continue
        owned = (owned or set()) | {record, *companions} | _names(data.get("files"))
        if record == "report.json":
            owned |= _names(data.get("figures"))
    return owned


#: results files that belong to one controller: kept beside a new report only when the
#: record's controller_sha256 is the new report's (a stale rate or firmware verdict is dropped)
CONTROLLER_RECORDS = {"rate.json": ("rate.json", "rate.png"),
                      "firmware.json": ("firmware.json", "firmware.md"),
                      "tune.json": ("tune.json", *RESULT_RECORDS["tune.json"])}


def _results_carry(previous: Path, new: Path) -> list[str]:
    report = _json(new / "report.json") or {}
    key = report.get("controller_sha256")
    out = []
    for record, files in CONTROLLER_RECORDS.items():
        data = _json(previous / record)
        # a tuning belongs to the design it started from and to the one it wrote
        keys = ({data.get("controller_sha256"), data.get("tuned_controller_sha256")}
                if data is not None else set())
        by_real = data.get("controller_sha256_by_real") if data is not None else None
        keys |= set(by_real.values()) if isinstance(by_real, dict) else set()
        if key is not None and key in keys:
            out += [f for f in files if not (new / f).exists()]
    return out


GENERATED = OutputKind("generated C", _generated_owned)
RESULTS = OutputKind("simulation results", _results_owned, _results_carry)

WORST_FILES = "*_run[0-9]*.toml"  # <campaign>[_g<grid>]_run<k>.toml (sim.campaign.summary)
CAMPAIGN_FILES = ("runs.csv", "summary.json", "summary.md", "campaign.toml", "progress.json",
                  "margin_histogram.png", "pass_rate_vs_rate.png", "start_vs_min_margin.png")


def worst_file(path: Path) -> bool:
    """Whether path is a worst/ scenario file a campaign wrote (its name line and the
    description sim.campaign.summary gives it), not a user's file of a similar name."""
    if path.is_symlink() or not fnmatch.fnmatchcase(path.name, WORST_FILES):
        return False
    try:
        with open(path, encoding="utf-8") as fh:
            head = [fh.readline(), fh.readline(64)]
    except (OSError, UnicodeDecodeError):
        return False
    return (head[0] == f'name = "{path.stem}"\n'
            and head[1].startswith('description = "campaign '))


def _campaign_owned(folder: Path) -> set[str] | None:
    if not any(_json(folder / f) is not None and "campaign" in _json(folder / f)
               for f in ("summary.json", "progress.json")):
        return None
    owned = {*CAMPAIGN_FILES, "worst/"}
    worst = folder / "worst"
    if worst.is_dir() and not worst.is_symlink():
        owned |= {f"worst/{e.name}" for e in os.scandir(worst) if worst_file(Path(e.path))}
    return owned


CAMPAIGN = OutputKind("campaign results", _campaign_owned)


# ---------------------------------------------------------------------- temporaries
def _marker_of(path: Path) -> Path:
    return path.parent / f".{path.name}{MARKER_SUFFIX}"


def _read_marker(entry: os.DirEntry) -> dict | None:
    """The record of a temporary's marker file, or None when entry is not one."""
    if not entry.name.endswith(MARKER_SUFFIX) or not entry.is_file(follow_symlinks=False):
        return None
    try:  # another account's marker is not edgeform's word (a shared, sticky folder)
        if entry.stat(follow_symlinks=False).st_uid != os.getuid():
            return None
    except OSError:
        return None
    try:
        with open(entry.path, "rb") as fh:
            data = json.loads(fh.read(_MARKER_MAX + 1)[:_MARKER_MAX])
    except (OSError, ValueError):
        return None
    if (not isinstance(data, dict) or not isinstance(data.get(_MARKER_KEY), str)
            or not isinstance(data.get("pid"), int)
            or entry.name != f".{data[_MARKER_KEY]}{MARKER_SUFFIX}"
            or "/" in data[_MARKER_KEY]):
        return None
    return data


def _alive(record: dict) -> bool:
    """Whether the process that made a temporary may still run (another machine's, or
    another user's: assumed so)."""
    if record.get("host") != socket.gethostname():
        return True
    try:
        os.kill(record["pid"], 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def temporaries(folder: Path) -> dict[str, bool]:
    """The names in folder that are edgeform's temporaries (each marked by a marker file
    edgeform wrote beside it, never recognised by its name), markers included, mapped to
    whether the process that made it may still run."""
    out: dict[str, bool] = {}
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return out
    for entry in entries:
        record = _read_marker(entry)
        if record is not None:
            alive = _alive(record)
            out[entry.name] = out[record[_MARKER_KEY]] = alive
    return out


def remove_stale_temporaries(parent: Path) -> None:
    """Remove the temporaries (and their markers) left in parent by processes that no
    longer run: only what a marker names, never an entry recognised by its name."""
    for name, alive in temporaries(parent).items():
        if alive or name.endswith(MARKER_SUFFIX):
            continue
        path = Path(parent) / name
        try:
            if os.lstat(path).st_uid != os.getuid():
                continue  # not made by this user: never removed for a marker
        except OSError:
            pass  # gone already: its marker goes below
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        if not os.path.lexists(path):
            _marker_of(path).unlink(missing_ok=True)
    for name, alive in temporaries(parent).items():  # markers whose temporary is gone
        if not alive and name.endswith(MARKER_SUFFIX):
            guarded = Path(parent) / name[1:-len(MARKER_SUFFIX)]
            if not os.path.lexists(guarded):
                (Path(parent) / name).unlink(missing_ok=True)


def _mark(parent: Path, prefix: str) -> tuple[Path, Path]:
    """(marker, name) of a new temporary in parent: the marker is written first, so a
    temporary never exists unmarked."""
    record = {_MARKER_KEY: "", "pid": os.getpid(), "host": socket.gethostname()}
    for _ in range(100):
        name = f"{prefix}{secrets.token_hex(6)}"
        marker = Path(parent) / f".{name}{MARKER_SUFFIX}"
        try:
            fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            continue
        # no Python function is entered between the open and this block (an interrupt is
        # raised on entering one: os.fdopen here once left an empty marker, which is no
        # record of edgeform's, and the folder then read as someone else's)
        try:
            os.write(fd, json.dumps(record | {_MARKER_KEY: name}).encode("utf-8"))
        except BaseException:
            marker.unlink(missing_ok=True)
            raise
        finally:
            os.close(fd)
        return marker, Path(parent) / name
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(parent))


def _discard(path: Path) -> None:
    """Remove a temporary (if still there) and then its marker."""
    if path.is_dir() and not path.is_symlink():
        for _ in range(3):  # again if another process's probe appeared in it meanwhile
            shutil.rmtree(path, ignore_errors=True)
            if not os.path.lexists(path):
                break
    elif os.path.lexists(path):
        path.unlink(missing_ok=True)
    if not os.path.lexists(path):
        _marker_of(path).unlink(missing_ok=True)


@contextmanager
def temporary(parent: Path, prefix: str, mode: int | None = None) -> Iterator[Path]:
    """A new marked folder in parent (``mode``, default a mkdir folder's permissions, since it
    may become an output folder by a rename); removed with its marker on leaving the block,
    whatever happens (renamed away, only the marker is removed)."""
    marker, path = _mark(parent, prefix)
    try:
        os.mkdir(path, 0o700)
        os.chmod(path, (0o777 & ~UMASK) if mode is None else mode)
        yield path
    finally:
        _discard(path)


def _foreign(folder: Path, kind: OutputKind) -> str | None:
    """The first entry of folder that is not a file edgeform's records say it wrote there
    (:attr:`OutputKind.owned`) nor one of its marked temporaries, or None; a folder with files
    but no record is not edgeform's at all (the first file is named)."""
    # another process's writability probe (there for microseconds) is not an entry
    entries = sorted((e for e in os.scandir(folder) if not e.name.startswith(PROBE_PREFIX)),
                     key=lambda e: e.name)
    if not entries:
        return None
    owned = kind.owned(folder)
    if owned is None:
        return entries[0].name + ("/" if entries[0].is_dir() else "")
    temps = temporaries(folder)
    for entry in entries:
        if entry.name in temps:
            continue
        if entry.is_dir(follow_symlinks=False):
            inner = temporaries(Path(entry.path))
            subs = sorted(os.scandir(entry.path), key=lambda e: e.name)
            if f"{entry.name}/" not in owned:
                return entry.name + "/"
            for sub in subs:
                if sub.name in inner:
                    continue
                if not (sub.is_file(follow_symlinks=False)
                        and f"{entry.name}/{sub.name}" in owned):
                    return f"{entry.name}/{sub.name}"
        elif not (entry.is_file(follow_symlinks=False) and entry.name in owned):
            return entry.name
    return None


def _fail(path: Path, message: str, flag: str = "--out") -> ScenarioError:
    return ScenarioError(str(path), flag, message)


def check_writable(folder: Path, flag: str) -> Path:
    """Refuse, before any work, a folder (given as ``flag``) that is a file, lies under one,
    or cannot be written into (its nearest existing ancestor, when it does not exist yet)."""
    folder = Path(folder)
    probe = folder
    while not probe.exists():
        if probe.is_symlink():
            raise _fail(folder, f"{probe} is a dangling symbolic link", flag)
        probe = probe.parent
    if not probe.is_dir():
        where = "is a file" if probe == folder else f"lies under {probe}, which is a file"
        raise _fail(folder, f"{where}; {flag} must name a folder", flag)
    try:  # the truth about writability (os.access says yes to root for a read-only folder)
        _probe(probe)
    except OSError as exc:
        raise _fail(folder, f"cannot write into {probe}: {exc.strerror}", flag) from None
    return folder


def check_output(parent: Path, name: str, kind: OutputKind, flag: str = "--out",
                 parent_locked: bool = False) -> Path:
    """Refuse, before any work, an output that could not be written or would replace
    something that is not edgeform's own output; returns parent/name. ``parent_locked``:
    this process holds parent's lock (:func:`_swap`), so it is not asked whether another does."""
    parent = check_writable(parent, flag)
    target = parent / name
    if not parent_locked and parent.is_dir() and held(parent):  # in a running campaign's
        raise _fail(parent, f"is in use by another edgeform process ({IN_USE}); choose "
                            "another --out", flag)
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise _fail(target, "exists and is not a folder edgeform wrote; it is left alone "
                            "(remove it or choose another --out)", flag)
    if target.is_dir():
        if held(target):
            raise _fail(target, f"is in use by another edgeform process ({IN_USE}); it is "
                                "left alone: wait for it to end, or choose another --out", flag)
        foreign = _foreign(target, kind)
        if foreign is not None:
            raise _fail(target, f"holds {foreign!r}, which is not {kind.name} edgeform "
                                "wrote; the folder is left alone (move that file, or "
                                "choose another --out)", flag)
        try:  # rate.json and firmware.json are written into it; a new output replaces it
            _probe(target)
        except FileNotFoundError:
            pass  # another edgeform process replaced it meanwhile: it can be replaced
        except OSError as exc:
            raise _fail(target, f"cannot be replaced or written into: {exc.strerror} (the "
                                "folder is left as it is)", flag) from None
        remove_stale_temporaries(target)  # an interrupted run's
        for entry in os.scandir(target):
            if entry.is_dir(follow_symlinks=False):
                remove_stale_temporaries(Path(entry.path))
    return target


def private_cache(root: Path, flag: str = "--build") -> Path:
    """root as a build cache whose code may be loaded: created 0700 when missing; refused
    (a :class:`~codegen.errors.ScenarioError` naming ``flag``) unless it is a real folder (not
    a symbolic link) owned by this user that nobody else can write into, since another account
    could otherwise plant a library that this process would load."""
    root = Path(root)
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        os.mkdir(root, 0o700)
    except FileExistsError:
        pass
    except OSError as exc:
        raise ScenarioError(str(root), flag, f"cannot create the build cache: "
                                             f"{exc.strerror}") from None
    check_ours(root, flag, "build cache")
    return root


def check_ours(path: Path, flag: str, what: str, folder: bool = True) -> None:
    """Refuse path unless it is a real folder (or file) of this user that no other user can
    write (the build cache's trust rule, :func:`private_cache`)."""
    try:
        st = os.lstat(path)
    except OSError as exc:
        raise ScenarioError(str(path), flag, f"cannot inspect the {what}: "
                                             f"{exc.strerror}") from None
    kind = stat.S_ISDIR(st.st_mode) if folder else stat.S_ISREG(st.st_mode)
    if not kind:
        raise ScenarioError(str(path), flag, f"the {what} is not a {'folder' if folder else 'file'}"
                                             " (a symbolic link or another kind of file); "
                                             "edgeform loads code only from a private cache: "
                                             "remove it or choose another build folder")
    if st.st_uid != os.getuid():
        raise ScenarioError(str(path), flag, f"the {what} belongs to another user (uid "
                                             f"{st.st_uid}, this is {os.getuid()}); edgeform "
                                             "loads code only from a cache of its own user: "
                                             "choose another build folder")
    if st.st_mode & 0o022:
        raise ScenarioError(str(path), flag, f"the {what} can be written by other users (mode "
                                             f"{stat.S_IMODE(st.st_mode):04o}); edgeform loads "
                                             f"code only from a private cache: chmod go-w "
                                             f"{path}, or choose another build folder")


PROBE_PREFIX = ".edgeform-probe-"


def _probe(folder: Path) -> None:
    """Create and remove a folder in folder (the truth about writability, for root too),
    through a descriptor: when another process swaps folder meanwhile, the probe is still
    removed from the folder it was made in."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        name = f"{PROBE_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
        os.mkdir(name, 0o700, dir_fd=fd)
        os.rmdir(name, dir_fd=fd)
    finally:
        os.close(fd)


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _libc_exchange() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        libc.renameat2  # noqa: B018
    except (OSError, AttributeError, TypeError):
        return None
    return libc


_LIBC = _libc_exchange()
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths atomically; False where the system cannot."""
    if _LIBC is None:
        return False
    rc = _LIBC.renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    if ctypes.get_errno() in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()), str(b))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


UMASK = _umask()  # read once: tempfile creates 0700 folders and 0600 files, outputs follow it


@contextmanager
def replace_directory(parent: Path, name: str, kind: OutputKind = GENERATED) -> Iterator[Path]:
    """Yield a temporary folder that replaces parent/name, whole, when the block succeeds.

    On any exception (a signal turned into one included) the temporary folder is removed
    and a previous parent/name stays as it was. The previous folder must hold only files
    edgeform's records say it wrote (checked again under the lock); the files ``kind.carry``
    names that the new folder does not write are carried over.
    """
    parent = Path(parent)
    check_output(parent, name, kind)
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(parent)
    target = parent / name
    with temporary(parent, f".{name}.tmp-") as tmp:
        yield tmp
        try:
            _swap(parent, name, kind, tmp)
        except OSError as exc:  # e.g. an immutable folder: the output is refused, not lost
            raise _fail(target, f"cannot be replaced ({exc.strerror}); the previous folder is "
                                "left as it was") from None
    if os.path.lexists(tmp):  # e.g. an immutable file in the previous folder: kept, and said
        print(f"warning: {tmp} (the previous {name}, or an unfinished one) could not be "
              "removed entirely; what is left of it is there", file=sys.stderr)


IN_USE = "a campaign running into it, or sim.plot redrawing it"  # who holds a folder
HOLD_ATTEMPTS = 25  # x 20 ms: another process's probe or swap lasts far less


def held(folder: Path) -> bool:
    """Whether another process holds folder's lock (:func:`hold`): a running campaign's. The
    probe takes a shared lock, so probes never see each other, and tries for a while, so the
    few milliseconds of another process's swap under its lock of the folder (as a parent) do
    not count."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return False
    try:
        return not _flock(fd, fcntl.LOCK_SH)
    finally:
        os.close(fd)  # releases a lock just taken


def _flock(fd: int, mode: int) -> bool:
    """Take flock ``mode`` on fd without blocking, retried HOLD_ATTEMPTS times 20 ms apart
    (another process's swap holds it for milliseconds); whether it was taken."""
    for _ in range(HOLD_ATTEMPTS):
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            time.sleep(0.02)
    return False


def hold(folder: Path) -> int:
    """Take folder's exclusive lock for as long as this process keeps the returned descriptor
    open (the lock belongs to the folder itself, so it follows the folder through a rename);
    a folder another process holds is refused."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    if _flock(fd, fcntl.LOCK_EX):
        return fd
    os.close(fd)
    raise _fail(folder, f"is in use by another edgeform process ({IN_USE}); wait for it to "
                        "end, or choose another --out")


def _swap(parent: Path, name: str, kind: OutputKind, tmp: Path) -> None:
    """Put tmp in place of parent/name under the lock (see :func:`replace_directory`)."""
    target = parent / name
    with _locked(parent):
        if target.exists():
            check_output(parent, name, kind, parent_locked=True)
            if held(target):
                raise _fail(target, f"is in use by another edgeform process ({IN_USE}); it is "
                                    "left as it is")
            for carried in (kind.carry(target, tmp) if kind.carry else []):
                source = target / carried
                if source.is_file() and not source.is_symlink():
                    shutil.copy2(source, tmp / carried)
            if _exchange(tmp, target):
                return  # tmp now holds the previous folder: removed by the caller
            with temporary(parent, f".{name}.old-") as old:
                os.rename(target, old / name)
                try:
                    os.rename(tmp, target)
                except BaseException:
                    os.rename(old / name, target)  # put the previous output back
                    raise
        else:
            os.rename(tmp, target)


def write_file(path: Path, data: bytes) -> None:
    """Replace one file atomically (a marked temporary sibling, then os.replace); on any
    failure the temporary is removed and path is as it was."""
    path = Path(path)
    marker, tmp = _mark(path.parent, f".{path.name}.tmp-")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # as open() would
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        _discard(tmp)

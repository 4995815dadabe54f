"""Output folders that never lose a user's file: checked before any work, written into a
temporary sibling, swapped into place atomically under a lock.

``OUT/<name>/`` is replaced only when everything in it is a file that edgeform itself writes
there (the :class:`OutputKind`'s patterns: a manifest and generated C, a report and its figures,
a campaign's tables); anything else in it, or an ``OUT`` that is a file, lies under a file or
cannot be written, is an :class:`~codegen.errors.ScenarioError` naming the folder (exit 2),
raised by :func:`check_output` before the expensive work starts.

Concurrency: the final swap runs under an exclusive ``flock`` of ``OUT`` itself, and uses
Linux's ``renameat2(RENAME_EXCHANGE)`` where available, so the target is never absent and two
processes replacing the same folder both succeed (the last one wins, whole). Temporary
folders are named ``.<name>.tmp-<pid>-<random>``; those of processes that no longer run (a
SIGKILL, a power cut) are removed by the next writer into the same ``OUT``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import fnmatch
import json
import os
import re
import secrets
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .errors import ScenarioError

_TEMP = re.compile(r"^\..+\.(?:tmp|old)-(\d+)-[A-Za-z0-9_]+$")


@dataclass(frozen=True)
class OutputKind:
    """What edgeform writes into one kind of output folder: file name patterns (fnmatch),
    folder name patterns (whose content must match ``folder_files``), and the patterns of
    other commands' files that a replacement carries over (e.g. firmware.json survives a new
    simulation report)."""

    name: str
    files: tuple[str, ...]
    folders: tuple[str, ...] = ()
    folder_files: tuple[str, ...] = ()
    # a file matching folder_files is edgeform's only when this says so (None: by name)
    folder_file_owned: Callable[[Path], bool] | None = None
    carry: tuple[str, ...] = ()
    # (file, key): a JSON file with this key marks the folder as edgeform's; a non-empty
    # folder needs one (file names alone do not tell a user's report.md from edgeform's)
    markers: tuple[tuple[str, str], ...] = ()


GENERATED = OutputKind("generated C", files=(
    "manifest.json", "Makefile", "firmware_example.c", "*agent_*.c", "*agent_*.h", "*.o",
    "lib*.a", "lib*.so", "example", "*.su", "*.map", "*.elf"),
    markers=(("manifest.json", "generator"),))
RESULTS = OutputKind("simulation results", files=(
    "report.json", "report.md", "*.png", "*.gif", "timeseries.npz", "rate.json",
    "firmware.json", "firmware.md", "comparison.json", "comparison.md"),
    carry=("rate.json", "rate.png", "firmware.json", "firmware.md"),
    markers=(("report.json", "scenario"), ("rate.json", "scenario"),
             ("firmware.json", "scenario"), ("comparison.json", "scenario")))

WORST_FILES = "*_run[0-9]*.toml"  # <campaign>[_g<grid>]_run<k>.toml (sim.campaign.summary)


def worst_file(path: Path) -> bool:
    """Whether path is a worst/ scenario file a campaign wrote (its name line and the
    description sim.campaign.summary gives it), not a user's file of a similar name."""
    if fnmatch.fnmatchcase(path.name, ".*.tmp-*"):
        return True
    try:
        with open(path, encoding="utf-8") as fh:
            head = [fh.readline(), fh.readline(64)]
    except (OSError, UnicodeDecodeError):
        return False
    return (head[0] == f'name = "{path.stem}"\n'
            and head[1].startswith('description = "campaign '))


CAMPAIGN = OutputKind("campaign results", files=(
    "runs.csv", "summary.json", "summary.md", "campaign.toml", "*.png", "progress.json",
    ".*.tmp-*"), folders=("worst",), folder_files=(WORST_FILES, ".*.tmp-*"),  # tmp: write_file's
    folder_file_owned=worst_file,
    markers=(("summary.json", "campaign"), ("progress.json", "campaign")))


def _marked(folder: Path, kind: OutputKind) -> bool:
    """Whether folder holds one of kind's marker files: edgeform's JSON with its key."""
    for name, key in kind.markers:
        try:
            data = json.loads((folder / name).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            continue
        if isinstance(data, dict) and key in data and (
                key != "generator" or str(data[key]).startswith("edgeform")):
            return True
    return False


def _foreign(folder: Path, kind: OutputKind) -> str | None:
    """The first entry of folder that ``kind`` does not account for, or None; a folder with
    files but none of kind's markers is not edgeform's at all (the first file is named)."""
    # another process's writability probe (there for microseconds) is not an entry
    entries = sorted((e for e in os.scandir(folder) if not e.name.startswith(PROBE_PREFIX)),
                     key=lambda e: e.name)
    if entries and kind.markers and not _marked(folder, kind):
        return entries[0].name + ("/" if entries[0].is_dir() else "")
    for entry in entries:
        if entry.is_dir(follow_symlinks=False):
            if not any(fnmatch.fnmatchcase(entry.name, p) for p in kind.folders):
                return entry.name + "/"
            for sub in os.scandir(entry.path):
                if not (sub.is_file(follow_symlinks=False)
                        and any(fnmatch.fnmatchcase(sub.name, p) for p in kind.folder_files)
                        and (kind.folder_file_owned is None
                             or kind.folder_file_owned(Path(sub.path)))):
                    return f"{entry.name}/{sub.name}"
        elif not (entry.is_file(follow_symlinks=False)
                  and any(fnmatch.fnmatchcase(entry.name, p) for p in kind.files)):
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


def check_output(parent: Path, name: str, kind: OutputKind, flag: str = "--out") -> Path:
    """Refuse, before any work, an output that could not be written or would replace
    something that is not edgeform's own output; returns parent/name."""
    parent = check_writable(parent, flag)
    target = parent / name
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise _fail(target, "exists and is not a folder edgeform wrote; it is left alone "
                            "(remove it or choose another --out)", flag)
    if target.is_dir():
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
    return target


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


def remove_stale_temporaries(parent: Path) -> None:
    """Remove temporary folders left in parent by processes that no longer run."""
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return
    for entry in entries:
        match = _TEMP.match(entry.name)
        if not match or int(match.group(1)) == os.getpid():
            continue
        try:
            os.kill(int(match.group(1)), 0)
        except ProcessLookupError:
            shutil.rmtree(entry.path, ignore_errors=True)
        except PermissionError:
            pass  # alive, another user's


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


UMASK = _umask()  # read once: tempfile creates 0700 folders and 0600 files, outputs follow it


def temporary_folder(parent: Path, prefix: str) -> Path:
    """A new folder in parent, with the permissions of a folder made by mkdir (tempfile's
    are private), since it becomes an output folder by a rename."""
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    os.chmod(path, 0o777 & ~UMASK)
    return path


def _temporary(parent: Path, name: str, what: str) -> Path:
    return temporary_folder(parent, f".{name}.{what}-{os.getpid()}-")


@contextmanager
def replace_directory(parent: Path, name: str, kind: OutputKind = GENERATED) -> Iterator[Path]:
    """Yield a temporary folder that replaces parent/name, whole, when the block succeeds.

    On any exception (a signal turned into one included) the temporary folder is removed
    and a previous parent/name stays as it was. The previous folder must hold only ``kind``'s
    files (checked again under the lock); files of ``kind.carry`` that the new folder does
    not write are carried over.
    """
    parent = Path(parent)
    check_output(parent, name, kind)
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(parent)
    target = parent / name
    tmp = _temporary(parent, name, "tmp")
    try:
        yield tmp
        try:
            _swap(parent, name, kind, tmp)
        except OSError as exc:  # e.g. an immutable folder: the output is refused, not lost
            raise _fail(target, f"cannot be replaced ({exc.strerror}); the previous folder is "
                                "left as it was") from None
    finally:
        for _ in range(3):  # again if another process's probe appeared in it meanwhile
            shutil.rmtree(tmp, ignore_errors=True)
            if not os.path.lexists(tmp):
                break
        else:  # e.g. an immutable file in the previous folder: kept, and said where
            print(f"warning: {tmp} (the previous {name}, or an unfinished one) could not be "
                  "removed entirely; what is left of it is there", file=sys.stderr)


def _swap(parent: Path, name: str, kind: OutputKind, tmp: Path) -> None:
    """Put tmp in place of parent/name under the lock (see :func:`replace_directory`)."""
    target = parent / name
    with _locked(parent):
        if target.exists():
            check_output(parent, name, kind)
            for entry in os.scandir(target):
                keep = any(fnmatch.fnmatchcase(entry.name, p) for p in kind.carry)
                if keep and entry.is_file() and not (tmp / entry.name).exists():
                    shutil.copy2(entry.path, tmp / entry.name)
            if _exchange(tmp, target):
                return  # tmp now holds the previous folder: removed by the caller
            old = _temporary(parent, name, "old")
            os.rename(target, old / name)
            try:
                os.rename(tmp, target)
            except BaseException:
                os.rename(old / name, target)  # put the previous output back
                raise
            finally:
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)


def write_file(path: Path, data: bytes) -> None:
    """Replace one file atomically (a temporary sibling, then os.replace)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-", dir=path.parent)
    os.chmod(tmp, 0o666 & ~UMASK)  # as open() would create it
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise

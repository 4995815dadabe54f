"""What every edgeform command line shares: one-line errors (exit 2), signals that leave
nothing half-done (SIGINT: exit 130; SIGTERM, SIGHUP: 128 + the signal), no warnings or
tracebacks for the user's input."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

import numpy as np

from . import signals
from .atomic import check_ours, check_writable
from .errors import ScenarioError
from .scenario import Scenario
from .signals import Terminated


def project_folder(name: str) -> Path:
    """The default output folder ``name`` (generated/, results/ or build/): always the one in
    the current working folder, wherever edgeform is installed (the Makefile passes the
    checkout's folders explicitly)."""
    return Path(name)


class Parser(argparse.ArgumentParser):
    """argparse with SPEC section 5's error format: one line on stderr, exit 2."""

    def error(self, message: str) -> NoReturn:
        """Print one error line and exit with status 2."""
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def number(kind: str, *, positive: bool = True, maximum: float | None = None,
           minimum: float | None = None) -> Callable[[str], float]:
    """An argparse type: a finite float (> 0 when positive, within [minimum, maximum])."""
    def convert(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{kind} must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{kind} must be a finite number, got {text}")
        if positive and value <= 0:
            raise argparse.ArgumentTypeError(f"{kind} must be > 0, got {text}")
        if minimum is not None and value < minimum:
            raise argparse.ArgumentTypeError(f"{kind} must be >= {minimum:g}, got {text}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"{kind} must be <= {maximum:g}, got {text}")
        return value
    return convert


def folder(kind: str) -> Callable[[str], Path]:
    """An argparse type: a folder path, not empty (an empty --out would mean "here")."""
    def convert(text: str) -> Path:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"{kind} must name a folder, got {text!r}")
        return Path(text)
    return convert


def integer(kind: str, minimum: int = 0) -> Callable[[str], int]:
    """An argparse type: an integer >= minimum."""
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{kind} must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{kind} must be >= {minimum}, got {text}")
        return value
    return convert


def folder_errors(generated: Path | None, build: Path) -> list[ScenarioError]:
    """The checks of a command that compiles: an explicit ``--generated`` must be a folder,
    ``--build`` one that can be written (nothing is compiled into a file or a read-only
    folder after the work)."""
    errors = []
    if generated is not None and not generated.is_dir():
        errors.append(ScenarioError(str(generated), "--generated", "is not a folder (the "
                                                                   "generated C to use)"))
    try:
        check_writable(build, "--build")
        if os.path.lexists(build):  # code is compiled into it and loaded: this user's only
            check_ours(Path(build), "--build", "build cache")  # (made 0700 when it is made)
    except ScenarioError as exc:
        errors.append(exc)
    return errors


def overlap_errors(out: Path, build: Path, names: Sequence[str] = ()) -> list[ScenarioError]:
    """``--out`` and ``--build`` must be apart: results written into the build cache (the same
    folder, or --out inside it), or a cache inside one of the output folders ``names``, would
    be refused only after the work, or mix the two."""
    a, b = Path(out).resolve(), Path(build).resolve()
    inside = [n for n in names if a / n == b or a / n in b.parents]
    if a == b or b in a.parents or inside:
        where = ("is the same folder as" if a == b else "contains" if b in a.parents
                 else f"lies in the output folder {inside[0]}/ of")
        return [ScenarioError(str(build), "--build", f"{where} --out {out}; give the build "
                                                     "cache a folder of its own")]
    return []


def duplicate_names(scenarios: Sequence[Scenario]) -> list[ScenarioError]:
    """One error per name that several of a batch's files use (each names its own output
    folder, so the later would silently replace the earlier)."""
    names = [s.name for s in scenarios]
    return [ScenarioError(scn.path, "name", f"{scn.name!r} is also the name of "
                          + ", ".join(s.path for s in scenarios[k + 1:] if s.name == scn.name)
                          + "; each names its own output folder")
            for k, scn in enumerate(scenarios)
            if names.count(scn.name) > 1 and k == names.index(scn.name)]


def print_errors(errors: Sequence[ScenarioError]) -> None:
    """Print one ``error: <file>: <key>: <what>`` line per error on stderr."""
    for exc in errors:
        print(f"error: {exc}", file=sys.stderr)


class _TolerantStdout:
    """stdout that goes quiet when its reader has gone (``| head``): the work goes on and
    its files are written; only the progress text is lost."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self._gone = False
        self.mid_line = False  # a progress line ("compiling ...") waits for its end

    def write(self, text: str) -> int:
        if text:
            self.mid_line = not text.endswith("\n")
        if not self._gone:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._gone = True
        return len(text)

    def flush(self) -> None:
        if not self._gone:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._gone = True

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _end_line() -> None:
    """End a progress line cut short, so that the message below starts on a line of its own
    in a terminal (stdout and stderr share it)."""
    if getattr(sys.stdout, "mid_line", False):
        sys.stdout.write("\n")
        sys.stdout.flush()


def run_main(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Run a command's main with the shared guards: ScenarioError -> one line, exit 2; an
    OSError (disk full, I/O error) -> one line, exit 2; SIGINT -> one line, exit 130;
    SIGTERM/SIGHUP -> one line, exit 128 + signal number;
    RuntimeWarnings (overflow in a user's extreme numbers) never printed."""
    stdout = sys.stdout
    sys.stdout = _TolerantStdout(stdout)
    try:
        with signals.install(), warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            return main(argv)
    except ScenarioError as exc:
        _end_line()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the disk is full, a quota, an I/O error: said in one line
        _end_line()
        where = exc.filename or "writing the output"
        print(f"error: {where}: {exc.strerror or exc}; no output folder was left half-written "
              "(what was being written was removed)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _end_line()
        print("interrupted: no output folder was left half-written", file=sys.stderr)
        return 130
    except Terminated as exc:
        _end_line()
        name = signal.Signals(exc.signum).name
        print(f"terminated by {name}: no output folder was left half-written", file=sys.stderr)
        return 128 + exc.signum
    finally:
        sys.stdout.flush()
        if getattr(sys.stdout, "_gone", False):  # let the interpreter's exit flush nothing
            sys.stdout = open(os.devnull, "w")
        else:
            sys.stdout = stdout

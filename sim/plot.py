"""python -m sim.plot results/<name>...: redraw every figure of a run (and report.md, which
links them) from its saved ``timeseries.npz``, without simulating again (e.g. after
--no-figures, or a figure change).

Each figure is written to a temporary file and renamed over the old one. Exit codes: 0 done,
2 bad input (a folder without timeseries.npz, or a damaged one; a folder that is not
edgeform's results or cannot be written).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

from codegen.atomic import RESULTS, check_output, hold, temporary
from codegen.cli import Parser, print_errors, run_main
from codegen.errors import ScenarioError


class _Descriptor:
    """A file descriptor to close at the end of a block (the folder's lock)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def close(self) -> None:
        os.close(self.fd)


def main(argv: list[str] | None = None) -> int:
    """Redraw the figures of every given results folder; returns the exit code."""
    p = Parser(prog="python -m sim.plot", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", type=Path, metavar="results/<name>")
    p.add_argument("--gif", action="store_true",
                   help="also draw the formation GIF (slower than every other figure together)")
    # the GIF used to be drawn unless --no-gif; the flag is still accepted, and does nothing
    p.add_argument("--no-gif", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    from .timeseries import TimeSeries

    loaded, errors = [], []
    for folder in args.folders:
        path = folder / "timeseries.npz"
        if not path.is_file():
            errors.append(ScenarioError(str(folder), "folder", "holds no timeseries.npz (the "
                                                               "output of python -m sim)"))
            continue
        try:  # figures and report.md are replaced: only in a results folder edgeform wrote
            check_output(folder.parent, folder.name, RESULTS, "folder")
            loaded.append((folder, TimeSeries.load(path)))
        except ScenarioError as exc:
            errors.append(exc)
    if errors:
        print_errors(errors)
        return 2
    from .figures import make_figures
    from .report import dumps, markdown

    for folder, series in loaded:
        lock = hold(folder)  # a run replacing the folder meanwhile is refused, not mixed in
        with contextlib.closing(_Descriptor(lock)), temporary(folder, ".plot-") as tmp:
            written = make_figures(series, Path(tmp), gif=args.gif)
            names = [q.name for q in written]
            (Path(tmp) / "report.md").write_text(markdown(series, names), encoding="utf-8")
            record = json.loads((folder / "report.json").read_text(encoding="utf-8"))
            record["figures"] = names  # the list of files edgeform owns in the folder
            (Path(tmp) / "report.json").write_text(dumps(record), encoding="utf-8")
            for path in [*written, Path(tmp) / "report.md", Path(tmp) / "report.json"]:
                try:
                    os.replace(path, folder / path.name)
                except OSError as exc:  # e.g. an immutable figure: the rest stays redrawn
                    raise ScenarioError(str(folder / path.name), "folder", f"cannot be "
                                        f"replaced ({exc.strerror}); the figures before it "
                                        "were redrawn, it and those after it not") from None
        print(f"{folder}: {', '.join(p.name for p in written)}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))

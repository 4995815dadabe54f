"""Atomic replacement of an output folder: write into a temporary sibling, then rename."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def replace_directory(parent: Path, name: str) -> Iterator[Path]:
    """Yield a temporary folder that replaces parent/name when the block succeeds.

    On any exception the temporary folder is removed and a previous parent/name stays as it
    was, so a failure never leaves partial output behind.
    """
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    target = parent / name
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=parent))
    old: Path | None = None
    try:
        yield tmp
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{name}.old.", dir=parent))
            target.rename(old / name)
        tmp.rename(target)
    except BaseException:
        if old is not None and (old / name).exists() and not target.exists():
            (old / name).rename(target)  # put the previous output back
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old)

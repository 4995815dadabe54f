"""SIGINT, SIGTERM and SIGHUP for the command lines: an exception in the main thread, never
raised inside CasADi.

A Python signal handler runs between two bytecodes, and inside a CasADi call that is often
SWIG's own Python code: an exception raised there is dropped (the command went on and wrote
its output as if no signal had come) or turns into ``SystemError: ... returned a result with
an exception set``. So while a :func:`deferred` block runs (one agent's symbolic build, one C
export), a signal is only recorded; the block's end raises it: ``KeyboardInterrupt`` for
SIGINT, :class:`Terminated` for the others. Outside such blocks, and where :func:`install`
was not called (the Python API), signals behave as Python's defaults.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived; raised in the main thread so that every temporary folder
    is cleaned up on the way out (like KeyboardInterrupt for SIGINT)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


_depth = 0  # deferred blocks entered (the handlers run in the main thread only)
_pending: list[int] = []


def _raise(signum: int) -> None:
    raise KeyboardInterrupt if signum == signal.SIGINT else Terminated(signum)


def _handler(signum: int, _frame: object) -> None:
    if _depth > 0:
        if not _pending:
            _pending.append(signum)
        return
    _raise(signum)


@contextmanager
def install() -> Iterator[None]:
    """The command lines' handlers for the duration of the block; the previous ones after."""
    previous = {s: signal.signal(s, _handler) for s in SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _pending.clear()


@contextmanager
def deferred() -> Iterator[None]:
    """A block of CasADi work: a signal that arrives in it is raised when it ends."""
    global _depth
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if _depth == 0 and _pending:
            _raise(_pending.pop())

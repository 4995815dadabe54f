"""The one error type for bad input, formatted as ``<file>: <key or edge/axis>: <what>``."""

from __future__ import annotations


class ScenarioError(ValueError):
    """Bad input: names the file, the key (or edge/axis) and what is wrong and allowed.

    The command-line tools print ``error: <str(exc)>`` and exit with status 2.
    """

    def __init__(self, file: str, key: str, message: str) -> None:
        self.file = file
        self.key = key
        self.message = message
        super().__init__(f"{file}: {key}: {message}")

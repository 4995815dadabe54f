"""The one renderer for C text that is not CasADi output (Makefiles, headers' frames, example
and test programs): ``{{field}}`` placeholders in a template file, filled from a mapping.

Strict both ways, so a template and its caller cannot drift apart silently: a placeholder
without a value and a value without a placeholder are both errors.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

TEMPLATES = Path(__file__).resolve().parent / "templates"
_FIELD = re.compile(r"\{\{(\w+)\}\}")


def render(template: str | Path, values: Mapping[str, object]) -> str:
    """The text of ``template`` (a file name under codegen/templates/, or a path) with every
    ``{{name}}`` replaced by ``str(values[name])``."""
    path = Path(template)
    if not path.is_absolute():
        path = TEMPLATES / path
    text = path.read_text(encoding="utf-8")
    fields = set(_FIELD.findall(text))
    missing, unused = sorted(fields - values.keys()), sorted(values.keys() - fields)
    if missing or unused:
        raise KeyError(f"template {path.name}: no value for {missing}, no placeholder for "
                       f"{unused}")
    return _FIELD.sub(lambda m: str(values[m.group(1)]), text)

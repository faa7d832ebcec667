"""How every benchmark writes its results: ``NAME.json`` (and ``NAME.md`` where it has a
table), each written whole or not at all.

A run that is interrupted while writing leaves the previous file in place rather than half
a file: the text goes to ``NAME.json.tmp`` first and is renamed over the old one (a rename
within a directory is atomic). JSON ends with a newline; values JSON has no type for
(datetimes, paths) are written as their ``str``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["write_json", "write_text"]


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` (its directory is created) in one rename; ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text, encoding="utf-8")
    os.replace(temporary, path)
    return path


def write_json(
    path: Path, report: Mapping[str, Any], *, indent: int = 2, allow_nan: bool = True
) -> Path:
    """Write ``report`` as JSON to ``path`` (see the module); ``path``.

    Args:
        indent: Spaces per level (the benchmarks keep the indent their files always had).
        allow_nan: ``False``: a NaN or infinity raises ``ValueError`` instead of writing
            JSON that strict parsers refuse.
    """
    text = json.dumps(report, indent=indent, allow_nan=allow_nan, default=str)
    return write_text(path, text + "\n")

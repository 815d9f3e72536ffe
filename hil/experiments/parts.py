"""Finished pieces of a long experiment on disk, so that a killed run loses nothing.

An experiment that runs for an hour writes each finished piece (a seed, a seed and controller) to
``<summary>.parts/<name>.json`` at once, with the options it was made with; a rerun with the same
options reads the piece instead of running it again. The options include a digest of the source
of the modules that make the numbers (:func:`source_digest`), so a part made by other code is run
again rather than mixed with new results. A part file is an input like any other: a missing,
unreadable, malformed or mismatched file is ignored (the piece is run again), never an error.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
from pathlib import Path
from typing import Any


def parts_dir_for(summary: Path) -> Path:
    """Where the parts of the run that writes ``summary`` go: ``<summary>.parts/`` beside it."""
    return summary.with_name(summary.name + ".parts")


def source_digest(*modules: str) -> str:
    """SHA-256 (16 hex digits) of the source files of the named modules, in the given order.

    Raises:
        ImportError: for a module that cannot be imported; OSError if its source cannot be read.
    """
    h = hashlib.sha256()
    for name in modules:
        path = inspect.getsourcefile(importlib.import_module(name))
        if path is None:
            raise OSError(f"no source file for module {name}")
        h.update(name.encode() + b"\0" + Path(path).read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _plain(key: dict[str, Any]) -> Any:
    """``key`` as it reads back from JSON (tuples become lists), so that a comparison is exact."""
    return json.loads(json.dumps(key))


def load_part(path: Path, key: dict[str, Any], needed: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """The result stored at ``path`` if it was made with ``key`` and has the ``needed`` keys, else None."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("key") != _plain(key):
        return None
    result = data.get("result")
    if not isinstance(result, dict) or any(k not in result for k in needed):
        return None
    return result


def save_part(path: Path, key: dict[str, Any], result: dict[str, Any]) -> None:
    """Store ``result`` made with ``key`` at ``path`` (atomically: a reader never sees half).

    Raises:
        OSError: when the file cannot be written.
    """
    from hil.common.files import write_json_atomic

    write_json_atomic(path, {"key": key, "result": result})

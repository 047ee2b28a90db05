"""Files the project writes: crash-safe writes shared by the episode store, checkpoints and weights (a
file replaced whole, written beside its target, flushed and renamed over it, or not at all), and the
standard JSON of every ``.json`` file.

Standard JSON (RFC 8259) has no infinity and no NaN. Python's ``json`` writes them as ``Infinity``
and ``NaN``, which other readers (``jq``, JavaScript, pandas' strict mode) refuse, so
:func:`standard_json` writes such a float as ``null``: "no value" (``min_surface_distance_m`` of an
episode in which nobody came near is ``null``, not ``Infinity``). Files written by earlier versions
may hold ``Infinity`` or ``NaN``; the project's readers (Python's ``json``) read them as written.
"""

from __future__ import annotations

import json
import math
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any


def fsync_path(path: Path) -> None:
    """Flush a file, or a folder's entries (a rename in it), to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomically(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write`` on a temporary file beside ``path``, flush it to disk and rename it over
    ``path`` (``os.replace``, atomic on POSIX); on any failure the temporary file is removed and
    ``path`` is as it was."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:12]}")
    try:
        write(tmp)
        fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_path(path.parent)  # the rename itself survives a power cut
    return path


def finite_or_null(obj: Any) -> Any:
    """``obj`` (JSON-like: dicts, lists, tuples, scalars) with every infinite or NaN float as None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_null(v) for v in obj]
    return obj


def standard_json(obj: Any, **dumps: Any) -> str:
    """``json.dumps`` of ``obj`` as standard JSON: non-finite floats as ``null`` (see the module's
    docstring); ``dumps`` are ``json.dumps``'s options (indent, sort_keys...)."""
    return json.dumps(finite_or_null(obj), allow_nan=False, **dumps)

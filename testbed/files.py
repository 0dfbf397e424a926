"""Writing output files safely, and JSON that every reader accepts.

``write_atomic`` writes through a temporary file beside the target and renames it into place, so a killed
writer never leaves a half-written output; ``cleanup_temporaries`` removes what such a writer left.
``json_ready`` turns values into strict JSON (RFC 8259 has no NaN or infinity: they become null).
``digest`` is the SHA-256 that every stored result is keyed by: what made it, as JSON, and its arrays' samples;
``write_unless_current`` rewrites a derived output (a recording, a figure) only when that key changed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

TEMPORARY_PREFIX = ".tmp-"
"""Name prefix of the temporary files ``write_atomic`` creates."""


def write_atomic(path: Path, write: Callable[[str], Any]) -> None:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it onto ``path``.

    A killed writer leaves at most a ``.tmp-*`` file, never a half-written ``path``; ``cleanup_temporaries``
    removes those. The folder is created if needed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{TEMPORARY_PREFIX}{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    """``write_atomic`` of a text file (UTF-8)."""
    write_atomic(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def cleanup_temporaries(folder: Path) -> list[Path]:
    """Remove the ``.tmp-*`` files a killed writer left in ``folder``; returns what was removed."""
    removed = []
    if folder.is_dir():
        for tmp in folder.glob(f"{TEMPORARY_PREFIX}*"):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def json_ready(value: Any) -> Any:
    """``value`` as strict JSON data: tuples to lists, numpy scalars and arrays to Python, non-finite floats
    to None (JSON null), recursively; mapping keys become strings."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def digest(how: Any, *arrays: Any) -> str:
    """SHA-256 (hex) of ``how`` as JSON (keys sorted, anything else by ``str``), then of each array's samples as
    contiguous float64: the key a stored result is reused by while what made it is unchanged."""
    hashed = hashlib.sha256(json.dumps(how, sort_keys=True, default=str).encode())
    for array in arrays:
        hashed.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return hashed.hexdigest()


FINGERPRINTS = ".fingerprints.json"
"""Beside a folder's derived outputs (recordings, figures): each file's fingerprint (a ``digest`` of what it was made
of, the package version included) and size, so that a study run again rewrites only the outputs whose inputs
changed."""


def write_unless_current(path: Path, fingerprint: str, write: Callable[[], Any]) -> bool:
    """Call ``write()``, which writes ``path``, unless ``path`` exists with the size it had when it was written from
    inputs of this ``fingerprint`` (its folder's ``FINGERPRINTS``); returns whether it wrote. The fingerprint is
    recorded only once ``write`` returned: a writer that failed leaves none."""
    path = Path(path)
    entry = _stored(path.parent).get(path.name)
    if (
        isinstance(entry, dict)
        and entry.get("fingerprint") == fingerprint
        and path.is_file()
        and path.stat().st_size == entry.get("size")
    ):
        return False
    _remember(path, None)
    write()
    _remember(path, fingerprint)
    return True


def _stored(folder: Path) -> dict[str, Any]:
    try:
        stored = json.loads((folder / FINGERPRINTS).read_text())
    except (OSError, ValueError):
        return {}
    return stored if isinstance(stored, dict) else {}


_REMEMBERING = threading.Lock()


def _remember(path: Path, fingerprint: str | None) -> None:
    """Record ``path``'s fingerprint and size (None: forget it) in its folder's ``FINGERPRINTS`` (one thread at a
    time: the file is read, changed and written whole)."""
    with _REMEMBERING:
        stored = _stored(path.parent)
        if fingerprint is None:
            if stored.pop(path.name, None) is None:
                return
        else:
            stored[path.name] = {"fingerprint": fingerprint, "size": path.stat().st_size}
        write_text_atomic(path.parent / FINGERPRINTS, json.dumps(stored, indent=1, sort_keys=True) + "\n")

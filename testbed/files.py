"""Writing output files safely, and JSON that every reader accepts.

``write_atomic`` writes through a temporary file beside the target and renames it into place, so a killed
writer never leaves a half-written output; ``cleanup_temporaries`` removes what such a writer left.
``json_ready`` turns values into strict JSON (RFC 8259 has no NaN or infinity: they become null).
(Keys of stored results, and reuse: ``testbed.store``.)
"""

from __future__ import annotations

import math
import os
import tempfile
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

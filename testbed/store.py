"""The result store: every stored result (a tracking run, a fitted model, a replay, a campaign's runs, a figure or a
recording) is reused only while the key of what made it still matches.

A key is ``result_key(stage, how, *arrays)``: the SHA-256 of the package version, the stage's entry of
``NUMERICS_VERSION``, ``how`` (JSON) and the arrays' samples (``digest``). ``NUMERICS_VERSION`` is a number per
stage that is bumped by hand whenever that stage's numbers change for the same inputs (a new integrator, a solver
setting, a fix): a study re-run into an old folder then recomputes that stage's results and everything keyed on
them, and reuses the rest. (A hash of the source files was the alternative: it recomputes on every comment edit,
and misses a change in a dependency, so the version is declared where the numerics are decided.)

A result is a set of files with a JSON record beside them, written last (``put``): the record holds the key and
the result's metadata, so a record means a finished result. ``get`` returns the record if its key matches and the
files it names exist; ``Tally`` counts what was reused and recomputed, and why, for the progress line. Derived
outputs that have no record of their own (figures, recordings) are listed with their key and size in their
folder's ``FINGERPRINTS`` (``write_unless_current``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from testbed._version import __version__
from testbed.files import write_text_atomic

NUMERICS_VERSION: Mapping[str, int] = MappingProxyType(
    {"campaign": 1, "fit": 1, "tracking": 2, "replay": 1, "figure": 1}
)
"""Per stage, the version of the numerics its results come from: bump a stage's number when its results change
for the same inputs (module docstring)."""


def digest(how: Any, *arrays: Any) -> str:
    """SHA-256 (hex) of ``how`` as JSON (keys sorted, anything else by ``str``), then of each array's samples as
    contiguous float64."""
    hashed = hashlib.sha256(json.dumps(how, sort_keys=True, default=str).encode())
    for array in arrays:
        hashed.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return hashed.hexdigest()


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    with Path(path).open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def result_key(stage: str, how: Any, *arrays: Any) -> str:
    """The key of a ``stage`` result made from ``how`` and ``arrays``: ``digest`` of them with the package version
    and the stage's ``NUMERICS_VERSION``.

    Raises:
        KeyError: ``stage`` is not a stage of ``NUMERICS_VERSION``.
    """
    return digest([__version__, stage, NUMERICS_VERSION[stage], how], *arrays)


Needs = Iterable[Path] | Callable[[dict[str, Any]], Iterable[Path]]
"""The files a record's result needs: paths, or a function of the record giving them."""


def get(record: Path, key: str, files: Needs = ()) -> dict[str, Any] | None:
    """The stored record at ``record`` (a ``.json``) if it was written with ``key`` and every path of ``files``
    (or of ``files(record)``) exists; else None (missing, unreadable, stale or incomplete)."""
    return _lookup(Path(record), key, files)[0]


def put(record: Path, key: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """Write ``values`` with ``key`` as the record at ``record`` (atomically; after the files it describes) and
    return what was written."""
    stored = {**values, "key": key}
    write_text_atomic(Path(record), json.dumps(stored, indent=1))
    return stored


def _lookup(record: Path, key: str, files: Needs) -> tuple[dict[str, Any] | None, str]:
    """``(record, "reused")``, or ``(None, why)``: ``"new"`` (no record), ``"stale"`` (another key: what made it
    changed) or ``"incomplete"`` (unreadable, or a file it needs is missing)."""
    try:
        stored = json.loads(record.read_text())
    except FileNotFoundError:
        return None, "new"
    except (OSError, ValueError):
        return None, "incomplete"
    if not isinstance(stored, dict):
        return None, "incomplete"
    if stored.get("key") != key:
        return None, "stale"
    if not all(Path(f).exists() for f in (files(stored) if callable(files) else files)):
        return None, "incomplete"
    return stored, "reused"


@dataclasses.dataclass
class Tally:
    """How many results of a stage a run reused and recomputed, and why the recomputed were not reused."""

    reused: int = 0
    new: int = 0
    stale: int = 0
    incomplete: int = 0

    def lookup(self, record: Path, key: str, files: Needs = ()) -> dict[str, Any] | None:
        """``get``, counted."""
        stored, why = _lookup(Path(record), key, files)
        self.count(why)
        return stored

    def count(self, why: str) -> None:
        """Count one result: ``"reused"``, ``"new"``, ``"stale"`` or ``"incomplete"``."""
        setattr(self, why, getattr(self, why) + 1)

    def add(self, other: Tally) -> None:
        """Count ``other``'s results too (a tally kept where the work ran, in a worker)."""
        for field in dataclasses.fields(self):
            setattr(self, field.name, getattr(self, field.name) + getattr(other, field.name))

    @property
    def recomputed(self) -> int:
        """Results that were not reused."""
        return self.new + self.stale + self.incomplete

    def line(self) -> str:
        """``"N reused, M to compute"`` and, if any, why: ``"(K stale: made by other inputs or numerics, J
        incomplete)"``."""
        why = [f"{n} {label}" for n, label in ((self.stale, "stale"), (self.incomplete, "incomplete")) if n]
        return f"{self.reused} reused, {self.recomputed} to compute" + (f" ({', '.join(why)})" if why else "")


FINGERPRINTS = ".fingerprints.json"
"""Beside a folder's derived outputs (recordings, figures): each file's key and size, so that a study run again
rewrites only the outputs whose inputs changed."""


def write_unless_current(path: Path, key: str, write: Callable[[], Any]) -> bool:
    """Call ``write()``, which writes ``path``, unless ``path`` exists with the size it had when it was written from
    inputs of this ``key`` (its folder's ``FINGERPRINTS``); returns whether it wrote. The key is recorded only once
    ``write`` returned: a writer that failed leaves none."""
    path = Path(path)
    entry = _stored(path.parent).get(path.name)
    if (
        isinstance(entry, dict)
        and entry.get("fingerprint") == key
        and path.is_file()
        and path.stat().st_size == entry.get("size")
    ):
        return False
    _remember(path, None)
    write()
    _remember(path, key)
    return True


def _stored(folder: Path) -> dict[str, Any]:
    try:
        stored = json.loads((folder / FINGERPRINTS).read_text())
    except (OSError, ValueError):
        return {}
    return stored if isinstance(stored, dict) else {}


_REMEMBERING = threading.Lock()
"""One thread at a time reads, changes and writes a folder's ``FINGERPRINTS``."""


def _remember(path: Path, key: str | None) -> None:
    """Record ``path``'s key and size (None: forget it) in its folder's ``FINGERPRINTS``."""
    with _REMEMBERING:
        stored = _stored(path.parent)
        if key is None:
            if stored.pop(path.name, None) is None:
                return
        else:
            stored[path.name] = {"fingerprint": key, "size": path.stat().st_size}
        write_text_atomic(path.parent / FINGERPRINTS, json.dumps(stored, indent=1, sort_keys=True) + "\n")

"""The campaign manifest (docs/design.md §5): its format, the checked reading of its runs, its atomic writing.

``manifest.json`` in a campaign directory holds the format tag ``MANIFEST_FORMAT``, the campaign's name,
the package version, its spec, and one entry per run (``run_id``, ``status``, ``file``, ``sha256``,
``rows``, ...). ``read_manifest_runs`` reads the entries a dataset loader needs, checked field by field;
``read_manifest`` reads the document for a campaign resuming, its shape checked (``RECOVER`` says what to do with
one that is not a manifest); ``write_manifest`` writes it.

A campaign still being written (its folder's lock, ``testbed.locks``, held by another live process) is refused by
``read_manifest_runs``: its runs change while they are read, so what is fitted on them could not be told from the
folder afterwards. An interrupted campaign (pending runs, no writer) reads as the runs it finished.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import Any

from testbed.errors import DataError
from testbed.files import write_text_atomic
from testbed.locks import LOCK_NAME

MANIFEST_NAME = "manifest.json"
"""File name of a campaign's manifest."""
MANIFEST_FORMAT = "testbed-campaign/1"
"""The manifest's format tag (its ``format`` field)."""
RUN_STATUSES = ("done", "failed", "pending")
"""A run entry's possible ``status``."""
RECOVER = "move the whole folder away, or pass another --out"
"""What to do with a campaign folder whose manifest cannot be read: without it the run files there cannot be told
from another campaign's, so they are not adopted (moving only the manifest away would adopt them unchecked)."""


def read_manifest(path: Path) -> dict[str, Any]:
    """The manifest at ``path`` as written, its shape checked: a JSON object whose ``spec`` is an object, whose
    ``runs`` is a list of objects with a string ``run_id``, and whose ``format`` (where present) is
    ``MANIFEST_FORMAT``. The entries' other fields are the resuming campaign's to check against its files.

    Raises:
        DataError: ``"<path>: not a campaign manifest (<what is wrong>); <RECOVER>"``: unreadable, not JSON, or
            of another shape.
    """

    def refuse(problem: str) -> DataError:
        return DataError(f"{path}: not a campaign manifest ({problem}); {RECOVER}")

    document = _read_object(Path(path), refuse)
    if "format" in document and document["format"] != MANIFEST_FORMAT:
        raise refuse(f"field 'format' is {document['format']!r}, expected {MANIFEST_FORMAT!r}")
    for field, kind in (("spec", dict), ("runs", list)):
        if not isinstance(document.get(field), kind):
            got = _json_type(document[field]) if field in document else "missing"
            raise refuse(
                f"field {field!r} must be {'an object' if kind is dict else 'a list of run entries'}, got {got}"
            )
    for k, entry in enumerate(document["runs"]):
        if not isinstance(entry, dict):
            raise refuse(f"field 'runs[{k}]' must be an object, got {_json_type(entry)}")
        if not isinstance(entry.get("run_id"), str) or not entry["run_id"]:
            got = repr(entry["run_id"]) if "run_id" in entry else "missing"
            raise refuse(f"field 'runs[{k}].run_id' must be a non-empty string, got {got}")
    return document


def _read_object(path: Path, refuse: Callable[[str], DataError]) -> dict[str, Any]:
    """The JSON object in ``path``; ``refuse(problem)`` is raised if it cannot be read, is not JSON or not an
    object."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise refuse(f"cannot read it: {error.strerror or error}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise refuse(f"not valid JSON: {error}") from None
    if not isinstance(document, dict):
        raise refuse(f"expected a JSON object, got {_json_type(document)}")
    return document


def _json_type(value: Any) -> str:
    """The JSON name of a parsed value's type (``array``, ``number``, ...)."""
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
    return names.get(type(value), "a number" if isinstance(value, int | float) else type(value).__name__)


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Write ``manifest`` (its ``runs`` a mapping run id -> entry, listed in order) atomically to ``path``."""
    listed = {**manifest, "runs": list(manifest["runs"].values())}
    write_text_atomic(Path(path), json.dumps(listed, indent=1, sort_keys=False))


def read_manifest_runs(manifest: Path) -> list[dict[str, Any]]:
    """The manifest's run entries, with the fields a dataset loader uses checked.

    Raises:
        DataError: unreadable or not JSON, wrong ``format``, ``runs`` not a list, or an entry's field of the
            wrong type (``"<manifest>: field 'runs[k].<name>': expected ..., got ..."``), duplicate run ids; the
            campaign is still being written (module docstring), naming its writer and how many runs are done.
    """
    document = _read_object(Path(manifest), lambda problem: DataError(f"{manifest}: {problem}"))
    if document.get("format") != MANIFEST_FORMAT:
        got = repr(document["format"]) if "format" in document else "missing"
        raise DataError(f"{manifest}: field 'format' is {got}, expected {MANIFEST_FORMAT!r}")
    entries = document.get("runs")
    if not isinstance(entries, list):
        got = type(entries).__name__ if "runs" in document else "missing"
        raise DataError(f"{manifest}: field 'runs' must be a list of run entries, got {got}")
    seen: dict[str, int] = {}
    for k, entry in enumerate(entries):
        _check_entry(manifest, k, entry)
        if entry["run_id"] in seen:
            raise DataError(
                f"{manifest}: field 'runs[{k}].run_id': {entry['run_id']!r} is also runs[{seen[entry['run_id']]}]"
            )
        seen[entry["run_id"]] = k
    writer = _writer(Path(manifest).parent)
    if writer is not None:
        done = sum(entry["status"] == "done" for entry in entries)
        raise DataError(
            f"{manifest}: the campaign is still being written ({done} of {len(entries)} runs done) by {writer}; "
            "wait for it to finish, or pass its finished data/*.parquet files"
        )
    return entries


def _writer(folder: Path) -> str | None:
    """Who holds ``folder``'s lock, if another live process does (None where none does, or this process)."""
    try:
        fd = os.open(folder / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:  # a shared lock is refused while a writer holds its exclusive one, and taken (then let go) otherwise
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            if holder.get("pid") == os.getpid():
                return None
            return f"PID {holder.get('pid', '?')} ({holder.get('command', 'another process')})"
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _read_holder(fd: int) -> dict[str, Any]:
    with contextlib.suppress(OSError, UnicodeDecodeError, json.JSONDecodeError):
        holder = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        if isinstance(holder, dict):
            return holder
    return {}


def _check_entry(manifest: Path, k: int, entry: Any) -> None:
    field = f"runs[{k}]"

    def bad(name: str, expected: str) -> DataError:
        got = entry.get(name, "<missing>") if isinstance(entry, dict) else entry
        return DataError(f"{manifest}: field '{field}.{name}': expected {expected}, got {got!r}")

    if not isinstance(entry, dict):
        raise DataError(f"{manifest}: field '{field}': expected a JSON object, got {type(entry).__name__}")
    if not isinstance(entry.get("run_id"), str) or not entry["run_id"]:
        raise bad("run_id", "a non-empty string")
    if entry.get("status") not in RUN_STATUSES:
        raise bad("status", "one of " + ", ".join(map(repr, RUN_STATUSES)))
    if entry["status"] != "done":
        return
    file = entry.get("file")
    if not isinstance(file, str) or not file or PurePosixPath(file).is_absolute() or ".." in PurePosixPath(file).parts:
        raise bad("file", "a relative path inside the campaign directory")
    if not (entry.get("sha256") is None or isinstance(entry["sha256"], str)):
        raise bad("sha256", "a hex string or null")
    rows = entry.get("rows")
    if not (rows is None or (isinstance(rows, int) and not isinstance(rows, bool))):
        raise bad("rows", "an integer or null")
    if not (entry.get("maneuver") is None or isinstance(entry["maneuver"], str)):
        raise bad("maneuver", "a string")

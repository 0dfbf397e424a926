"""Reading Rerun recordings back, and verifying them (for tests, checks and ``testbed`` commands).

``read_chunks`` returns a file's chunks (salvaging the part of a killed run's file that was written),
``read_recording`` counts the rows logged per entity, ``read_written`` reads a just-written file back strictly,
``verify_rrd`` runs ``rerun rrd verify``. The
entity paths are those of ``testbed.outputs.rerun.layout``; ``TIMELINE`` is every recording's timeline.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

from rerun.chunk import Chunk, RrdReader
from rerun.error_utils import RerunWarning

from testbed.errors import ConfigError, DataError

TIMELINE = "sim_time"
"""The timeline of every recording: simulated time since reset, a duration in seconds."""


def read_chunks(path: str | Path) -> list[Chunk]:
    """The chunks of a recording's data store, read back from a complete or a partial file.

    A partial file (a run killed before ``close``) has no footer, and its last message may be cut
    short; such a file is read through ``rerun rrd merge``, which drops the cut message.

    Raises:
        DataError: if the file is missing or is not a readable recording.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        return _read_chunks(path)
    except (RuntimeError, ValueError) as error:
        failure = _tool_message(str(error))  # e.g. a cut-short last message: salvage what precedes it
    with tempfile.TemporaryDirectory(prefix="testbed-rrd-") as folder:
        salvaged = Path(folder) / path.name
        command = [_rerun_executable(), "rrd", "merge", str(path), "-o", str(salvaged)]
        result = subprocess.run(command, capture_output=True, text=True, check=False)
        if result.returncode == 0 and salvaged.is_file():
            try:
                return _read_chunks(salvaged)
            except (RuntimeError, ValueError):
                pass
    raise DataError(f"{path}: not a readable Rerun recording ({failure})")


def read_recording(path: str | Path) -> dict[str, int]:
    """Rows logged per entity, read back from a complete or a partial recording (for tests and checks).

    Args:
        path: an ``.rrd`` file.

    Returns:
        Entity path (as in ``Paths``, no leading ``/``) -> number of rows on the ``sim_time``
        timeline; an entity with only static data maps to 0. Rerun's ``__properties`` are left out.

    Raises:
        DataError: if the file is missing or is not a readable recording.
    """
    rows: dict[str, int] = {}
    for chunk in read_chunks(path):
        entity = chunk.entity_path.removeprefix("/")
        if entity.startswith("__"):
            continue
        temporal = not chunk.is_static and TIMELINE in chunk.timeline_names
        rows[entity] = rows.get(entity, 0) + (chunk.num_rows if temporal else 0)
    return dict(sorted(rows.items()))


def verify_rrd(path: str | Path, *, require_footer: bool = True) -> None:
    """Check that Rerun can load an ``.rrd`` file, with ``rerun rrd verify``.

    Args:
        path: the file.
        require_footer: also require the footer that ``close`` writes; pass False for the partial
            file of a killed run.

    Raises:
        DataError: with the first line of the verifier's output, if the file fails: a non-zero exit, an ERROR
            line in its output whatever its exit status, or a file that is not an RRD stream at all (which the
            verifier itself passes as "0 files verified").
        ConfigError: if the ``rerun`` executable is found neither beside ``sys.executable`` nor on PATH.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    command = [_rerun_executable(), "rrd", "verify", f"--check-footers={str(require_footer).lower()}", str(path)]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    output = _strip_ansi(result.stderr + result.stdout)
    errors = [line for line in output.splitlines() if re.match(r"^\S*\s*ERROR\b|^\d{4}-\S+\s+ERROR\s", line)]
    if result.returncode != 0 or errors:  # the verifier may print an ERROR and still exit 0: a failure either way
        raise DataError(f"{path}: rerun rrd verify failed: {_tool_message(output)}")
    if not re.search(r"^1 files? verified without error", output, flags=re.MULTILINE):
        raise DataError(f"{path}: not an RRD file (rerun rrd verify: {_tool_message(output)})")


def read_written(path: str | Path) -> list[Chunk]:
    """The chunks of a recording its writer has just closed, read back strictly: unlike ``read_chunks``, a file
    without the footer ``close`` writes, or one Rerun's loader cannot read whole, is a ``DataError`` (nothing is
    salvaged). What a writer checks of its own file: ``verify_rrd`` (``rerun rrd verify``, which also checks every
    component against its schema) costs about 15x as much, and the tests run it on every writer's output.

    Raises:
        DataError: the file is missing, has no footer, or cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RerunWarning)
        try:
            chunks = RrdReader(path).stream().to_chunks()
        except (RuntimeError, ValueError) as error:
            raise DataError(f"{path}: not a readable Rerun recording ({_tool_message(str(error))})") from None
    for warning in caught:
        if issubclass(warning.category, RerunWarning):
            raise DataError(f"{path}: not a complete Rerun recording ({_tool_message(str(warning.message))})")
    return chunks


def _read_chunks(path: Path) -> list[Chunk]:
    """Chunks of the first recording in ``path``; RuntimeError or ValueError if it cannot be read."""
    with warnings.catch_warnings():
        # A file without footer is what a killed run leaves; reading it whole is the intent here.
        warnings.filterwarnings("ignore", message="RRD file has no footer", category=RerunWarning)
        return RrdReader(path).stream().to_chunks()


def _rerun_executable() -> str:
    beside = Path(sys.executable).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    if beside.is_file():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise ConfigError(f"the rerun executable is neither in {beside.parent} nor on PATH; install rerun-sdk")
    return found


def _strip_ansi(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def _tool_message(text: str) -> str:
    """The first line of a tool's output that is not an informational log line, without its timestamp."""
    log = re.compile(r"^\d{4}-\d\d-\d\dT\S+\s+([A-Z]+)\s+")
    lines = [line.strip() for line in _strip_ansi(text).splitlines() if line.strip()]
    useful = [line for line in lines if (match := log.match(line)) is None or match.group(1) in ("WARN", "ERROR")]
    return log.sub("", (useful or lines or ["no output"])[0])

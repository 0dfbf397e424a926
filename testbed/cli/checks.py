"""What every command's arguments are checked for before it starts, and the line a file-system fault becomes.

``check_arguments`` runs before any command does its work (``testbed.cli.main``): the files and folders the
command will write (``outputs``) must be writable, that is, exist as the right kind (a file where a file goes, a
folder where a folder goes) or be creatable in a writable folder, and its ``--seed`` must be >= 0 (numpy's
``SeedSequence`` refuses negative seeds). A fault that gets past these (a disk that fills up, a folder removed
while the command runs) is an ``OSError``; ``describe_os_error`` turns it into the one line the command exits 2
with: ``<path>: <reason>``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from testbed.errors import ConfigError, first_line
from testbed.files import TEMPORARY_PREFIX

FILE_OUTPUTS = {"simulate": ("out", "rrd"), "fit": ("out",), "calibrate": ("out",), "split": ("out",), "tune": ("out",)}
"""The options that name a file a command writes (the rest of ``outputs`` are folders)."""
FOLDER_COMMANDS = ("import", "evaluate", "predict", "track", "reproduce", "regime", "fidelity", "campaign")
"""The commands whose ``--out`` is a folder."""


def outputs(args: argparse.Namespace) -> list[tuple[str, Path, str]]:
    """``(option, path, kind)`` of every file (kind ``"file"``) or folder (``"folder"``) command ``args.command``
    writes, defaults included: ``evaluate`` writes beside its first model, ``campaign`` in ``runs/<name>``.

    Raises:
        ConfigError: ``campaign`` without ``--out`` whose campaign does not load.
    """
    command = args.command
    if command in FILE_OUTPUTS:
        options = FILE_OUTPUTS[command]
        return [(f"--{o}", Path(getattr(args, o)), "file") for o in options if getattr(args, o, None) is not None]
    if command not in FOLDER_COMMANDS:
        return []
    if args.out is not None:
        return [("--out", Path(args.out), "folder")]
    if command == "evaluate" and len(args.paths) > 1:
        return [("--out (default: the first model's folder)", Path(args.paths[0]).parent, "folder")]
    if command == "campaign":
        from testbed.driving.spec import load_spec  # the stages load only when a command runs

        return [("--out (default: runs/<name>)", Path("runs") / load_spec(args.config).name, "folder")]
    return []


def check_arguments(args: argparse.Namespace) -> None:
    """Check what command ``args.command`` will write (``check_out_file``, ``check_out_folder``) and its ``--seed``,
    before it does anything.

    Raises:
        ConfigError: one line naming the option and the path, or the seed.
    """
    seed = getattr(args, "seed", None)
    if seed is not None and seed < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {seed}")
    for option, path, kind in outputs(args):
        (check_out_file if kind == "file" else check_out_folder)(path, option=option)


def check_out_file(path: str | Path, *, option: str = "--out") -> Path:
    """``path`` if a file can be written there (atomically, by rename): it is a regular file or does not exist,
    and its folder exists as a writable folder or can be created in one.

    Raises:
        ConfigError: ``"<option> <path>: is a directory; ..."``, ``"...: <folder> is not a directory"``,
            ``"...: cannot write in <folder> (permission denied)"`` or ``"... (read-only file system)"``.
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory; name the file to write")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{option} {path}: exists and is not a regular file")
    _check_creatable(path.parent, option, path)
    return path


def check_out_folder(path: str | Path, *, option: str = "--out") -> Path:
    """``path`` if files can be written in it: it is a writable folder, or it can be created in one.

    Raises:
        ConfigError: ``"<option> <path>: exists and is not a directory"``, or as ``check_out_file``.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option} {path}: exists and is not a directory")
    _check_creatable(path, option, path)
    return path


def _check_creatable(folder: Path, option: str, path: Path) -> None:
    """``folder`` is a writable folder, or its nearest existing ancestor is one (``folder`` can be made)."""
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{option} {path}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        read_only = bool(os.statvfs(existing).f_flag & os.ST_RDONLY)
        why = "read-only file system" if read_only else "permission denied"
        raise ConfigError(f"{option} {path}: cannot write in {existing} ({why})")


def describe_os_error(error: OSError, args: argparse.Namespace | None = None) -> str:
    """``"<path>: <reason>"`` for a file-system fault, the path the user named: the target of a rename, a temporary
    file's target (``testbed.files.write_atomic``) and, where the error names no file (a full disk on a write), the
    command's first output (``outputs(args)``)."""
    reason = error.strerror or first_line(error)
    name = error.filename2 if error.filename2 is not None else error.filename
    if not isinstance(name, str | bytes | os.PathLike):  # none, or a file descriptor
        try:
            written = outputs(args) if args is not None else []
        except ConfigError:
            written = []
        return f"{written[0][1]}: {reason}" if written else reason
    path = Path(os.fsdecode(name))
    if path.name.startswith(TEMPORARY_PREFIX):  # write_atomic's ".tmp-<name>.<random>"
        path = path.with_name(path.name.removeprefix(TEMPORARY_PREFIX).rpartition(".")[0] or path.name)
    return f"{path}: {reason}"

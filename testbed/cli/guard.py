"""What every ``testbed`` command runs inside: the output folder's lock and the stop on SIGINT/SIGTERM.

The commands that write an output folder (``LOCKED``) hold it exclusively while they run
(``testbed.locks.FolderLock``): a second writer exits 2 at once naming the holder, or, with ``--wait``, waits.
SIGINT and SIGTERM stop the workers and end the command with one line saying what was finished and how to resume,
exit 130 or 143 (``testbed.signals``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from testbed.errors import Interrupted
from testbed.locks import FolderLock
from testbed.signals import stop_on_signals

LOCKED = ("campaign", "reproduce", "fidelity", "track", "regime", "import", "predict")
"""The commands that write an output folder, and lock it."""
RESUMABLE = ("campaign", "reproduce", "fidelity", "regime")
"""The commands that reuse what an interrupted run of them finished."""


def add_wait_options(subparsers: dict[str, argparse.ArgumentParser]) -> None:
    """``--wait`` on every command of ``LOCKED``."""
    for name in LOCKED:
        subparsers[name].add_argument(
            "--wait", action="store_true", help="if another process holds --out, wait for it instead of exiting 2"
        )


def output_folder(args: argparse.Namespace) -> Path | None:
    """The folder command ``args.command`` writes (None for the commands that lock none)."""
    if args.command not in LOCKED:
        return None
    if args.command == "campaign" and not args.out:
        from testbed.driving.spec import load_spec  # the stages load only when a command runs

        return Path("runs") / load_spec(args.config).name
    return Path(args.out) if args.out else None


def run_guarded(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    """Run ``testbed.cli.commands.<args.handler>.run(args)`` holding its output folder, stopping cleanly on
    SIGINT/SIGTERM (module docstring); returns the exit status."""
    handler: Any = importlib.import_module(f"testbed.cli.commands.{args.handler}").run
    folder = output_folder(args)
    words = " ".join(sys.argv[1:] if argv is None else argv)
    lock = FolderLock(folder, f"testbed {words}", wait=args.wait) if folder else contextlib.nullcontext()
    try:
        with stop_on_signals(), lock:
            return handler(args)
    except Interrupted as stop:
        kept = stop.progress or (f"what was finished is kept in {folder}" if folder else "")
        again = "run the same command again to resume" if args.command in RESUMABLE else "run it again"
        print(f"testbed {args.command}: interrupted by {stop.signal_name}: {kept}; {again}", file=sys.stderr)
        return stop.status

"""Stopping cleanly on SIGINT (Ctrl-C) and SIGTERM.

``stop_on_signals`` (the ``testbed`` command installs it) turns either signal into ``Interrupted`` in the main
process, after it has stopped the worker processes itself (a process pool's or a local Dask cluster's: every
``multiprocessing`` child), so that nothing runs on after the command has gone and no worker prints a traceback.
Workers ignore SIGINT (started under ``spawning``, and ``ignore_interrupts`` as a pool's initializer): a
terminal's Ctrl-C reaches the whole process group, and it is the main process that decides what stops. The
command catches ``Interrupted``, says in one line what was finished and how to resume, and exits 130 (SIGINT) or
143 (SIGTERM).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import signal
import threading
from collections.abc import Iterator
from types import FrameType

from testbed.errors import Interrupted

_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}


def stop_workers() -> None:
    """Terminate every ``multiprocessing`` child of this process (pool workers, a local Dask cluster's), and quiet
    the loggers of the libraries that would report their loss."""
    for name in ("distributed", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    children = multiprocessing.active_children()
    for child in children:
        child.terminate()
    for child in children:
        child.join(timeout=5)
        if child.is_alive():
            child.kill()


class _Handler:
    """The handler one ``stop_on_signals`` block installs: it stops the workers and raises ``Interrupted`` once; a
    second signal while stopping lets the first one's cleanup go on."""

    def __init__(self) -> None:
        self.stopping = False

    def __call__(self, number: int, frame: FrameType | None) -> None:
        if self.stopping:
            return
        self.stopping = True
        stop_workers()
        raise Interrupted(signal.Signals(number).name, _STATUS[signal.Signals(number)])


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within the block, the SIGINT and SIGTERM handlers (module docstring) in the main process; a signal the
    process was started ignoring (SIGINT in a shell's background job) stays ignored. The handlers that were there
    before are back on exit, so that a command run in-process (a test, a notebook) leaves its host's as they
    were. Elsewhere than the main thread (which alone handles signals) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handle = _Handler()
    previous = {number: signal.getsignal(number) for number in _STATUS}
    for number, handler in previous.items():
        if handler is not signal.SIG_IGN:
            signal.signal(number, handle)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


@contextlib.contextmanager
def spawning() -> Iterator[None]:
    """Ignore SIGINT while worker processes are started: a process started with SIGINT ignored keeps ignoring
    it (Python installs its own handler only over the default), so a Ctrl-C that reaches a worker while it is
    still starting up cannot end it with a traceback. The main process's handler is back on exit."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread handles signals
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def ignore_interrupts() -> None:
    """A worker's initializer: ignore SIGINT (the main process stops the workers)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

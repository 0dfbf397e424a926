"""An exclusive lock on an output folder, so that two writers never share one (``FolderLock``).

The lock is ``<folder>/.testbed.lock``, held with ``flock`` for as long as the command runs: the kernel releases
it when the process ends, however it ends. The file names its holder (PID, host, start time, command) as JSON, so a
second writer can say who has the folder; a holder that was killed leaves the file behind without the ``flock``,
and the next writer takes it over and says so. On release the file is removed, and so is the folder if the lock
created it and nothing else was written there (a command that failed on bad input leaves nothing behind).
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from testbed.errors import ConfigError, FolderLockedError

LOCK_NAME = ".testbed.lock"
"""The lock file's name inside the locked folder."""
_HELD: dict[Path, int] = {}
"""The folders this process holds, and how many times (a holder may take its own lock again: the command's
lock, then the campaign runner's on the same folder)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _describe(holder: dict[str, Any]) -> str:
    return (
        f"PID {holder.get('pid', '?')} on {holder.get('host', '?')} since {holder.get('started', '?')} "
        f"({holder.get('command', '?')})"
    )


class FolderLock:
    """Hold ``folder`` exclusively (module docstring).

    Args:
        folder: the output folder (created if missing).
        command: what holds it, for the message a second writer gets (e.g. ``"testbed campaign quick"``).
        wait: wait for the holder to finish instead of failing at once.
        say: where the lock reports a stale lock taken over or a wait begun (stderr by default).
        poll_s: how often a waiting writer tries again, s.

    Raises (on entry):
        FolderLockedError: another live process holds the folder (and ``wait`` is False); the message names it.
    """

    def __init__(
        self,
        folder: str | Path,
        command: str,
        *,
        wait: bool = False,
        say: Callable[[str], None] | None = None,
        poll_s: float = 0.2,
    ) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.command = command
        self.wait = wait
        self.say = say or (lambda line: print(line, file=sys.stderr))
        self.poll_s = poll_s
        self._fd: int | None = None
        self._created = False
        self._nested: Path | None = None

    def __enter__(self) -> FolderLock:
        if self.folder.exists() and not self.folder.is_dir():
            raise ConfigError(f"--out {self.folder}: exists and is not a directory")
        key = self.folder.resolve()
        if key in _HELD:
            _HELD[key] += 1
            self._nested = key
            return self
        self._created = False
        waited = False
        while True:
            if not self.folder.is_dir():  # (again, if the holder we waited for removed the folder it had made)
                self.folder.mkdir(parents=True, exist_ok=True)
                self._created = True
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._read(fd)
                for _ in range(100):  # the holder writes its name just after it takes the lock
                    if "pid" in holder:
                        break
                    time.sleep(0.01)
                    holder = self._read(fd)
                os.close(fd)
                if not self.wait:
                    self._forget_folder()
                    raise FolderLockedError(
                        f"{self.folder} is in use by {_describe(holder)}; wait for it to finish, pass --wait, "
                        "or use another --out"
                    ) from None
                if not waited:
                    self.say(f"{self.folder} is in use by {_describe(holder)}; waiting for it")
                    waited = True
                time.sleep(self.poll_s)
                continue
            # the file may have been removed (and a new one made) by the holder we waited for: lock the live one
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = self._read(fd)
        if previous.get("pid") not in (None, os.getpid()):
            here = previous.get("host") == socket.gethostname()
            state = "no longer running" if here and not _alive(int(previous["pid"])) else "no longer holding it"
            self.say(f"{self.folder}: took over the stale lock of {_describe(previous)}, {state}")
        started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": started, "command": self.command}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        _HELD[self.folder.resolve()] = 1
        return self

    def __exit__(self, *exc: object) -> None:
        if self._nested is not None:
            _HELD[self._nested] -= 1
            self._nested = None
            return
        if self._fd is None:
            return
        _HELD.pop(self.folder.resolve(), None)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self._fd)
        self._fd = None
        self._forget_folder()

    def _forget_folder(self) -> None:
        """Remove the folder if this lock created it and nothing else is in it."""
        if self._created:
            with contextlib.suppress(OSError):
                self.folder.rmdir()

    @staticmethod
    def _read(fd: int) -> dict[str, Any]:
        try:
            text = os.pread(fd, 4096, 0).decode()
            holder = json.loads(text) if text.strip() else {}
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return {}
        return holder if isinstance(holder, dict) else {}

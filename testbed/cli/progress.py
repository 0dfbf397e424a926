"""Progress on the terminal: the campaign's progress line, and the studies' progress lines."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any


class ProgressBar:
    """Runs done, failures and ETA on one line (redrawn on a terminal, a line per 10 % otherwise)."""

    def __init__(self, stream: Any):
        self._stream = stream
        self._tty = stream.isatty()
        self._last_decile = -1
        self._start_done: int | None = None

    def __call__(self, done: int, total: int, failed: int, elapsed: float) -> None:
        fraction = done / total if total else 1.0
        if self._start_done is None:
            self._start_done = done
        rate = (done - self._start_done) / elapsed if elapsed > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("nan")
        bar = "#" * int(30 * fraction) + "." * (30 - int(30 * fraction))
        eta_text = "--:--" if eta != eta else f"{int(eta) // 60}:{int(eta) % 60:02d}"
        line = f"[{bar}] {done}/{total} runs, {failed} failed, ETA {eta_text}"
        if self._tty:
            self._stream.write("\r" + line)
            self._stream.flush()
        elif int(10 * fraction) > self._last_decile:
            self._last_decile = int(10 * fraction)
            self._stream.write(line + "\n")

    def finish(self) -> None:
        """End the bar's line on a terminal."""
        if self._tty:
            self._stream.write("\n")


def say_unless_json(args: Any) -> Callable[[str], None] | None:
    """Progress lines on stderr, or None under ``--json`` (whose stdout is one JSON object)."""
    return None if args.json else (lambda message: print(message, file=sys.stderr, flush=True))

"""Screenshot a Rerun recording as a viewer shows it: Rerun's web viewer, rendered by headless Chromium, to a PNG.

    python scripts/rrd_screenshot.py RECORDING.rrd OUT.png [--timeout 300] [--size 1600x1000]

Opens RECORDING.rrd in Rerun's web viewer (``rerun --web-viewer``, the viewer the project's venv installs),
points a headless Chromium at it, waits until the viewer shows the recording laid out, and saves what the browser
shows. The viewer applies the recording's own blueprint, so the picture is what ``rerun RECORDING.rrd`` opens with.

The viewer draws into one canvas (there is no page text to read), so the script watches the pixels: every
``POLL_S`` seconds it takes a half-size shot, and the recording counts as shown when ``STEADY`` shots in a row
have drawn content (at least ``MIN_CONTENT`` of the pixels below the top bar in colour: the plots' lines, the
paths; an empty viewer, "No data available" or a loading page is grey) and are the same (at most ``MAX_CHANGE``
of the pixels changed: the data has stopped arriving). Then it saves a full-size shot. If that has not happened
within ``--timeout`` seconds it exits 1, saving nothing. Chromium renders WebGL in software (SwiftShader), which
is slow: a recording takes 30 s to 2 min to show on a loaded machine.

Needs Chromium, which is not part of the set-up: ``apt-get update && apt-get install -y chromium`` (Debian,
Ubuntu: ``chromium-browser``), or pass ``--chromium PATH``. The viewer and the browser listen on loopback only (the
browser is driven over a pipe, not a port) and are stopped on every exit, Ctrl-C and SIGTERM included.

Exit status: 0 the PNG is written; 1 the viewer or the browser failed, or the recording did not show within
``--timeout``; 2 a missing file, program or bad option (one line on stderr); 130/143 stopped by SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import dataclasses
import fcntl
import io
import itertools
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

NAME = "rrd_screenshot"
INSTALL = "apt-get update && apt-get install -y chromium"
_VIEWER_URL = re.compile(r"connect at (http://127\.0\.0\.1:\d+\S*)")
POLL_S = 2.0
"""Seconds between two looks at the page."""
STEADY = 3
"""Shots in a row that must have content and agree before the recording counts as shown."""
MIN_CONTENT = 0.002
"""The least share of pixels (below the top bar) in colour for a shot to have content: a loaded recording's plot
lines and paths are 0.4 % to 3 % of a 1600x1000 window, an empty viewer's grey text and frames none."""
MAX_CHANGE = 0.001
"""The most share of pixels that may change between two shots of a recording that has finished loading."""
_TOP_BAR = 0.05
"""The share of the window's height, from the top, left out of the content (the viewer's menu bar has coloured
badges whatever it shows)."""


@dataclasses.dataclass(frozen=True)
class Shot:
    """One look at the page: its pixels below the top bar, RGB, shape ``(h, w, 3)``, uint8, and how much of it is
    in colour (a share of the pixels)."""

    pixels: np.ndarray
    content: float

    @classmethod
    def from_png(cls, png: bytes) -> Shot:
        rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
        below = rgb[round(_TOP_BAR * rgb.shape[0]) :]
        spread = below.max(axis=2).astype(int) - below.min(axis=2)
        return cls(pixels=below, content=float(np.mean(spread > 60)) if spread.size else 0.0)


def verdict(shots: list[Shot], elapsed_s: float, timeout_s: float) -> str:
    """What to do after the latest of ``shots`` (oldest first), taken ``elapsed_s`` after the page was opened:
    ``"ready"`` when the last ``STEADY`` shots all have content and each differs from the one before in at most
    ``MAX_CHANGE`` of its pixels; else ``"timeout"`` once ``elapsed_s`` >= ``timeout_s``; else ``"wait"``."""
    last = shots[-STEADY:]
    if len(last) == STEADY and all(shot.content >= MIN_CONTENT for shot in last):
        if all(_changed(a, b) <= MAX_CHANGE for a, b in itertools.pairwise(last)):
            return "ready"
    return "timeout" if elapsed_s >= timeout_s else "wait"


def _changed(a: Shot, b: Shot) -> float:
    """The share of pixels that differ (by more than a little, in any channel) between two shots; 1 if their sizes
    differ."""
    if a.pixels.shape != b.pixels.shape:
        return 1.0
    return float(np.mean(np.abs(a.pixels.astype(int) - b.pixels).max(axis=2) > 24))


class Failure(Exception):
    """A failure to report in one line, with its exit status."""

    def __init__(self, message: str, status: int = 1):
        super().__init__(message)
        self.status = status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="rrd_screenshot.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("recording", type=Path, help="the .rrd file to show")
    parser.add_argument("out", type=Path, help="the PNG to write (its folder is created)")
    parser.add_argument(
        "--timeout",
        type=float,
        default=300.0,
        metavar="S",
        help="the most seconds the viewer gets to show the recording; exit 1 after it (300)",
    )
    parser.add_argument("--size", default="1600x1000", metavar="WxH", help="the browser window in pixels (1600x1000)")
    parser.add_argument("--chromium", metavar="PATH", help="the browser (default: chromium, chromium-browser)")
    parser.add_argument("--rerun", metavar="PATH", help="the rerun executable (default: beside python, then on PATH)")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _stop)
    try:
        width, height = _size(args.size)
        if not args.timeout > 0.0:
            raise Failure(f"--timeout must be > 0 seconds, got {args.timeout}", 2)
        if not args.recording.is_file():
            raise Failure(f"{args.recording}: no such file", 2)
        rerun, chromium = _rerun(args.rerun), _chromium(args.chromium)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        png = screenshot(args.recording, rerun, chromium, width=width, height=height, timeout_s=args.timeout)
        args.out.write_bytes(png)
    except Failure as failure:
        print(f"{NAME}: {failure}", file=sys.stderr)
        return failure.status
    except OSError as error:
        print(f"{NAME}: {error.filename or ''}: {error.strerror or error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{NAME}: stopped; the viewer and the browser are closed", file=sys.stderr)
        return 130
    except SystemExit as stop:
        if stop.code == 143:
            print(f"{NAME}: terminated; the viewer and the browser are closed", file=sys.stderr)
        raise
    print(args.out)
    return 0


def screenshot(recording: Path, rerun: str, chromium: str, *, width: int, height: int, timeout_s: float) -> bytes:
    """The PNG of ``recording`` in Rerun's web viewer once it shows it (``verdict``), in a ``width`` x ``height``
    window.

    Raises:
        Failure: the viewer did not come up, the browser failed or exited, or the recording did not show within
            ``timeout_s`` seconds.
    """
    with tempfile.TemporaryDirectory(prefix="rrd-screenshot-") as folder:
        log = Path(folder) / "viewer.log"
        viewer = [rerun, str(recording), "--web-viewer", "--renderer", "webgl", "--bind", "127.0.0.1"]
        viewer += ["--web-viewer-port", "0", "--port", "0", "--hide-welcome-screen"]
        with _process(viewer, log, env=dict(os.environ, BROWSER="true")) as process:
            url = _viewer_url(process, log)
            with _Browser(chromium, Path(folder) / "profile", width, height) as browser:
                browser.open(url)
                opened, shots = time.monotonic(), []
                while True:
                    time.sleep(POLL_S)
                    shots = [*shots[-STEADY:], Shot.from_png(browser.capture(scale=0.5))]
                    elapsed = time.monotonic() - opened
                    decided = verdict(shots, elapsed, timeout_s)
                    if decided == "ready":
                        return browser.capture()
                    if decided == "timeout":
                        raise Failure(
                            f"the viewer did not show the recording within {timeout_s:g} s (the last look: "
                            f"{shots[-1].content:.2%} of the window drawn in colour, {len(shots)} looks); nothing saved"
                        )


@contextlib.contextmanager
def _process(command: list[str], log: Path, *, env: dict[str, str] | None = None, **options: Any) -> Iterator:
    """A process in its own session, its output to ``log``; its whole process group is stopped on exit."""
    with log.open("wb") as output:
        process = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=output, stderr=output, env=env, start_new_session=True, **options
        )
    try:
        yield process
    finally:
        _stop_group(process)


def _stop_group(process: subprocess.Popen) -> None:
    """SIGTERM the process's group, then SIGKILL what is left after 5 s."""
    for sig, grace in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=grace)
            if sig == signal.SIGTERM:  # the leader is gone; make sure its children are too
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
            return


def _viewer_url(process: subprocess.Popen, log: Path, timeout_s: float = 30.0) -> str:
    """The web viewer's URL, read from its log once it serves (on loopback)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = _VIEWER_URL.search(log.read_text(errors="replace"))
        if found:
            url = found.group(1).replace("localhost", "127.0.0.1")
            _wait_for_http(url.split("?")[0], deadline)
            return url
        if process.poll() is not None:
            raise Failure(f"the rerun viewer exited with status {process.returncode}: {_last_line(log)}")
        time.sleep(0.1)
    raise Failure(f"the rerun viewer did not serve within {timeout_s:.0f} s: {_last_line(log)}")


def _wait_for_http(url: str, deadline: float) -> None:
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2.0):
                return
        except OSError as error:
            if time.monotonic() > deadline:
                raise Failure(f"the rerun viewer's page {url} does not answer: {error}") from None
            time.sleep(0.2)


class _Browser:
    """Headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: the browser
    reads commands on its fd 3 and answers on fd 4, NUL-terminated JSON), so it opens no port."""

    def __init__(self, chromium: str, profile: Path, width: int, height: int):
        self.command = [
            chromium,
            "--headless=new",
            "--no-sandbox",
            "--no-first-run",
            "--disable-gpu-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            f"--user-data-dir={profile}",
            f"--window-size={width},{height}",
            "--remote-debugging-pipe",
            "about:blank",
        ]
        self.size = (width, height)
        self.log = profile.parent / "chromium.log"
        self._next_id = 0
        self._buffer = b""
        self._session: str | None = None

    def __enter__(self) -> _Browser:
        reads, self._commands = os.pipe()
        self._answers, writes = os.pipe()
        # The browser's ends, moved above 9 (close-on-exec) so that the child can put them on fds 3 and 4.
        ends = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (reads, writes)]
        os.close(reads)
        os.close(writes)

        def on_fds_3_and_4() -> None:  # in the child before exec: dup2 leaves the copies inheritable
            os.dup2(ends[0], 3)
            os.dup2(ends[1], 4)

        # close_fds=False: only inheritable fds pass (Python opens none, PEP 446), so 3 and 4 survive the exec.
        self._context = _process(self.command, self.log, close_fds=False, preexec_fn=on_fds_3_and_4)
        try:
            self.process = self._context.__enter__()
        finally:
            for fd in ends:
                os.close(fd)
        return self

    def __exit__(self, *exc_info: object) -> None:
        for fd in (self._commands, self._answers):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._context.__exit__(*exc_info)

    def open(self, url: str) -> None:
        """A new page of the window's size at ``url``."""
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self._session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        width, height = self.size
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        self.call("Page.navigate", url=url)

    def capture(self, *, scale: float = 1.0) -> bytes:
        """The page as a PNG, ``scale`` times the window's size."""
        width, height = self.size
        clip = {"x": 0, "y": 0, "width": width, "height": height, "scale": scale}
        return base64.b64decode(self.call("Page.captureScreenshot", format="png", clip=clip, timeout_s=60.0)["data"])

    def call(self, method: str, *, timeout_s: float = 30.0, **params: Any) -> dict[str, Any]:
        """Send one DevTools command and return its result (events on the way are skipped)."""
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params}
        if self._session is not None:
            message["sessionId"] = self._session
        try:
            os.write(self._commands, json.dumps(message).encode() + b"\0")
        except BrokenPipeError:
            raise self._exited(method) from None
        deadline = time.monotonic() + timeout_s
        while True:
            answer = self._read(deadline, method)
            if answer.get("id") == self._next_id:
                if "error" in answer:
                    raise Failure(f"chromium refused {method}: {answer['error'].get('message', answer['error'])}")
                return answer.get("result", {})

    def _exited(self, method: str) -> Failure:
        try:
            status = self.process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            status = "still running"
        return Failure(f"chromium exited (status {status}) before {method}: {_last_line(self.log)}")

    def _read(self, deadline: float, method: str) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            ready, _, _ = select.select([self._answers], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                raise Failure(f"chromium did not answer {method} in time")
            chunk = os.read(self._answers, 1 << 20)
            if not chunk:
                raise self._exited(method)
            self._buffer += chunk
        message, _, self._buffer = self._buffer.partition(b"\0")
        return json.loads(message)


def _size(text: str) -> tuple[int, int]:
    found = re.fullmatch(r"(\d+)x(\d+)", text)
    if not found or not all(100 <= int(v) <= 8000 for v in found.groups()):
        raise Failure(f"--size must be WIDTHxHEIGHT in pixels, 100 to 8000 each (e.g. 1600x1000), got {text!r}", 2)
    return int(found.group(1)), int(found.group(2))


def _rerun(given: str | None) -> str:
    if given is not None:
        if shutil.which(given) is None:
            raise Failure(f"--rerun {given}: no such executable", 2)
        return given
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.is_file() else shutil.which("rerun")
    if found is None:
        raise Failure(f"rerun is neither beside {sys.executable} nor on PATH; run this with .venv/bin/python", 2)
    return found


def _chromium(given: str | None) -> str:
    if given is not None:
        if shutil.which(given) is None:
            raise Failure(f"--chromium {given}: no such executable; install Chromium with: {INSTALL}", 2)
        return given
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        raise Failure(f"chromium is not on PATH; install it with: {INSTALL} (or pass --chromium PATH)", 2)
    return found


def _last_line(log: Path) -> str:
    lines = [line.strip() for line in log.read_text(errors="replace").splitlines() if line.strip()]
    return re.sub(r"\x1b\[[0-9;]*m", "", lines[-1])[:200] if lines else "no output"


def _stop(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    sys.exit(main())

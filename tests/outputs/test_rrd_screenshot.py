"""``scripts/rrd_screenshot.py`` without a browser: a missing Chromium, rerun or recording, or a bad option, exits 2
in one line naming what to do; a browser that dies, or a Ctrl-C or SIGTERM while it loads, leaves neither the
viewer nor the browser running; the shot waits until the page shows content that has stopped changing
(``verdict``), and a page that never does (an empty viewer) exits 1 in one line after ``--timeout``, saving nothing.
A fake browser that speaks the DevTools protocol on its pipe stands in for Chromium. (The screenshot itself needs
Chromium: ``make screenshots``.)"""

from __future__ import annotations

import importlib.util
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from testbed.outputs.rerun.overlay import Compared, record_overlay
from tests.support.paths import REPO

SCRIPT = REPO / "scripts" / "rrd_screenshot.py"


def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    command = [sys.executable, str(SCRIPT), *args]
    return subprocess.run(command, capture_output=True, text=True, env=env, timeout=60, check=False)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    t = np.arange(10) / 30.0
    xy = np.column_stack([0.2 * t, 0.0 * t])
    path = tmp_path_factory.mktemp("shots") / "tiny.rrd"
    options = {"group": "plants", "reference_label": "log", "title": "tiny", "what": "A made-up path."}
    return record_overlay(path, t, xy, {"nigel": Compared(t, xy + 1e-3, xy)}, **options)


def one_line(result: subprocess.CompletedProcess) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert result.stdout == ""
    return lines[0]


def load_script():
    """The script as a module (``scripts/`` is not a package)."""
    spec = importlib.util.spec_from_file_location("rrd_screenshot", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


shot = load_script()


def png(colour_share: float, *, seed: int = 0, size: tuple[int, int] = (200, 120)) -> bytes:
    """A light-grey page with ``colour_share`` of its pixels below the top bar red (a seeded scatter)."""
    width, height = size
    pixels = np.full((height, width, 3), 235, dtype=np.uint8)
    top = round(shot._TOP_BAR * height)
    chosen = np.random.default_rng(seed).random((height - top, width)) < colour_share
    pixels[top:][chosen] = (214, 39, 40)
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG")
    return out.getvalue()


def test_help_says_how_to_install_chromium_and_how_long_it_may_wait() -> None:
    result = run("--help")
    assert result.returncode == 0
    assert "apt-get install -y chromium" in result.stdout and "--timeout S" in result.stdout
    assert "--wait" not in result.stdout, "no fixed sleep"


def test_the_shot_is_taken_only_once_the_page_has_content_and_has_stopped_changing() -> None:
    empty, drawn = shot.Shot.from_png(png(0.0)), shot.Shot.from_png(png(0.01))
    assert empty.content == 0.0 and drawn.content == pytest.approx(0.01, rel=0.2)
    steady = [drawn] * shot.STEADY
    assert shot.verdict(steady, 5.0, 60.0) == "ready"
    assert shot.verdict(steady[1:], 5.0, 60.0) == "wait", "too few looks"
    assert shot.verdict([empty] * shot.STEADY, 5.0, 60.0) == "wait", "an empty viewer is not a recording"
    changing = [shot.Shot.from_png(png(0.01, seed=k)) for k in range(shot.STEADY)]
    assert shot.verdict(changing, 5.0, 60.0) == "wait", "still loading: the content changes"
    assert shot.verdict([drawn, *steady[:-1], empty], 5.0, 60.0) == "wait"
    assert shot.verdict([empty] * shot.STEADY, 60.0, 60.0) == "timeout"
    assert shot.verdict(steady, 60.0, 60.0) == "ready", "content that is there at the deadline still counts"
    bar_only = np.full((120, 200, 3), 235, dtype=np.uint8)
    bar_only[:5] = (255, 127, 14)  # the viewer's menu bar badges: not content
    out = io.BytesIO()
    Image.fromarray(bar_only).save(out, format="PNG")
    assert shot.Shot.from_png(out.getvalue()).content == 0.0


def test_missing_chromium_exits_2_in_one_line(recording: Path, tmp_path: Path) -> None:
    empty = tmp_path / "bin"
    empty.mkdir()
    result = run(str(recording), str(tmp_path / "out.png"), env={**os.environ, "PATH": str(empty)})
    assert result.returncode == 2
    assert "chromium is not on PATH; install it with: apt-get update && apt-get install -y chromium" in one_line(result)
    assert not (tmp_path / "out.png").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["missing.rrd"], "missing.rrd: no such file"),
        (["{rrd}", "--rerun", "/nonexistent/rerun"], "--rerun /nonexistent/rerun: no such executable"),
        (["{rrd}", "--chromium", "/nonexistent/chromium"], "--chromium /nonexistent/chromium: no such executable"),
        (["{rrd}", "--size", "wide"], "--size must be WIDTHxHEIGHT"),
        (["{rrd}", "--timeout", "-1"], "--timeout must be > 0"),
        (["{rrd}", "--timeout", "0"], "--timeout must be > 0"),
    ],
)
def test_a_missing_file_or_program_or_a_bad_option_exits_2(
    recording: Path, tmp_path: Path, args: list[str], message: str
) -> None:
    first, *rest = (a.format(rrd=recording) for a in args)
    result = run(str(tmp_path / first) if first == "missing.rrd" else first, str(tmp_path / "out.png"), *rest)
    assert result.returncode == 2
    assert message in one_line(result)
    assert not (tmp_path / "out.png").exists()


def fake_chromium(folder: Path, body: str) -> Path:
    """A "browser" that records its pid in ``folder/pid``, then runs ``body``."""
    script = folder / "chromium"
    script.write_text(f'#!/bin/sh\necho $$ > "{folder}/pid"\n{body}\n')
    script.chmod(0o755)
    return script


_DEVTOOLS = """#!{python}
import base64, json, os, sys
open({pid!r}, "w").write(str(os.getpid()))
page = base64.b64encode(open({page!r}, "rb").read()).decode()
buffer = b""
while True:
    chunk = os.read(3, 1 << 16)
    if not chunk:
        sys.exit(0)
    buffer += chunk
    while b"\\0" in buffer:
        message, _, buffer = buffer.partition(b"\\0")
        call = json.loads(message)
        result = {{"targetId": "t"}} if call["method"] == "Target.createTarget" else {{}}
        result = {{"sessionId": "s"}} if call["method"] == "Target.attachToTarget" else result
        result = {{"data": page}} if call["method"] == "Page.captureScreenshot" else result
        os.write(4, json.dumps({{"id": call["id"], "result": result}}).encode() + b"\\0")
"""


def devtools_browser(folder: Path, page: bytes) -> Path:
    """A "browser" on the DevTools pipe (fds 3 and 4) whose page always looks like the PNG ``page``."""
    (folder / "page.png").write_bytes(page)
    script = folder / "chromium"
    script.write_text(_DEVTOOLS.format(python=sys.executable, pid=str(folder / "pid"), page=str(folder / "page.png")))
    script.chmod(0o755)
    return script


def test_a_viewer_that_never_shows_the_recording_times_out_with_exit_1_and_no_png(
    recording: Path, tmp_path: Path
) -> None:
    browser = devtools_browser(tmp_path, png(0.0))  # "No data available": grey only
    out = tmp_path / "out.png"
    result = run(str(recording), str(out), "--chromium", str(browser), "--timeout", "5")
    assert result.returncode == 1
    line = one_line(result)
    assert "the viewer did not show the recording within 5 s" in line and "nothing saved" in line
    assert not out.exists()
    assert not viewers_of(recording)


def test_a_page_with_steady_content_is_saved_at_full_size(recording: Path, tmp_path: Path) -> None:
    page = png(0.01)
    browser = devtools_browser(tmp_path, page)
    out = tmp_path / "shots" / "out.png"
    result = run(str(recording), str(out), "--chromium", str(browser), "--timeout", "50")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str(out) and out.read_bytes() == page
    assert not viewers_of(recording)


def test_a_browser_that_dies_exits_1_and_stops_the_viewer(recording: Path, tmp_path: Path) -> None:
    browser = fake_chromium(tmp_path, "exit 3")
    result = run(str(recording), str(tmp_path / "out.png"), "--chromium", str(browser))
    assert result.returncode == 1
    assert "chromium exited (status 3)" in one_line(result)
    assert not viewers_of(recording)


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_stop_while_the_viewer_loads_closes_viewer_and_browser(
    recording: Path, tmp_path: Path, sig: signal.Signals, status: int
) -> None:
    browser = fake_chromium(tmp_path, "exec sleep 60")  # never answers: the script waits for it
    command = [sys.executable, str(SCRIPT), str(recording), str(tmp_path / "out.png"), "--chromium", str(browser)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30.0
        while not (tmp_path / "pid").exists() or not (tmp_path / "pid").read_text().strip():
            assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
            time.sleep(0.1)
        browser_pid = int((tmp_path / "pid").read_text())
        assert viewers_of(recording), "the viewer runs while the browser loads"
        process.send_signal(sig)
        _, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == status
    assert len(stderr.strip().splitlines()) == 1 and "the viewer and the browser are closed" in stderr
    assert not Path(f"/proc/{browser_pid}").exists(), "the browser is gone"
    assert not viewers_of(recording), "the viewer is gone"


def viewers_of(recording: Path) -> list[int]:
    """Pids of live processes with ``recording`` on their command line (the rerun viewer showing it)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                command = (entry / "cmdline").read_bytes().split(b"\0")
                state = (entry / "stat").read_text().split(") ")[-1][:1]
            except OSError:
                continue
            if str(recording).encode() in command and state != "Z":
                found.append(int(entry.name))
    return found

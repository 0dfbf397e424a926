"""``scripts/rrd_screenshot.py`` without a browser: a missing Chromium, rerun or recording, or a bad option, exits 2
in one line naming what to do; a browser that dies, or a Ctrl-C or SIGTERM while it loads, leaves neither the
viewer nor the browser running. (The screenshot itself needs Chromium: ``make screenshots``.)"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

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


def test_help_says_how_to_install_chromium_and_how_long_to_wait() -> None:
    result = run("--help")
    assert result.returncode == 0
    assert "apt-get install -y chromium" in result.stdout and "--wait S" in result.stdout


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
        (["{rrd}", "--wait", "-1"], "--wait must be >= 0"),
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

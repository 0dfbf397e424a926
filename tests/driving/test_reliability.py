"""Nothing lost, nothing faked: output folders are locked (two writers never share one; a stale lock is taken
over), run files are adopted only when their fingerprint is the run's, and SIGTERM / SIGINT stop the workers and
end the command in one line with what was finished. Real processes, as a user's shell starts them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from testbed.cli import main as cli
from testbed.data.trajectory import read_metadata
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import load_spec
from testbed.locks import LOCK_NAME, FolderLock
from tests.support.paths import REPO

SPEC = """name = "race"
root_seed = 5
[[maneuvers]]
maneuver = "skidpad"
grid = { tau = [0.4, 0.8], delta = [0.2, 0.4] }
duration_s = 3
"""
"""Four short runs: a campaign that takes a second or two after start-up."""
LONG = SPEC.replace("duration_s = 3", "duration_s = 600").replace('name = "race"', 'name = "long"')
"""Four 600 s runs (several seconds of physics on two workers): a signal sent a second after the workers start
lands while they run (with 20 s runs a fast start-up let the campaign finish first)."""


def _command(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "testbed", *map(str, args)]


def _hashes(out: Path) -> dict[str, str]:
    manifest = json.loads((out / "manifest.json").read_text())
    return {r["run_id"]: r["sha256"] for r in manifest["runs"]}


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    root = tmp_path_factory.mktemp("reliability")
    (root / "race.toml").write_text(SPEC)
    run_campaign(load_spec(root / "race.toml"), root / "undisturbed", workers=1)
    return root / "race.toml", _hashes(root / "undisturbed")


@pytest.mark.integration
def test_two_campaigns_on_one_folder_one_refused_naming_the_other(tmp_path: Path) -> None:
    """``scripts/lock_race.py`` with three tries (each is two interpreters starting MuJoCo; the script's default is
    twenty): in each, one campaign exits 2 naming the other's PID in one line without a traceback, the other's run
    files have the SHA-256 of an undisturbed run, and no lock file is left."""
    script = REPO / "scripts" / "lock_race.py"
    done = subprocess.run(
        [sys.executable, str(script), "--tries", "3", "--out", str(tmp_path / "race")], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 of 3 tries: one refused naming the other" in done.stdout


@pytest.mark.integration
def test_a_stale_lock_is_taken_over_and_said(undisturbed, tmp_path: Path, capsys) -> None:
    spec, reference = undisturbed
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "stale"
    out.mkdir()
    holder = {"pid": dead.pid, "host": os.uname().nodename, "started": "2026-01-01T00:00:00+00:00", "command": "x"}
    (out / LOCK_NAME).write_text(json.dumps(holder))
    assert cli.main(["campaign", str(spec), "--out", str(out), "--workers", "1", "--json"]) == 0
    assert f"took over the stale lock of PID {dead.pid}" in capsys.readouterr().err
    assert _hashes(out) == reference and not (out / LOCK_NAME).exists()


@pytest.mark.integration
def test_wait_waits_for_the_holder_then_runs(undisturbed, tmp_path: Path) -> None:
    spec, reference = undisturbed
    out = tmp_path / "wait"
    with FolderLock(out, "the test, holding the folder"):
        second = subprocess.Popen(
            _command("campaign", spec, "--out", out, "--workers", "1", "--wait", "--json"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        first_line = second.stderr.readline()
        assert f"is in use by PID {os.getpid()}" in first_line and "waiting for it" in first_line
        time.sleep(0.5)
        assert second.poll() is None, "it waits while the folder is held"
    stdout, _ = second.communicate(timeout=120)
    assert second.returncode == 0 and json.loads(stdout)["succeeded"] == 4 and _hashes(out) == reference


@pytest.mark.integration
def test_a_file_of_another_spec_is_not_adopted(undisturbed, tmp_path: Path, capsys) -> None:
    spec, _ = undisturbed
    out = tmp_path / "foreign"
    assert cli.main(["campaign", str(spec), "--out", str(out), "--workers", "1", "--json"]) == 0
    (out / "manifest.json").unlink()
    other = tmp_path / "other.toml"
    for changed, field in (("root_seed = 5\n[variant]\nmu = 0.2", "settings.mu"), ("duration_s = 2", "duration_s")):
        other.write_text(SPEC.replace("root_seed = 5" if "mu" in changed else "duration_s = 3", changed))
        capsys.readouterr()
        assert cli.main(["campaign", str(other), "--out", str(out), "--workers", "1"]) == 2
        message = capsys.readouterr().err.strip()
        assert len(message.splitlines()) == 1 and f"its {field} is" in message and "--overwrite" in message
        assert ".parquet was not made by this campaign's run" in message
    assert cli.main(["campaign", str(other), "--out", str(out), "--workers", "1", "--overwrite", "--json"]) == 0
    made = read_metadata(out / "data" / "skidpad_tau0.4_delta0.2.parquet")
    assert made["fingerprint"]["duration_s"] == 2.0 and made["fingerprint"]["package_version"]


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        found += [int(c) for c in text]
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.split(") ")[1][0] != "Z"  # a zombie is dead, waiting to be reaped


@pytest.mark.integration
@pytest.mark.parametrize(("how", "status"), [("term", 143), ("int", 130), ("dask", 143)])
def test_a_signal_stops_the_workers_and_says_in_one_line_what_was_done(how: str, status: int, tmp_path: Path) -> None:
    spec = tmp_path / "long.toml"
    spec.write_text(LONG)
    out = tmp_path / "stopped"
    dask = ("--scheduler", "local") if how == "dask" else ()
    proc = subprocess.Popen(
        _command("campaign", spec, "--out", out, "--workers", "2", *dask),
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 60
    while (len(_children(proc.pid)) < 2 or not (out / "manifest.json").exists()) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)
    workers = _children(proc.pid)
    if how in ("term", "dask"):
        proc.send_signal(signal.SIGTERM)
    else:
        os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole group
    assert proc.wait(timeout=30) == status
    stderr = proc.communicate()[1]
    lines = [line for line in stderr.splitlines() if not line.startswith("[")]  # the progress bar's lines
    assert "Traceback" not in stderr and len(lines) == 1, stderr
    assert f"interrupted by SIG{'INT' if how == 'int' else 'TERM'}" in lines[0]
    assert "runs of campaign long finished" in lines[0]
    assert "run the same command again to resume" in lines[0]
    time.sleep(0.5)
    assert not [w for w in workers if _alive(w)], "the workers stopped with the command"
    assert not (out / LOCK_NAME).exists(), "the lock is released"


@pytest.mark.integration
def test_a_command_run_in_process_leaves_the_signal_handlers_as_they_were(tmp_path: Path, capsys) -> None:
    before = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}
    spec = tmp_path / "race.toml"
    spec.write_text(SPEC)
    assert cli.main(["campaign", str(spec), "--out", str(tmp_path / "out")]) == 0
    assert cli.main(["campaign", str(tmp_path / "missing.toml")]) == 2
    assert {number: signal.getsignal(number) for number in before} == before


def test_a_failed_import_leaves_no_folder_behind(tmp_path: Path) -> None:
    mapping = tmp_path / "mapping.toml"
    mapping.write_text('rate_hz = 30.0\n[[files]]\nglob = "*.csv"\nheader = false\ncolumns = ["x"]\n')
    assert cli.main(["import", str(mapping), "--out", str(tmp_path / "imported")]) == 2
    assert not (tmp_path / "imported").exists()


def test_a_damaged_recording_fails_verification_whatever_the_verifiers_exit_status(tmp_path: Path, monkeypatch) -> None:
    from testbed.outputs.rerun import rrd_files

    class Verifier:  # what `rerun rrd verify` printed on a damaged file while exiting 0
        returncode = 0
        stdout = ""
        stderr = "2026-12-17T00:00:00Z ERROR re_log: failed to decode chunk\n1 files verified without error\n"

    path = tmp_path / "run.rrd"
    path.write_bytes(b"RRF2 damaged")
    monkeypatch.setattr(rrd_files.subprocess, "run", lambda *a, **k: Verifier())
    with pytest.raises(rrd_files.DataError, match=r"rerun rrd verify failed: .*failed to decode chunk"):
        rrd_files.verify_rrd(path)

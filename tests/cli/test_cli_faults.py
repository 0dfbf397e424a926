"""File-system faults and out-of-range sizes on the command line: exit 2, one line naming the path or field, no
traceback, and nothing long computed (or written) first.

The checks run before a command's handler (``testbed.cli.checks.check_arguments``), so most tests replace every
handler by one that fails: a check that came after the work would fail the test.
"""

from __future__ import annotations

import errno
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from testbed import Trajectory
from testbed.cli.checks import describe_os_error
from testbed.cli.commands import campaign as campaign_command
from testbed.cli.commands import simulate as simulate_command
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import MAX_STEPS, check_steps, simulate
from testbed.driving.spec import BUILTIN_DIR, builtin_names, load_spec, parse_spec
from testbed.errors import ConfigError
from testbed.plants.registry import make_plant

HANDLERS = (
    "calibrate",
    "simulate",
    "import_logs",
    "fit",
    "evaluate",
    "track",
    "reproduce",
    "regime",
    "fidelity",
    "campaign",
)
TINY = 'name = "tiny"\nplant = "kinematic-bicycle"\n[[maneuvers]]\nmaneuver = "straight"\nduration_s = 0.5\n'
RECOVER = "move the whole folder away, or pass another --out"


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every command's handler fails if it is called: what is checked must be checked before it."""

    def refuse(*args: object, **kwargs: object) -> int:
        raise AssertionError("the command started its work")

    for name in HANDLERS:
        monkeypatch.setattr(importlib.import_module(f"testbed.cli.commands.{name}"), "run", refuse)


def _writers(out: Path) -> list[list[object]]:
    """A command line of every command that writes, each with its output at ``out`` (a file's with its suffix)."""
    return [
        ["simulate", "--maneuver", "straight", "--out", out.with_suffix(".parquet")],
        ["simulate", "--maneuver", "straight", "--out", "ok.parquet", "--rrd", out.with_suffix(".rrd")],
        ["campaign", "quick", "--out", out],
        ["import", "mapping.toml", "--out", out],
        ["fit", "data", "--lifting", "lie", "--out", out.with_suffix(".npz")],
        ["evaluate", "model.npz", "data", "--out", out],
        ["track", "--controller", "bicycle", "--reference", "ref.parquet", "--out", out],
        ["reproduce", "--quick", "--out", out],
        ["fidelity", "--quick", "--out", out],
        ["fidelity", "--logs", "data", "--out", out],
        ["regime", "--quick", "--out", out],
        ["calibrate", "--to-logs", "data", "--out", out.with_suffix(".toml")],
    ]


@pytest.mark.parametrize("k", range(len(_writers(Path("x")))))
def test_an_output_under_a_file_exits_2_before_any_work(k: int, tmp_path: Path, no_work: None, exits_2) -> None:
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where a folder should be")
    argv = _writers(blocker / "sub" / "out")[k]
    exits_2(argv, f"{blocker} is not a directory", str(blocker / "sub"), cwd=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker"], "nothing written"


@pytest.mark.parametrize("k", range(len(_writers(Path("x")))))
def test_an_unwritable_folder_exits_2_before_any_work(
    k: int, tmp_path: Path, no_work: None, exits_2, monkeypatch: pytest.MonkeyPatch
) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere: deny it what the mode denies others
        access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != locked and access(p, mode))
    try:
        exits_2(_writers(locked / "out")[k], f"cannot write in {locked} (permission denied)", cwd=tmp_path)
    finally:
        locked.chmod(0o755)
    assert list(locked.iterdir()) == []


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "--maneuver", "straight", "--out", "{dir}.parquet"], "is a directory; name the file"),
        (["fit", "data", "--lifting", "lie", "--out", "{dir}.npz"], "is a directory; name the file"),
        (["calibrate", "--to-logs", "data", "--out", "{dir}.toml"], "is a directory; name the file"),
        (["campaign", "quick", "--out", "{file}"], "exists and is not a directory"),
        (["track", "--controller", "bicycle", "--reference", "r.parquet", "--out", "{file}"], "not a directory"),
        (["evaluate", "model.npz", "data", "--out", "{file}"], "exists and is not a directory"),
    ],
)
def test_an_output_of_the_wrong_kind_exits_2(
    argv: list[str], needle: str, tmp_path: Path, no_work: None, exits_2
) -> None:
    (tmp_path / "folder.parquet").mkdir()
    (tmp_path / "folder.npz").mkdir()
    (tmp_path / "folder.toml").mkdir()
    (tmp_path / "file").write_text("")
    argv = [a.format(dir=tmp_path / "folder", file=tmp_path / "file") for a in argv]
    exits_2(argv, needle, str(tmp_path), cwd=tmp_path)


def test_inputs_that_are_a_directory_exit_2_before_simulating(
    tmp_path: Path, exits_2, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(simulate_command, "simulate", lambda *a, **k: pytest.fail("simulated"))
    exits_2(["simulate", "--inputs", tmp_path, "--out", tmp_path / "x.parquet"], f"inputs file {tmp_path}: a directory")


def test_a_full_disk_while_writing_exits_2_naming_the_output(
    tmp_path: Path, exits_2, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full(self: Trajectory, path: Path) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a write() on a full disk: no file name

    monkeypatch.setattr(Trajectory, "to_parquet", full)
    out = tmp_path / "run.parquet"
    argv = ["simulate", "--maneuver", "straight", "--duration", "0.2", "--plant", "kinematic-bicycle", "--out", out]
    line = exits_2(argv, f"{out}: No space left on device")
    assert line.startswith("testbed simulate: error: ")


@pytest.mark.parametrize(
    ("error", "named"),
    [
        (PermissionError(errno.EACCES, "Permission denied", "/data/x.parquet"), "/data/x.parquet: Permission denied"),
        (OSError(errno.ENOSPC, "No space left on device", "/data/.tmp-x.parquet.k2j4"), "/data/x.parquet: No space"),
        (
            IsADirectoryError(errno.EISDIR, "Is a directory", "/d/.tmp-m.npz.abc", "/d/m.npz"),
            "/d/m.npz: Is a directory",
        ),
    ],
)
def test_an_os_error_names_the_path_the_user_gave(error: OSError, named: str) -> None:
    assert describe_os_error(error).startswith(named)


@pytest.mark.integration
@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
def test_an_os_error_in_a_command_is_one_line_without_a_traceback(tmp_path: Path) -> None:
    """End to end, as a user sees it: a folder that cannot be made (/proc refuses new entries, which a writable
    /proc does not show up front) is one line on stderr and exit 2."""
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY)
    done = subprocess.run(
        [sys.executable, "-m", "testbed", "campaign", str(spec), "--out", "/proc/testbed-no-such-entry/out"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert done.stderr.startswith("testbed campaign: error: ") and "/proc/testbed-no-such-entry" in done.stderr


@pytest.mark.parametrize("command", ["simulate", "fit", "evaluate", "track"])
def test_a_negative_seed_exits_2_before_any_work(command: str, tmp_path: Path, no_work: None, exits_2) -> None:
    argv = {
        "simulate": ["simulate", "--maneuver", "eight", "--out", "x.parquet"],
        "fit": ["fit", "data", "--lifting", "lie", "--out", "m.npz"],
        "evaluate": ["evaluate", "m.npz", "data"],
        "track": ["track", "--controller", "bicycle", "--reference", "r.parquet", "--out", "t"],
    }[command]
    exits_2([*argv, "--seed", "-5"], "--seed must be a non-negative integer, got -5", cwd=tmp_path)


def test_simulate_refuses_a_negative_seed() -> None:
    plant = make_plant("kinematic-bicycle")
    with pytest.raises(ConfigError, match="'seed' must be an integer >= 0, got -1"):
        simulate(plant, make_maneuver("eight"), duration_s=1.0, seed=-1)


def test_a_duration_whose_rows_do_not_fit_exits_2_with_their_size(
    tmp_path: Path, exits_2, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(simulate_command, "simulate", lambda *a, **k: pytest.fail("simulated"))
    out, rrd = tmp_path / "x.parquet", tmp_path / "x.rrd"
    argv = ["simulate", "--maneuver", "straight", "--duration", "1e9", "--out", out, "--rrd", rrd]
    exits_2(argv, "'duration_s'", "3e+10 control steps", "2.18 TiB", f"{MAX_STEPS:,}")
    assert list(tmp_path.iterdir()) == [], "no recording begun"


def test_an_inputs_file_of_huge_times_exits_2_naming_the_file(
    tmp_path: Path, exits_2, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(simulate_command, "simulate", lambda *a, **k: pytest.fail("simulated"))
    inputs = tmp_path / "inputs.csv"
    inputs.write_text("t,tau,delta_cmd\n0,0.5,0\n1e9,0.5,0\n")
    exits_2(["simulate", "--inputs", inputs, "--out", tmp_path / "x.parquet"], f"inputs file {inputs}", "TiB")


def test_check_steps_counts_the_rows_and_refuses_past_the_limit() -> None:
    assert check_steps(20.0, 1 / 30) == 600
    assert check_steps(1e-6, 1 / 30) == 2
    assert check_steps(MAX_STEPS / 30, 1 / 30) == MAX_STEPS
    with pytest.raises(ConfigError, match=r"^run: .* 1e\+07 control steps"):
        check_steps((MAX_STEPS + 1) / 30, 1 / 30, what="run")


def test_a_spec_duration_whose_rows_do_not_fit_exits_2_before_any_worker(
    tmp_path: Path, exits_2, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(campaign_command, "run_campaign", lambda *a, **k: pytest.fail("the campaign started"))
    spec = tmp_path / "big.toml"
    spec.write_text(TINY.replace("duration_s = 0.5", "duration_s = 1e9"))
    exits_2(["campaign", spec, "--out", tmp_path / "out"], f"campaign file {spec}", "maneuvers[0] (straight)", "TiB")
    assert not (tmp_path / "out").exists()


def test_the_fastest_rate_of_a_spec_bounds_its_runs() -> None:
    """The variants' and the realism profile's rates count, not only the plant's."""
    document = {"plant": "kinematic-bicycle", "maneuvers": [{"maneuver": "straight", "duration_s": 100_000.0}]}
    assert len(parse_spec(document).runs) == 1  # 3e6 steps at 30 Hz
    with pytest.raises(ConfigError, match="at 1000 Hz"):
        parse_spec({**document, "variants": {"control_rate_hz": [30.0, 1000.0]}})
    with pytest.raises(ConfigError, match="at 500 Hz"):
        parse_spec({**document, "realism": {"timing": {"rate_hz_range": [400.0, 500.0]}}})


@pytest.mark.parametrize(
    ("manifest", "needle"),
    [
        ("[]", "expected a JSON object, got an array"),
        ('{"runs": 5}', "field 'spec' must be an object, got missing"),
        ("{spec_runs_5}", "field 'runs' must be a list of run entries, got a number"),
        ('{"spec": {}, "runs": [5]}', "field 'runs[0]' must be an object, got a number"),
        ('{"spec": {}, "runs": [{}]}', "field 'runs[0].run_id' must be a non-empty string, got missing"),
        ('{"spec": {}, "runs": [], "format": "testbed-campaign/9"}', "field 'format' is 'testbed-campaign/9'"),
        ("{not json", "not valid JSON"),
        ("<a directory>", "cannot read it: Is a directory"),
    ],
)
def test_a_malformed_manifest_exits_2_and_adopts_nothing(manifest: str, needle: str, tmp_path: Path, exits_2) -> None:
    spec_file = tmp_path / "tiny.toml"
    spec_file.write_text(TINY)
    out = tmp_path / "out"
    (out / "data").mkdir(parents=True)
    stray = out / "data" / "straight.parquet"
    stray.write_bytes(b"an older run file")
    path = out / "manifest.json"
    if manifest == "<a directory>":
        path.mkdir()
    else:
        spec = json.dumps(load_spec(spec_file).to_dict())
        path.write_text(manifest.replace("{spec_runs_5}", f'{{"spec": {spec}, "runs": 5}}'))
    line = exits_2(["campaign", spec_file, "--out", out], str(path), needle, RECOVER)
    assert "move it away" not in line
    assert stray.read_bytes() == b"an older run file", "the folder's files are left as they were"
    assert sorted(p.name for p in out.iterdir()) == ["data", "manifest.json"]


def test_a_folder_named_like_a_builtin_does_not_hide_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for name in builtin_names():
        (tmp_path / name).mkdir()
        assert load_spec(name).runs == load_spec(BUILTIN_DIR / f"{name}.toml").runs


def test_a_directory_given_as_a_campaign_exits_2_without_contradiction(tmp_path: Path, exits_2) -> None:
    (tmp_path / "quick").mkdir()
    listed = ", ".join(builtin_names())
    line = exits_2(
        ["campaign", "./quick"], "campaign './quick': a directory, not a campaign file", listed, cwd=tmp_path
    )
    assert "no such file" not in line and "not a built-in" not in line
    exits_2(["campaign", "nosuch"], "campaign 'nosuch': no such file, and not a built-in campaign", listed)

"""Campaigns: determinism, resuming after SIGKILL, Dask against the process pool, failures recorded,
and a dozen malformed campaign files refused before anything runs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from testbed.cli import main as cli
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import derive_seed, load_spec
from testbed.outputs.rerun.recording import recording
from testbed.outputs.rerun.rrd_files import read_recording, verify_rrd

SMALL = """
name = "small"
root_seed = 11
[[maneuvers]]
maneuver = "skidpad"
grid = { tau = [0.6], delta = [0.3142, 0.5236], direction = ["ccw", "cw"] }
duration_s = 4
[[maneuvers]]
maneuver = "eight"
grid = { tau = [1.0] }
duration_s = 3
repeats = 2
[[maneuvers]]
maneuver = "slalom"
grid = { tau = [0.4, 0.8] }
duration_s = 5
"""


def _write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _hashes(out: Path) -> dict[str, str]:
    manifest = json.loads((out / "manifest.json").read_text())
    return {r["run_id"]: r["sha256"] for r in manifest["runs"]}


def _files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small campaign, run uninterrupted with the default process pool."""
    root = tmp_path_factory.mktemp("reference")
    spec = load_spec(_write(root, SMALL))
    result = run_campaign(spec, root / "out", workers=2)
    assert result.succeeded == result.runs == 8 and result.failed == 0
    return root / "out"


@pytest.mark.integration
def test_campaign_writes_data_and_manifest(reference: Path) -> None:
    manifest = json.loads((reference / "manifest.json").read_text())
    assert manifest["format"] == "testbed-campaign/1"
    assert {r["status"] for r in manifest["runs"]} == {"done"}
    expected = {f"data/{r['run_id']}.parquet" for r in manifest["runs"]} | {"manifest.json"}
    assert _files(reference) == expected
    eights = [r for r in manifest["runs"] if r["maneuver"] == "eight"]
    assert [r["seed"] for r in eights] == [derive_seed(11, r["run_id"]) for r in eights]
    assert len({r["seed"] for r in eights}) == 2


@pytest.mark.integration
def test_same_seed_gives_bit_identical_parquet(reference: Path, tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, SMALL))
    run_campaign(spec, tmp_path / "again", workers=1)
    assert _hashes(tmp_path / "again") == _hashes(reference)
    for name in _hashes(reference):
        assert (tmp_path / "again" / "data" / f"{name}.parquet").read_bytes() == (
            reference / "data" / f"{name}.parquet"
        ).read_bytes()


@pytest.mark.integration
def test_another_root_seed_changes_the_eights_only(reference: Path, tmp_path: Path) -> None:
    """Only the eight's driver draws random numbers; open-loop runs are the same data (their files
    differ only by the seed in the metadata)."""
    spec = load_spec(_write(tmp_path, SMALL.replace("root_seed = 11", "root_seed = 12")))
    run_campaign(spec, tmp_path / "other", workers=2)
    for run_id in _hashes(reference):
        ours = Trajectory.from_parquet(tmp_path / "other" / "data" / f"{run_id}.parquet")
        theirs = Trajectory.from_parquet(reference / "data" / f"{run_id}.parquet")
        same = np.array_equal(ours.states, theirs.states)
        assert same == (not run_id.startswith("eight")), run_id


@pytest.mark.integration
def test_dask_local_scheduler_gives_the_same_data(reference: Path, tmp_path: Path) -> None:
    status = cli.main(
        [
            "campaign",
            str(_write(tmp_path, SMALL)),
            "--out",
            str(tmp_path / "dask"),
            "--scheduler",
            "local",
            "--workers",
            "2",
            "--json",
        ]
    )
    assert status == 0
    assert _hashes(tmp_path / "dask") == _hashes(reference)
    assert _files(tmp_path / "dask") == _files(reference) | {"overview.png"}  # the command draws the overview


@pytest.mark.integration
@pytest.mark.slow
def test_sigkill_part_way_then_rerun_gives_exactly_the_uninterrupted_data(reference: Path, tmp_path: Path) -> None:
    spec_path = _write(tmp_path, SMALL)
    out = tmp_path / "killed"
    command = [
        sys.executable,
        "-m",
        "testbed.cli",
        "campaign",
        str(spec_path),
        "--out",
        str(out),
        "--workers",
        "1",
        "--json",
    ]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list((out / "data").glob("*.parquet"))) < 2:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)  # the campaign and its worker process, mid-campaign
    process.wait()
    written = len(list((out / "data").glob("*.parquet")))
    assert 2 <= written < 8, "the kill must land part-way"

    result = run_campaign(load_spec(spec_path), out, workers=2)
    assert result.succeeded == 8
    assert _hashes(out) == _hashes(reference)
    assert _files(out) == _files(reference), "no stray temporary or partial files"


@pytest.mark.integration
def test_rerun_verifies_and_repairs_what_is_there(reference: Path, tmp_path: Path) -> None:
    spec_path = _write(tmp_path, SMALL)
    out = tmp_path / "repair"
    run_campaign(load_spec(spec_path), out, workers=2)
    damaged = out / "data" / "eight_tau1_r0.parquet"
    damaged.write_bytes(damaged.read_bytes()[:100])  # truncated
    (out / "data" / "slalom_tau0.4.parquet").unlink()  # lost
    (out / "data" / ".tmp-stray.parquet.abc").write_text("half")  # a killed writer's leftover
    result = run_campaign(load_spec(spec_path), out, workers=1)
    assert result.succeeded == 8
    assert _hashes(out) == _hashes(reference)
    assert not list((out / "data").glob(".tmp-*"))


@pytest.mark.integration
def test_failed_runs_are_recorded_and_the_campaign_goes_on(tmp_path: Path) -> None:
    spec = SMALL.replace("root_seed = 11", "root_seed = 11\n[variant]\nmotor_gain = 1e6")
    status = cli.main(["campaign", str(_write(tmp_path, spec)), "--out", str(tmp_path / "fail"), "--json"])
    assert status == 1, "the exit status says not every run succeeded"
    manifest = json.loads((tmp_path / "fail" / "manifest.json").read_text())
    assert len(manifest["runs"]) == 8
    assert all(r["status"] == "failed" and "diverged" in r["error"] for r in manifest["runs"])


@pytest.mark.integration
def test_out_dir_of_another_campaign_is_refused(reference: Path, tmp_path: Path, capsys) -> None:
    other = SMALL.replace("duration_s = 5", "duration_s = 6")
    assert cli.main(["campaign", str(_write(tmp_path, other)), "--out", str(reference)]) == 2
    assert "holds a different campaign" in capsys.readouterr().err


def test_builtin_table1_expands_the_papers_grid() -> None:
    spec = load_spec("table1")
    by = {}
    for run in spec.runs:
        by.setdefault(run.maneuver, []).append(run)
    assert len(by["skidpad"]) == len(by["slalom"]) == 5 * 5 * 2
    assert {(r.params["tau"], r.params["delta"], r.params["direction"]) for r in by["skidpad"]} == {
        (t, d, s)
        for t in (0.2, 0.4, 0.6, 0.8, 1.0)
        for d in (0.1047, 0.2094, 0.3142, 0.4189, 0.5236)
        for s in ("ccw", "cw")
    }
    assert len(by["eight"]) == 20 and len(by["straight"]) == 10
    assert {"fishhook", "ramp-steer"} <= set(by)
    # a skidpad run shows a full circle where the speed allows it within 120 s
    fast = next(r for r in by["skidpad"] if r.params["tau"] == 1.0 and r.params["delta"] == 0.1047)
    assert fast.duration_s * 0.267 > 2 * 3.1416 * 1.3465


BAD_SPECS = [
    ('name = "x"\ncolour = "red"\n[[maneuvers]]\nmaneuver = "straight"\n', "unknown key 'colour'"),
    ('[[maneuvers]]\nmaneuver = "straight"\nspeed = 2\n', "maneuvers[0]: unknown key 'speed'"),
    ('[[maneuvers]]\nmaneuver = "skidpad"\ngrid = { tau = [3.0] }\n', "'tau' must be in [-1.0, 1.0], got 3.0"),
    ('[[maneuvers]]\nmaneuver = "straight"\nduration_s = -5\n', "'duration_s' must be a positive number"),
    ('[[maneuvers]]\nmaneuver = "donut"\n', "unknown maneuver 'donut'"),
    ('[[maneuvers]]\nmaneuver = "skidpad"\ngrid = { tau = "fast" }\n', "'grid' must be a table of non-empty arrays"),
    ('[[maneuvers]]\nmaneuver = "skidpad"\ngrid = { tau = ["fast"] }\n', "'tau' must be a float, got 'fast'"),
    ('root_seed = -1\n[[maneuvers]]\nmaneuver = "straight"\n', "'root_seed' must be an integer >= 0"),
    ('root_seed = "abc"\n[[maneuvers]]\nmaneuver = "straight"\n', "'root_seed' must be an integer >= 0"),
    ('plant = "tank"\n[[maneuvers]]\nmaneuver = "straight"\n', "unknown plant 'tank'"),
    ('[variant]\nmu = "sticky"\n[[maneuvers]]\nmaneuver = "straight"\n', "'mu' must be a float"),
    ('[variant]\nmu = -1.0\n[[maneuvers]]\nmaneuver = "straight"\n', "'mu' must be a positive number"),
    ('name = "x"\n', "'maneuvers' must be a non-empty array of tables"),
    ('[[maneuvers]]\nmaneuver = "straight"\nrepeats = 0\n', "'repeats' must be an integer in [1, 10000]"),
    ('[[maneuvers]]\nmaneuver = "replay"\nparams = { path = "nope.csv" }\n', "no such file"),
    ('[[maneuvers]]\nmaneuver = "skidpad"\ngrid = { tau = [0.2, 0.2] }\n', "appears twice"),
    ("[[maneuvers]\nmaneuver = 'straight'\n", "invalid TOML"),
    ('variants = { mu = 0.4 }\n[[maneuvers]]\nmaneuver = "straight"\n', "'variants' must be a table of non-empty"),
    ('variants = { mu = [0.4, -1.0] }\n[[maneuvers]]\nmaneuver = "straight"\n', "variants: plant nigel: variant"),
]


@pytest.mark.parametrize(("text", "needle"), BAD_SPECS)
def test_malformed_campaign_files_exit_2_with_one_line(tmp_path: Path, text: str, needle: str, capsys) -> None:
    path = _write(tmp_path, text)
    assert cli.main(["campaign", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(path) in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists(), "nothing runs before the spec is valid"


@pytest.mark.integration
def test_missing_campaign_file_exit_2_from_the_console(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "testbed.cli", "campaign", str(tmp_path / "nope.toml")], capture_output=True, text=True
    )
    assert out.returncode == 2
    assert "no such file, and not a built-in campaign (fast, quick, table1)" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.integration
def test_rrd_campaign_writes_a_verified_recording_per_run(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "rrd"
    result = run_campaign(load_spec(_write(tmp_path, SMALL)), out, workers=2, recorder=recording)
    assert result.succeeded == 8
    assert _hashes(out) == _hashes(reference), "recording does not change the data"
    manifest = json.loads((out / "manifest.json").read_text())
    for run in manifest["runs"]:
        path = out / run["rrd"]
        verify_rrd(path)
        rows = read_recording(path)
        assert rows["signals/v"] == rows["signals/tau"] == rows["map/car"] == run["rows"]
        assert ("map/track" in rows) == (run["maneuver"] == "eight")
    assert not list((out / "rrd").glob("*.partial.rrd"))


@pytest.mark.integration
def test_variants_repeat_every_run_per_plant_setting_and_reach_the_plant(tmp_path: Path) -> None:
    text = (
        'name = "v"\nvariants = { mu = [1.0, 0.2] }\n[[maneuvers]]\nmaneuver = "straight"\n'
        "grid = { tau = [1.0] }\nduration_s = 1.5\n"
    )
    spec = load_spec(_write(tmp_path, text))
    assert [(r.run_id, r.variant) for r in spec.runs] == [
        ("straight_tau1_mu1", {"mu": 1.0}),
        ("straight_tau1_mu0.2", {"mu": 0.2}),
    ]
    assert spec.to_dict()["variants"] == {"mu": [1.0, 0.2]}
    run_campaign(spec, tmp_path / "out", workers=1)
    runs = {
        r: Trajectory.from_parquet(tmp_path / "out" / "data" / f"{r}.parquet")
        for r in ("straight_tau1_mu1", "straight_tau1_mu0.2")
    }
    assert runs["straight_tau1_mu0.2"].meta["variant"] == {"mu": 0.2}
    # the nigel motor at full throttle slips on mu = 0.2: its 1.5 s speed is lower than on mu = 1.0
    assert runs["straight_tau1_mu0.2"].states[-1, 3] < runs["straight_tau1_mu1"].states[-1, 3]
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert [r["variant"] for r in manifest["runs"]] == [{"mu": 1.0}, {"mu": 0.2}]


def test_builtin_fast_campaign_holds_out_the_regime_speeds_on_four_floors() -> None:
    spec = load_spec("fast")
    assert spec.plant == "nigel-fast" and spec.variants == {"mu": [1.0, 0.6, 0.4, 0.2]}
    per_mu = {}
    for run in spec.runs:
        per_mu.setdefault(run.variant["mu"], []).append(run)
    assert len({len(runs) for runs in per_mu.values()}) == 1
    maneuvers = {r.maneuver for r in spec.runs}
    assert maneuvers == {"straight", "skidpad", "slalom", "eight", "lane-change"}
    speeds = {r.params["speed_mps"] for r in spec.runs if r.maneuver in ("eight", "lane-change")}
    assert not speeds & {0.5, 1.0, 1.5, 2.0}, "the paths at speed train; the regime's speeds are not among them"

"""Hostile imports: mappings and logs that once crashed the importer or slipped through it. Each is refused by
``testbed import`` with exit 2 and one line naming what is wrong, and leaves an earlier import in ``--out`` byte for
byte as it was; the inputs that were mishandled but are valid (an absolute glob, a delimiter of several characters)
import as their plain equivalents do."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed.car import vehicle
from testbed.cli import main as cli
from testbed.data import importer
from testbed.data.dataset import load_dataset
from testbed.data.mapping import MAX_ROWS
from testbed.locks import LOCK_NAME

MAPPING = (
    'vehicle = "nigel"\nrate_hz = 30.0\n[[files]]\nglob = "measurement_*/odom.csv"\n'
    'columns = { t = "stamp", x = "px", y = "py", theta = "yaw", v = "speed" }\n'
    '[[files]]\nglob = "measurement_*/cmd.csv"\ncolumns = { t = "stamp", tau = "throttle", delta_cmd = "steer" }\n'
)


def _write_run(folder: Path, seconds: float = 3.0, period: float = 1 / 30) -> None:
    """A gentle left turn of Nigel as a car logs it: odom.csv (stamp, px, py, yaw, speed) and cmd.csv (stamp,
    throttle, steer)."""
    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(round(seconds / period)) * period
    yaw = 0.3 * t
    odom = {"stamp": t, "px": 0.2 * np.sin(yaw) / 0.3, "py": 0.2 * (1 - np.cos(yaw)) / 0.3, "yaw": yaw}
    pd.DataFrame({**odom, "speed": np.full_like(t, 0.2)}).to_csv(folder / "odom.csv", index=False)
    cmd = {"stamp": t, "throttle": np.full_like(t, 0.7), "steer": np.full_like(t, 0.2)}
    pd.DataFrame(cmd).to_csv(folder / "cmd.csv", index=False)


@pytest.fixture
def logs(tmp_path: Path) -> Path:
    """Two runs' logs and their mapping in tmp_path/logs."""
    root = tmp_path / "logs"
    for k in range(2):
        _write_run(root / f"measurement_{k}")
    (root / "mapping.toml").write_text(MAPPING)
    return root


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def earlier(logs: Path, tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    """An earlier, good import of the logs' mapping in tmp_path/out, and its files' bytes."""
    out = tmp_path / "out"
    assert cli.main(["import", str(logs / "mapping.toml"), "--out", str(out)]) == 0
    assert len(load_dataset(out)) == 2
    return out, _snapshot(out)


def _refused(argv: list[str], needles: list[str], capsys) -> str:
    """Run ``testbed ARGV``: it exits 2 with one error line holding every needle (after any progress lines)."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith(f"testbed {argv[0]}: error: ")]
    assert len(errors) == 1 and err.strip().splitlines()[-1] == errors[0] and "Traceback" not in err, err
    assert all(needle in errors[0] for needle in needles), err
    return errors[0]


def _odom(logs: Path, k: int = 0) -> pd.DataFrame:
    return pd.read_csv(logs / f"measurement_{k}" / "odom.csv")


# (what to change, the words the one line must hold)
MAPPINGS = [
    pytest.param(MAPPING.replace("30.0", "inf"), ["'rate_hz' must be a number in (0, 10000] Hz, got inf"], id="inf"),
    pytest.param(MAPPING.replace("30.0", "1e12"), ["'rate_hz' must be a number in (0, 10000] Hz"], id="1e12"),
    pytest.param(MAPPING + 'units = "ms"\n', ["files[1]: 'units' must be a table signal -> unit", "'ms'"], id="units"),
    pytest.param(MAPPING + 'units = { steer = "deg" }\n', ["files[1].units: 'steer' = 'deg'"], id="unit-of-column"),
    pytest.param(MAPPING + 'units = { delta_cmd = "m" }\n', ["'delta_cmd' is an angle", "got 'm'"], id="unit-kind"),
    pytest.param(MAPPING + 'delimiter = ""\n', ["files[1]: 'delimiter' must be a non-empty string"], id="empty-sep"),
    pytest.param(MAPPING.replace('"throttle"', '["throttle"]'), ["files[1]: 'columns' must be a table"], id="list"),
    pytest.param(
        MAPPING.replace('tau = "throttle"', 'tau = "throttle", x = "stamp"'),
        ["signal 'x' is in two of its files", "odom.csv", "cmd.csv"],
        id="twice",
    ),
    pytest.param(MAPPING.replace('"measurement_*/cmd.csv"', '""'), ["files[1]: 'glob' must be a non-empty"], id="glob"),
]


@pytest.mark.parametrize(("text", "needles"), MAPPINGS)
def test_a_bad_mapping_exits_2_and_leaves_the_earlier_import(logs, earlier, text, needles, capsys) -> None:
    out, before = earlier
    (logs / "mapping.toml").write_text(text)
    _refused(["import", str(logs / "mapping.toml"), "--out", str(out)], needles, capsys)
    assert _snapshot(out) == before


def _header_only(logs: Path) -> list[str]:
    (logs / "measurement_1" / "cmd.csv").write_text("stamp,throttle,steer\n")
    return [f"{logs / 'measurement_1' / 'cmd.csv'}: 0 data rows"]


def _stamp_jump(logs: Path) -> list[str]:
    odom = _odom(logs)
    odom.loc[len(odom) - 1, "stamp"] = 1e9  # the last stamp of a log jumps to 1e9 s
    odom.to_csv(logs / "measurement_0" / "odom.csv", index=False)
    return ["odom.csv: field 't': a gap of 1e+09 s between rows 88 and 89", "split it into two runs"]


def _huge_steer(logs: Path) -> list[str]:
    cmd = pd.read_csv(logs / "measurement_1" / "cmd.csv")
    cmd.loc[5, "steer"] = 1e308
    cmd.to_csv(logs / "measurement_1" / "cmd.csv", index=False)
    limit = 2 * vehicle.NIGEL.steer_max_rad
    return [f"cmd.csv: field 'delta_cmd': 1e+308 at row 5 is outside ±{limit:.6g}", "twice nigel's steering limit"]


def _mm_per_s(logs: Path) -> list[str]:
    odom = _odom(logs)
    odom["speed"] *= 1000  # mm/s, mapped without units
    odom.to_csv(logs / "measurement_0" / "odom.csv", index=False)
    return ["odom.csv: field 'v': 200 at row 0 is outside ±10", "ten times nigel's top speed"]


def _backwards(logs: Path) -> list[str]:
    odom = _odom(logs)
    odom.loc[10, "stamp"] = odom.loc[9, "stamp"]
    odom.to_csv(logs / "measurement_0" / "odom.csv", index=False)
    return ["odom.csv: field 't': time stamps must increase strictly (row 10 is not after 9)"]


def _too_long(logs: Path) -> list[str]:
    (logs / "mapping.toml").write_text(MAPPING.replace("30.0", "10000.0"))
    for k in range(2):  # 1400 s at 2 Hz: 14 million rows at 10 kHz
        _write_run(logs / f"measurement_{k}", seconds=1400.0, period=0.5)
    return ["run 'measurement_0'", f"more than {MAX_ROWS}", "lower 'rate_hz'"]


@pytest.mark.parametrize("spoil", [_header_only, _stamp_jump, _huge_steer, _mm_per_s, _backwards, _too_long])
def test_a_bad_log_exits_2_naming_the_file_and_leaves_the_earlier_import(logs, earlier, spoil, capsys) -> None:
    out, before = earlier
    needles = spoil(logs)
    _refused(["import", str(logs / "mapping.toml"), "--out", str(out)], needles, capsys)
    assert _snapshot(out) == before


def test_a_folder_the_topic_glob_matches_must_be_a_bag(tmp_path: Path, capsys) -> None:
    (tmp_path / "bags" / "run_a").mkdir(parents=True)
    (tmp_path / "bags" / "run_a" / "run_a_0.db3").write_bytes(b"SQLite format 3\x00")  # its metadata.yaml lost
    (tmp_path / "bags" / "notes.txt").write_text("a file beside the bags is not one")
    mapping = tmp_path / "mapping.toml"
    mapping.write_text('[[files]]\nglob = "bags/*"\ntopic = "/odom"\ncolumns = { x = "pose.pose.position.x" }\n')
    needles = [f"{tmp_path / 'bags' / 'run_a'} is a folder but no ROS 2 bag (it holds no metadata.yaml)"]
    _refused(["import", str(mapping), "--out", str(tmp_path / "out")], needles, capsys)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("wheelbase_m = 0.1415", "wheelbase_m = 1000000.0"), "'wheelbase_m' must be in (0, 20] m, got 1000000.0"),
        (("yaw_inertia_kgm2 = 0.0194", "yaw_inertia_kgm2 = 1e-30"), "'yaw_inertia_kgm2' 1e-30 kg m² gives a radius"),
    ],
)
def test_an_impossible_vehicle_file_exits_2_naming_the_field(logs, earlier, change, field, capsys) -> None:
    out, before = earlier
    text = vehicle.NIGEL.to_toml()
    assert change[0] in text
    (logs / "car.toml").write_text(text.replace(*change))
    (logs / "mapping.toml").write_text(MAPPING.replace('vehicle = "nigel"', 'vehicle = "car.toml"'))
    _refused(
        ["import", str(logs / "mapping.toml"), "--out", str(out)], [f"vehicle file {logs / 'car.toml'}", field], capsys
    )
    assert _snapshot(out) == before


def test_a_dataset_being_written_is_refused_until_its_writer_ends(logs, earlier, capsys) -> None:
    out, _ = earlier
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["runs"].append({"run_id": "measurement_2", "status": "pending", "file": "data/measurement_2.parquet"})
    (out / "manifest.json").write_text(json.dumps(manifest))  # a campaign's manifest while its third run is made
    hold = (
        "import sys, time\nfrom testbed.locks import FolderLock\n"
        "with FolderLock(sys.argv[1], 'testbed campaign spec.toml'):\n"
        "    print('held', flush=True)\n    time.sleep(60)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        needles = ["the campaign is still being written (2 of 3 runs done)", f"PID {holder.pid}", "campaign spec.toml"]
        _refused(["dataset", str(out)], needles, capsys)
        _refused(
            ["fit", str(out), "--lifting", "lie", "--split", "run", "--out", str(out.parent / "m.npz")], needles, capsys
        )
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    assert not (out.parent / "m.npz").exists()
    assert (out / LOCK_NAME).is_file()  # what a killed writer leaves: no longer held, so the finished runs read
    assert len(load_dataset(out)) == 2


def test_an_out_holding_another_dataset_is_refused(logs, earlier, tmp_path: Path, capsys) -> None:
    out, before = earlier
    manifest = json.loads((out / "manifest.json").read_text())
    campaign = tmp_path / "campaign"
    (campaign / "data").mkdir(parents=True)
    (campaign / "manifest.json").write_text(json.dumps({**manifest, "name": "table1", "spec": {"seed": 1}}))
    _refused(
        ["import", str(logs / "mapping.toml"), "--out", str(campaign)],
        ["holds the dataset of campaign 'table1'"],
        capsys,
    )
    loose = tmp_path / "loose"
    (loose / "data").mkdir(parents=True)
    (loose / "data" / "run.parquet").write_bytes((out / "data" / "measurement_0.parquet").read_bytes())
    _refused(["import", str(logs / "mapping.toml"), "--out", str(loose)], ["holds run files (data/*.parquet)"], capsys)
    other = logs / "other.toml"
    other.write_text(MAPPING)
    _refused(
        ["import", str(other), "--out", str(out)],
        [f"holds the import of mapping {(logs / 'mapping.toml').resolve()}"],
        capsys,
    )
    assert _snapshot(out) == before


def test_a_reimport_replaces_what_it_reads_again_and_keeps_the_rest(logs, earlier) -> None:
    out, before = earlier
    (logs / "mapping.toml").write_text(MAPPING.replace("measurement_*", "measurement_1"))
    assert cli.main(["import", str(logs / "mapping.toml"), "--out", str(out)]) == 0
    assert sorted(r.run_id for r in load_dataset(out)) == ["measurement_0", "measurement_1"]
    assert _snapshot(out)["data/measurement_0.parquet"] == before["data/measurement_0.parquet"]


def test_a_failure_while_writing_leaves_the_earlier_import(logs, earlier, monkeypatch) -> None:
    out, before = earlier
    _write_run(logs / "measurement_2")
    written = []

    def full_disk(self, path):
        if written:
            raise OSError(28, "No space left on device")
        written.append(path)
        return original(self, path)

    original = importer.Trajectory.to_parquet
    monkeypatch.setattr(importer.Trajectory, "to_parquet", full_disk)
    with pytest.raises(OSError, match="No space left"):
        importer.import_logs(logs / "mapping.toml", out)
    assert _snapshot(out) == before


def test_an_absolute_glob_imports_as_its_relative_one(logs, earlier, tmp_path: Path) -> None:
    out, _ = earlier
    elsewhere = tmp_path / "mappings" / "abs.toml"  # the mapping outside the logs' folder
    elsewhere.parent.mkdir()
    elsewhere.write_text(MAPPING.replace('"measurement_*', f'"{logs}/measurement_*'))
    assert cli.main(["import", str(elsewhere), "--out", str(tmp_path / "abs")]) == 0
    relative, absolute = load_dataset(out), load_dataset(tmp_path / "abs")
    assert [r.run_id for r in absolute] == [r.run_id for r in relative] == ["measurement_0", "measurement_1"]
    for a, b in zip(absolute, relative, strict=True):
        np.testing.assert_array_equal(a.states, b.states)


@pytest.mark.parametrize("delimiter", ["||", " ; ", "\t"])
def test_a_delimiter_of_any_length_is_read_literally(logs, earlier, tmp_path: Path, delimiter: str) -> None:
    out, _ = earlier
    for k in range(2):
        for name in ("odom.csv", "cmd.csv"):
            path = logs / f"measurement_{k}" / name
            frame = pd.read_csv(path)
            rows = [list(frame), *frame.to_numpy().tolist()]
            path.write_text("\n".join(delimiter.join(map(str, row)) for row in rows) + "\n")
    text = MAPPING.replace('cmd.csv"\n', f'cmd.csv"\ndelimiter = {json.dumps(delimiter)}\n')
    text = text.replace('odom.csv"\n', f'odom.csv"\ndelimiter = {json.dumps(delimiter)}\n')
    (logs / "mapping.toml").write_text(text)
    assert cli.main(["import", str(logs / "mapping.toml"), "--out", str(tmp_path / "sep")]) == 0
    for a, b in zip(load_dataset(tmp_path / "sep"), load_dataset(out), strict=True):
        np.testing.assert_allclose(a.states, b.states, rtol=1e-15)
        np.testing.assert_allclose(a.inputs, b.inputs, rtol=1e-15)
    assert math.isclose(load_dataset(tmp_path / "sep").dt, 1 / 30)

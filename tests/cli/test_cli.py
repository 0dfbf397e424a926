"""The `simulate` and `dataset` commands end to end, and their bad input: exit 2, one line, no traceback."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from testbed import Trajectory
from testbed.cli import main as cli


@pytest.fixture(scope="module")
def run_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sim") / "slalom.parquet"
    status = cli.main(
        [
            "simulate",
            "--maneuver",
            "slalom",
            "--param",
            "tau=0.6",
            "--param",
            "delta=0.3142",
            "--duration",
            "4",
            "--out",
            str(path),
            "--json",
        ]
    )
    assert status == 0
    return path


def test_simulate_writes_a_valid_run_file(run_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = Trajectory.from_parquet(run_file)
    assert len(run.t) == 120 and run.dt == pytest.approx(1 / 30)
    assert run.meta["maneuver"] == "slalom" and run.meta["params"]["tau"] == 0.6
    assert run.meta["plant"] == "nigel" and len(run.meta["model_hash"]) == 64
    assert cli.main(["dataset", str(run_file), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["runs"] == 1 and summary["maneuvers"]["slalom"]["runs"] == 1


def test_simulate_replays_an_inputs_file_on_another_plant(run_file: Path, tmp_path: Path) -> None:
    run = Trajectory.from_parquet(run_file)
    csv = tmp_path / "inputs.csv"
    pd.DataFrame({"t": run.t, "tau": run.inputs[:, 0], "delta_cmd": run.inputs[:, 1]}).to_csv(csv, index=False)
    out = tmp_path / "replay.parquet"
    assert cli.main(["simulate", "--inputs", str(csv), "--plant", "kinematic-bicycle", "--out", str(out)]) == 0
    replay = Trajectory.from_parquet(out)
    np.testing.assert_allclose(replay.inputs, run.inputs, atol=1e-15)
    assert replay.meta["plant"] == "kinematic-bicycle"


def test_simulate_inputs_take_the_vehicles_drive_name_and_refuse_the_other_kind(tmp_path: Path, exits_2) -> None:
    csv = tmp_path / "speed.csv"
    pd.DataFrame({"t": [0.0, 1.0], "speed_cmd": [1.0, 2.0], "delta_cmd": [0.1, 0.0]}).to_csv(csv, index=False)
    out = tmp_path / "f1.parquet"
    argv = ["simulate", "--plant", "dynamic-bicycle", "--vehicle", "f1tenth", "--inputs", csv, "--duration", "2"]
    assert cli.main([str(a) for a in [*argv, "--out", out]]) == 0
    run = Trajectory.from_parquet(out)
    assert run.inputs[0].tolist() == [1.0, 0.1] and run.inputs[-1].tolist() == [2.0, 0.0]
    exits_2(
        ["simulate", "--plant", "dynamic-bicycle", "--inputs", csv, "--out", tmp_path / "n.parquet"],
        "column 'speed_cmd' is a speed command, but vehicle nigel takes 'tau'",
    )
    both = tmp_path / "both.csv"
    pd.DataFrame({"t": [0.0], "tau": [0.5], "speed_cmd": [1.0], "delta_cmd": [0.0]}).to_csv(both, index=False)
    exits_2(["simulate", "--inputs", both, "--out", tmp_path / "b.parquet"], "give one drive input, not both")
    assert not (tmp_path / "n.parquet").exists() and not (tmp_path / "b.parquet").exists()


def _damage(source: Path, folder: Path, how: str) -> Path:
    path = folder / f"{how}.parquet"
    table = pq.read_table(source)
    if how == "missing-column":
        pq.write_table(table.drop(["omega"]), path)
    elif how == "nan":
        values = table.column("v").to_numpy().copy()
        values[7] = np.nan
        pq.write_table(table.set_column(table.schema.get_field_index("v"), "v", pa.array(values)), path)
    elif how == "truncated":
        path.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    elif how == "int-time":
        t = pa.array(np.arange(table.num_rows, dtype=np.int64))
        pq.write_table(table.set_column(0, "t", t), path)
    return path


@pytest.mark.parametrize(
    ("how", "needle"),
    [
        ("missing-column", "column 'omega': missing"),
        ("nan", "column 'v': non-finite value nan at row 7"),
        ("truncated", "not a readable Parquet file"),
        ("int-time", "column 't': dtype int64, expected float64"),
    ],
)
def test_damaged_parquet_exits_2_naming_file_and_column(
    run_file: Path, tmp_path: Path, how: str, needle: str, exits_2
) -> None:
    damaged = _damage(run_file, tmp_path, how)
    exits_2(["dataset", damaged], needle, str(damaged))


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (
            ["simulate", "--maneuver", "skidpad", "--param", "tau=3", "--out", "x.parquet"],
            "'tau' must be in [-1.0, 1.0]",
        ),
        (
            ["simulate", "--maneuver", "skidpad", "--duration", "-1", "--out", "x.parquet"],
            "'duration_s' must be a positive number",
        ),
        (["simulate", "--maneuver", "skidpad", "--out", "x.csv"], "--out must name a .parquet file"),
        (["simulate", "--inputs", "missing.csv", "--out", "x.parquet"], "missing.csv: no such file"),
        (["simulate", "--maneuver", "donut", "--out", "x.parquet"], "invalid choice: 'donut'"),
        (["simulate", "--maneuver", "eight", "--param", "speed=1", "--out", "x.parquet"], "unknown key 'speed'"),
        (["dataset", "no/such/dir"], "no/such/dir"),
    ],
)
def test_bad_simulate_and_dataset_input_exits_2(argv: list[str], needle: str, tmp_path: Path, exits_2) -> None:
    exits_2(argv, needle, cwd=tmp_path)
    assert list(tmp_path.iterdir()) == [], "nothing written"
    assert not list(tmp_path.iterdir()), "nothing is written on bad input"

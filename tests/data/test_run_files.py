"""Run files and frames describe themselves: every row names its run and maneuver, frames carry the maneuver's
parameters, each column's unit is in the Parquet schema, the docs list every column, and files written before
any of that still load."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from testbed.data.dataset import Dataset, load_dataset
from testbed.data.trajectory import (
    COLUMNS,
    ESTIMATE_COLUMNS,
    FIELDS,
    IDENTITY_COLUMNS,
    TRUE_COLUMNS,
    Trajectory,
    write_parquet,
)
from tests.support.paths import GOLDENS, REPO

OLD_FILE = GOLDENS / "skidpad_before_identity_columns.parquet"
"""``data/skidpad_tau0.4_delta0.2094_ccw.parquet`` of ``testbed campaign quick`` as the code wrote it before run
files had ``run_id`` and ``maneuver`` columns and units (at e2c1507)."""


def run(run_id: str, maneuver: str, params: dict, *, n: int = 30, speed: bool = False) -> Trajectory:
    """A run of ``n`` steps at 30 Hz with distinct values in every column (its vy too)."""
    rng = np.random.default_rng(len(run_id))
    t = np.arange(n) / 30.0
    meta = {"run_id": run_id, "maneuver": maneuver, "params": params, "seed": 3}
    if speed:
        meta["vehicle"] = {"actuation": "speed"}
    return Trajectory(t, rng.normal(size=(n, 6)), rng.normal(size=(n, 2)), meta, vy=rng.normal(size=n))


def skidpads() -> list[Trajectory]:
    return [
        run("skid-ccw", "skidpad", {"tau": 0.4, "delta": 0.2094, "direction": "ccw"}),
        run("skid-cw", "skidpad", {"tau": 0.4, "delta": 0.2094, "direction": "cw"}, n=20),
        run("straight", "straight", {"tau": 0.6}, n=10),
    ]


def test_the_runs_frames_concatenate_into_one_that_tells_them_apart() -> None:
    runs = skidpads()
    frame = pd.concat([r.to_pandas() for r in runs], ignore_index=True)
    logged = [*COLUMNS, "vy"]
    assert list(frame.columns) == [*logged, *IDENTITY_COLUMNS, "param_tau", "param_delta", "param_direction"]
    assert frame.groupby("run_id", sort=False).size().to_dict() == {"skid-ccw": 30, "skid-cw": 20, "straight": 10}
    assert frame.groupby("maneuver").size().to_dict() == {"skidpad": 50, "straight": 10}
    by_run = frame.groupby("run_id")
    assert by_run["param_tau"].first().to_dict() == {"skid-ccw": 0.4, "skid-cw": 0.4, "straight": 0.6}
    directions = by_run["param_direction"].first()
    assert directions[["skid-ccw", "skid-cw"]].tolist() == ["ccw", "cw"]
    assert pd.isna(directions["straight"]) and pd.isna(by_run["param_delta"].first()["straight"])  # no such parameter
    for r in runs:  # every run's own rows hold its own signals, vy included
        rows = frame[frame["run_id"] == r.run_id]
        np.testing.assert_array_equal(rows[list(COLUMNS)].to_numpy(), r.rows())
        np.testing.assert_array_equal(rows["vy"].to_numpy(), r.vy)


def test_a_datasets_frame_is_its_runs_frames_end_to_end() -> None:
    runs = [*skidpads(), dataclasses.replace(run("real", "real-log", {}), truth=np.zeros((30, 7)))]
    frame = Dataset(tuple(runs)).to_pandas()
    own = [r.to_pandas() for r in runs]
    assert list(frame.columns[:2]) == list(IDENTITY_COLUMNS)
    assert list(frame.columns[2 : 2 + len(COLUMNS)]) == list(COLUMNS)
    assert [c for c in frame.columns if c.startswith("param_")] == ["param_tau", "param_delta", "param_direction"]
    assert {"vy", *TRUE_COLUMNS, "true_vy"} <= set(frame.columns)
    start = 0
    for r, expected in zip(runs, own, strict=True):
        rows = frame.iloc[start : start + len(r.t)]
        start += len(r.t)
        assert set(rows["run_id"]) == {r.run_id}
        for column in frame.columns:
            if column in expected:
                assert rows[column].tolist() == expected[column].tolist(), (r.run_id, column)
            else:  # a column the run does not have: NaN, or None among strings
                assert rows[column].isna().all(), (r.run_id, column)
    assert start == len(frame)


def test_parameters_that_are_not_scalars_become_their_json() -> None:
    frame = run("odd", "replay", {"path": "in.csv", "gains": [1, 2], "on": True}).to_pandas()
    assert frame["param_gains"].iloc[0] == "[1, 2]" and frame["param_path"].iloc[0] == "in.csv"
    assert frame["param_on"].dtype == bool


def test_every_column_of_a_run_file_has_its_unit_in_the_schema(tmp_path: Path) -> None:
    measured = skidpads()[0]
    measured = dataclasses.replace(measured, truth=np.zeros((30, 7)), estimates=np.zeros((30, 6)))
    paths = [
        measured.to_parquet(tmp_path / "realism.parquet"),
        run("fast", "straight", {"tau": 0.5}, speed=True).to_parquet(tmp_path / "speed.parquet"),
    ]
    expected = {"t": "s", "x": "m", "y": "m", "theta": "rad", "v": "m/s", "omega": "rad/s", "delta": "rad"}
    expected |= {"tau": "1", "speed_cmd": "m/s", "delta_cmd": "rad", "vy": "m/s", "true_vy": "m/s"}
    expected |= {"true_t": "s", "true_theta": "rad", "est_x": "m", "est_omega": "rad/s"}
    seen = set()
    for path in paths:
        schema = pq.read_schema(path)
        for field in schema:
            seen.add(field.name)
            metadata = field.metadata or {}
            assert metadata.get(b"description"), field.name
            if field.name in IDENTITY_COLUMNS:
                assert b"unit" not in metadata and str(field.type) == "string", field.name
            else:
                assert metadata[b"unit"] == FIELDS[field.name][b"unit"], field.name
        assert schema.field("x").metadata[b"unit"] == b"m"
    assert set(expected) <= seen
    assert {name: FIELDS[name][b"unit"].decode() for name in expected} == expected
    assert {*ESTIMATE_COLUMNS, *TRUE_COLUMNS} <= seen


def test_the_docs_list_every_column_with_its_unit() -> None:
    text = (REPO / "docs" / "campaigns.md").read_text()
    table = dict(re.findall(r"^\| `(\w+)` \| ([^|]+?) \|", text, flags=re.MULTILINE))
    plain = [name for name in FIELDS if not name.startswith(("true_", "est_"))]
    assert set(plain) <= set(table), set(plain) - set(table)
    for name in plain:
        unit = FIELDS[name].get(b"unit", b"\xe2\x80\x93").decode()  # an en dash for the strings
        assert table[name] == unit, name
    for name in FIELDS:
        if name.startswith(("true_", "est_")):
            assert name in text, name


def test_a_folder_of_run_files_read_with_pandas_tells_the_runs_apart(tmp_path: Path) -> None:
    runs = skidpads()
    for r in runs:
        r.to_parquet(tmp_path / "data" / f"{r.run_id}.parquet")
    rows = pd.read_parquet(tmp_path / "data")
    assert sorted(rows["run_id"].unique()) == sorted(r.run_id for r in runs)
    for r in runs:
        mine = rows[rows["run_id"] == r.run_id]
        assert set(mine["maneuver"]) == {r.maneuver}
        np.testing.assert_array_equal(mine[list(COLUMNS)].to_numpy(), r.rows())


def test_the_files_identity_columns_follow_its_metadata(tmp_path: Path) -> None:
    r = skidpads()[0]
    stale = r.to_pandas().assign(run_id="stale", extra=1.0)  # e.g. a tracking run's frame, renamed by its job
    path = write_parquet(tmp_path / "renamed.parquet", stale, {**r.meta, "run_id": "job-1"})
    table = pq.read_table(path)
    assert table.column_names[-2:] == list(IDENTITY_COLUMNS)
    assert set(table.column("run_id").to_pylist()) == {"job-1"} and set(table.column("maneuver").to_pylist()) == {
        "skidpad"
    }
    assert pq.read_schema(path).field("extra").metadata is None  # a column the data stage does not know
    anonymous = dataclasses.replace(r, meta={"seed": 1}).to_parquet(tmp_path / "mystery.parquet")
    assert set(pd.read_parquet(anonymous)["run_id"]) == {"mystery"} and set(pd.read_parquet(anonymous)["maneuver"]) == {
        "unknown"
    }
    loaded = load_dataset(anonymous)
    assert loaded.run_ids == ("mystery",) and loaded.maneuvers == ("unknown",)  # as the file's column says


def test_a_file_written_before_identity_columns_and_units_loads_alike(tmp_path: Path) -> None:
    schema = pq.read_schema(OLD_FILE)
    assert "run_id" not in schema.names and schema.field("x").metadata is None, "the fixture is an old file"
    old = Trajectory.from_parquet(OLD_FILE)
    assert old.run_id == "skidpad_tau0.4_delta0.2094_ccw" and old.vy is not None
    frame = old.to_pandas()
    assert set(frame["run_id"]) == {old.run_id} and set(frame["param_direction"]) == {"ccw"}
    rewritten = Trajectory.from_parquet(old.to_parquet(tmp_path / "data" / OLD_FILE.name))
    np.testing.assert_array_equal(rewritten.rows(), old.rows())
    np.testing.assert_array_equal(rewritten.vy, old.vy)
    assert rewritten.meta == old.meta == json.loads(schema.metadata[b"testbed"])
    new = pq.read_table(tmp_path / "data" / OLD_FILE.name)
    before = pq.read_table(OLD_FILE)
    assert new.column_names == [*before.column_names, *IDENTITY_COLUMNS]
    for column in before.column_names:  # the numbers are the same bytes
        assert new.column(column).to_numpy().tobytes() == before.column(column).to_numpy().tobytes(), column
    both = load_dataset(OLD_FILE, run("other", "straight", {"tau": 0.4}).to_parquet(tmp_path / "other.parquet"))
    assert both.run_ids == (old.run_id, "other")


@pytest.mark.parametrize("source", ["old", "new"])
def test_run_files_of_either_age_load_with_their_metadatas_identity(source: str, tmp_path: Path) -> None:
    path = OLD_FILE if source == "old" else Trajectory.from_parquet(OLD_FILE).to_parquet(tmp_path / OLD_FILE.name)
    dataset = load_dataset(path)
    assert dataset.run_ids == ("skidpad_tau0.4_delta0.2094_ccw",) and dataset.maneuvers == ("skidpad",)
    assert dataset.to_pandas()["param_tau"].unique().tolist() == [0.4]

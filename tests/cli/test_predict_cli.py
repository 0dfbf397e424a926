"""``testbed predict`` (``testbed.cli.commands.predict.run``) on imported logs: a Parquet file whose first row is the
logged state, a figure and a recording per run; JSON and text reports that agree with the files; ``--no-rrd`` writes
no recording and loads no Rerun; bad input raises the documented error naming what is wrong and writes nothing, and
through ``testbed predict`` exits 2 in one line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from testbed.cli import main as cli
from testbed.cli.commands.predict import run as predict
from testbed.data.dataset import load_dataset
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.errors import ConfigError, DataError
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import lift_state
from testbed.plants.registry import make_plant
from tests.support.cli import run_json

MANEUVERS = [("skidpad", {"tau": 0.6, "delta": 0.3}), ("slalom", {"tau": 0.8}), ("straight", {"tau": 0.5})]


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 5 s kinematic-bicycle runs logged as a real car would (headerless x, y, wrapped theta, v and the
    inputs, CSV at 30 Hz) and brought in with ``testbed import``: the campaign folder (its manifest, its run files
    in ``data/``)."""
    root = tmp_path_factory.mktemp("logs")
    for k, (name, params) in enumerate(MANEUVERS):
        run = simulate(make_plant("kinematic-bicycle"), make_maneuver(name, params), duration_s=5.0, seed=k)
        folder = root / f"measurement_{k}"
        folder.mkdir()
        wrapped = np.remainder(run.states[:, 2] + math.pi, math.tau) - math.pi
        states = np.column_stack([run.states[:, 0], run.states[:, 1], wrapped, run.states[:, 3]])
        pd.DataFrame(states).to_csv(folder / "trajectory.csv", header=False, index=False)
        pd.DataFrame(run.inputs).to_csv(folder / "input.csv", header=False, index=False)
    (root / "mapping.toml").write_text(
        'vehicle = "nigel"\nrate_hz = 30.0\n[[files]]\nglob = "measurement_*/trajectory.csv"\nheader = false\n'
        'columns = ["x", "y", "theta", "v"]\n[[files]]\nglob = "measurement_*/input.csv"\nheader = false\n'
        'columns = ["tau", "delta_cmd"]\n'
    )
    assert cli.main(["import", str(root / "mapping.toml"), "--out", str(root / "data")]) == 0
    return root / "data"


@pytest.fixture(scope="module")
def model(imported: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ``lie`` model with bilinear inputs fitted on the imported runs."""
    path = tmp_path_factory.mktemp("model") / "lie.npz"
    KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(inputs="bilinear")).fit(load_dataset(imported)).save(path)
    return path


def args(model: Path, runs: list, out: Path, **options: object) -> argparse.Namespace:
    settings = {"horizon": 1.0, "every": None, "no_rrd": False, "json": False} | options
    return argparse.Namespace(model=str(model), runs=[str(r) for r in runs], out=str(out), **settings)


def test_each_run_gets_its_files_and_the_first_row_is_the_logged_state(model, imported, tmp_path, capsys) -> None:
    assert predict(args(model, [imported], tmp_path / "out")) == 0
    lines = capsys.readouterr().out.splitlines()
    data = load_dataset(imported)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        f"{r}.prediction.{suffix}" for r in data.run_ids for suffix in ("parquet", "png", "rrd")
    )
    for run, line in zip(data, lines, strict=False):
        table = pq.read_table(tmp_path / "out" / f"{run.run_id}.prediction.parquet")
        assert all(field.metadata and b"unit" in field.metadata for field in table.schema)
        frame = table.to_pandas()
        first, logged = frame.iloc[0], lift_state(run.states[0])
        np.testing.assert_array_equal(first[["x", "y", "theta", "v", "delta"]].to_numpy(float), logged)
        np.testing.assert_array_equal(
            first[["x_logged", "y_logged", "theta_logged", "v_logged", "delta_logged"]], logged
        )
        assert first["position_error"] == 0.0 and first["t"] == run.t[0]
        at_horizon = frame.loc[frame.step == 30, "position_error"] * 1e3
        assert line == (
            f"{run.run_id}: {len(at_horizon)} windows of 1 s (30 steps) every 1 s: position error at the horizon mean "
            f"{at_horizon.mean():.3g} mm, max {at_horizon.max():.3g} mm"
        )
    assert lines[len(data)].startswith("(position error at the horizon: the distance between the predicted and")
    assert lines[-1].startswith("wrote ") and len(lines) == len(data) + 2


def test_json_reports_the_files_and_the_error_at_the_horizon(model, imported, tmp_path, capsys) -> None:
    run_file = imported / "data" / "measurement_1.parquet"  # one run file of the imported campaign
    options = {"horizon": 0.5, "every": 0.25, "json": True, "no_rrd": True}
    assert predict(args(model, [run_file], tmp_path / "out", **options)) == 0
    report = json.loads(capsys.readouterr().out)
    (entry,) = report["runs"]
    assert entry["run_id"] == "measurement_1" and (entry["horizon_steps"], entry["every_steps"]) == (15, 8)
    parquet = tmp_path / "out" / "measurement_1.prediction.parquet"
    assert report["files"] == entry["files"] == [str(parquet), str(tmp_path / "out" / "measurement_1.prediction.png")]
    frame = pd.read_parquet(parquet)
    at_horizon = frame.loc[frame.step == 15, "position_error"]
    assert entry["windows"] == len(at_horizon) == frame.window.nunique()
    assert entry["position_error_at_horizon_m"] == pytest.approx({"mean": at_horizon.mean(), "max": at_horizon.max()})
    meta = json.loads(pq.read_schema(parquet).metadata[b"testbed"])
    assert meta["model"] == str(model) and meta["run_file"] == str(run_file) and meta["every_steps"] == 8


def test_no_rrd_loads_no_rerun(model, imported, tmp_path) -> None:
    code = (
        "import argparse, sys; from testbed.cli.commands.predict import run; "
        f"run(argparse.Namespace(model={str(model)!r}, runs=[{str(imported)!r}], out={str(tmp_path)!r}, horizon=1.0, "
        "every=None, no_rrd=True, json=True)); print(sorted(m for m in sys.modules if m.split('.')[0] == 'rerun'))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.splitlines()[-1] == "[]"
    assert not list(tmp_path.glob("*.rrd")) and len(list(tmp_path.glob("*.png"))) == 3


@pytest.fixture(scope="module")
def slow_model(imported: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same model fitted on the runs at 15 Hz (every time doubled)."""
    runs = [
        dataclasses.replace(r, t=2.0 * r.t, meta={**r.meta, "nominal_period_s": 2.0 / 30})
        for r in load_dataset(imported)
    ]
    path = tmp_path_factory.mktemp("slow") / "slow.npz"
    KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(inputs="bilinear")).fit(runs).save(path)
    return path


@pytest.mark.parametrize(
    ("which", "options", "error", "needle"),
    [
        (
            "slow",
            {},
            DataError,
            "has sample period 0.0333333 s (30 Hz) but the model was fitted at 0.0666667 s (15 Hz)",
        ),
        ("model", {"horizon": 10.0}, ConfigError, "--horizon 10 s (300 steps) is longer than run 'measurement_0'"),
        ("model", {"horizon": 0.0}, ConfigError, "--horizon must be a positive number of seconds, got 0.0"),
        ("model", {"horizon": -1.0}, ConfigError, "--horizon must be a positive number of seconds, got -1.0"),
        ("model", {"every": -0.5}, ConfigError, "--every must be a positive number of seconds, got -0.5"),
        ("missing", {}, DataError, "missing.npz: no such file"),
        ("missing run", {}, DataError, "nowhere.parquet"),
    ],
)
def test_bad_input_names_what_is_wrong_and_writes_nothing(
    model, slow_model, imported, tmp_path, which, options, error, needle
) -> None:
    chosen = {"slow": slow_model, "model": model, "missing": tmp_path / "missing.npz", "missing run": model}[which]
    runs = [imported / "nowhere.parquet"] if which == "missing run" else [imported]
    with pytest.raises(error) as raised:
        predict(args(chosen, runs, tmp_path / "out", **options))
    assert needle in str(raised.value) and "\n" not in str(raised.value)
    assert not (tmp_path / "out").exists()


def test_the_command_line_runs_it(model, imported, tmp_path) -> None:
    report = run_json(["predict", model, imported, "--horizon", "0.5", "--out", tmp_path / "out", "--no-rrd"])
    assert [r["run_id"] for r in report["runs"]] == ["measurement_0", "measurement_1", "measurement_2"]
    assert all(r["horizon_steps"] == 15 == r["every_steps"] for r in report["runs"])
    assert sorted(report["files"]) == sorted(str(p) for p in (tmp_path / "out").iterdir())


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--horizon", "-2"], "--horizon must be a positive number of seconds, got -2.0"),
        (["--horizon", "20"], "is longer than run 'measurement_0'"),
        (["--every", "0"], "--every must be a positive number of seconds, got 0.0"),
    ],
)
def test_the_command_line_exits_2_in_one_line_and_writes_nothing(
    model, imported, tmp_path, exits_2, argv, needle
) -> None:
    exits_2(["predict", model, imported, "--out", tmp_path / "out", *argv], "testbed predict: error: ", needle)
    assert not (tmp_path / "out").exists()


def test_the_command_line_refuses_a_model_of_another_rate(slow_model, imported, tmp_path, exits_2) -> None:
    exits_2(["predict", slow_model, imported, "--out", tmp_path / "out"], "but the model was fitted at 0.0666667 s")
    assert not (tmp_path / "out").exists()

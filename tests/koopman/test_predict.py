"""Open-loop prediction windows (``testbed.koopman.predict``): the windows equal a plain loop of ``predict`` from each
window's logged state, start from the logged state exactly, tile the run by default; the Parquet file has a unit on
every column; the figure and the recording hold every window; a diverging model is reported, not an error; bad
horizons and runs of another rate are refused naming what is wrong."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from matplotlib.image import imread

from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.errors import ConfigError, DataError
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.predict import METADATA_KEY, columns, predict_run
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import lift_state
from testbed.outputs.predicted_windows import predicted_windows_figure
from testbed.outputs.rerun.predicted_windows import PREDICTION_PATHS, record_predicted_windows
from testbed.outputs.rerun.rrd_files import read_recording
from testbed.plants.registry import make_plant


@pytest.fixture(scope="module")
def runs() -> list:
    """Three 6 s kinematic-bicycle runs at 30 Hz (180 samples), with run ids."""
    out = []
    for k, (name, params) in enumerate(
        [("skidpad", {"tau": 0.6, "delta": 0.3}), ("slalom", {"tau": 0.8}), ("straight", {"tau": 0.5})]
    ):
        run = simulate(make_plant("kinematic-bicycle"), make_maneuver(name, params), duration_s=6.0, seed=k)
        out.append(dataclasses.replace(run, meta={**run.meta, "run_id": f"{name}_{k}", "maneuver": name}))
    return out


@pytest.fixture(scope="module")
def model(runs: list) -> KoopmanEDMDc:
    return KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(inputs="bilinear")).fit(runs)


def test_windows_equal_a_loop_of_predict_from_each_logged_state(model: KoopmanEDMDc, runs: list) -> None:
    run = runs[1]
    prediction = predict_run(model, run, horizon_s=1.0, every_s=0.5)
    assert (prediction.steps, prediction.stride) == (30, 15)
    n = len(run.t)
    np.testing.assert_array_equal(prediction.start, np.arange(0, n - 30, 15))
    x = lift_state(run.states)
    for k, start in enumerate(prediction.start):
        expected = model.predict(x[start], run.inputs[start : start + 30])
        np.testing.assert_allclose(prediction.predicted[k], expected, rtol=1e-9, atol=1e-9)  # batched BLAS
        np.testing.assert_array_equal(prediction.logged[k], x[start : start + 31])
        np.testing.assert_array_equal(prediction.t[k], run.t[start : start + 31])
    # C is a selection (the lie dictionary starts with the state): every window starts at the logged state exactly
    np.testing.assert_array_equal(prediction.predicted[:, 0], x[prediction.start])
    np.testing.assert_array_equal(prediction.position_error()[:, 0], 0.0)


def test_by_default_the_windows_tile_the_run(model: KoopmanEDMDc, runs: list) -> None:
    prediction = predict_run(model, runs[0], horizon_s=1.0)
    assert prediction.every_s == pytest.approx(1.0)
    assert prediction.windows == (len(runs[0].t) - 1) // 30
    np.testing.assert_array_equal(prediction.t[1:, 0], prediction.t[:-1, -1])  # each window's end is the next's start
    error = prediction.horizon_error()
    summary = prediction.summary()
    assert summary["position_error_at_horizon_m"] == {"mean": float(np.mean(error)), "max": float(np.max(error))}
    assert summary["windows"] == prediction.windows and summary["diverged_windows"] == 0
    assert 0 < np.max(error) < 0.05  # a model of this car: millimetres after 1 s, not a run's length


def test_horizons_are_rounded_to_whole_steps(model: KoopmanEDMDc, runs: list) -> None:
    prediction = predict_run(model, runs[0], horizon_s=0.51, every_s=0.049)
    assert (prediction.steps, prediction.stride) == (15, 1)
    assert prediction.horizon_s == pytest.approx(0.5)


def test_parquet_has_a_unit_on_every_column_and_a_row_per_window_step(
    model: KoopmanEDMDc, runs: list, tmp_path
) -> None:
    prediction = predict_run(model, runs[2], horizon_s=0.5)
    path = prediction.to_parquet(tmp_path / "p.parquet", meta={"model": "m.npz"})
    table = pq.read_table(path)
    assert table.column_names == list(columns())
    for field in table.schema:
        assert field.metadata[b"unit"] == columns()[field.name][0].encode(), field.name
    assert {f.name: f.metadata[b"unit"] for f in table.schema}["x_logged"] == b"m"
    frame = table.to_pandas()
    assert len(frame) == prediction.windows * (prediction.steps + 1)
    first = frame.iloc[0]
    logged = lift_state(runs[2].states[0])
    for i, name in enumerate(("x", "y", "theta", "v", "delta")):
        assert first[name] == logged[i] and first[f"{name}_logged"] == logged[i]
    np.testing.assert_array_equal(frame["position_error"], np.hypot(frame.x - frame.x_logged, frame.y - frame.y_logged))
    about = json.loads(table.schema.metadata[METADATA_KEY])
    assert about["model"] == "m.npz" and about["run_id"] == "straight_2" and about["horizon_steps"] == 15


def test_figure_and_recording_hold_every_window(model: KoopmanEDMDc, runs: list, tmp_path) -> None:
    run = runs[1]
    prediction = predict_run(model, run, horizon_s=1.0)
    image = imread(predicted_windows_figure(run, prediction, tmp_path / "p.png", model_label="lie+bilinear"))
    assert image.shape[0] > 400 and image.shape[1] > 1000
    rows = read_recording(record_predicted_windows(run, prediction, tmp_path / "p.rrd", model_label="lie+bilinear"))
    for k in range(prediction.windows):
        assert rows[PREDICTION_PATHS.window(k)] == prediction.steps + 1
        assert rows[PREDICTION_PATHS.window_error(k)] == prediction.steps + 1
    assert PREDICTION_PATHS.window(prediction.windows) not in rows
    assert rows[PREDICTION_PATHS.logged_trail] == len(run.t)
    assert rows[PREDICTION_PATHS.horizon] == prediction.windows
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png", "p.rrd"]  # no temporary file left


def test_a_diverging_model_is_reported_and_still_drawn(model: KoopmanEDMDc, runs: list, tmp_path) -> None:
    unstable = copy.copy(model)
    unstable.A_ = model.A_ * 50.0
    prediction = predict_run(unstable, runs[0], horizon_s=1.0)
    summary = prediction.summary()
    assert summary["diverged_windows"] == prediction.windows
    assert summary["position_error_at_horizon_m"] == {"mean": None, "max": None}
    json.dumps(summary, allow_nan=False)
    predicted_windows_figure(runs[0], prediction, tmp_path / "p.png", model_label="unstable")
    rows = read_recording(record_predicted_windows(runs[0], prediction, tmp_path / "p.rrd", model_label="unstable"))
    assert 1 <= rows[PREDICTION_PATHS.window(0)] < prediction.steps + 1  # drawn up to its last finite step
    assert PREDICTION_PATHS.horizon not in rows


@pytest.mark.parametrize(
    ("horizon", "every", "needle"),
    [
        (0.0, None, "--horizon must be a positive number of seconds, got 0.0"),
        (-1.0, None, "--horizon must be a positive number of seconds"),
        (float("nan"), None, "--horizon must be a positive number of seconds, got nan"),
        (0.01, None, "--horizon 0.01 s is shorter than one sample period"),
        (1.0, 0.0, "--every must be a positive number of seconds"),
        (7.0, None, "--horizon 7 s (210 steps) is longer than run 'skidpad_0' (5.967 s, 180 samples)"),
    ],
)
def test_bad_horizons_are_config_errors_naming_the_option(
    model: KoopmanEDMDc, runs: list, horizon: float, every: float | None, needle: str
) -> None:
    with pytest.raises(ConfigError) as error:
        predict_run(model, runs[0], horizon_s=horizon, every_s=every)
    assert needle in str(error.value)


def test_a_run_at_another_rate_than_the_model_is_a_data_error(model: KoopmanEDMDc, runs: list) -> None:
    run = runs[0]
    slow = dataclasses.replace(run, t=run.t * 2.0, meta={k: v for k, v in run.meta.items() if k != "nominal_period_s"})
    with pytest.raises(DataError, match=r"run 'skidpad_0' has sample period 0.0666667 s \(15 Hz\) but the model was"):
        predict_run(model, slow, horizon_s=1.0)


def test_a_lateral_model_needs_the_run_s_lateral_velocity(runs: list) -> None:
    lateral = KoopmanEDMDc(make_dictionary("lie+lateral"), EDMDSettings(inputs="bilinear")).fit(runs)
    prediction = predict_run(lateral, runs[0], horizon_s=1.0)
    assert prediction.predicted.shape[-1] == 5 and lateral.n_state == 7
    with pytest.raises(DataError, match="no vy column"):
        predict_run(lateral, dataclasses.replace(runs[0], vy=None), horizon_s=1.0)

"""Rerun recordings: a streamed run verifies and reads back with one row per step on the documented
entity paths; recording a finished trajectory gives the same data; a run killed with SIGKILL leaves a
readable partial file; bad paths, bad arguments and bad files give the documented errors."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from testbed import ConfigError, DataError, MujocoPlant
from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.outputs.rerun.layout import PATHS, SIGNALS
from testbed.outputs.rerun.recording import RunRecorder, record_trajectory
from testbed.outputs.rerun.rrd_files import TIMELINE, read_chunks, read_recording, read_written, verify_rrd
from tests.support.blueprints import read_blueprint
from tests.support.paths import REPO

STEPS = 300
FLUSH_EVERY = 30
STATIC = {PATHS.map, PATHS.car_body, PATHS.car_heading, PATHS.track, PATHS.description}
STATIC |= {PATHS.grid, f"{PATHS.grid}/labels"}
TEMPORAL = {PATHS.car, PATHS.trail, *(getattr(PATHS, name) for name in SIGNALS)}


def figure_eight(radius: float = 1.0, points: int = 200) -> np.ndarray:
    """A lemniscate of Gerono through the origin, shape ``(points, 2)``, m."""
    s = np.linspace(0.0, 2.0 * np.pi, points)
    return np.column_stack([radius * np.sin(s), radius * np.sin(s) * np.cos(s)])


@pytest.fixture(scope="module")
def run() -> Trajectory:
    """300 steps of the MuJoCo plant at tau 0.6, delta_cmd 0.3 (row k: state at t_k, input from t_k)."""
    plant = MujocoPlant()
    state = plant.reset()
    t, states = [], []
    for _ in range(STEPS):
        t.append(state.t)
        states.append(state.as_array())
        state = plant.step(0.6, 0.3)
    inputs = np.tile([0.6, 0.3], (STEPS, 1))
    return Trajectory(np.array(t), np.array(states), inputs, {"run_id": "circle"})


@pytest.fixture(scope="module")
def streamed(run: Trajectory, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run streamed step by step through a RunRecorder."""
    path = tmp_path_factory.mktemp("streamed") / "runs" / "circle.rrd"
    recorder = RunRecorder(
        path, run_id="circle", track_xy=figure_eight(), flush_every=FLUSH_EVERY, min_flush_interval_s=0
    )
    with recorder:
        for t, state, (tau, delta_cmd) in zip(run.t, run.states, run.inputs, strict=True):
            recorder.log_step(t, *state, tau, delta_cmd)
    assert recorder.steps == STEPS
    return path


def columns(path: Path) -> dict[tuple[str, str], tuple[np.ndarray, list]]:
    """(entity, component) -> (sim_time in ns, values) of every temporal column, sorted by time."""
    parts: dict[tuple[str, str], list[tuple[np.ndarray, list]]] = {}
    for chunk in read_chunks(path):
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        times = batch.column(TIMELINE).cast(pa.int64()).to_numpy()
        for field in batch.schema:
            if field.metadata and field.metadata.get(b"rerun:kind") == b"data":
                key = (chunk.entity_path.removeprefix("/"), field.name)
                parts.setdefault(key, []).append((times, batch.column(field.name).to_pylist()))
    result = {}
    for key, pieces in parts.items():
        times = np.concatenate([p[0] for p in pieces])
        values = [v for p in pieces for v in p[1]]
        order = np.argsort(times, kind="stable")
        result[key] = (times[order], [values[i] for i in order])
    return result


def test_streamed_run_verifies_with_one_row_per_step_on_the_documented_paths(streamed: Path) -> None:
    verify_rrd(streamed)
    assert len(read_written(streamed)) == len(read_chunks(streamed)) > 0  # a closed file reads back strictly
    rows = read_recording(streamed)
    assert set(rows) == STATIC | TEMPORAL
    assert {path: rows[path] for path in TEMPORAL} == dict.fromkeys(TEMPORAL, STEPS)
    assert {path: rows[path] for path in STATIC} == dict.fromkeys(STATIC, 0)


def test_rows_hold_the_run_on_the_sim_time_timeline(streamed: Path, run: Trajectory) -> None:
    data = columns(streamed)
    expected_ns = np.rint(run.t * 1e9).astype(np.int64)
    table = np.column_stack([run.t, run.states, run.inputs])
    for name in SIGNALS:
        times, values = data[(getattr(PATHS, name), "Scalars:scalars")]
        np.testing.assert_array_equal(times, expected_ns)
        np.testing.assert_array_equal(np.array(values)[:, 0], table[:, COLUMNS.index(name)], err_msg=name)
    _, translation = data[(PATHS.car, "Transform3D:translation")]
    np.testing.assert_allclose(np.array(translation)[:, 0, :2], run.states[:, :2], atol=1e-6)
    _, quaternion = data[(PATHS.car, "Transform3D:quaternion")]
    yaw = 2.0 * np.arctan2(np.array(quaternion)[:, 0, 2], np.array(quaternion)[:, 0, 3])
    np.testing.assert_allclose(np.unwrap(yaw), run.states[:, 2], atol=1e-5)
    schema = next(c for c in read_chunks(streamed) if c.entity_path == f"/{PATHS.v}" and not c.is_static)
    assert schema.to_record_batch().schema.field(TIMELINE).type == pa.duration("ns")


def test_trail_is_one_segment_per_step_joining_up_across_flushes(streamed: Path, run: Trajectory) -> None:
    _, strips = columns(streamed)[(PATHS.trail, "LineStrips2D:strips")]
    segments = np.array([row[0] for row in strips])  # (n, 2 points, 2)
    xy = run.states[:, :2].astype(np.float32)
    np.testing.assert_array_equal(segments[:, 1], xy)
    np.testing.assert_array_equal(segments[1:, 0], xy[:-1])
    np.testing.assert_array_equal(segments[0, 0], xy[0])


def test_plans_of_any_length_read_back_at_their_times_across_flushes(tmp_path: Path) -> None:
    """Buffered plans (paths and reference windows of varying length, solve times) come back, one row per plan at
    its step's time, in the body frame of that step's pose, with their colours logged once as static data."""
    rng = np.random.default_rng(5)
    plans = [(0.1 * k, rng.normal(size=(3 + k % 4, 2)), float(k), rng.normal(size=(1 + k % 3, 2))) for k in range(25)]
    poses = rng.normal(size=(len(plans), 3))
    path = tmp_path / "plans.rrd"
    with RunRecorder(path, run_id="plans", reference_xy=figure_eight(), flush_every=7, min_flush_interval_s=0) as r:
        for (t, xy, solve_ms, window), (x, y, theta) in zip(plans, poses, strict=True):
            r.log_step(t, x, y, theta, 0.2, 0.0, 0.0, 0.5, 0.0)
            r.log_plan(t, xy, solve_ms, window)
    verify_rrd(path)
    data = columns(path)
    expected_ns = np.rint(np.array([p[0] for p in plans]) * 1e9).astype(np.int64)

    def body(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
        c, s = np.cos(pose[2]), np.sin(pose[2])
        d = points - pose[:2]
        return np.column_stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0]])

    times, strips = data[(PATHS.plan, "LineStrips2D:strips")]
    np.testing.assert_array_equal(times, expected_ns)
    windows_times, windows = data[(PATHS.plan_window, "Points2D:positions")]
    np.testing.assert_array_equal(windows_times, expected_ns)
    for (_, xy, _, window), pose, strip, seen in zip(plans, poses, strips, windows, strict=True):
        np.testing.assert_allclose(np.array(strip[0]), body(xy, pose), atol=1e-5)
        np.testing.assert_allclose(np.array(seen), body(window, pose), atol=1e-5)
    _, solve_ms = data[(PATHS.solve_ms, "Scalars:scalars")]
    np.testing.assert_array_equal(np.array(solve_ms)[:, 0], [p[2] for p in plans])
    static = {c.entity_path.removeprefix("/") for c in read_chunks(path) if c.is_static}
    assert {PATHS.plan, PATHS.plan_window, PATHS.plan_car, PATHS.plan_trail} <= static
    with RunRecorder(tmp_path / "bad.rrd", run_id="bad") as bad:
        with pytest.raises(ConfigError, match=r"predicted_xy must have shape \(H \+ 1, 2\)"):
            bad.log_plan(0.0, np.zeros((4, 3)), 1.0)
        with pytest.raises(ConfigError, match=r"reference_xy must have shape \(m, 2\)"):
            bad.log_plan(0.0, np.zeros((4, 2)), 1.0, np.zeros(3))


def test_the_file_carries_the_provisional_and_the_final_blueprint(streamed: Path) -> None:
    reader = RrdReader(streamed)
    assert [entry.recording_id for entry in reader.recordings()] == ["circle"]
    assert len(reader.blueprints()) == 2  # sent at the start (a killed run keeps it) and at close (it wins)
    assert all(view.time_axis is not None for view in read_blueprint(streamed) if view.kind == "TimeSeries")


def test_recording_a_finished_trajectory_equals_streaming_it(run: Trajectory, streamed: Path, tmp_path: Path) -> None:
    recorded = record_trajectory(run, tmp_path / "finished.rrd", track_xy=figure_eight())
    verify_rrd(recorded)
    assert read_recording(recorded) == read_recording(streamed)
    finished, stepped = columns(recorded), columns(streamed)
    assert finished.keys() == stepped.keys()
    for key, (times, values) in stepped.items():
        np.testing.assert_array_equal(finished[key][0], times, err_msg=str(key))
        assert finished[key][1] == values, key


def test_rows_reach_the_file_while_the_run_proceeds(tmp_path: Path) -> None:
    path = tmp_path / "live.rrd"
    with RunRecorder(path, run_id="live", flush_every=7, min_flush_interval_s=0) as recorder:
        for k in range(23):
            recorder.log_step(k / 30, 0.01 * k, 0.0, 0.0, 0.3, 0.0, 0.0, 0.5, 0.0)
        deadline = time.monotonic() + 5.0
        while read_recording(path).get(PATHS.v, 0) < 21 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert read_recording(path)[PATHS.v] == 21  # three flushes of 7; 2 steps still buffered
    assert read_recording(path)[PATHS.v] == 23


def test_writes_are_at_least_min_flush_interval_apart(tmp_path: Path) -> None:
    path = tmp_path / "fast.rrd"
    with RunRecorder(path, run_id="fast", flush_every=1, min_flush_interval_s=60.0) as recorder:
        for k in range(50):
            recorder.log_step(k / 30, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        time.sleep(0.05)
        assert read_recording(path).get(PATHS.v, 0) == 0  # all 50 still buffered
    assert read_recording(path)[PATHS.v] == 50


def test_closing_after_an_exception_keeps_the_steps(tmp_path: Path) -> None:
    path = tmp_path / "failed.rrd"
    with pytest.raises(RuntimeError, match="controller failed"), RunRecorder(path, run_id="failed") as recorder:
        for k in range(45):
            recorder.log_step(k / 30, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        raise RuntimeError("controller failed")
    verify_rrd(path)
    assert read_recording(path)[PATHS.tau] == 45
    with pytest.raises(ConfigError, match="after close"):
        recorder.log_step(2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


_KILLED_CHILD = """
import sys
from testbed import MujocoPlant
from testbed.outputs.rerun.recording import RunRecorder

plant = MujocoPlant()
state = plant.reset()
recorder = RunRecorder(sys.argv[1], run_id="killed")  # the defaults a campaign uses
for k in range(1, 200_000):
    recorder.log_step(state.t, state.x, state.y, state.theta, state.v, state.omega, state.delta, 0.6, 0.3)
    state = plant.step(0.6, 0.3)
    if k == 300:
        print("ready", flush=True)
"""


def test_a_run_killed_with_sigkill_leaves_a_readable_partial_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.rrd"
    child = subprocess.Popen(
        [sys.executable, "-c", _KILLED_CHILD, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(0.3)  # the child keeps stepping and recording (writes >= 0.1 s apart); kill it mid-run
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
    finally:
        child.kill()
        child.wait()
        if child.stdout is not None:
            child.stdout.close()
    with pytest.raises(DataError, match="footer"):
        verify_rrd(path)  # no footer: close never ran
    with pytest.raises(DataError, match=r"not a complete Rerun recording.*footer"):
        read_written(path)  # the writers' own check of a file they closed
    verify_rrd(path, require_footer=False)
    rows = read_recording(path)
    assert set(rows) == STATIC - {PATHS.track} | TEMPORAL
    assert min(rows[p] for p in TEMPORAL) >= 300  # every step up to "ready" was written
    for (entity, component), (times, _) in columns(path).items():  # a prefix of the run, no gaps
        assert entity in TEMPORAL, component
        expected = np.rint(np.arange(len(times)) * (1.0 / 30.0) * 1e9).astype(np.int64)
        np.testing.assert_array_equal(times, expected, err_msg=entity)


def test_a_cut_short_file_is_read_up_to_the_cut(streamed: Path, tmp_path: Path) -> None:
    data = streamed.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: int(0.4 * len(data))])  # inside a message, before the footer
    verify_rrd(cut, require_footer=False)
    with pytest.raises(DataError, match=r"not a (complete|readable) Rerun recording"):
        read_written(cut)
    rows = read_recording(cut)
    assert 0 < rows[PATHS.v] < STEPS
    assert rows[PATHS.v] % FLUSH_EVERY == 0


def test_unwritable_path_gives_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("a file")
    with pytest.raises(ConfigError, match=r"cannot write .*not_a_folder/sub/run\.rrd"):
        RunRecorder(blocker / "sub" / "run.rrd", run_id="r")
    with pytest.raises(ConfigError, match=r"must end in \.rrd"):
        RunRecorder(tmp_path / "run.parquet", run_id="r")
    folder = tmp_path / "folder.rrd"
    folder.mkdir()
    with pytest.raises(ConfigError, match="is a folder"):
        RunRecorder(folder, run_id="r")


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"run_id": ""}, "run_id"),
        ({"run_id": "r", "flush_every": 0}, "flush_every"),
        ({"run_id": "r", "min_flush_interval_s": -1.0}, "min_flush_interval_s"),
        ({"run_id": "r", "track_xy": np.zeros((5, 3))}, "track_xy"),
        ({"run_id": "r", "track_xy": np.full((5, 2), np.nan)}, "track_xy"),
    ],
)
def test_invalid_options_are_rejected(tmp_path: Path, options: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        RunRecorder(tmp_path / "run.rrd", **options)


def test_log_rows_checks_its_shape(tmp_path: Path) -> None:
    with RunRecorder(tmp_path / "run.rrd", run_id="r") as recorder, pytest.raises(ConfigError, match=r"\(n, 9\)"):
        recorder.log_rows(np.zeros((4, 8)))


@pytest.mark.parametrize("content", [b"x\n", b"not a recording at all"])
def test_files_that_are_not_recordings_are_rejected(tmp_path: Path, content: bytes) -> None:
    """Too short to hold a header (the verifier itself passes it as "0 files verified"), or no header."""
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(content)
    with pytest.raises(DataError, match="rerun rrd verify"):
        verify_rrd(garbage, require_footer=False)
    with pytest.raises(DataError, match="not a readable Rerun recording"):
        read_recording(garbage)
    with pytest.raises(DataError, match=r"not a (complete|readable) Rerun recording"):
        read_written(garbage)


def test_missing_files_are_reported(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such file"):
        verify_rrd(tmp_path / "missing.rrd")
    with pytest.raises(DataError, match="no such file"):
        read_recording(tmp_path / "missing.rrd")
    with pytest.raises(DataError, match="no such file"):
        read_written(tmp_path / "missing.rrd")


def test_paths_are_fixed() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        PATHS.car = "elsewhere"  # type: ignore[misc]
    assert PATHS.reference == "map/reference"
    assert PATHS.plan == "plan/predicted" and PATHS.plan_root == "plan"
    assert PATHS.solve_ms == "signals/solve_ms"

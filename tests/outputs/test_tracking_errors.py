"""A tracking run's recording holds its errors against the reference, read back from the file: a run offset from a
known reference by a known along-track, cross-track and heading amount records exactly those (signed, in the
reference's frame, the heading wrapped), a run more than ``LOST_M`` off is described as lost from the step it left,
and the tracking stage's recording (``run_job``) holds the errors its run file's ``ref_*`` columns give."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed import make_maneuver, make_plant, simulate
from testbed.control.closed_loop import LOST_M
from testbed.data.trajectory import Trajectory
from testbed.outputs.rerun.layout import ERROR_PLOTS, PATHS
from testbed.outputs.rerun.recording import RunRecorder
from testbed.outputs.rerun.rrd_files import verify_rrd
from testbed.outputs.rerun.tracking_errors import ERROR_FLOORS
from testbed.plants.kinematic import BicycleSettings
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import run_job
from tests.support.blueprints import read_blueprint, read_description, read_scalars

DT = 1.0 / 30.0
N = 60
SPEED = 0.2


def reference_run(xy: np.ndarray, theta: np.ndarray) -> Trajectory:
    """A reference of poses ``xy``, ``theta`` at 30 Hz, driven at ``SPEED``."""
    t = DT * np.arange(len(xy))
    states = np.column_stack([xy, theta, np.full(len(t), SPEED), np.zeros(len(t)), np.zeros(len(t))])
    return Trajectory(t, states, np.zeros((len(t), 2)), {"run_id": "reference"})


def straight(heading: float) -> Trajectory:
    distance = SPEED * DT * np.arange(N)
    xy = np.column_stack([0.3 + distance * math.cos(heading), -0.2 + distance * math.sin(heading)])
    return reference_run(xy, np.full(N, heading))


def circle(radius: float = 0.5) -> Trajectory:
    """Counter-clockwise about (0, radius) from the origin, heading 2.9 rad at the start (the wrap is near)."""
    angle = 2.9 + SPEED * DT * np.arange(N) / radius
    xy = np.column_stack([radius * np.sin(angle), radius * (1.0 - np.cos(angle))])
    return reference_run(xy, angle)


def record(path: Path, reference: Trajectory, poses: np.ndarray, *, times: np.ndarray | None = None) -> Path:
    """Stream poses (x, y, theta), shape ``(n, 3)``, through a recorder given ``reference``, several writes."""
    times = reference.t if times is None else times
    with RunRecorder(path, run_id="offset", reference=reference, flush_every=7, min_flush_interval_s=0) as recorder:
        for t, (x, y, theta) in zip(times, poses, strict=True):
            recorder.log_step(t, x, y, theta, SPEED, 0.0, 0.0, 0.5, 0.0)
    verify_rrd(path)
    return path


def offset(reference: Trajectory, along: float, cross: float, heading: float) -> np.ndarray:
    """The reference's poses moved ``along`` its heading and ``cross`` to its left, m, and turned by ``heading``."""
    x, y, theta = reference.states[:, 0], reference.states[:, 1], reference.states[:, 2]
    c, s = np.cos(theta), np.sin(theta)
    return np.column_stack([x + along * c - cross * s, y + along * s + cross * c, theta + heading])


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.5])
def test_a_known_offset_from_a_straight_reference_is_recorded_as_that_error(tmp_path: Path, heading: float) -> None:
    reference = straight(heading)
    path = record(tmp_path / "straight.rrd", reference, offset(reference, 0.004, 0.010, 0.02))
    for entity, expected in ((PATHS.along_mm, 4.0), (PATHS.cross_mm, 10.0), (PATHS.heading_mrad, 20.0)):
        times, values = read_scalars(path, entity)
        np.testing.assert_allclose(times, reference.t, atol=1e-9)
        np.testing.assert_allclose(values, expected, atol=1e-9, err_msg=entity)
    np.testing.assert_allclose(read_scalars(path, PATHS.ref_v)[1], SPEED, atol=1e-12)


def test_signs_follow_the_reference_on_a_curve_and_the_heading_error_is_wrapped(tmp_path: Path) -> None:
    """Outside a counter-clockwise circle is right of it (cross < 0); behind is along < 0; a heading one turn
    minus 0.05 rad away is a -0.05 rad error, however the yaw was unwrapped."""
    reference = circle()
    poses = offset(reference, -0.003, -0.008, -0.05)
    poses[:, 2] += 2.0 * math.pi * np.where(np.arange(N) % 2, 1.0, -1.0)  # the same heading, a turn apart
    path = record(tmp_path / "curve.rrd", reference, poses)
    np.testing.assert_allclose(read_scalars(path, PATHS.along_mm)[1], -3.0, atol=1e-9)
    np.testing.assert_allclose(read_scalars(path, PATHS.cross_mm)[1], -8.0, atol=1e-9)
    np.testing.assert_allclose(read_scalars(path, PATHS.heading_mrad)[1], -50.0, atol=1e-9)


def test_between_samples_the_reference_is_interpolated_in_time(tmp_path: Path) -> None:
    """Rows half a step after the reference's samples, on its straight line at its speed: no error."""
    reference = straight(0.7)
    times = reference.t[:-1] + 0.5 * DT
    poses = np.column_stack([np.interp(times, reference.t, reference.states[:, i]) for i in range(3)])
    path = record(tmp_path / "between.rrd", reference, poses, times=times)
    for entity in (PATHS.along_mm, PATHS.cross_mm, PATHS.heading_mrad):
        np.testing.assert_allclose(read_scalars(path, entity)[1], 0.0, atol=1e-9, err_msg=entity)


def test_a_run_more_than_lost_m_off_is_described_as_lost_from_the_step_it_left(tmp_path: Path) -> None:
    reference = straight(0.0)
    poses = offset(reference, 0.0, 0.0, 0.0)
    poses[20:, 1] += LOST_M + 0.05
    path = record(tmp_path / "lost.rrd", reference, poses)
    assert f"Lost: more than {LOST_M} m from the reference from t = {20 * DT:.2f} s." in read_description(path)
    kept = record(tmp_path / "kept.rrd", reference, offset(reference, 0.0, LOST_M - 0.05, 0.0))
    assert "Lost:" not in read_description(kept)


def test_the_error_views_are_in_the_layout_with_floored_ranges_symmetric_about_zero(tmp_path: Path) -> None:
    reference = straight(0.7)
    path = record(tmp_path / "small.rrd", reference, offset(reference, 0.0001, -0.0002, 0.0003))
    views = {v.name: v for v in read_blueprint(path) if v.kind == "TimeSeries"}
    for title, signals in ERROR_PLOTS:
        assert views[title].contents == tuple(f"/{getattr(PATHS, s)}" for s in signals), title
    for title, signals in ERROR_PLOTS[1:]:
        low, high = views[title].y_range
        floor = max(ERROR_FLOORS[s] for s in signals)
        assert (low, high) == pytest.approx((-0.5 * floor, 0.5 * floor)), "0.1 to 0.3 of a unit, on the floor"


def test_the_tracking_stage_records_the_errors_its_run_file_gives(tmp_path: Path) -> None:
    """``run_job`` with a recording: the recorded errors at each row are those of the run file's true pose against
    its ``ref_*`` columns (the reference at the row's time), in the reference's frame."""
    plant = make_plant("kinematic-bicycle", {})
    reference = simulate(plant, make_maneuver("skidpad", {"tau": 0.6, "delta": 0.3}), duration_s=2.0, run_id="ref")
    job = TrackingJob(
        controller="bicycle",
        reference=reference,
        bicycle=BicycleSettings(),
        plant="kinematic-bicycle",
        start_offset=(0.01, -0.02, 0.05),
        path=str(tmp_path / "tracked.parquet"),
        record=True,
    )
    run_job(job)
    frame = pd.read_parquet(tmp_path / "tracked.parquet")
    dx, dy = frame["x"] - frame["ref_x"], frame["y"] - frame["ref_y"]
    c, s = np.cos(frame["ref_theta"]), np.sin(frame["ref_theta"])
    recording = tmp_path / "tracked.rrd"
    for entity, values in (
        (PATHS.along_mm, 1e3 * (c * dx + s * dy)),
        (PATHS.cross_mm, 1e3 * (c * dy - s * dx)),
        (PATHS.heading_mrad, 1e3 * (np.remainder(frame["theta"] - frame["ref_theta"] + math.pi, math.tau) - math.pi)),
        (PATHS.ref_v, frame["ref_v"]),
    ):
        times, recorded = read_scalars(recording, entity)
        np.testing.assert_allclose(times, frame["t"], atol=1e-9)
        np.testing.assert_allclose(recorded, values, atol=1e-9, err_msg=entity)
    first = [read_scalars(recording, e)[1][0] for e in (PATHS.along_mm, PATHS.cross_mm, PATHS.heading_mrad)]
    np.testing.assert_allclose(first, [10.0, -20.0, 50.0], atol=1e-6, err_msg="the start offset, as given")

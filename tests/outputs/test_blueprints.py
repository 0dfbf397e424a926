"""The layout a user sees, read back from the recordings (not from a screenshot): every signal plot spans the whole
run (absolute [0, t_end] on ``sim_time``) with a y range no narrower than its signal's floor and centred on the
data (a tracking run's error plots: on zero); the map, the follow view and the description show the documented
entities; the follow view's data is in the car's body frame; the description names the run, its controller, plant,
realism profile and scores; every recording written here verifies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from testbed import make_maneuver, make_plant, simulate
from testbed.errors import DataError
from testbed.outputs.rerun.layout import (
    ERROR_PLOTS,
    FLOORS,
    FOLLOW_HALF_WIDTH_M,
    FOLLOW_VIEW,
    MAP_VIEW,
    PATHS,
    PLOTS,
    SOLVE_PLOT,
    TRAIL_POINTS,
    TRAIL_STEPS,
)
from testbed.outputs.rerun.recording import RunRecorder, recording
from testbed.outputs.rerun.rrd_files import TIMELINE, read_chunks, read_recording, verify_rrd
from testbed.outputs.rerun.views import MARGIN, data_range, whole_run_range, widen
from testbed.plants.kinematic import BicycleSettings
from testbed.realism.profile import load_profile
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import track
from tests.support.blueprints import Boundary, read_blueprint, read_description, read_scalars

SPEED = 0.05536995
"""A constant speed, m/s (the issue's: plotted from 0.05536995 to 0.05536998 it looked like a cliff)."""
THROTTLE = 0.2000031
STEPS = 95
RADIUS = 0.5


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("blueprints")


@pytest.fixture(scope="module")
def circle(folder: Path) -> Path:
    """A synthetic closed loop at constant speed and throttle on a circle: steps, plans, reference windows,
    measured and estimated poses, across several writes."""
    path = folder / "circle.rrd"
    phase = np.arange(STEPS) * (SPEED / 30.0) / RADIUS
    reference = RADIUS * np.column_stack([np.sin(np.linspace(0, 7, 300)), 1 - np.cos(np.linspace(0, 7, 300))])
    with RunRecorder(path, run_id="circle", reference_xy=reference, flush_every=7, min_flush_interval_s=0) as r:
        r.note({"controller": "koopman", "reference": "ref-0", "plant": "nigel", "maneuver": "skidpad"})
        for k, a in enumerate(phase):
            x, y, theta = RADIUS * np.sin(a), RADIUS * (1 - np.cos(a)), a
            r.log_step(k / 30, x, y, theta, SPEED, SPEED / RADIUS, 0.28, THROTTLE, 0.28)
            ahead = a + np.arange(1, 6) * 0.02
            window = RADIUS * np.column_stack([np.sin(ahead), 1 - np.cos(ahead)])
            r.log_plan(k / 30, np.vstack([[x, y], window]), 2.0 + 0.01 * k, window)
            r.log_measurement(k / 30, np.array([x + 0.01, y, theta]), np.array([x, y - 0.01, theta]))
    return path


@pytest.fixture(scope="module")
def runs(folder: Path) -> dict[str, Path]:
    """A maneuver run (``simulate``, as a campaign records it) and a tracking run of it (``track``, as the tracking
    study and ``testbed track --rrd`` record it), both under the ``paper`` realism profile."""
    plant = make_plant("kinematic-bicycle", {})
    paper = load_profile("paper")
    maneuver = make_maneuver("skidpad", {"tau": 0.6, "delta": 0.3})
    with RunRecorder(folder / "skidpad.rrd", run_id="skidpad") as sink:
        reference = simulate(plant, maneuver, duration_s=3.0, run_id="skidpad", sink=sink, realism=paper, seed=2)
    with recording(folder / "tracked.rrd", run_id="tracked", reference=reference) as recorder:  # as run_job does
        job = TrackingJob(controller="bicycle", reference=reference, bicycle=BicycleSettings(),
                          plant="kinematic-bicycle", realism=paper, seed=3)  # fmt: skip
        track(job, recorder=recorder)
    return {"campaign": folder / "skidpad.rrd", "tracking": folder / "tracked.rrd"}


def positions(path: Path, entity: str, component: str) -> list[np.ndarray]:
    """Each row of a ``Points2D`` or ``LineStrips2D`` entity (points, ``(m, 2)``), in time order."""
    rows: list[tuple[int, np.ndarray]] = []
    for chunk in read_chunks(path):
        if chunk.entity_path == f"/{entity}" and not chunk.is_static:
            batch = chunk.to_record_batch()
            times = batch.column(TIMELINE).cast(pa.int64()).to_numpy()
            for t, row in zip(times, batch.column(component).to_pylist(), strict=True):
                rows.append((t, np.array(row[0] if component.endswith("strips") else row, dtype=float)))
    return [row for _, row in sorted(rows, key=lambda r: r[0])]


def recordings(circle: Path, runs: dict[str, Path]) -> dict[str, Path]:
    return {"circle": circle, **runs}


def plots_of(name: str) -> dict[str, tuple[str, ...]]:
    """The time-series views of recording ``name``, title -> signals, in layout order: a tracking run's error column
    (the speed plot with the reference's speed) before its other plots."""
    if name == "campaign":
        return dict(PLOTS)
    if name == "tracking":
        return dict([*ERROR_PLOTS, *PLOTS[1:], SOLVE_PLOT])
    return dict([*PLOTS, SOLVE_PLOT])


@pytest.mark.parametrize("name", ["circle", "campaign", "tracking"])
def test_every_signal_plot_spans_the_whole_run_with_a_floored_centred_y_range(
    name: str, circle: Path, runs: dict[str, Path]
) -> None:
    path = recordings(circle, runs)[name]
    views = [v for v in read_blueprint(path) if v.kind == "TimeSeries"]
    plots = plots_of(name)
    assert [v.name for v in views] == list(plots)
    t_end = read_scalars(path, PATHS.v)[0].max()
    for view in views:
        assert view.origin == f"/{PATHS.signals}"
        assert view.contents == tuple(f"/{getattr(PATHS, s)}" for s in plots[view.name])
        assert view.time_axis is not None, view.name
        start, end = view.time_axis
        assert (start, end.kind) == (Boundary("absolute", 0.0), "absolute"), view.name
        assert end.seconds == pytest.approx(t_end, abs=1e-9), view.name
        assert view.time_ranges[TIMELINE] == (Boundary("infinite"), Boundary("infinite")), view.name
        values = np.concatenate([read_scalars(path, getattr(PATHS, s))[1] for s in plots[view.name]])
        low, high = view.y_range
        floor = max(FLOORS[s] for s in plots[view.name])
        assert high - low >= floor * (1 - 1e-9), view.name
        assert low <= values.min() and values.max() <= high, view.name
        if view.name in dict(ERROR_PLOTS) and view.name != ERROR_PLOTS[0][0]:  # an error: centred on zero
            largest = max(abs(values.min()), abs(values.max()))
            assert (low, high) == pytest.approx((-high, max(largest * (1 + 2 * MARGIN), 0.5 * floor))), view.name
        else:
            assert 0.5 * (low + high) == pytest.approx(0.5 * (values.min() + values.max()), abs=1e-9), view.name


def test_a_steady_run_is_plotted_flat_not_as_float_noise(circle: Path) -> None:
    ranges = {v.name: v.y_range for v in read_blueprint(circle) if v.kind == "TimeSeries"}
    assert ranges["speed v [m/s]"] == pytest.approx((SPEED - 0.025, SPEED + 0.025))
    assert ranges["throttle tau [-]"] == pytest.approx((THROTTLE - 0.05, THROTTLE + 0.05))


@pytest.mark.parametrize("name", ["circle", "campaign", "tracking"])
def test_the_layout_shows_the_documented_entities(name: str, circle: Path, runs: dict[str, Path]) -> None:
    path = recordings(circle, runs)[name]
    views = read_blueprint(path)
    entities = set(read_recording(path))
    closed_loop = name != "campaign"
    spatial = [v for v in views if v.kind == "2D"]
    (text,) = [v for v in views if v.kind == "TextDocument"]
    assert [v.name for v in spatial] == ([MAP_VIEW, FOLLOW_VIEW] if closed_loop else [MAP_VIEW])
    map_view = spatial[0]
    assert (map_view.origin, map_view.contents) == ("/", (f"/{PATHS.map}/**",))
    assert map_view.time_ranges[TIMELINE] == (Boundary("infinite"), Boundary("cursor", 0.0))
    assert {PATHS.car, PATHS.car_body, PATHS.trail, PATHS.measured, PATHS.grid} <= entities
    assert (text.origin, PATHS.description in entities) == (f"/{PATHS.description}", True)
    for view in views:
        for query in view.contents:
            if query.startswith("/"):
                prefix = query.removeprefix("/").removesuffix("/**")
                assert any(e == prefix or e.startswith(prefix + "/") for e in entities), (view.name, query)
    if not closed_loop:
        assert not any(e.startswith(PATHS.plan_root) for e in entities)
        return
    follow = spatial[1]
    assert (follow.origin, follow.contents) == ("/", (f"/{PATHS.plan_root}/**",))
    assert follow.time_ranges == {}, "the follow view shows the latest step only"
    (x_low, x_high), (y_low, y_high) = follow.visual_bounds
    assert x_low == -x_high and y_low == -y_high == x_low
    assert FOLLOW_HALF_WIDTH_M[0] <= x_high <= FOLLOW_HALF_WIDTH_M[1]
    drawn = {PATHS.plan, PATHS.plan_window, PATHS.plan_trail, PATHS.plan_car, PATHS.plan_measured, PATHS.solve_ms}
    assert drawn | {PATHS.plan_grid} <= entities
    errors = {PATHS.ref_v, PATHS.along_mm, PATHS.cross_mm, PATHS.heading_mrad}
    assert (errors <= entities) == (name == "tracking"), "a tracking run (given its reference) has its errors"
    if name == "circle":
        assert PATHS.plan_estimate in entities


def test_the_follow_view_holds_plan_window_trail_and_poses_in_the_body_frame(circle: Path) -> None:
    """On the circle the car's pose at step k is (R sin a_k, R (1 - cos a_k), a_k): the window points ahead on the
    circle lie at x = R sin(da), y = R (1 - cos(da)) in the body frame; the plan starts at the car; the trail ends
    at the car and reaches ``TRAIL_STEPS`` back; measured +1 cm in world x, estimate -1 cm in world y."""
    plans = positions(circle, PATHS.plan, "LineStrips2D:strips")
    windows = positions(circle, PATHS.plan_window, "Points2D:positions")
    trails = positions(circle, PATHS.plan_trail, "LineStrips2D:strips")
    measured = positions(circle, PATHS.plan_measured, "Points2D:positions")
    estimated = positions(circle, PATHS.plan_estimate, "Points2D:positions")
    assert len(plans) == len(windows) == len(trails) == len(measured) == len(estimated) == STEPS
    da = np.arange(1, 6) * 0.02
    ahead = RADIUS * np.column_stack([np.sin(da), 1 - np.cos(da)])
    for k in range(STEPS):
        np.testing.assert_allclose(windows[k], ahead, atol=2e-6)
        np.testing.assert_allclose(plans[k], np.vstack([[0.0, 0.0], ahead]), atol=2e-6)
        assert trails[k].shape == (TRAIL_POINTS, 2)
        np.testing.assert_allclose(trails[k][-1], [0.0, 0.0], atol=2e-6)
        back = min(k, TRAIL_STEPS) * (SPEED / 30.0) / RADIUS  # the angle swept back to the trail's first point
        np.testing.assert_allclose(trails[k][0], RADIUS * np.array([-np.sin(back), 1 - np.cos(back)]), atol=2e-6)
    a = np.arange(STEPS) * (SPEED / 30.0) / RADIUS
    np.testing.assert_allclose(np.vstack(measured), 0.01 * np.column_stack([np.cos(a), -np.sin(a)]), atol=2e-6)
    np.testing.assert_allclose(np.vstack(estimated), -0.01 * np.column_stack([np.sin(a), np.cos(a)]), atol=2e-6)


def test_the_description_names_the_run_and_its_scores(circle: Path, runs: dict[str, Path]) -> None:
    tracking = read_description(runs["tracking"])
    for needle in (
        "tracked",
        "`bicycle`",
        "reference `skidpad`",
        "`kinematic-bicycle`",
        "`paper`",
        "x-MSE",
        "fallbacks",
    ):
        assert needle in tracking, needle
    assert "**follow**" in tracking and "reference window" in tracking
    campaign = read_description(runs["campaign"])
    for needle in ("skidpad", "maneuver `skidpad` (tau 0.6, delta 0.3", "`kinematic-bicycle`", "`paper`", "**map**"):
        assert needle in campaign, needle
    assert "**follow**" not in campaign and "x-MSE" not in campaign
    assert "`koopman` tracking reference `ref-0`" in read_description(circle)


def test_a_run_stopped_by_an_error_says_so_and_still_gets_the_final_layout(tmp_path: Path) -> None:
    path = tmp_path / "stopped.rrd"
    with pytest.raises(RuntimeError, match="diverged"), RunRecorder(path, run_id="stopped") as recorder:
        for k in range(40):
            recorder.log_step(k / 30, 0.01 * k, 0.0, 0.0, 0.3, 0.0, 0.0, 0.5, 0.0)
        raise RuntimeError("diverged")
    verify_rrd(path)
    assert "stopped early by an error" in read_description(path)
    (speed,) = [v for v in read_blueprint(path) if v.name == "speed v [m/s]"]
    assert speed.time_axis[1].seconds == pytest.approx(39 / 30)


def test_every_recording_written_here_verifies(circle: Path, runs: dict[str, Path]) -> None:
    for path in recordings(circle, runs).values():
        verify_rrd(path)


def test_y_range_is_the_data_widened_to_the_floor_centred_on_it() -> None:
    assert widen(data_range([SPEED, SPEED + 3e-8, np.nan]), 0.05) == pytest.approx(
        (SPEED + 1.5e-8 - 0.025, SPEED + 1.5e-8 + 0.025)
    )
    assert widen(data_range([-1.0, 3.0]), 0.05) == pytest.approx((-1.0 - 4 * MARGIN, 3.0 + 4 * MARGIN))
    assert widen(data_range([np.nan]), 0.1) == (-0.05, 0.05) == widen(None, 0.1)
    for floor in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="floor"):
            widen((0.0, 1.0), floor)
    with pytest.raises(ValueError, match="min <= max"):
        widen((1.0, 0.0), 0.1)


def test_whole_run_range_is_absolute_from_zero_to_the_end() -> None:
    span = whole_run_range(12.5)
    assert span.start.inner.value == 0 and span.end.inner.value == 12_500_000_000
    assert span.end.kind == "absolute"
    assert whole_run_range(0.0).end.inner.value > 0, "a one-step run still gets an axis"
    for bad in (-1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="t_end_s"):
            whole_run_range(bad)


def test_read_blueprint_and_description_report_bad_files(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such file"):
        read_blueprint(tmp_path / "missing.rrd")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"not a recording at all")
    with pytest.raises(DataError, match="not a readable Rerun recording"):
        read_blueprint(garbage)
    with pytest.raises(DataError, match="not a readable Rerun recording"):
        read_description(garbage)


def test_facts_of_any_shape_still_give_a_description_and_the_final_layout(tmp_path: Path) -> None:
    """``close`` must not fail on what a caller noted: missing, partial or oddly typed facts are left out."""
    path = tmp_path / "odd.rrd"
    with RunRecorder(path, run_id="odd", reference_xy=np.array([[0.0, 0.0], [1.0, 0.0]])) as recorder:
        recorder.note({"metrics": {"x_mse": 1e-4, "failures": True, "solve_ms": None}, "realism": "paper"})
        recorder.note({"params": [1, 2], "vehicle": "car", "controller": "koopman"})
        recorder.log_step(0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.3, 0.0)
    text = read_description(path)
    assert "x-MSE 1.00e-04 m²" in text and "fallbacks" not in text and "realism `ideal`" in text
    assert any(v.time_axis is not None for v in read_blueprint(path))


@pytest.mark.parametrize("name", ["circle", "campaign", "tracking"])
def test_the_map_view_frames_everything_drawn(name: str, circle: Path, runs: dict[str, Path]) -> None:
    """The map's visual bounds hold the whole driven path and the reference (in the view's y-down coordinates:
    the map's y-flip), with a margin of at least a car length, and no more than a quarter of the extent."""
    path = recordings(circle, runs)[name]
    (view,) = [v for v in read_blueprint(path) if v.name == MAP_VIEW]
    assert view.visual_bounds is not None
    (x0, x1), (y0, y1) = view.visual_bounds
    driven = np.array([p[-1] for p in positions(path, "map/trail", "LineStrips2D:strips")])
    if name != "campaign":
        (reference,) = [c for c in read_chunks(path) if c.entity_path == "/map/reference"]
        points = reference.to_record_batch().column("LineStrips2D:strips").to_pylist()[0][0]
        driven = np.vstack([driven, np.array(points, dtype=float)])
    low, high = driven.min(axis=0), driven.max(axis=0)
    extent = max(high - low)
    for lo, hi, (a, b) in ((x0, x1, (low[0], high[0])), (y0, y1, (-high[1], -low[1]))):
        assert lo <= a - 0.2 and hi >= b + 0.2
        assert lo >= a - 0.25 - 0.25 * extent and hi <= b + 0.25 + 0.25 * extent

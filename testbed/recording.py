"""Rerun recordings of runs: one streamed ``.rrd`` file per run, laid out for the viewer (DESIGN.md §5).

``RunRecorder`` owns one Rerun recording stream that saves to an ``.rrd`` file. It buffers control
steps and writes them out as columns, one chunk per entity, every ``flush_every`` steps but at most
once per ``min_flush_interval_s`` of wall-clock time; a run killed part-way thus leaves a readable
file (without footer) holding all but its last unwritten steps. ``close`` writes the rest and the
footer. ``record_trajectory`` records a finished ``Trajectory`` with the same entity paths and rows;
``read_recording``, ``read_chunks`` and ``verify_rrd`` (in ``testbed.recording_files``, importable from
here) read a file back, for tests and checks.

A write costs ~1 ms whatever its size (7 chunks, ~60 µs of Rerun's time each, more with caches cold
in a simulation loop); the wall-clock floor keeps that cheap for fast plants: the MuJoCo plant (~330 µs
a step) writes every ~300 steps, the kinematic bicycle every ~3000, a real-time loop every 30.

Every entity path is in ``Paths``. Time is the ``sim_time`` timeline: simulated seconds since reset,
a duration. Row k of an entity is its value at t_k, as in ``Trajectory``: the state at t_k and the
inputs applied over [t_k, t_k+1).

The map view shows everything under ``map`` from the start of the run up to the time cursor, so the
trail grows by one logged segment per step (linear in the run length; nothing is re-logged). The
car's body and heading arrow are static geometry in the car frame, placed by one ``Transform3D`` per
step; the viewer resolves transforms at the cursor, not over the view's time range (rerun issue #723),
so the car shows only its current pose. Rerun's 2-D views draw y downwards (issue #1387); a static
y-flip on ``map`` makes the world's y axis point up, so counter-clockwise stays counter-clockwise.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from types import TracebackType

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from testbed import vehicle
from testbed.errors import ConfigError
from testbed.recording_files import TIMELINE, read_chunks, read_recording, verify_rrd
from testbed.trajectory import COLUMNS, Trajectory

__all__ = [
    "PATHS",
    "SIGNALS",
    "TIMELINE",
    "Paths",
    "RunRecorder",
    "blueprint",
    "read_chunks",
    "read_recording",
    "record_trajectory",
    "verify_rrd",
]


@dataclasses.dataclass(frozen=True)
class Paths:
    """Entity paths of a run recording (Rerun stores them with a leading ``/``; these omit it).

    Attributes:
        map: the world frame, m; a static y-flip so that y points up on screen.
        car: the car's pose (rear-axle point, yaw) as a ``Transform3D``, one row per step.
        car_body: the car's footprint, a static ``Boxes2D`` in the car frame.
        car_heading: the heading, a static ``Arrows2D`` from the rear axle along body x.
        trail: the path driven, one ``LineStrips2D`` segment (previous position to this one) per step.
        track: the track to follow (e.g. a figure-eight), a static ``LineStrips2D``.
        reference: a closed loop's reference path, a static ``LineStrips2D`` on the map.
        plan_root: the plan view's frame (the same y-flip as ``map``); it shows the latest step only.
        plan: the controller's predicted path at each step, a ``LineStrips2D`` per step.
        plan_reference: the reference path again, static, in the plan view.
        plan_car: the car's position at each step, in the plan view.
        signals: the root of the time series (``Scalars``, one row per step).
        v: forward speed, m/s.
        omega: yaw rate, rad/s.
        delta: actual steering angle, rad.
        delta_cmd: steering command, rad.
        tau: throttle applied, [-].
        solve_ms: the controller's time per step (lift, update, solve), ms.
    """

    map: str = "map"
    car: str = "map/car"
    car_body: str = "map/car/body"
    car_heading: str = "map/car/heading"
    trail: str = "map/trail"
    track: str = "map/track"
    reference: str = "map/reference"
    plan_root: str = "plan"
    plan: str = "plan/predicted"
    plan_reference: str = "plan/reference"
    plan_car: str = "plan/car"
    signals: str = "signals"
    v: str = "signals/v"
    omega: str = "signals/omega"
    delta: str = "signals/delta"
    delta_cmd: str = "signals/delta_cmd"
    tau: str = "signals/tau"
    solve_ms: str = "signals/solve_ms"


PATHS = Paths()
"""The entity paths every recording uses."""

SIGNALS = ("v", "omega", "delta", "delta_cmd", "tau")
"""The signals logged per step: ``Paths`` attributes, and columns of ``testbed.trajectory.COLUMNS``."""

_SERIES_STYLE = (  # signal, legend, colour
    ("v", "v [m/s]", (31, 119, 180)),
    ("omega", "omega [rad/s]", (44, 160, 44)),
    ("delta", "delta [rad]", (214, 39, 40)),
    ("delta_cmd", "delta_cmd [rad]", (255, 127, 14)),
    ("tau", "tau [-]", (148, 103, 189)),
)
_CAR_COLOR = (31, 119, 180)
_TRAIL_COLOR = (255, 127, 14)
_TRACK_COLOR = (150, 150, 150)
_PLAN_COLOR = (214, 39, 40)
_OVERHANG_M = 0.04
"""Body length beyond each axle, m (drawing only)."""


class RunRecorder:
    """Stream one run to an ``.rrd`` file as it proceeds.

    Use it as a context manager (or call ``close``); closing after an exception still records the
    steps logged so far. Typical loop, with the row convention of ``Trajectory``::

        s = plant.reset()
        with RunRecorder(path, run_id=run_id) as recorder:
            for tau, delta_cmd in inputs:
                recorder.log_step(s.t, s.x, s.y, s.theta, s.v, s.omega, s.delta, tau, delta_cmd)
                s = plant.step(tau, delta_cmd)

    Args:
        path: the ``.rrd`` file to write (replaced if it exists; its folder is created).
        run_id: the run's id: the recording's id and name.
        track_xy: a track to draw, shape ``(m, 2)``, ``[m, m]``, world frame; or None.
        flush_every: steps buffered before a write to the file (>= 1).
        min_flush_interval_s: least wall-clock time between two such writes, s (>= 0); 0 writes every
            ``flush_every`` steps exactly.
        application_id: the Rerun application id (the viewer keeps one layout per application).

    Raises:
        ConfigError: a path not ending in ``.rrd`` or not writable, an empty run id, ``flush_every``
            < 1, a negative ``min_flush_interval_s``, or ``track_xy`` not finite of shape ``(m, 2)``,
            m >= 2.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        run_id: str,
        track_xy: np.ndarray | None = None,
        flush_every: int = 30,
        min_flush_interval_s: float = 0.1,
        application_id: str = "testbed",
        reference_xy: np.ndarray | None = None,
    ):
        if not run_id:
            raise ConfigError("RunRecorder: run_id must be a non-empty string")
        if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 1:
            raise ConfigError(f"RunRecorder: flush_every must be an integer >= 1, got {flush_every!r}")
        if not (isinstance(min_flush_interval_s, (int, float)) and min_flush_interval_s >= 0.0):
            raise ConfigError(f"RunRecorder: min_flush_interval_s must be >= 0, got {min_flush_interval_s!r}")
        track = None if track_xy is None else _validate_track(track_xy)
        reference = None if reference_xy is None else _validate_track(reference_xy)
        self.path = _writable_rrd_path(path)
        self.run_id = run_id
        self.flush_every = flush_every
        self.min_flush_interval_s = float(min_flush_interval_s)
        self._rows: list[tuple[float, ...]] = []
        self._plans: list[tuple[float, np.ndarray, float]] = []
        self._plans_styled = False
        self._last_xy: np.ndarray | None = None
        self._steps = 0
        self._closed = False
        self._columns = _ComponentColumns.create()
        self._stream = rr.RecordingStream(application_id, recording_id=run_id)
        try:
            self._stream.save(self.path)
            self._stream.send_blueprint(
                blueprint(closed_loop=reference is not None), make_active=True, make_default=True
            )
            self._stream.send_recording_name(run_id)
            _log_static(self._stream, track)
            if reference is not None:
                _log_reference(self._stream, reference)
            self._stream.flush(timeout_sec=0.0)
        except BaseException:
            self._stream.disconnect()
            raise
        self._last_write = time.monotonic()

    @property
    def steps(self) -> int:
        """Control steps logged so far (sent or buffered)."""
        return self._steps

    def log_step(
        self,
        t: float,
        x: float,
        y: float,
        theta: float,
        v: float,
        omega: float,
        delta: float,
        tau: float,
        delta_cmd: float,
    ) -> None:
        """Buffer one control step: the state at ``t`` and the inputs applied from ``t``.

        Args:
            t, x, y, theta, v, omega, delta, tau, delta_cmd: one row of a run file (``COLUMNS`` of
                ``testbed.trajectory``): time [s], rear-axle position [m, m] and yaw [rad] in the world
                frame, speed [m/s], yaw rate [rad/s], steering angle [rad], throttle applied [-],
                steering command [rad].

        Raises:
            ConfigError: if the recorder is closed.
        """
        if self._closed:
            raise ConfigError(f"RunRecorder {self.run_id}: log_step after close")
        self._rows.append((t, x, y, theta, v, omega, delta, tau, delta_cmd))
        self._steps += 1
        if len(self._rows) >= self.flush_every:
            now = time.monotonic()
            if now - self._last_write >= self.min_flush_interval_s:
                self._last_write = now
                self._send_buffer()
                self._stream.flush(timeout_sec=0.0)  # start writing; do not wait for the disk

    def log_plan(self, t: float, predicted_xy: np.ndarray, solve_ms: float) -> None:
        """Buffer a controller step at ``t``: its predicted path (shape ``(H + 1, 2)``, m, world frame) and
        its time, ms. Sent with the buffered steps (one chunk per entity per write; logging each plan as
        an archetype took about 0.8 ms, as long as the plant's step)."""
        if self._closed:
            raise ConfigError(f"RunRecorder {self.run_id}: log_plan after close")
        xy = np.asarray(predicted_xy, dtype=np.float32)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 1:
            raise ConfigError(f"RunRecorder.log_plan: predicted_xy must have shape (H + 1, 2), got {xy.shape}")
        if not self._plans_styled:  # colours and radii once, static; the paths themselves over time
            self._plans_styled = True
            self._stream.log(PATHS.plan, rr.LineStrips2D.from_fields(colors=[_PLAN_COLOR], radii=0.004), static=True)
            self._stream.log(PATHS.plan_car, rr.Points2D.from_fields(colors=[_CAR_COLOR], radii=0.01), static=True)
        self._plans.append((float(t), xy, float(solve_ms)))

    def log_rows(self, rows: np.ndarray) -> None:
        """Log many steps at once (after any buffered ones) and flush them.

        Args:
            rows: shape ``(n, 9)``, columns ``testbed.trajectory.COLUMNS`` (units as in ``log_step``).

        Raises:
            ConfigError: if the recorder is closed or ``rows`` is not of shape ``(n, 9)``.
        """
        if self._closed:
            raise ConfigError(f"RunRecorder {self.run_id}: log_rows after close")
        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != len(COLUMNS):
            raise ConfigError(f"RunRecorder.log_rows: rows must have shape (n, {len(COLUMNS)}), got {rows.shape}")
        self._send_buffer()
        self._send(rows)
        self._steps += len(rows)
        self._stream.flush(timeout_sec=0.0)

    def close(self) -> None:
        """Send the buffered steps, write the file's footer and close it. Closing twice does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_buffer()
            self._stream.flush()
        finally:
            self._stream.disconnect()

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    def _send_buffer(self) -> None:
        if self._rows:
            rows = np.array(self._rows, dtype=float)
            self._rows.clear()
            self._send(rows)
        if self._plans:
            plans, self._plans = self._plans, []
            self._send_plans(plans)

    def _send_plans(self, plans: list[tuple[float, np.ndarray, float]]) -> None:
        """Send buffered plans as one chunk per entity: the predicted paths, their first points, the times."""
        n = len(plans)
        nanos = np.rint(np.array([p[0] for p in plans]) * 1e9).astype(np.int64).astype("timedelta64[ns]")
        times = [rr.TimeColumn(TIMELINE, duration=nanos)]
        offsets = np.arange(n + 1, dtype=np.int32)
        build, send = self._columns, self._stream.send_columns
        paths = [p[1] for p in plans]
        lengths = np.concatenate([[0], np.cumsum([len(xy) for xy in paths])]).astype(np.int32)
        send(PATHS.plan, times, build.strips(np.concatenate(paths), lengths, offsets), strict=True)
        send(PATHS.plan_car, times, build.points(np.array([xy[0] for xy in paths]), offsets), strict=True)
        solve_ms = np.array([p[2] for p in plans], dtype=float)
        send(PATHS.solve_ms, times, build.scalars(solve_ms, offsets), strict=True)

    def _send(self, rows: np.ndarray) -> None:
        """Send rows, shape ``(n, 9)``, as one chunk per entity."""
        n = len(rows)
        if n == 0:
            return
        build = self._columns
        nanos = np.rint(rows[:, 0] * 1e9).astype(np.int64).astype("timedelta64[ns]")
        times = [rr.TimeColumn(TIMELINE, duration=nanos)]
        offsets = np.arange(n + 1, dtype=np.int32)  # one component instance per row
        pose = np.zeros((n, 7), dtype=np.float32)  # translation (x, y, 0), quaternion (0, 0, sin, cos)
        pose[:, 0:2] = rows[:, 1:3]
        pose[:, 5] = np.sin(0.5 * rows[:, 3])
        pose[:, 6] = np.cos(0.5 * rows[:, 3])
        segments = np.empty((n, 2, 2), dtype=np.float32)  # (previous position, position)
        segments[:, 1] = pose[:, 0:2]
        segments[0, 0] = pose[0, 0:2] if self._last_xy is None else self._last_xy
        segments[1:, 0] = pose[:-1, 0:2]
        self._last_xy = pose[-1, 0:2].copy()
        send = self._stream.send_columns
        send(PATHS.car, times, build.pose(pose, offsets), strict=True)
        send(PATHS.trail, times, build.segments(segments, offsets), strict=True)
        for name in SIGNALS:
            values = np.ascontiguousarray(rows[:, COLUMNS.index(name)])
            send(getattr(PATHS, name), times, build.scalars(values, offsets), strict=True)


@dataclasses.dataclass(frozen=True)
class _ComponentColumns:
    """Builds component columns straight from NumPy arrays, without Rerun's per-archetype conversion.

    The descriptors and Arrow types are read once from Rerun's own archetypes and component batches,
    so they follow the installed Rerun version. Building a write's 7 chunks this way takes a fraction
    of the time ``Archetype.columns(...)`` takes (~65 µs against ~400 µs for 30 rows).
    """

    scalar: rr.ComponentDescriptor
    translation: rr.ComponentDescriptor
    quaternion: rr.ComponentDescriptor
    strip: rr.ComponentDescriptor
    position: rr.ComponentDescriptor
    vec3_type: pa.DataType
    vec4_type: pa.DataType
    strip_type: pa.DataType
    position_type: pa.DataType

    @classmethod
    def create(cls) -> _ComponentColumns:
        (scalar,) = rr.Scalars.columns(scalars=[0.0])
        translation, quaternion = rr.Transform3D.columns(translation=[[0.0] * 3], quaternion=[[0.0, 0.0, 0.0, 1.0]])
        (strip,) = rr.LineStrips2D.columns(strips=[[[0.0, 0.0], [1.0, 0.0]]])
        (position,) = rr.Points2D.columns(positions=[[0.0, 0.0]])
        components = rr.components
        return cls(
            *(column.component_descriptor() for column in (scalar, translation, quaternion, strip, position)),
            vec3_type=components.Translation3DBatch([[0.0] * 3]).as_arrow_array().type,
            vec4_type=components.RotationQuatBatch([[0.0, 0.0, 0.0, 1.0]]).as_arrow_array().type,
            strip_type=components.LineStrip2DBatch([[[0.0, 0.0], [1.0, 0.0]]]).as_arrow_array().type,
            position_type=components.Position2DBatch([[0.0, 0.0]]).as_arrow_array().type,
        )

    def pose(self, pose: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``Transform3D`` translation and quaternion (x, y, z, w) from float32 ``(n, 7)``."""
        translation = pa.FixedSizeListArray.from_arrays(pa.array(pose[:, :3].ravel()), type=self.vec3_type)
        quaternion = pa.FixedSizeListArray.from_arrays(pa.array(pose[:, 3:].ravel()), type=self.vec4_type)
        return [
            rr.ComponentColumn(self.translation, rr.components.Translation3DBatch(translation), offsets=offsets),
            rr.ComponentColumn(self.quaternion, rr.components.RotationQuatBatch(quaternion), offsets=offsets),
        ]

    def segments(self, segments: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``LineStrips2D:strips``, one two-point strip per row, from float32 ``(n, 2, 2)``."""
        return self.strips(segments.reshape(-1, 2), 2 * offsets, offsets)

    def strips(self, points: np.ndarray, lengths: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``LineStrips2D:strips``, one strip per row: float32 points ``(m, 2)``, strip k spanning
        ``points[lengths[k]:lengths[k + 1]]``."""
        flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).ravel())
        points = pa.FixedSizeListArray.from_arrays(flat, type=self.strip_type.value_type)
        strips = pa.ListArray.from_arrays(pa.array(lengths), points, type=self.strip_type)
        return [rr.ComponentColumn(self.strip, rr.components.LineStrip2DBatch(strips), offsets=offsets)]

    def points(self, points: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``Points2D:positions``, one point per row, from float32 ``(n, 2)``."""
        flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).ravel())
        positions = pa.FixedSizeListArray.from_arrays(flat, type=self.position_type)
        return [rr.ComponentColumn(self.position, rr.components.Position2DBatch(positions), offsets=offsets)]

    def scalars(self, values: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``Scalars:scalars`` from float64 ``(n,)``."""
        return [rr.ComponentColumn(self.scalar, rr.components.ScalarBatch(pa.array(values)), offsets=offsets)]


def blueprint(*, closed_loop: bool = False) -> rrb.Blueprint:
    """The viewer layout: the map (car, trail, track) beside speed, yaw rate, steering and throttle;
    for a closed loop also the plan view (reference, the latest predicted plan) and the solve time."""
    up_to_cursor = rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    map_view = rrb.Spatial2DView(name="map", origin="/", contents=f"/{PATHS.map}/**", time_ranges=up_to_cursor)

    def series(name: str, *signals: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin=f"/{PATHS.signals}", contents=[f"/{s}" for s in signals])

    views = [
        series("speed v [m/s]", PATHS.v),
        series("yaw rate omega [rad/s]", PATHS.omega),
        series("steering delta, delta_cmd [rad]", PATHS.delta, PATHS.delta_cmd),
        series("throttle tau [-]", PATHS.tau),
    ]
    left: rrb.Container | rrb.View = map_view
    if closed_loop:
        views.append(series("controller time [ms]", PATHS.solve_ms))
        plan_view = rrb.Spatial2DView(name="plan (latest step)", origin="/", contents=f"/{PATHS.plan_root}/**")
        left = rrb.Vertical(map_view, plan_view)
    plots = rrb.Vertical(*views)
    return rrb.Blueprint(rrb.Horizontal(left, plots, column_shares=[3, 2]), rrb.TimePanel(timeline=TIMELINE))


def record_trajectory(trajectory: Trajectory, path: str | Path, *, track_xy: np.ndarray | None = None) -> Path:
    """Record a finished run: the same entity paths and rows as streaming it step by step.

    Args:
        trajectory: the run; its ``run_id`` names the recording (the file's stem if it has none).
        path: the ``.rrd`` file to write.
        track_xy: a track to draw, shape ``(m, 2)``, ``[m, m]``; or None.

    Returns:
        The path written.

    Raises:
        ConfigError: as ``RunRecorder``.
    """
    path = Path(path)
    rows = np.column_stack([trajectory.t, trajectory.states, trajectory.inputs])
    with RunRecorder(path, run_id=trajectory.run_id or path.stem, track_xy=track_xy) as recorder:
        recorder.log_rows(rows)
    return path


def _writable_rrd_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix != ".rrd":
        raise ConfigError(f"RunRecorder: path {str(path)!r} must end in .rrd")
    if path.is_dir():
        raise ConfigError(f"RunRecorder: path {str(path)!r} is a folder; pass a file name ending in .rrd")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
    except OSError as error:
        raise ConfigError(
            f"RunRecorder: cannot write {str(path)!r} ({error.strerror or error}); pass a path in a writable folder"
        ) from None
    return path


def _validate_track(track_xy: np.ndarray) -> np.ndarray:
    track = np.asarray(track_xy, dtype=float)
    if track.ndim != 2 or track.shape[1] != 2 or len(track) < 2:
        raise ConfigError(f"RunRecorder: track_xy must have shape (m, 2) with m >= 2, got {track.shape}")
    if not np.isfinite(track).all():
        raise ConfigError("RunRecorder: track_xy must be finite")
    return track


def _log_static(stream: rr.RecordingStream, track: np.ndarray | None) -> None:
    """The y-flip on the map, the car's geometry, the trail's and the series' styles, and the track."""
    stream.log(PATHS.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True, strict=True)
    length = vehicle.WHEELBASE_M + 2.0 * _OVERHANG_M
    body = rr.Boxes2D(
        centers=[[0.5 * vehicle.WHEELBASE_M, 0.0]],
        half_sizes=[[0.5 * length, 0.5 * vehicle.TRACK_M + 0.01]],
        colors=[_CAR_COLOR],
    )
    stream.log(PATHS.car_body, body, static=True, strict=True)
    heading = rr.Arrows2D(origins=[[0.0, 0.0]], vectors=[[length, 0.0]], colors=[_CAR_COLOR], radii=0.005)
    stream.log(PATHS.car_heading, heading, static=True, strict=True)
    stream.log(PATHS.trail, rr.LineStrips2D.from_fields(colors=[_TRAIL_COLOR], radii=0.004), static=True, strict=True)
    for name, legend, color in _SERIES_STYLE:
        stream.log(getattr(PATHS, name), rr.SeriesLines(names=legend, colors=[color]), static=True, strict=True)
    if track is not None:
        stream.log(PATHS.track, rr.LineStrips2D([track], colors=[_TRACK_COLOR], radii=0.003), static=True, strict=True)


def _log_reference(stream: rr.RecordingStream, reference: np.ndarray) -> None:
    """A closed loop's reference path on the map and in the plan view (with the plan view's y-flip)."""
    stream.log(PATHS.plan_root, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True, strict=True)
    line = rr.LineStrips2D([reference], colors=[_TRACK_COLOR], radii=0.003)
    stream.log(PATHS.reference, line, static=True, strict=True)
    stream.log(PATHS.plan_reference, line, static=True, strict=True)
    stream.log(PATHS.solve_ms, rr.SeriesLines(names="controller [ms]", colors=[_PLAN_COLOR]), static=True, strict=True)

"""Rerun recordings of runs: one streamed ``.rrd`` file per run, laid out for the viewer (DESIGN.md §5).

``RunRecorder`` owns one Rerun recording stream that saves to an ``.rrd`` file. It buffers control
steps and writes them out as columns, one chunk per entity, every ``flush_every`` steps but at most
once per ``min_flush_interval_s`` of wall-clock time; a run killed part-way thus leaves a readable
file (without footer) holding all but its last unwritten steps. ``close`` writes the rest and the
footer. ``recording`` writes a run's file under a partial name and renames it into place when the run
completes; ``record_trajectory`` records a finished ``Trajectory`` with the same entity paths and rows.
What a recording holds and how it is laid out is in ``testbed.outputs.layout``; reading files back is
``testbed.outputs.rrd_files``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

import numpy as np
import pyarrow as pa
import rerun as rr

from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.errors import ConfigError
from testbed.outputs.layout import (
    PATHS,
    SIGNALS,
    blueprint,
    log_measurement_style,
    log_plan_style,
    log_reference,
    log_static,
)
from testbed.outputs.rrd_files import TIMELINE

PARTIAL_SUFFIX = ".partial.rrd"
"""A recording is written as ``<stem>.partial.rrd`` until its run completes (``recording``)."""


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
        self._measured: list[tuple[float, np.ndarray, np.ndarray | None]] = []
        self._measured_styled = False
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
            log_static(self._stream, track)
            if reference is not None:
                log_reference(self._stream, reference)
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
        its time, ms. Sent with the buffered steps, one chunk per entity per write."""
        if self._closed:
            raise ConfigError(f"RunRecorder {self.run_id}: log_plan after close")
        xy = np.asarray(predicted_xy, dtype=np.float32)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 1:
            raise ConfigError(f"RunRecorder.log_plan: predicted_xy must have shape (H + 1, 2), got {xy.shape}")
        if not self._plans_styled:  # colours and radii once, static; the paths themselves over time
            self._plans_styled = True
            log_plan_style(self._stream)
        self._plans.append((float(t), xy, float(solve_ms)))

    def log_measurement(self, t: float, measured: np.ndarray, estimate: np.ndarray | None) -> None:
        """Buffer, at ``t``, the pose the sensors delivered (x, y, theta), shape ``(3,)``, and the estimator's (or
        None); sent with the buffered steps (``map/measured``, ``map/estimate``)."""
        if self._closed:
            raise ConfigError(f"RunRecorder {self.run_id}: log_measurement after close")
        if not self._measured_styled:
            self._measured_styled = True
            log_measurement_style(self._stream)
        pose = np.asarray(measured, dtype=np.float32)[:2]
        self._measured.append((float(t), pose, None if estimate is None else np.asarray(estimate, np.float32)[:2]))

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
        if self._measured:
            measured, self._measured = self._measured, []
            self._send_measured(measured)

    def _send_measured(self, measured: list[tuple[float, np.ndarray, np.ndarray | None]]) -> None:
        """Send buffered measured (and estimated) positions as one chunk per entity."""
        nanos = np.rint(np.array([m[0] for m in measured]) * 1e9).astype(np.int64).astype("timedelta64[ns]")
        times = [rr.TimeColumn(TIMELINE, duration=nanos)]
        offsets = np.arange(len(measured) + 1, dtype=np.int32)
        send, build = self._stream.send_columns, self._columns
        send(PATHS.measured, times, build.points(np.array([m[1] for m in measured]), offsets), strict=True)
        if all(m[2] is not None for m in measured):
            send(PATHS.estimate, times, build.points(np.array([m[2] for m in measured]), offsets), strict=True)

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
    so they follow the installed Rerun version.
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


@contextlib.contextmanager
def recording(
    path: str | Path, *, run_id: str, track_xy: np.ndarray | None = None, reference_xy: np.ndarray | None = None
) -> Iterator[RunRecorder]:
    """A ``RunRecorder`` writing ``<stem>.partial.rrd`` beside ``path``, renamed onto ``path`` when the block
    completes without an exception (a killed or failed run leaves only the partial file).

    Raises:
        ConfigError: as ``RunRecorder``.
    """
    path = Path(path)
    partial = path.with_name(path.stem + PARTIAL_SUFFIX)
    with RunRecorder(partial, run_id=run_id, track_xy=track_xy, reference_xy=reference_xy) as recorder:
        yield recorder
    partial.replace(path)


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

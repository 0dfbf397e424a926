"""Rerun recordings of runs: one streamed ``.rrd`` file per run, laid out for the viewer (docs/design.md §5).

``RunRecorder`` owns one Rerun recording stream that saves to an ``.rrd`` file. It buffers control
steps and writes them out as columns, one chunk per entity, every ``flush_every`` steps but at most
once per ``min_flush_interval_s`` of wall-clock time; a run killed part-way thus leaves a readable
file (without footer) holding all but its last unwritten steps, laid out by the provisional blueprint.
``close`` writes the rest, the description (``note`` adds the run's facts to it), the final blueprint
(plots spanning the whole run, y ranges from the data) and the footer. ``recording`` writes a run's
file under a partial name and renames it into place when the run completes; ``record_trajectory``
records a finished ``Trajectory`` with the same entity paths and rows. What a recording holds and how
it is laid out is in ``testbed.outputs.rerun.layout``; reading files back is ``testbed.outputs.rerun.rrd_files``
(the data) and ``testbed.outputs.rerun.views.read_blueprint`` (the layout).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import rerun as rr

from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.errors import ConfigError
from testbed.outputs.rerun.columns import ComponentColumns, time_column
from testbed.outputs.rerun.layout import (
    PATHS,
    SIGNALS,
    TRAIL_POINTS,
    TRAIL_STEPS,
    blueprint,
    body_frame,
    describe_run,
    follow_half_width,
    log_measurement_style,
    log_plan_style,
    log_reference,
    log_static,
)
from testbed.outputs.rerun.views import data_range, log_description

PARTIAL_SUFFIX = ".partial.rrd"
"""A recording is written as ``<stem>.partial.rrd`` until its run completes (``recording``)."""

_UNFINISHED = (
    "**{run_id}**: a run that has not ended, or was killed: its description, its final layout (the plots over the "
    "whole run) and its last buffered steps are written when it ends."
)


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
        reference_xy: a closed loop's reference path, shape ``(m, 2)``, ``[m, m]``, world frame; or None. With
            it the recording has the follow view and the controller-time plot.

    Raises:
        ConfigError: a path not ending in ``.rrd`` or not writable, an empty run id, ``flush_every``
            < 1, a negative ``min_flush_interval_s``, or ``track_xy`` (``reference_xy``) not finite of shape
            ``(m, 2)``, m >= 2.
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
        self._follow = reference is not None
        self._rows: list[tuple[float, ...]] = []
        self._last_row: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self._plans: list[tuple[float, np.ndarray, float, np.ndarray | None, tuple[float, ...]]] = []
        self._plans_styled = False
        self._measured: list[tuple[float, np.ndarray, np.ndarray | None, tuple[float, ...]]] = []
        self._measured_styled = False
        self._last_xy: np.ndarray | None = None
        self._recent = np.empty((0, 2))  # the last TRAIL_STEPS positions sent (the follow view's trail)
        self._ranges: dict[str, tuple[float, float]] = {}
        for drawn in (line for line in (track, reference) if line is not None):  # the map's extent: "x", "y"
            self._extend_range("x", drawn[:, 0]), self._extend_range("y", drawn[:, 1])
        self._t_end = 0.0
        self._facts: dict[str, Any] = {}
        self._reach: list[np.ndarray] = []  # how far each plan and window reach from the car, m
        self._steps = 0
        self._closed = False
        self._columns = ComponentColumns.create()
        self._stream = rr.RecordingStream(application_id, recording_id=run_id)
        try:
            self._stream.save(self.path)
            self._stream.send_blueprint(blueprint(closed_loop=self._follow), make_active=True, make_default=True)
            self._stream.send_recording_name(run_id)
            log_static(self._stream, track)
            if reference is not None:
                log_reference(self._stream, reference)
            log_description(self._stream, _UNFINISHED.format(run_id=run_id))  # replaced at close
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
        self._last_row = row = (t, x, y, theta, v, omega, delta, tau, delta_cmd)
        self._rows.append(row)
        self._steps += 1
        if len(self._rows) >= self.flush_every:
            now = time.monotonic()
            if now - self._last_write >= self.min_flush_interval_s:
                self._last_write = now
                self._send_buffer()
                self._stream.flush(timeout_sec=0.0)  # start writing; do not wait for the disk

    def log_plan(
        self, t: float, predicted_xy: np.ndarray, solve_ms: float, reference_xy: np.ndarray | None = None
    ) -> None:
        """Buffer a controller step at ``t`` (after ``log_step`` of that step, whose pose is the follow view's
        frame): its predicted path, shape ``(H + 1, 2)``, m, world frame, its time, ms, and the reference
        window it was given, shape ``(m, 2)``, m, world frame (or None). Sent with the buffered steps, one
        chunk per entity per write, in the car's body frame."""
        if self._closed:
            raise ConfigError(f"RunRecorder {self.run_id}: log_plan after close")
        xy = np.asarray(predicted_xy, dtype=float)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 1:
            raise ConfigError(f"RunRecorder.log_plan: predicted_xy must have shape (H + 1, 2), got {xy.shape}")
        window = None if reference_xy is None else np.asarray(reference_xy, dtype=float)
        if window is not None and (window.ndim != 2 or window.shape[1] != 2):
            raise ConfigError(f"RunRecorder.log_plan: reference_xy must have shape (m, 2), got {window.shape}")
        if not self._plans_styled:  # colours and radii once, static; the paths themselves over time
            self._plans_styled = True
            log_plan_style(self._stream)
        self._plans.append((float(t), xy, float(solve_ms), window, self._last_row[1:4]))

    def log_measurement(self, t: float, measured: np.ndarray, estimate: np.ndarray | None) -> None:
        """Buffer, at ``t`` (after ``log_step`` of that step), the pose the sensors delivered (x, y, theta), shape
        ``(3,)``, and the estimator's (or None); sent with the buffered steps (``map/measured``, ``map/estimate``
        and, for a closed loop, their positions in the car's body frame)."""
        if self._closed:
            raise ConfigError(f"RunRecorder {self.run_id}: log_measurement after close")
        if not self._measured_styled:
            self._measured_styled = True
            log_measurement_style(self._stream, follow=self._follow)
        pose = np.asarray(measured, dtype=float)[:2]
        estimated = None if estimate is None else np.asarray(estimate, dtype=float)[:2]
        self._measured.append((float(t), pose, estimated, self._last_row[1:4]))

    def note(self, facts: Mapping[str, Any]) -> None:
        """Add facts of the run to its description (written at ``close``): a run's metadata (``run_id``,
        ``campaign``, ``maneuver``, ``params``, ``controller``, ``reference``, ``plant``, ``vehicle``,
        ``realism``) and, for a closed loop, ``metrics`` (``ClosedLoopResult.metrics``); other keys are kept
        but not shown."""
        self._facts.update(facts)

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
        if len(rows):
            self._last_row = tuple(rows[-1])
        self._stream.flush(timeout_sec=0.0)

    def close(self) -> None:
        """Send the buffered steps, the description and the final blueprint, write the file's footer and close
        it. Closing twice does nothing."""
        self._finish(stopped=False)

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self._finish(stopped=kind is not None)

    def _finish(self, *, stopped: bool) -> None:
        """``close``; ``stopped``: the run ended by an exception (the description says so)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_buffer()
            text = describe_run(
                self.run_id,
                self._facts,
                steps=self._steps,
                t_end_s=self._t_end,
                closed_loop=self._follow,
                stopped=stopped,
            )
            log_description(self._stream, text)
            reach = np.concatenate(self._reach) if self._reach else np.empty(0)
            final = blueprint(
                closed_loop=self._follow,
                t_end_s=self._t_end,
                ranges=self._ranges,
                follow_half_width_m=follow_half_width(reach),
            )
            self._stream.send_blueprint(final, make_active=True, make_default=True)
            self._stream.flush()
        finally:
            self._stream.disconnect()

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

    def _extend_range(self, name: str, values: np.ndarray) -> None:
        """Widen signal ``name``'s (min, max) over the run by ``values`` (non-finite ones ignored)."""
        found = data_range(values)
        if found is not None:
            low, high = self._ranges.get(name, found)
            self._ranges[name] = (min(low, found[0]), max(high, found[1]))

    def _send_measured(self, measured: list[tuple[float, np.ndarray, np.ndarray | None, tuple[float, ...]]]) -> None:
        """Send buffered measured (and estimated) positions as one chunk per entity, on the map and (for a closed
        loop) in the car's body frame."""
        times = time_column(np.array([m[0] for m in measured]))
        offsets = np.arange(len(measured) + 1, dtype=np.int32)
        send, build = self._stream.send_columns, self._columns
        poses = np.array([m[3] for m in measured])
        for column, on_map, in_car in (
            (1, PATHS.measured, PATHS.plan_measured),
            (2, PATHS.estimate, PATHS.plan_estimate),
        ):
            if not all(m[column] is not None for m in measured):
                continue
            points = np.array([m[column] for m in measured])
            send(on_map, times, build.points(points.astype(np.float32), offsets), strict=True)
            if self._follow:
                send(in_car, times, build.points(body_frame(points, poses), offsets), strict=True)

    def _send_plans(self, plans: list[tuple[float, np.ndarray, float, np.ndarray | None, tuple[float, ...]]]) -> None:
        """Send buffered plans as one chunk per entity: the predicted paths and the reference windows in the car's
        body frame, the controller's times."""
        n = len(plans)
        times = time_column(np.array([p[0] for p in plans]))
        offsets = np.arange(n + 1, dtype=np.int32)
        build, send = self._columns, self._stream.send_columns
        poses = np.array([p[4] for p in plans])
        counts = np.array([len(p[1]) for p in plans])
        body = body_frame(np.concatenate([p[1] for p in plans]), np.repeat(poses, counts, axis=0))
        lengths = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        send(PATHS.plan, times, build.strips(body, lengths, offsets), strict=True)
        reach = np.maximum.reduceat(np.abs(body).max(axis=1), lengths[:-1])  # each plan's farthest point, m
        windows = [np.empty((0, 2)) if p[3] is None else p[3] for p in plans]
        counts = np.array([len(w) for w in windows])
        if counts.any():
            body = body_frame(np.concatenate(windows), np.repeat(poses, counts, axis=0))
            starts = np.concatenate([[0], np.cumsum(counts)])
            send(PATHS.plan_window, times, build.points(body, starts), strict=True)
            if counts.all():
                reach = np.maximum(reach, np.maximum.reduceat(np.abs(body).max(axis=1), starts[:-1]))
        self._reach.append(reach)
        solve_ms = np.array([p[2] for p in plans], dtype=float)
        self._extend_range("solve_ms", solve_ms)
        send(PATHS.solve_ms, times, build.scalars(solve_ms, offsets), strict=True)

    def _send(self, rows: np.ndarray) -> None:
        """Send rows, shape ``(n, 9)``, as one chunk per entity (and, for a closed loop, the follow view's trail)."""
        n = len(rows)
        if n == 0:
            return
        build = self._columns
        times = time_column(rows[:, 0])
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
        self._t_end = max(self._t_end, float(rows[-1, 0]))
        send = self._stream.send_columns
        send(PATHS.car, times, build.pose(pose, offsets), strict=True)
        send(PATHS.trail, times, build.segments(segments, offsets), strict=True)
        self._extend_range("x", rows[:, 1]), self._extend_range("y", rows[:, 2])
        for name in SIGNALS:
            values = np.ascontiguousarray(rows[:, COLUMNS.index(name)])
            self._extend_range(name, values)
            send(getattr(PATHS, name), times, build.scalars(values, offsets), strict=True)
        if self._follow:
            send(PATHS.plan_trail, times, build.strips(*self._trail(rows), offsets), strict=True)

    def _trail(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each row's last ``TRAIL_STEPS`` positions (``TRAIL_POINTS`` of them, oldest first; from the run's start
        while it is shorter) in its body frame: points, shape ``(n * TRAIL_POINTS, 2)``, and strip lengths."""
        n, kept = len(rows), len(self._recent)
        history = np.vstack([self._recent, rows[:, 1:3]])
        back = np.rint(np.linspace(TRAIL_STEPS, 0, TRAIL_POINTS)).astype(int)
        index = np.maximum(kept + np.arange(n)[:, None] - back[None, :], 0)
        points = body_frame(history[index].reshape(-1, 2), np.repeat(rows[:, 1:4], TRAIL_POINTS, axis=0))
        self._recent = history[-TRAIL_STEPS:]
        return points, (TRAIL_POINTS * np.arange(n + 1)).astype(np.int32)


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
        recorder.note(trajectory.meta)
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

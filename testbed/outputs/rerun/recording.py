"""Rerun recordings of runs: one streamed ``.rrd`` file per run, laid out for the viewer (docs/design.md §5).

``RunRecorder`` owns one Rerun recording stream that saves to an ``.rrd`` file. It buffers control
steps and writes them out as columns, one chunk per entity, every ``flush_every`` steps but at most
once per ``min_flush_interval_s`` of wall-clock time; a run killed part-way thus leaves a readable
file (without footer) holding all but its last unwritten steps, laid out by the provisional blueprint.
``close`` writes the rest, the description (``note`` adds the run's facts to it), the final blueprint
(plots spanning the whole run, y ranges from the data) and the footer. ``recording`` writes a run's
file under a partial name and renames it into place when the run completes; ``record_trajectory``
records a finished ``Trajectory`` with the same entity paths and rows. Given a tracking run's ``reference``, a
recording also holds, per step, the errors against it (``testbed.outputs.rerun.tracking_errors``). What a recording
holds and how it is laid out is in ``testbed.outputs.rerun.layout``, how the buffered data is sent in
``testbed.outputs.rerun.chunks``; reading files back is ``testbed.outputs.rerun.rrd_files``.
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

from testbed.control.closed_loop import followed
from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.errors import ConfigError
from testbed.outputs.rerun.chunks import Measured, Plans, RunChunks
from testbed.outputs.rerun.description import describe_run
from testbed.outputs.rerun.layout import (
    blueprint,
    follow_half_width,
    log_error_style,
    log_follow_grid,
    log_map_grid,
    log_measurement_style,
    log_plan_style,
    log_reference,
    log_static,
)
from testbed.outputs.rerun.views import log_description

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
        reference: a tracking run's whole reference run, or None. With it the recording adds, per step, the
            reference's speed and the errors against it at the step's time (``testbed.outputs.rerun.tracking_errors``;
            under realism against its true path, as ``testbed.control.closed_loop.followed``) and their plots; its
            path is ``reference_xy`` if that is None.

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
        reference: Trajectory | None = None,
    ):
        if not run_id:
            raise ConfigError("RunRecorder: run_id must be a non-empty string")
        if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 1:
            raise ConfigError(f"RunRecorder: flush_every must be an integer >= 1, got {flush_every!r}")
        if not (isinstance(min_flush_interval_s, (int, float)) and min_flush_interval_s >= 0.0):
            raise ConfigError(f"RunRecorder: min_flush_interval_s must be >= 0, got {min_flush_interval_s!r}")
        track = None if track_xy is None else _validate_track(track_xy)
        reference = None if reference is None else followed(reference)  # under realism: its true path
        if reference_xy is None and reference is not None:
            reference_xy = reference.states[:, :2]
        path_xy = None if reference_xy is None else _validate_track(reference_xy)
        self._reference = reference
        self.path = _writable_rrd_path(path)
        self.run_id = run_id
        self.flush_every = flush_every
        self.min_flush_interval_s = float(min_flush_interval_s)
        self._follow = path_xy is not None
        self._rows: list[tuple[float, ...]] = []
        self._last_row: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self._plans: Plans = []
        self._plans_styled = False
        self._measured: Measured = []
        self._measured_styled = False
        self._facts: dict[str, Any] = {}
        self._steps = 0
        self._closed = False
        self._stream = rr.RecordingStream(application_id, recording_id=run_id)
        self._chunks = chunks = RunChunks(self._stream, follow=self._follow, reference=reference)
        for drawn in (line for line in (track, path_xy) if line is not None):  # the map's extent: "x", "y"
            chunks.extend_range("x", drawn[:, 0]), chunks.extend_range("y", drawn[:, 1])
        try:
            self._stream.save(self.path)
            provisional = blueprint(closed_loop=self._follow, errors=reference is not None)
            self._stream.send_blueprint(provisional, make_active=True, make_default=True)
            self._stream.send_recording_name(run_id)
            log_static(self._stream, track)
            log_map_grid(self._stream, chunks.ranges.get("x"), chunks.ranges.get("y"))
            if path_xy is not None:
                log_reference(self._stream, path_xy)
            if reference is not None:
                log_error_style(self._stream)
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
        self._chunks.send_rows(rows)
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
                {**self._facts, **self._chunks.facts},
                steps=self._steps,
                t_end_s=self._chunks.t_end,
                closed_loop=self._follow,
                stopped=stopped,
                errors=self._reference is not None,
            )
            log_description(self._stream, text)
            chunks = self._chunks
            half_width = follow_half_width(np.concatenate(chunks.reach) if chunks.reach else np.empty(0))
            log_map_grid(self._stream, chunks.ranges.get("x"), chunks.ranges.get("y"))
            if self._follow:
                log_follow_grid(self._stream, half_width)
            final = blueprint(
                closed_loop=self._follow,
                errors=self._reference is not None,
                t_end_s=chunks.t_end,
                ranges=chunks.ranges,
                follow_half_width_m=half_width,
            )
            self._stream.send_blueprint(final, make_active=True, make_default=True)
            self._stream.flush()
        finally:
            self._stream.disconnect()

    def _send_buffer(self) -> None:
        if self._rows:
            rows = np.array(self._rows, dtype=float)
            self._rows.clear()
            self._chunks.send_rows(rows)
        if self._plans:
            plans, self._plans = self._plans, []
            self._chunks.send_plans(plans)
        if self._measured:
            measured, self._measured = self._measured, []
            self._chunks.send_measured(measured)


@contextlib.contextmanager
def recording(
    path: str | Path,
    *,
    run_id: str,
    track_xy: np.ndarray | None = None,
    reference_xy: np.ndarray | None = None,
    reference: Trajectory | None = None,
) -> Iterator[RunRecorder]:
    """A ``RunRecorder`` writing ``<stem>.partial.rrd`` beside ``path``, renamed onto ``path`` when the block
    completes without an exception (a killed or failed run leaves only the partial file).

    Raises:
        ConfigError: as ``RunRecorder``.
    """
    path = Path(path)
    partial = path.with_name(path.stem + PARTIAL_SUFFIX)
    options = {"track_xy": track_xy, "reference_xy": reference_xy, "reference": reference}
    with RunRecorder(partial, run_id=run_id, **options) as recorder:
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

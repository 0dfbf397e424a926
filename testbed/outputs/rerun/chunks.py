"""How a run recording's buffered steps, plans and measurements become Rerun columns: one chunk per entity per write.

``RunChunks`` sends what ``testbed.outputs.rerun.recording.RunRecorder`` buffered, on the entity paths of
``testbed.outputs.rerun.layout``, and keeps what the final layout needs: each signal's range over the run, the run's
last time, how far the plans reach, and the facts the recording found (``lost_at_s``: when a tracking run was first
more than ``LOST_M`` from its reference).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import rerun as rr

from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.outputs.rerun.columns import ComponentColumns, time_column
from testbed.outputs.rerun.layout import ERROR_SIGNALS, PATHS, SIGNALS, TRAIL_POINTS, TRAIL_STEPS, body_frame
from testbed.outputs.rerun.tracking_errors import tracking_errors
from testbed.outputs.rerun.views import data_range

Plans = list[tuple[float, np.ndarray, float, np.ndarray | None, tuple[float, ...]]]
"""Buffered plans: (t, predicted path ``(H + 1, 2)``, solve time in ms, reference window ``(m, 2)`` or None, the car's
(x, y, theta) at t)."""
Measured = list[tuple[float, np.ndarray, np.ndarray | None, tuple[float, ...]]]
"""Buffered measurements: (t, measured (x, y), estimated (x, y) or None, the car's (x, y, theta) at t)."""


class RunChunks:
    """Sends a run's data to ``stream`` as columns (module docstring).

    Args:
        stream: the recording stream.
        follow: also send the follow view's data (a closed loop's, in the car's body frame).
        reference: a tracking run's reference: also send its speed and the errors against it
            (``testbed.outputs.rerun.tracking_errors``) at each row's time; or None.

    Attributes:
        ranges: signal (and "x", "y": the map's extent) -> (min, max) over what was sent.
        t_end: the last row's time, s. reach: how far each plan and window reached from the car, m, one array per
        write. facts: what the data showed (``lost_at_s``).
    """

    def __init__(self, stream: rr.RecordingStream, *, follow: bool, reference: Trajectory | None):
        self._stream, self._follow, self._reference = stream, follow, reference
        self._columns = ComponentColumns.create()
        self._last_xy: np.ndarray | None = None
        self._recent = np.empty((0, 2))  # the last TRAIL_STEPS positions sent (the follow view's trail)
        self.ranges: dict[str, tuple[float, float]] = {}
        self.t_end = 0.0
        self.reach: list[np.ndarray] = []
        self.facts: dict[str, Any] = {}

    def extend_range(self, name: str, values: np.ndarray) -> None:
        """Widen signal ``name``'s (min, max) over the run by ``values`` (non-finite ones ignored)."""
        found = data_range(values)
        if found is not None:
            low, high = self.ranges.get(name, found)
            self.ranges[name] = (min(low, found[0]), max(high, found[1]))

    def send_measured(self, measured: list[tuple[float, np.ndarray, np.ndarray | None, tuple[float, ...]]]) -> None:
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

    def send_plans(self, plans: list[tuple[float, np.ndarray, float, np.ndarray | None, tuple[float, ...]]]) -> None:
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
        self.reach.append(reach)
        solve_ms = np.array([p[2] for p in plans], dtype=float)
        self.extend_range("solve_ms", solve_ms)
        send(PATHS.solve_ms, times, build.scalars(solve_ms, offsets), strict=True)

    def send_rows(self, rows: np.ndarray) -> None:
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
        self.t_end = max(self.t_end, float(rows[-1, 0]))
        send = self._stream.send_columns
        send(PATHS.car, times, build.pose(pose, offsets), strict=True)
        send(PATHS.trail, times, build.segments(segments, offsets), strict=True)
        self.extend_range("x", rows[:, 1]), self.extend_range("y", rows[:, 2])
        for name in SIGNALS:
            values = np.ascontiguousarray(rows[:, COLUMNS.index(name)])
            self.extend_range(name, values)
            send(getattr(PATHS, name), times, build.scalars(values, offsets), strict=True)
        if self._follow:
            send(PATHS.plan_trail, times, build.strips(*self._trail(rows), offsets), strict=True)
        if self._reference is not None:
            errors = tracking_errors(rows[:, 0], rows[:, 1:4], self._reference)
            for name in ERROR_SIGNALS:
                values = getattr(errors, name)
                self.extend_range(name, values)
                send(getattr(PATHS, name), times, build.scalars(values, offsets), strict=True)
            if errors.lost.any() and "lost_at_s" not in self.facts:
                self.facts["lost_at_s"] = float(rows[np.argmax(errors.lost), 0])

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

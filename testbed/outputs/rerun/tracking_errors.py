"""A closed loop's error against its reference at each logged row, in the reference's frame (what the recordings plot).

At time t the reference is at (x_r, y_r) heading theta_r with speed v_r (``testbed.control.closed_loop.reference_at``:
linear in time between its samples, continued along its last arc after its end; the run file's ``ref_*`` columns).
The car's position error p - p_r is split along the reference's heading:

    along = cos(theta_r) (x - x_r) + sin(theta_r) (y - y_r)     (> 0: the car is ahead of the reference)
    cross = -sin(theta_r) (x - x_r) + cos(theta_r) (y - y_r)    (> 0: the car is left of the reference)

and the heading error is wrap(theta - theta_r) in [-pi, pi) (``testbed.angles.wrap_angle``), > 0 counter-clockwise
of the reference. ``LOST_M`` (``testbed.control.closed_loop``) is the distance at which a run lost the car.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from testbed.angles import wrap_angle
from testbed.control.closed_loop import LOST_M, reference_at
from testbed.data.trajectory import Trajectory

ERROR_FLOORS = {"along_mm": 10.0, "cross_mm": 10.0, "heading_mrad": 10.0}
"""The least y span of each error plot (mm, mm, mrad): +-5 mm and +-5 mrad, the physics-cost study's drift budget
(docs/design.md §3) below which two paths are the same path; smaller errors are drawn small on it, not magnified."""


@dataclasses.dataclass(frozen=True)
class TrackingErrors:
    """The errors of rows against a reference (module docstring), each shape ``(n,)``.

    Attributes:
        along_mm: along-track position error, mm, > 0 ahead of the reference.
        cross_mm: cross-track position error, mm, > 0 left of the reference.
        heading_mrad: wrapped heading error, mrad, > 0 counter-clockwise of the reference.
        ref_v: the reference's speed, m/s.
        lost: whether the car was more than ``LOST_M`` from the reference at that row.
    """

    along_mm: np.ndarray
    cross_mm: np.ndarray
    heading_mrad: np.ndarray
    ref_v: np.ndarray
    lost: np.ndarray


def tracking_errors(t: np.ndarray, pose: np.ndarray, reference: Trajectory) -> TrackingErrors:
    """The errors at times ``t`` (s, shape ``(n,)``) of poses (x, y, theta), shape ``(n, 3)``, m, m, rad, world frame,
    against ``reference`` at the same times."""
    t = np.asarray(t, dtype=float)
    pose = np.asarray(pose, dtype=float)
    ref = reference_at(reference, t)
    dx, dy = pose[:, 0] - ref[:, 0], pose[:, 1] - ref[:, 1]
    c, s = np.cos(ref[:, 2]), np.sin(ref[:, 2])
    return TrackingErrors(
        along_mm=1e3 * (c * dx + s * dy),
        cross_mm=1e3 * (c * dy - s * dx),
        heading_mrad=1e3 * wrap_angle(pose[:, 2] - ref[:, 2]),
        ref_v=ref[:, 3].copy(),
        lost=np.hypot(dx, dy) > LOST_M,
    )

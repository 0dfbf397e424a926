"""Tracks for scripted drivers as dense polylines: the figure-eight (a lemniscate of Bernoulli, closed) and
the double lane change of ISO 3888-1 scaled to the car (open).

The eight of Table 1 starts at pose (1.327, 0.711, 5.498): that point is the crossing of the eight
and the heading is the crossing direction, 45 degrees to the lobes' axis, which is exactly where a
lemniscate of Bernoulli crosses itself. With half-length a (centre to lobe tip) the lobes are about
a long, the tips' radius of curvature is a / 3 and a lap is 5.244 a.

The double lane change (ISO 3888-1, severe lane change) is, at full scale: 15 m in the entry lane, 30 m to move
3.5 m sideways, 25 m in the side lane, 25 m back, 15 m in the exit lane. ``lane_change`` scales it by the
car's scale (1:14 for Nigel: 7.9 m long, 0.25 m offset) and joins the lanes' centre lines with cosine
transitions.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.angles import wrap_angle

EIGHT_START = (1.327, 0.711, 5.498)
"""Start pose of the eight in Table 1 of the paper: x [m], y [m], theta [rad]."""


ISO_3888_1_M = (15.0, 30.0, 25.0, 25.0, 15.0)
"""Full-scale section lengths of the ISO 3888-1 double lane change, m (entry, out, side lane, back, exit)."""
ISO_3888_1_OFFSET_M = 3.5
"""Its full-scale lateral offset, m."""
NIGEL_SCALE = 14.0
"""Nigel is a 1:14 car."""


@dataclasses.dataclass(frozen=True, eq=False)
class Track:
    """A track as a dense polyline with arc length, heading and curvature at each point.

    Attributes:
        xy: points, shape ``(n, 2)``, m; on a closed track the last point is not repeated (it closes onto xy[0]).
        s: arc length at each point, shape ``(n,)``, m.
        heading: travel direction at each point, shape ``(n,)``, rad.
        curvature: signed curvature (> 0 turning left), shape ``(n,)``, 1/m.
        length: total length, m.
        closed: whether the track closes onto its start (laps) or ends.
    """

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    length: float
    closed: bool = True

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each of ``points`` (shape ``(m, 2)``) to the track polyline, shape ``(m,)``, m."""
        a = self.xy
        b = np.roll(self.xy, -1, axis=0)
        ab = b - a
        out = np.empty(len(points))
        for i, p in enumerate(np.asarray(points, dtype=float)):
            u = np.clip(((p - a) * ab).sum(axis=1) / (ab * ab).sum(axis=1), 0.0, 1.0)
            out[i] = np.sqrt((((a + u[:, None] * ab) - p) ** 2).sum(axis=1).min())
        return out


def figure_eight(
    *, lobe_m: float = 1.0, start: tuple[float, float, float] = EIGHT_START, mirror: bool = False, n: int = 6000
) -> Track:
    """The figure-eight track through ``start``, crossing it in the start heading.

    Args:
        lobe_m: half-length a of the lemniscate (centre to lobe tip), m.
        start: (x, y, theta) of the crossing point and the direction the car crosses it in.
        mirror: False: the first lobe turns left (counter-clockwise); True: the mirror image about the
            start heading, whose first lobe turns right.
        n: number of polyline points.
    """
    u = 1.5 * math.pi + np.arange(n) * (math.tau / n)
    sin_u, cos_u = _libm(math.sin, u), _libm(math.cos, u)
    den = 1.0 + sin_u**2
    x = lobe_m * cos_u / den
    y = lobe_m * sin_u * cos_u / den
    # heading of the lemniscate at u = 3 pi / 2 is -pi / 4; rotate so it matches the start heading
    x0, y0, theta0 = start
    rotation = theta0 + math.pi / 4
    c, s_ = math.cos(rotation), math.sin(rotation)
    px, py = c * x - s_ * y, s_ * x + c * y
    if mirror:  # reflect about the line through the start along theta0
        c2, s2 = math.cos(2 * theta0), math.sin(2 * theta0)
        px, py = c2 * px + s2 * py, s2 * px - c2 * py
    xy = np.column_stack([px + x0, py + y0])
    return _track_from_points(xy)


def _libm(function: Any, *arrays: np.ndarray) -> np.ndarray:
    """``function`` (of ``math``) element by element: the C library's result, the same on every x86-64 machine,
    where numpy's vectorized sin, cos and arctan2 take CPU-specific SIMD paths (SVML on AVX-512) whose last bits
    differ, and a campaign would then not be bit-identical across machines."""
    return np.array([function(*values) for values in zip(*(a.tolist() for a in arrays), strict=True)])


def _track_from_points(xy: np.ndarray) -> Track:
    forward = np.roll(xy, -1, axis=0) - xy
    seg = _libm(math.hypot, forward[:, 0], forward[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    central = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
    heading = np.unwrap(_libm(math.atan2, central[:, 1], central[:, 0]))
    # curvature = d heading / d s by central differences on the closed curve
    dh = np.roll(heading, -1) - np.roll(heading, 1)
    dh = wrap_angle(dh)
    ds = np.roll(s, -1) - np.roll(s, 1)
    ds[0] += seg.sum()
    ds[-1] += seg.sum()
    return Track(xy=xy, s=s, heading=heading, curvature=dh / ds, length=float(seg.sum()))


def lane_change(
    *,
    scale: float = NIGEL_SCALE,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    mirror: bool = False,
    spacing_m: float = 0.001,
) -> Track:
    """The ISO 3888-1 double lane change scaled by 1 / ``scale`` (module docstring), an open track from ``start``
    along its heading, moving left (``mirror``: right) and back; points every ``spacing_m``."""
    lengths = np.array(ISO_3888_1_M) / scale
    offset = (-1.0 if mirror else 1.0) * ISO_3888_1_OFFSET_M / scale
    ends = np.cumsum(lengths)
    u = np.arange(0.0, ends[-1] + spacing_m / 2, spacing_m)
    lateral = np.zeros_like(u)
    out = (u > ends[0]) & (u <= ends[1])
    lateral[out] = offset * (1 - _libm(math.cos, math.pi * (u[out] - ends[0]) / lengths[1])) / 2
    lateral[(u > ends[1]) & (u <= ends[2])] = offset
    back = (u > ends[2]) & (u <= ends[3])
    lateral[back] = offset * (1 + _libm(math.cos, math.pi * (u[back] - ends[2]) / lengths[3])) / 2
    x0, y0, theta0 = start
    c, s_ = math.cos(theta0), math.sin(theta0)
    xy = np.column_stack([x0 + c * u - s_ * lateral, y0 + s_ * u + c * lateral])
    return open_track(xy)


def open_track(xy: np.ndarray) -> Track:
    """An open track through the points ``xy``, shape ``(n, 2)``: arc length, heading and curvature at each."""
    seg = _libm(math.hypot, *np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.unwrap(_libm(math.atan2, np.gradient(xy[:, 1]), np.gradient(xy[:, 0])))
    curvature = np.gradient(heading, s)
    return Track(xy=xy, s=s, heading=heading, curvature=curvature, length=float(s[-1]), closed=False)

"""Closed tracks for scripted drivers: the figure-eight (a lemniscate of Bernoulli) as a dense polyline.

The eight of Table 1 starts at pose (1.327, 0.711, 5.498): that point is the crossing of the eight
and the heading is the crossing direction, 45 degrees to the lobes' axis, which is exactly where a
lemniscate of Bernoulli crosses itself. With half-length a (centre to lobe tip) the lobes are about
a long, the tips' radius of curvature is a / 3 and a lap is 5.244 a.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from testbed.angles import wrap_angle

EIGHT_START = (1.327, 0.711, 5.498)
"""Start pose of the eight in Table 1 of the paper: x [m], y [m], theta [rad]."""


@dataclasses.dataclass(frozen=True, eq=False)
class Track:
    """A closed track as a dense polyline with arc length, heading and curvature at each point.

    Attributes:
        xy: points, shape ``(n, 2)``, m; the last point is not repeated (the track closes onto xy[0]).
        s: arc length at each point, shape ``(n,)``, m.
        heading: travel direction at each point, shape ``(n,)``, rad.
        curvature: signed curvature (> 0 turning left), shape ``(n,)``, 1/m.
        length: total length, m.
    """

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    length: float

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
    den = 1.0 + np.sin(u) ** 2
    x = lobe_m * np.cos(u) / den
    y = lobe_m * np.sin(u) * np.cos(u) / den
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


def _track_from_points(xy: np.ndarray) -> Track:
    forward = np.roll(xy, -1, axis=0) - xy
    seg = np.hypot(forward[:, 0], forward[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    central = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
    heading = np.unwrap(np.arctan2(central[:, 1], central[:, 0]))
    # curvature = d heading / d s by central differences on the closed curve
    dh = np.roll(heading, -1) - np.roll(heading, 1)
    dh = wrap_angle(dh)
    ds = np.roll(s, -1) - np.roll(s, 1)
    ds[0] += seg.sum()
    ds[-1] += seg.sum()
    return Track(xy=xy, s=s, heading=heading, curvature=dh / ds, length=float(seg.sum()))

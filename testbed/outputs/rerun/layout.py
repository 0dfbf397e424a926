"""What a run recording holds and how the viewer lays it out: entity paths, styles, the blueprint, the description.

Every entity path is in ``Paths`` (``PATHS``). Time is the ``sim_time`` timeline: simulated seconds since
reset, a duration. Row k of an entity is its value at t_k, as in ``Trajectory``: the state at t_k and the
inputs applied over [t_k, t_k+1).

The map view shows everything under ``map`` from the start of the run up to the time cursor, so the
trail grows by one logged segment per step (linear in the run length; nothing is re-logged). The
car's body and heading arrow are static geometry in the car frame, placed by one ``Transform3D`` per
step; the viewer resolves transforms at the cursor, not over the view's time range (rerun issue #723),
so the car shows only its current pose. Rerun's 2-D views draw y downwards (issue #1387); a static
y-flip on ``map`` makes the world's y axis point up, so counter-clockwise stays counter-clockwise.

A closed loop's follow view shows ``plan`` at the cursor: the car's neighbourhood in its body frame (rear axle
at the origin, x forward drawn to the right, y left drawn up), ``follow_half_width`` each way. Each step
logs, in that frame, the predicted path, the reference window the controller was given, the last
``TRAIL_STEPS`` steps of the path driven and, under realism, the measured and estimated positions.

The signal plots span the whole run (t = 0 to its last step) with y ranges no narrower than each signal's
floor (``testbed.outputs.rerun.views.series_view``). ``blueprint`` without ``t_end_s`` is the provisional layout
a recording starts with (what a killed run's partial file keeps); ``RunRecorder.close`` sends the final one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from testbed.car import vehicle
from testbed.outputs.rerun.rrd_files import TIMELINE
from testbed.outputs.rerun.scales import grid_step, log_grid
from testbed.outputs.rerun.tracking_errors import ERROR_FLOORS
from testbed.outputs.rerun.views import (
    DESCRIPTION_PATH,
    description_view,
    follow_view,
    series_view,
    up_to_cursor,
)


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
        measured: under realism, the pose the sensors delivered at each step (``Points2D``; the car is the truth).
        estimate: under realism with an estimator, its pose at each step (``Points2D``).
        plan_root: the follow view's frame: the car's body frame at each step (a static y-flip, as ``map``).
        plan: the controller's predicted path at each step, a ``LineStrips2D`` per step, body frame.
        plan_window: the reference points the controller was given at each step (``Points2D``), body frame.
        plan_trail: the last ``TRAIL_STEPS`` steps of the path driven at each step, a ``LineStrips2D``, body frame.
        plan_car: the car's footprint, static ``Boxes2D``, body frame.
        plan_axle: the rear axle (the body frame's origin), a static ``LineStrips2D`` along body y.
        plan_measured: under realism, the measured position at each step (``Points2D``), body frame.
        plan_estimate: under realism with an estimator, the estimated position at each step, body frame.
        description: what the recording shows and how the run was made, a static markdown ``TextDocument``.
        signals: the root of the time series (``Scalars``, one row per step).
        v: forward speed, m/s.
        omega: yaw rate, rad/s.
        delta: actual steering angle, rad.
        delta_cmd: steering command, rad.
        tau: throttle applied, [-].
        solve_ms: the controller's time per step (lift, update, solve), ms.
        ref_v: a tracking run's reference speed at each step, m/s.
        along_mm, cross_mm, heading_mrad: its errors against the reference at each step, in the reference's frame
            (``testbed.outputs.rerun.tracking_errors``): along-track (> 0 ahead) and cross-track (> 0 left), mm, and
            the wrapped heading error, mrad.
        grid: the map's metre grid and its labels (``testbed.outputs.rerun.scales``), static.
        plan_grid: the follow view's grid in the body frame, static.
    """

    map: str = "map"
    car: str = "map/car"
    car_body: str = "map/car/body"
    car_heading: str = "map/car/heading"
    trail: str = "map/trail"
    track: str = "map/track"
    reference: str = "map/reference"
    measured: str = "map/measured"
    estimate: str = "map/estimate"
    plan_root: str = "plan"
    plan: str = "plan/predicted"
    plan_window: str = "plan/window"
    plan_trail: str = "plan/trail"
    plan_car: str = "plan/car"
    plan_axle: str = "plan/axle"
    plan_measured: str = "plan/measured"
    plan_estimate: str = "plan/estimate"
    description: str = DESCRIPTION_PATH
    signals: str = "signals"
    v: str = "signals/v"
    omega: str = "signals/omega"
    delta: str = "signals/delta"
    delta_cmd: str = "signals/delta_cmd"
    tau: str = "signals/tau"
    solve_ms: str = "signals/solve_ms"
    ref_v: str = "signals/ref_v"
    along_mm: str = "signals/error/along"
    cross_mm: str = "signals/error/cross"
    heading_mrad: str = "signals/error/heading"
    grid: str = "map/grid"
    plan_grid: str = "plan/grid"


PATHS = Paths()
"""The entity paths every recording uses."""

SIGNALS = ("v", "omega", "delta", "delta_cmd", "tau")
"""The signals logged per step: ``Paths`` attributes, and columns of ``testbed.data.trajectory.COLUMNS``."""

ERROR_SIGNALS = ("ref_v", "along_mm", "cross_mm", "heading_mrad")
"""What a tracking run's recording adds per step (``Paths`` attributes; ``TrackingErrors`` fields)."""

FLOORS = {"v": 0.05, "omega": 0.05, "delta": 0.05, "delta_cmd": 0.05, "tau": 0.1, "solve_ms": 1.0, "ref_v": 0.05}
"""The least y span of each signal's plot, in its unit (m/s, rad/s, rad, rad, -, ms, m/s); the errors' are
``ERROR_FLOORS``."""
FLOORS |= ERROR_FLOORS

PLOTS = (  # title, signals; the y range spans all of them
    ("speed v [m/s]", ("v",)),
    ("yaw rate omega [rad/s]", ("omega",)),
    ("steering delta, delta_cmd [rad]", ("delta", "delta_cmd")),
    ("throttle tau [-]", ("tau",)),
)
"""The time-series views of every recording; a closed loop adds ``SOLVE_PLOT``."""
SOLVE_PLOT = ("controller time [ms]", ("solve_ms",))
ERROR_PLOTS = (
    ("speed v and the reference's ref_v [m/s]", ("v", "ref_v")),
    ("position error [mm]: along (+ ahead), cross (+ left)", ("along_mm", "cross_mm")),
    ("heading error [mrad], wrapped (+ counter-clockwise)", ("heading_mrad",)),
)
"""A tracking run's error views (in the place of the speed plot): their y ranges are symmetric about zero."""

MAP_VIEW = "map (grid in m)"
FOLLOW_VIEW = "follow (body frame, grid in m)"
"""The titles of the map and the follow view."""

FOLLOW_HALF_WIDTH_M = (0.25, 0.6)
"""The least and the most half width of the follow view, m: 1.5 times the typical reach of the plan and the
reference window plus 5 cm (``follow_half_width``); the car is 0.22 m long, a plan at 0.2 m/s ~0.13 m."""
TRAIL_STEPS = 60
"""How much of the path driven the follow view shows behind the car, in steps (2 s at 30 Hz)."""
TRAIL_POINTS = 21
"""Points of the follow view's trail (``TRAIL_STEPS`` back to now, evenly spaced)."""

_SERIES_STYLE = (  # signal, legend, colour
    ("v", "v [m/s]", (31, 119, 180)),
    ("omega", "omega [rad/s]", (44, 160, 44)),
    ("delta", "delta [rad]", (214, 39, 40)),
    ("delta_cmd", "delta_cmd [rad]", (255, 127, 14)),
    ("tau", "tau [-]", (148, 103, 189)),
)
_ERROR_STYLE = (  # a tracking run's
    ("ref_v", "reference ref_v [m/s]", (40, 40, 40)),
    ("along_mm", "along-track [mm]", (31, 119, 180)),
    ("cross_mm", "cross-track [mm]", (214, 39, 40)),
    ("heading_mrad", "heading [mrad]", (148, 103, 189)),
)
_CAR_COLOR = (31, 119, 180)
_FOLLOW_CAR_COLOR = (130, 170, 215)
_TRAIL_COLOR = (255, 127, 14)
_TRACK_COLOR = (150, 150, 150)
_PLAN_COLOR = (214, 39, 40)
_WINDOW_COLOR = (150, 150, 150)
_MEASURED_COLOR = (190, 40, 160)
_ESTIMATE_COLOR = (44, 160, 44)
_OVERHANG_M = 0.04
"""Body length beyond each axle, m (drawing only)."""


def follow_half_width(reach_m: np.ndarray) -> float:
    """The follow view's half width, m, for plans and reference windows that reach ``reach_m`` (m, one per step,
    the farthest point from the car): 1.5 times their median plus 5 cm, within ``FOLLOW_HALF_WIDTH_M``."""
    reach = np.asarray(reach_m, dtype=float)
    reach = reach[np.isfinite(reach)]
    typical = float(np.median(reach)) if reach.size else 0.0
    return float(np.clip(1.5 * typical + 0.05, *FOLLOW_HALF_WIDTH_M))


def body_frame(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """World points, shape ``(m, 2)``, m, in the body frame of ``poses`` (x, y, theta), shape ``(m, 3)``: x forward,
    y left, float32."""
    dx, dy = points[:, 0] - poses[:, 0], points[:, 1] - poses[:, 1]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.column_stack([c * dx + s * dy, c * dy - s * dx]).astype(np.float32)


def map_extent(ranges: Mapping[str, tuple[float, float]]) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """What the map shows, ((x_min, x_max), (y_min, y_max)), m, world frame: everything drawn ("x" and "y" of
    ``ranges``: the path, the track, the reference) with a margin of a car length and 5 %; None without them."""
    if "x" not in ranges or "y" not in ranges:
        return None
    (x0, x1), (y0, y1) = ranges["x"], ranges["y"]
    margin = vehicle.WHEELBASE_M + 2.0 * _OVERHANG_M + 0.05 * max(x1 - x0, y1 - y0)
    return (x0 - margin, x1 + margin), (y0 - margin, y1 + margin)


def map_bounds(ranges: Mapping[str, tuple[float, float]]) -> rrb.VisualBounds2D | None:
    """The map view's bounds: ``map_extent`` in the view's coordinates (the map's y-flip); None without it."""
    extent = map_extent(ranges)
    if extent is None:
        return None
    (x0, x1), (y0, y1) = extent
    return rrb.VisualBounds2D(x_range=(x0, x1), y_range=(-y1, -y0))


def blueprint(
    *,
    closed_loop: bool = False,
    errors: bool = False,
    t_end_s: float | None = None,
    ranges: Mapping[str, tuple[float, float]] | None = None,
    follow_half_width_m: float = FOLLOW_HALF_WIDTH_M[1],
) -> rrb.Blueprint:
    """The viewer layout: the map (car, trail, track) and the description beside speed, yaw rate, steering and
    throttle; for a closed loop also the follow view (module docstring) and the controller's time; with ``errors``
    (a tracking run) a column of ``ERROR_PLOTS`` between the map and the other plots.

    Args:
        closed_loop: add the follow view and the controller-time plot.
        errors: add the error column (``ERROR_PLOTS``; the speed plot moves there, with the reference's speed).
        t_end_s: the run's last time, s: the plots span [0, t_end_s]; None (the provisional layout while the
            run proceeds) leaves the plots to the viewer's defaults.
        ranges: each signal's (min, max) over the run (``SIGNALS``, ``ERROR_SIGNALS`` and ``solve_ms``; missing
            ones use the floor), and the map's extent, "x" and "y" (``map_bounds``).
        follow_half_width_m: the follow view's half width, m (``follow_half_width``).
    """
    ranges = ranges or {}
    map_view = rrb.Spatial2DView(
        name=MAP_VIEW,
        origin="/",
        contents=f"/{PATHS.map}/**",
        time_ranges=up_to_cursor(),
        visual_bounds=map_bounds(ranges),
    )
    plots = [*PLOTS, SOLVE_PLOT] if closed_loop else list(PLOTS)

    def series(title: str, names: tuple[str, ...]) -> rrb.TimeSeriesView:
        contents = [f"/{getattr(PATHS, name)}" for name in names]
        if t_end_s is None:
            return rrb.TimeSeriesView(name=title, origin=f"/{PATHS.signals}", contents=contents)
        spans = [ranges[name] for name in names if name in ranges]
        span = (min(s[0] for s in spans), max(s[1] for s in spans)) if spans else None
        if span is not None and set(names) <= set(ERROR_FLOORS):  # an error: symmetric about zero
            span = (-max(abs(span[0]), abs(span[1])), max(abs(span[0]), abs(span[1])))
        floor = max(FLOORS[name] for name in names)
        return series_view(title, f"/{PATHS.signals}", contents, t_end_s=t_end_s, data_range=span, floor=floor)

    if closed_loop:
        follow = follow_view(
            FOLLOW_VIEW,
            "/",
            f"/{PATHS.plan_root}/**",
            half_width_m=follow_half_width_m,
        )
        if errors:  # a narrower column: one view under the other
            column = rrb.Vertical(map_view, follow, description_view(), row_shares=[5, 3, 4])
        else:
            below = rrb.Horizontal(follow, description_view(), column_shares=[3, 2])
            column = rrb.Vertical(map_view, below, row_shares=[1, 1])
    else:
        column = rrb.Vertical(map_view, description_view(), row_shares=[4, 1])
    if errors:
        inputs = rrb.Vertical(*(series(title, names) for title, names in plots[1:]))
        checks = rrb.Vertical(*(series(title, names) for title, names in ERROR_PLOTS))
        layout = rrb.Horizontal(column, checks, inputs, column_shares=[6, 7, 7])  # plots wide enough for time ticks
    else:
        layout = rrb.Horizontal(column, rrb.Vertical(*(series(t, n) for t, n in plots)), column_shares=[3, 2])
    return rrb.Blueprint(  # the panels collapsed (the time panel to its slider): the views get the room
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
    )


def log_measurement_style(stream: rr.RecordingStream, *, follow: bool = False) -> None:
    """The colours and radii of the measured and estimated poses (static), on the map and, with ``follow``, in
    the follow view."""
    pairs = [(PATHS.measured, PATHS.estimate), (PATHS.plan_measured, PATHS.plan_estimate)]
    for measured, estimate in pairs[: 2 if follow else 1]:
        style = {"radii": 0.004, "draw_order": 45.0}
        stream.log(measured, rr.Points2D.from_fields(colors=[_MEASURED_COLOR], **style), static=True)
        stream.log(estimate, rr.Points2D.from_fields(colors=[_ESTIMATE_COLOR], **style), static=True)


def log_plan_style(stream: rr.RecordingStream) -> None:
    """The colours and radii of the predicted plans and of the reference windows in the follow view (static)."""
    plan = rr.LineStrips2D.from_fields(colors=[_PLAN_COLOR], radii=0.0015, draw_order=40.0)
    stream.log(PATHS.plan, plan, static=True)
    # beads wider than the plan's line under it: a plan that follows the window exactly still shows both
    window = rr.Points2D.from_fields(colors=[_WINDOW_COLOR], radii=0.0075, draw_order=30.0)
    stream.log(PATHS.plan_window, window, static=True)


def log_static(stream: rr.RecordingStream, track: np.ndarray | None) -> None:
    """The y-flip on the map, the car's geometry, the trail's and the series' styles, and the track."""
    stream.log(PATHS.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True, strict=True)
    stream.log(PATHS.car_body, _footprint(_CAR_COLOR), static=True, strict=True)
    length = vehicle.WHEELBASE_M + 2.0 * _OVERHANG_M
    heading = rr.Arrows2D(origins=[[0.0, 0.0]], vectors=[[length, 0.0]], colors=[_CAR_COLOR], radii=0.005)
    stream.log(PATHS.car_heading, heading, static=True, strict=True)
    stream.log(PATHS.trail, rr.LineStrips2D.from_fields(colors=[_TRAIL_COLOR], radii=0.004), static=True, strict=True)
    for name, legend, color in _SERIES_STYLE:
        stream.log(getattr(PATHS, name), rr.SeriesLines(names=legend, colors=[color]), static=True, strict=True)
    if track is not None:
        stream.log(PATHS.track, rr.LineStrips2D([track], colors=[_TRACK_COLOR], radii=0.003), static=True, strict=True)


def log_reference(stream: rr.RecordingStream, reference: np.ndarray) -> None:
    """A closed loop's reference path on the map, the follow view's frame (its y-flip, the car's geometry, the
    trail's style) and the controller time's style."""
    stream.log(PATHS.plan_root, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True, strict=True)
    line = rr.LineStrips2D([reference], colors=[_TRACK_COLOR], radii=0.003)
    stream.log(PATHS.reference, line, static=True, strict=True)
    stream.log(PATHS.plan_car, _footprint(_FOLLOW_CAR_COLOR, radii=0.0015, draw_order=10.0), static=True, strict=True)
    axle = rr.LineStrips2D([[[0.0, -0.5 * vehicle.TRACK_M], [0.0, 0.5 * vehicle.TRACK_M]]], colors=[_FOLLOW_CAR_COLOR])
    stream.log(PATHS.plan_axle, axle, static=True, strict=True)
    trail = rr.LineStrips2D.from_fields(colors=[_TRAIL_COLOR], radii=0.003, draw_order=20.0)
    stream.log(PATHS.plan_trail, trail, static=True, strict=True)
    stream.log(PATHS.solve_ms, rr.SeriesLines(names="controller [ms]", colors=[_PLAN_COLOR]), static=True, strict=True)


def log_error_style(stream: rr.RecordingStream) -> None:
    """The names and colours of a tracking run's reference speed and errors (static)."""
    for name, legend, color in _ERROR_STYLE:
        stream.log(getattr(PATHS, name), rr.SeriesLines(names=legend, colors=[color]), static=True, strict=True)


def log_map_grid(stream: rr.RecordingStream, x: tuple[float, float] | None, y: tuple[float, float] | None) -> None:
    """The map's grid (``testbed.outputs.rerun.scales``) over the extent ``x`` by ``y`` (m, world frame; None: 1 m)
    widened as ``map_bounds`` widens the view, static (logged again, it replaces the last)."""
    extent = map_extent({"x": x or (0.0, 1.0), "y": y or (0.0, 1.0)})
    if extent is not None:
        log_grid(stream, PATHS.grid, *extent)


def log_follow_grid(stream: rr.RecordingStream, half_width_m: float) -> None:
    """The follow view's grid in the car's body frame over ``half_width_m`` each way, static: half as many lines as a
    map's (the view is small)."""
    span = (-half_width_m, half_width_m)
    log_grid(stream, PATHS.plan_grid, span, span, step=grid_step(4.0 * half_width_m))


def _footprint(color: tuple[int, ...], *, radii: float | None = None, draw_order: float | None = None) -> rr.Boxes2D:
    """The car's footprint in its frame (rear axle at the origin, x forward), an outline of ``color``."""
    length = vehicle.WHEELBASE_M + 2.0 * _OVERHANG_M
    return rr.Boxes2D(
        centers=[[0.5 * vehicle.WHEELBASE_M, 0.0]],
        half_sizes=[[0.5 * length, 0.5 * vehicle.TRACK_M + 0.01]],
        colors=[color],
        radii=radii,
        draw_order=draw_order,
    )

"""What a run recording holds and how the viewer lays it out: entity paths, styles and the blueprint.

Every entity path is in ``Paths`` (``PATHS``). Time is the ``sim_time`` timeline: simulated seconds since
reset, a duration. Row k of an entity is its value at t_k, as in ``Trajectory``: the state at t_k and the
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

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from testbed.car import vehicle
from testbed.outputs.rrd_files import TIMELINE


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
    measured: str = "map/measured"
    estimate: str = "map/estimate"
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
"""The signals logged per step: ``Paths`` attributes, and columns of ``testbed.data.trajectory.COLUMNS``."""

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
_MEASURED_COLOR = (127, 127, 127)
_ESTIMATE_COLOR = (44, 160, 44)
_OVERHANG_M = 0.04
"""Body length beyond each axle, m (drawing only)."""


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


def log_measurement_style(stream: rr.RecordingStream) -> None:
    """The colours and radii of the measured and estimated poses (static)."""
    stream.log(PATHS.measured, rr.Points2D.from_fields(colors=[_MEASURED_COLOR], radii=0.004), static=True)
    stream.log(PATHS.estimate, rr.Points2D.from_fields(colors=[_ESTIMATE_COLOR], radii=0.004), static=True)


def log_plan_style(stream: rr.RecordingStream) -> None:
    """The colours and radii of the predicted plans and the car's position in the plan view (static)."""
    stream.log(PATHS.plan, rr.LineStrips2D.from_fields(colors=[_PLAN_COLOR], radii=0.004), static=True)
    stream.log(PATHS.plan_car, rr.Points2D.from_fields(colors=[_CAR_COLOR], radii=0.01), static=True)


def log_static(stream: rr.RecordingStream, track: np.ndarray | None) -> None:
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


def log_reference(stream: rr.RecordingStream, reference: np.ndarray) -> None:
    """A closed loop's reference path on the map and in the plan view (with the plan view's y-flip)."""
    stream.log(PATHS.plan_root, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True, strict=True)
    line = rr.LineStrips2D([reference], colors=[_TRACK_COLOR], radii=0.003)
    stream.log(PATHS.reference, line, static=True, strict=True)
    stream.log(PATHS.plan_reference, line, static=True, strict=True)
    stream.log(PATHS.solve_ms, rr.SeriesLines(names="controller [ms]", colors=[_PLAN_COLOR]), static=True, strict=True)

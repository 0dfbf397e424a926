"""The recording of a model's predicted windows over one logged run (``testbed predict``): one ``.rrd`` file.

The map shows the logged path and, on the ``sim_time`` timeline, each window's prediction growing from the logged
state it starts from as the time cursor passes its steps; a plot shows each window's position error against the
logged path at the same time, mm. Entity paths (``PREDICTION_PATHS``):

- ``map``: the world frame, with a static y-flip so that y points up on screen;
- ``map/logged/path``: the whole logged path (static, grey); ``map/logged/trail``: one segment per step (black; the
  map shows everything up to the cursor, so it grows); ``map/logged/position``: a dot at the logged position;
- ``map/predicted/all``: every window's predicted path (static, faint: the whole picture at any cursor);
- ``map/predicted/window_<k>``: window k's prediction, one segment per step at the logged times of its steps (in
  the colour of its start time, viridis, as in the figure); ``map/predicted/horizon``: a dot where each window
  ends, shown from its last step on;
- ``error/window_<k>``: window k's position error at each of its steps, mm (``Scalars``);
- ``description``: what the panels show, the windows and the error at the horizon, markdown.

A prediction that diverges (not finite, or further than 1000 km) is drawn up to its last finite step. The file
is written under a temporary name, checked with ``rerun rrd verify`` and then renamed into place: nothing
half-written is left.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from testbed.data.trajectory import Trajectory
from testbed.errors import DataError
from testbed.files import write_atomic
from testbed.koopman.predict import RunPrediction
from testbed.outputs.predicted_windows import window_colours
from testbed.outputs.rerun.columns import time_column
from testbed.outputs.rerun.overlay import DISTANCE_FLOOR_MM
from testbed.outputs.rerun.rrd_files import TIMELINE, verify_rrd
from testbed.outputs.rerun.views import description_view, log_description, series_view, up_to_cursor

_LOGGED = (0, 0, 0)
_LOGGED_AHEAD = (170, 170, 170)
_FAINT_ALPHA = 60
_MIN_MAP_SIZE_M = 0.5
"""The least extent of the map's view, m (a straight run is a line)."""
_DRAWABLE_M = 1e6
"""A predicted position further than this from the origin, m, has diverged: it is not drawn."""


@dataclasses.dataclass(frozen=True)
class PredictionPaths:
    """Entity paths of a prediction recording (stored with a leading ``/``; these omit it); module docstring."""

    map: str = "map"
    logged: str = "map/logged/path"
    logged_trail: str = "map/logged/trail"
    logged_position: str = "map/logged/position"
    predicted: str = "map/predicted/all"
    horizon: str = "map/predicted/horizon"
    error: str = "error"

    def window(self, k: int) -> str:
        """``map/predicted/window_<k>``, k zero-padded to 3 digits."""
        return f"map/predicted/window_{k:03d}"

    def window_error(self, k: int) -> str:
        """``error/window_<k>``."""
        return f"{self.error}/window_{k:03d}"


PREDICTION_PATHS = PredictionPaths()
"""The entity paths every prediction recording uses."""


def record_predicted_windows(run: Trajectory, prediction: RunPrediction, path: str | Path, *, model_label: str) -> Path:
    """Write the recording (module docstring) of ``prediction`` over ``run``; returns ``path``.

    Args:
        run: the logged run (its whole path is drawn).
        prediction: its windows (``testbed.koopman.predict.predict_run``).
        path: the ``.rrd`` file to write (replaced if it exists).
        model_label: what predicted, for the recording's name and description.

    Raises:
        DataError: a prediction without windows, or a file that fails ``rerun rrd verify``.
    """
    if prediction.windows == 0:
        raise DataError(f"{path}: run {prediction.run_id!r} has no prediction windows to record")
    path = Path(path)
    paths = PREDICTION_PATHS
    t, xy = np.asarray(run.t, dtype=float), np.asarray(run.states[:, :2], dtype=float)
    rgb = np.round(window_colours(prediction)[:, :3] * 255).astype(np.uint8)
    error_mm = prediction.position_error() * 1e3
    finite = _finite_steps(prediction)
    title = f"Predicted windows, {prediction.run_id or 'run'}"
    largest = max((float(np.max(e[:n])) for e, n in zip(error_mm, finite, strict=True) if n), default=0.0)

    def write(tmp: str) -> None:
        stream = rr.RecordingStream("testbed-predict", recording_id=f"predict-{path.stem}")
        stream.save(tmp)
        try:
            whole = [w[:n, :2] for w, n in zip(prediction.predicted, finite, strict=True) if n]
            layout = _blueprint(t_end_s=float(t[-1]), largest_mm=largest, map_bounds=_map_bounds(xy, whole))
            stream.send_blueprint(layout, make_active=True, make_default=True)
            stream.send_recording_name(title)
            log_description(stream, describe(prediction, model_label=model_label, title=title))
            _log_logged(stream, t, xy)
            faint = [[*c, _FAINT_ALPHA] for c, n in zip(rgb, finite, strict=True) if n]
            stream.log(paths.predicted, rr.LineStrips2D(whole, colors=faint, radii=0.002), static=True)
            for k, n in enumerate(finite):
                if n:
                    _log_window(
                        stream, k, prediction.t[k, :n], prediction.predicted[k, :n, :2], error_mm[k, :n], rgb[k]
                    )
            ends = np.array([n == prediction.steps + 1 for n in finite])
            if ends.any():
                stream.log(paths.horizon, rr.Points2D.from_fields(radii=-5.0), static=True)
                dots = rr.Points2D.columns(positions=prediction.predicted[ends, -1, :2], colors=rgb[ends])
                stream.send_columns(paths.horizon, time_column(prediction.t[ends, -1]), dots)
            stream.flush()
        finally:
            stream.disconnect()
        verify_rrd(tmp)

    write_atomic(path, write)
    return path


def describe(prediction: RunPrediction, *, model_label: str, title: str) -> str:
    """The description (markdown): what the map and the plot show, the windows, the error at the horizon, mm."""
    error = prediction.horizon_error() * 1e3
    return (
        f"**{title}**: {model_label}. Each window starts from the logged state at its first step and is driven by the "
        f"logged inputs, open loop, for {prediction.horizon_s:g} s ({prediction.steps} steps); a window starts every "
        f"{prediction.every_s:g} s ({prediction.windows} windows). **Map**: the logged path in black up to the time "
        "cursor (grey beyond it), every window's prediction faint, and each window's prediction in the colour of its "
        "start time (viridis: early dark, late yellow) growing as the cursor passes its steps, a dot where it ends. "
        "**Plot**: each window's position error, the distance between the predicted and the logged rear-axle "
        f"positions at the same time, mm; a y axis spans at least {DISTANCE_FLOOR_MM:g} mm. Drag the time cursor to "
        "replay.\n\n"
        "| position error at the horizon | mean [mm] | max [mm] |\n|---|---|---|\n"
        f"| {prediction.horizon_s:g} s after each window's start | {np.mean(error):.3g} | {np.max(error):.3g} |\n"
    )


def _finite_steps(prediction: RunPrediction) -> list[int]:
    """Per window, the number of its leading steps whose predicted position is finite (and within ``_DRAWABLE_M``
    of the origin: the viewer's positions are 32-bit floats)."""
    xy = prediction.predicted[..., :2]
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(xy) & (np.abs(xy) <= _DRAWABLE_M)).all(axis=-1)
    return [int(np.argmin(row)) if not row.all() else len(row) for row in ok]


def _map_bounds(xy: np.ndarray, windows: list[np.ndarray]) -> tuple[tuple[float, float], tuple[float, float]]:
    """The map view's visual bounds ((x_min, x_max), (y_min, y_max)) in the view's frame (the y-flip puts world y
    down: the view's y is -y): around the logged path and the predictions, no further than the path's extent
    beyond it, with a margin."""
    low, high = xy.min(axis=0), xy.max(axis=0)
    size = max(float(np.max(high - low)), _MIN_MAP_SIZE_M)
    points = np.concatenate([xy, *windows])
    low, high = np.maximum(points.min(axis=0), low - size), np.minimum(points.max(axis=0), high + size)
    margin = 0.08 * size
    return (float(low[0] - margin), float(high[0] + margin)), (float(-high[1] - margin), float(-low[1] + margin))


def _blueprint(
    *, t_end_s: float, largest_mm: float, map_bounds: tuple[tuple[float, float], tuple[float, float]]
) -> rrb.Blueprint:
    """The map (up to the cursor) above the description, beside the plot of the windows' position errors."""
    map_view = rrb.Spatial2DView(
        name="map: logged path and predicted windows (up to the time cursor)",
        origin="/",
        contents=f"/{PREDICTION_PATHS.map}/**",
        time_ranges=up_to_cursor(),
        visual_bounds=rrb.VisualBounds2D(x_range=map_bounds[0], y_range=map_bounds[1]),
    )
    plot = series_view(
        "position error of each predicted window [mm]",
        f"/{PREDICTION_PATHS.error}",
        ["$origin/**"],
        t_end_s=t_end_s,
        data_range=(0.0, max(largest_mm, DISTANCE_FLOOR_MM)),
        floor=DISTANCE_FLOOR_MM,
        legend=rrb.PlotLegend(visible=False),  # a line per window: the colours say its start time
    )
    left = rrb.Vertical(map_view, description_view(), row_shares=[3, 2])
    return rrb.Blueprint(
        rrb.Horizontal(left, plot, column_shares=[1, 1]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
    )


def _segments(xy: np.ndarray) -> np.ndarray:
    """(previous position, position) at each step, shape ``(m, 2, 2)`` (the first: a point)."""
    return np.stack([np.vstack([xy[:1], xy[:-1]]), xy], axis=1)


def _log_logged(stream: rr.RecordingStream, t: np.ndarray, xy: np.ndarray) -> None:
    """The y-flip, the whole logged path (static, grey), its trail up to the cursor (black) and its dot."""
    paths = PREDICTION_PATHS
    stream.log(paths.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    stream.log(paths.logged, rr.LineStrips2D([xy], colors=[_LOGGED_AHEAD], radii=0.002), static=True)
    stream.log(paths.logged_trail, rr.LineStrips2D.from_fields(colors=[_LOGGED], radii=0.002), static=True)
    stream.send_columns(paths.logged_trail, time_column(t), rr.LineStrips2D.columns(strips=_segments(xy)))
    dot = rr.Points2D([[0.0, 0.0]], colors=[_LOGGED], radii=-4.0, labels=["logged"], show_labels=False)
    stream.log(paths.logged_position, dot, static=True)
    translation = np.column_stack([xy, np.zeros(len(xy))])
    stream.send_columns(paths.logged_position, time_column(t), rr.Transform3D.columns(translation=translation))


def _log_window(
    stream: rr.RecordingStream, k: int, t: np.ndarray, xy: np.ndarray, error_mm: np.ndarray, colour: np.ndarray
) -> None:
    """Window ``k``'s prediction, a segment per step, and its position error series, in its colour."""
    paths = PREDICTION_PATHS
    stream.log(paths.window(k), rr.LineStrips2D.from_fields(colors=[colour], radii=0.004), static=True)
    stream.send_columns(paths.window(k), time_column(t), rr.LineStrips2D.columns(strips=_segments(xy)))
    series = paths.window_error(k)
    stream.log(series, rr.SeriesLines(names=f"window {k}", colors=[colour], widths=1.5), static=True)
    stream.send_columns(series, time_column(t), rr.Scalars.columns(scalars=error_mm))

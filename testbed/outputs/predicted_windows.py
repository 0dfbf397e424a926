"""The figure of a model's predicted windows over one logged run (``testbed predict``), written to a file.

Two panels: the map (the logged path in black, each predicted window in the colour of its start time, a dot at
each window's start, a cross where it ends) and the position error of each window against time, mm, in the same
colours, a dot at each window's horizon and a dashed line at their mean. The figure is built on a
``matplotlib.figure.Figure`` (the Agg canvas renders it when saved) and written atomically; nothing touches
pyplot's global state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from testbed.data.trajectory import Trajectory
from testbed.errors import DataError
from testbed.files import write_atomic
from testbed.koopman.predict import RunPrediction

_MIN_MAP_SIZE_M = 0.5
"""The least extent of the map, m (a straight run is a line)."""


def predicted_windows_figure(
    run: Trajectory, prediction: RunPrediction, path: str | Path, *, model_label: str, dpi: int = 110
) -> Path:
    """Write the figure (module docstring) of ``prediction``; returns ``path``.

    Args:
        run: the logged run (its whole path is drawn).
        prediction: its windows (``testbed.koopman.predict.predict_run``).
        path: the file to write; its suffix picks the format (``.png`` if none).
        model_label: what predicted, for the title (e.g. the model file and its dictionary).
        dpi: resolution, dots per inch.

    Raises:
        DataError: a prediction without windows.
    """
    if prediction.windows == 0:
        raise DataError(f"{path}: run {prediction.run_id!r} has no prediction windows to draw")
    figure = Figure(figsize=(14.0, 5.6), layout="constrained")
    map_ax, error_ax = figure.subplots(1, 2, width_ratios=[1.1, 1.0])
    scale = _start_scale(prediction)
    colours = scale.to_rgba(prediction.t[:, 0])
    _draw_map(map_ax, prediction, np.asarray(run.states[:, :2], dtype=float), colours)
    _draw_errors(error_ax, prediction, colours)
    figure.colorbar(scale, ax=error_ax, label="window start t [s]", fraction=0.05, pad=0.02)
    error = prediction.horizon_error() * 1e3
    figure.suptitle(
        f"{prediction.run_id or 'run'} ({prediction.maneuver}): {model_label}, open loop from the logged state over "
        f"{prediction.horizon_s:g} s windows every {prediction.every_s:g} s; position error at the horizon: mean "
        f"{np.mean(error):.3g} mm, max {np.max(error):.3g} mm ({prediction.windows} windows)",
        fontsize=10,
    )
    out = Path(path)
    fmt = out.suffix.lstrip(".").lower() or "png"
    write_atomic(out, lambda tmp: figure.savefig(tmp, format=fmt, dpi=dpi))
    return out


def window_colours(prediction: RunPrediction) -> np.ndarray:
    """Each window's colour, RGBA in [0, 1], shape ``(W, 4)``: viridis over the windows' start times (the figure's
    and the recording's)."""
    return _start_scale(prediction).to_rgba(prediction.t[:, 0])


def _start_scale(prediction: RunPrediction) -> ScalarMappable:
    starts = prediction.t[:, 0]
    return ScalarMappable(Normalize(float(starts[0]), float(max(starts[-1], starts[0] + 1e-9))), colormaps["viridis"])


def _draw_map(ax: Axes, prediction: RunPrediction, path_xy: np.ndarray, colours: np.ndarray) -> None:
    """The logged path, the predicted windows and their start dots."""
    ax.plot(path_xy[:, 0], path_xy[:, 1], color="black", lw=2.0, alpha=0.55, label="logged path", zorder=1)
    windows = [np.where(np.isfinite(w[:, :2]), w[:, :2], np.nan) for w in prediction.predicted]
    lines = LineCollection(windows, colors=colours, linewidths=1.3, label="predicted windows", zorder=2)
    ax.add_collection(lines, autolim=False)
    start = prediction.logged[:, 0, :2]
    ax.scatter(start[:, 0], start[:, 1], s=12, color="black", zorder=3, label="window starts (logged state)")
    end = np.array([w[-1] for w in windows])
    ax.scatter(end[:, 0], end[:, 1], s=22, marker="x", color=colours, zorder=3, label="predicted at the horizon")
    ax.update_datalim(np.array(_map_bounds(path_xy, windows)))
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("map: logged path and predicted windows", fontsize=10)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.legend(fontsize=8, loc="best")


def _map_bounds(path_xy: np.ndarray, windows: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The map's (low, high) corners: around the logged path and the predictions, but no further than the logged
    path's extent beyond it (a diverged window would shrink the path to a dot)."""
    low, high = path_xy.min(axis=0), path_xy.max(axis=0)
    size = max(float(np.max(high - low)), _MIN_MAP_SIZE_M)
    points = np.concatenate([path_xy, *windows])
    points = points[np.isfinite(points).all(axis=1)]
    return np.maximum(points.min(axis=0), low - size), np.minimum(points.max(axis=0), high + size)


def _draw_errors(ax: Axes, prediction: RunPrediction, colours: np.ndarray) -> None:
    """Each window's position error against time, mm, a dot at its horizon, the mean at the horizon dashed."""
    error = prediction.position_error() * 1e3
    error = np.where(np.isfinite(error), error, np.nan)
    curves = [np.column_stack([t, e]) for t, e in zip(prediction.t, error, strict=True)]
    ax.add_collection(LineCollection(curves, colors=colours, linewidths=1.2))
    ax.scatter(prediction.t[:, -1], error[:, -1], s=14, color=colours, zorder=3, label="at the horizon")
    mean = float(np.nanmean(error[:, -1])) if np.isfinite(error[:, -1]).any() else float("nan")
    ax.axhline(mean, color="black", lw=0.9, ls="--", label=f"mean at the horizon: {mean:.3g} mm")
    ax.autoscale_view()
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"position error |p_predicted - p_logged| of each window ({prediction.horizon_s:g} s)", fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [mm]")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.legend(fontsize=8, loc="upper left")

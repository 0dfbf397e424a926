"""Figures of datasets, written to files; nothing here opens a window or touches pyplot's global state.

Each function builds a ``matplotlib.figure.Figure`` (rendered by the Agg canvas when saved), writes it
atomically (temporary file, then rename) and returns the path. The format follows the file's suffix
(``.png`` if none).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import DataError
from testbed.files import write_atomic

_MAX_LEGEND_RUNS = 8
_MIN_TAU_SPREAD = 1e-3  # below this, colour by run rather than by throttle
_ROW_HEIGHT_IN = 3.4
_WIDTH_IN = 15.0
Y_FLOORS = {"v": 0.05, "omega": 0.1}
"""The least y span of the overview's speed (m/s) and yaw-rate (rad/s) axes, centred on the data, so that a steady
signal is drawn as the flat line it is instead of its float noise magnified (a straight run's yaw rate autoscaled to
+-4e-14 rad/s): speed +-0.025 m/s, the recordings' speed floor (an eighth of Nigel's 0.2 m/s cruise, finer than the
spread between runs one throttle step apart); yaw rate +-0.05 rad/s, below which Nigel at 0.2 m/s turns on a radius
over 4 m, straight on the testbed's 2 m tracks."""


def campaign_overview(dataset: Dataset, path: str | Path, *, title: str | None = None, dpi: int = 110) -> Path:
    """Write an overview of a dataset: one row per maneuver, with paths, speed and yaw rate.

    Columns: (1) the x–y paths (equal aspect, start points dotted), (2) speed ``v`` against time, (3) yaw
    rate ``omega`` against time, their y axes at least ``Y_FLOORS`` wide. Each panel is titled with the maneuver
    and its number of runs. A row's runs are coloured by their mean applied throttle (the row's colour bar on the
    right) or, when they share one throttle, one colour per run; a maneuver with at most 8 runs gets a legend of run
    ids and throttles. Lines are thin and translucent, so that hundreds of runs stay readable.

    Args:
        dataset: the runs to draw (at least one).
        path: the file to write; its suffix picks the format (``.png`` if none).
        title: the figure's title; default: the number of runs and the sample period.
        dpi: resolution, dots per inch.

    Returns:
        ``path``, as a ``Path``.

    Raises:
        DataError: the dataset is empty.
    """
    return _save(overview_figure(dataset, title=title), path, dpi)


def overview_figure(dataset: Dataset, *, title: str | None = None) -> Figure:
    """The figure ``campaign_overview`` writes (its docstring), not yet saved: its axes are in row-major order, three
    per maneuver (path, speed, yaw rate).

    Raises:
        DataError: the dataset is empty.
    """
    if not len(dataset):
        raise DataError("campaign_overview: the dataset has no runs to draw")
    by_maneuver: dict[str, list[Trajectory]] = {}
    for run, maneuver in zip(dataset, dataset.maneuvers, strict=True):
        by_maneuver.setdefault(maneuver, []).append(run)
    names = sorted(by_maneuver)
    fig = Figure(figsize=(_WIDTH_IN, _ROW_HEIGHT_IN * len(names) + 0.6), layout="constrained")
    axes = fig.subplots(len(names), 3, squeeze=False)
    for row, name in zip(axes, names, strict=True):
        _draw_row(fig, row, name, by_maneuver[name])
    fig.suptitle(title or f"{len(dataset)} runs, {len(names)} maneuvers, dt = {dataset.dt * 1e3:.4g} ms")
    return fig


def _save(figure: Figure, path: str | Path, dpi: int) -> Path:
    """Write ``figure`` atomically in the format of ``path``'s suffix (PNG if none); returns the path."""
    out = Path(path)
    fmt = out.suffix.lstrip(".").lower() or "png"
    write_atomic(out, lambda tmp: figure.savefig(tmp, format=fmt, dpi=dpi))
    return out


def _draw_row(fig: Figure, row: np.ndarray, name: str, runs: list[Trajectory]) -> None:
    """Paths, speed and yaw rate of one maneuver's runs on the three axes of ``row``."""
    heading = f"{name} ({len(runs)} run{'s' if len(runs) != 1 else ''})"
    taus = np.array([run.inputs[:, 0].mean() for run in runs])
    mappable = _throttle_scale(taus)
    colours = _colours(len(runs)) if mappable is None else mappable.to_rgba(taus)
    alpha = float(np.clip(3.0 / np.sqrt(len(runs)), 0.15, 0.9))
    path_ax, speed_ax, yaw_ax = row
    _lines(path_ax, [run.states[:, :2] for run in runs], colours, alpha)
    starts = np.array([run.states[0, :2] for run in runs])
    path_ax.scatter(starts[:, 0], starts[:, 1], s=10, c=colours, zorder=3)
    path_ax.set_aspect("equal", adjustable="datalim")
    _label(path_ax, f"{heading}: path", "x [m]", "y [m]")
    _lines(speed_ax, [np.column_stack([run.t, run.states[:, 3]]) for run in runs], colours, alpha)
    _label(speed_ax, f"{heading}: speed", "t [s]", "v [m/s]")
    _floor_ylim(speed_ax, Y_FLOORS["v"])
    _lines(yaw_ax, [np.column_stack([run.t, run.states[:, 4]]) for run in runs], colours, alpha)
    _label(yaw_ax, f"{heading}: yaw rate", "t [s]", "omega [rad/s]")
    _floor_ylim(yaw_ax, Y_FLOORS["omega"])
    if mappable is not None:
        fig.colorbar(mappable, ax=yaw_ax, label="mean throttle tau [-]", fraction=0.06, pad=0.02)
    if len(runs) <= _MAX_LEGEND_RUNS:
        handles = [Line2D([], [], color=c, lw=1.5) for c in colours]
        labels = [f"{_short(run.run_id)}  tau {tau:.2f}" for run, tau in zip(runs, taus, strict=True)]
        path_ax.legend(handles, labels, fontsize=7, loc="best", framealpha=0.8)


def _lines(ax: Axes, curves: list[np.ndarray], colours: np.ndarray, alpha: float) -> None:
    """Draw curves (each shape ``(n, 2)``) as one collection and rescale the axes to them."""
    ax.add_collection(LineCollection(curves, colors=colours, linewidths=0.8, alpha=alpha))
    ax.autoscale_view()


def _floor_ylim(ax: Axes, floor: float) -> None:
    """Widen ``ax``'s y limits to at least ``floor``, centred where they were (kept if already wider)."""
    low, high = ax.get_ylim()
    if high - low < floor:
        centre = 0.5 * (low + high)
        ax.set_ylim(centre - 0.5 * floor, centre + 0.5 * floor)


def _label(ax: Axes, title: str, xlabel: str, ylabel: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, lw=0.4, alpha=0.5)


def _throttle_scale(taus: np.ndarray) -> ScalarMappable | None:
    """Colour scale of the runs' mean throttles, or None when they (nearly) share one."""
    if np.ptp(taus) < _MIN_TAU_SPREAD:
        return None
    return ScalarMappable(Normalize(taus.min(), taus.max()), colormaps["viridis"])


def _colours(n: int) -> np.ndarray:
    """One RGBA colour per run, shape ``(n, 4)``: qualitative for a few runs, else a sequence."""
    return colormaps["tab10"](np.arange(n)) if n <= 10 else colormaps["viridis"](np.linspace(0.0, 0.9, n))


def plant_colours(n: int) -> np.ndarray:
    """Distinct colours for ``n`` plants, RGBA in [0, 1], shape ``(n, 4)``: tab20's ten strong shades
    first (tab10's), then its ten light ones, then repeating."""
    k = np.arange(n) % 20
    return colormaps["tab20"](np.where(k < 10, 2 * k, 2 * (k - 10) + 1))


def _short(run_id: str, width: int = 28) -> str:
    return run_id if len(run_id) <= width else run_id[: width - 1] + "…"


def prediction_figure(
    runs: list[Trajectory],
    predictions: dict[str, list[np.ndarray]],
    path: str | Path,
    *,
    horizon_s: float,
    dpi: int = 110,
) -> Path:
    """Predicted against true paths: one panel per run (titled with its maneuver).

    Args:
        runs: the true runs.
        predictions: model name -> per run, predicted (x, y) paths of the windows, each ``(w, h + 1, 2)``, m.
        path: output file.
        horizon_s: the windows' length, for the title.
    """
    if not runs:
        raise DataError(f"{path}: no runs to plot")
    columns = min(3, len(runs))
    rows = -(-len(runs) // columns)
    figure = Figure(figsize=(5.0 * columns, 4.4 * rows), layout="constrained")
    colours = colormaps["tab10"]
    for i, run in enumerate(runs):
        ax = figure.add_subplot(rows, columns, i + 1)
        ax.plot(run.states[:, 0], run.states[:, 1], color="black", lw=1.6, label="true")
        for j, (name, per_run) in enumerate(predictions.items()):
            windows = per_run[i]
            for k, window in enumerate(windows):
                ax.plot(
                    window[:, 0], window[:, 1], color=colours(j % 10), lw=1.0, alpha=0.9, label=name if k == 0 else None
                )
                ax.plot(window[0, 0], window[0, 1], "o", color="black", ms=2.5)
        _finish_map_panel(ax, f"{run.meta.get('maneuver', '?')}: {run.run_id}", legend=i == 0)
    figure.suptitle(f"open-loop predictions over {horizon_s:g} s windows (dots: window starts) against the true path")
    return _save(figure, path, dpi)


def tracking_figure(
    runs: dict[str, dict[str, pd.DataFrame]],
    path: str | Path,
    *,
    labels: dict[str, str] | None = None,
    dpi: int = 110,
) -> Path:
    """Figure-2-style tracking plot: per maneuver, the paths on the map, the position error and the heading
    against time, the reference and each controller. Under realism (``true_*`` columns) each path is the true
    one, with the measured one faint beside it.

    Args:
        runs: maneuver -> controller -> ``ClosedLoopResult.to_pandas()`` of one tracking run (same reference).
        path: output file.
        labels: controller -> its legend label (the name if absent).
    """
    if not runs:
        raise DataError(f"{path}: no tracking runs to plot")
    labels = labels or {}
    names = list(dict.fromkeys(c for by_controller in runs.values() for c in by_controller))
    colours = dict(zip(names, plant_colours(len(names)), strict=True))
    figure = Figure(figsize=(15.0, 4.0 * len(runs)), layout="constrained")
    axes = figure.subplots(len(runs), 3, squeeze=False)
    measured = any("true_x" in f for by_controller in runs.values() for f in by_controller.values())
    for row, (maneuver, by_controller) in enumerate(runs.items()):
        any_run = next(iter(by_controller.values()))
        t = any_run["t"].to_numpy()
        ax_map, ax_err, ax_theta = axes[row]
        ax_map.plot(any_run["ref_x"], any_run["ref_y"], color="black", lw=2.2, alpha=0.5, label="reference")
        ax_theta.plot(t, any_run["ref_theta"], color="black", lw=2.2, alpha=0.5, label="reference")
        for controller, frame in by_controller.items():
            colour, label = colours[controller], labels.get(controller, controller)
            true = "true_" if "true_x" in frame else ""
            if true:
                ax_map.plot(frame["x"], frame["y"], color=colour, lw=0.6, alpha=0.3)
                seen = np.hypot(frame["x"] - frame["ref_x"], frame["y"] - frame["ref_y"])
                ax_err.plot(frame["t"], np.maximum(seen * 1e3, 1e-3), color=colour, lw=0.5, alpha=0.25)
            ax_map.plot(frame[f"{true}x"], frame[f"{true}y"], color=colour, lw=1.1, label=label)
            error = np.hypot(frame[f"{true}x"] - frame["ref_x"], frame[f"{true}y"] - frame["ref_y"])
            ax_err.plot(frame["t"], np.maximum(error * 1e3, 1e-3), color=colour, lw=1.1, label=label)
            ax_theta.plot(frame["t"], frame[f"{true}theta"], color=colour, lw=1.1, label=label)
        ax_map.set(title=f"{maneuver}: path", xlabel="x [m]", ylabel="y [m]")
        ax_map.set_aspect("equal", adjustable="datalim")
        ax_err.set(title=f"{maneuver}: position error", xlabel="t [s]", ylabel="|p - p_ref| [mm]", yscale="log")
        ax_theta.set(title=f"{maneuver}: heading", xlabel="t [s]", ylabel="theta [rad]")
        for ax in (ax_map, ax_err, ax_theta):
            ax.grid(True, alpha=0.3)
    handles, names = axes[0][0].get_legend_handles_labels()
    note = "; faint: as measured (the car's sensors)" if measured else ""
    figure.legend(
        handles,
        names,
        loc="outside upper center",
        ncols=min(len(names), 3),
        fontsize=9,
        frameon=False,
        title=f"true paths and errors{note}; the error axis is logarithmic (floor 1 µm)",
        title_fontsize=9,
    )
    return _save(figure, path, dpi)


def fidelity_figure(
    runs: dict[str, Trajectory], paths: dict[str, dict[str, np.ndarray]], path: str | Path, *, dpi: int = 110
) -> Path:
    """Every plant's path under the same inputs: one panel per maneuver (``runs``: maneuver -> one run).

    Args:
        runs: maneuver -> the run shown for it.
        paths: run id -> plant -> states ``(n, 6)``; the first plant is the reference (drawn in black).
        path: output file.
    """
    if not runs:
        raise DataError(f"{path}: no runs to plot")
    columns = min(3, len(runs))
    rows = -(-len(runs) // columns)
    figure = Figure(figsize=(5.2 * columns, 4.6 * rows), layout="constrained")
    for i, (maneuver, run) in enumerate(runs.items()):
        ax = figure.add_subplot(rows, columns, i + 1)
        (reference, first), *others = paths[run.run_id].items()
        ax.plot(first[:, 0], first[:, 1], color="black", lw=2.2, alpha=0.5, label=f"{reference} (reference)")
        for (plant, states), colour in zip(others, plant_colours(len(others)), strict=True):
            ax.plot(states[:, 0], states[:, 1], color=colour, lw=1.0, label=plant)
        _finish_map_panel(ax, f"{maneuver}: {run.run_id}", legend=i == 0)
    figure.suptitle("the same inputs on every plant")
    return _save(figure, path, dpi)


def _finish_map_panel(ax: Axes, title: str, *, legend: bool) -> None:
    """Title, x/y labels in metres, equal aspect and a light grid; a legend on the first panel."""
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(fontsize=7, loc="best")


def closed_loop_figure(
    metrics: dict[str, dict[str, np.ndarray]],
    controllers: Sequence[str],
    plants: Sequence[str],
    path: str | Path,
    *,
    outlined: Sequence[tuple[int, int]] = (),
    title: str = "",
    dpi: int = 110,
) -> Path:
    """Heatmaps of a controller x plant matrix: one row of panels per metric, one panel per maneuver, each
    cell annotated with its value; a logarithmic colour scale per metric with its colour bar.

    Args:
        metrics: colour-bar label (with units) -> maneuver -> values, shape ``(len(controllers), len(plants))``,
            > 0; NaN: no result ("failed").
        controllers: row labels. plants: column labels.
        path: output file.
        outlined: (row, column) cells to draw a box around (the diagonal: identified on the plant driven).
        title: the figure's title.
    """
    if not metrics or not any(metrics.values()):
        raise DataError(f"{path}: no matrix to plot")
    columns = max(len(panels) for panels in metrics.values())
    width = max(3.0, 0.85 * len(plants) + 1.6)
    height = 0.42 * len(controllers) + 1.9
    figure = Figure(figsize=(width * columns + 1.2, height * len(metrics) + 0.5), layout="constrained")
    axes = figure.subplots(len(metrics), columns, squeeze=False)
    cmap = colormaps["viridis"].with_extremes(bad="0.85")
    for row, (label, panels) in zip(axes, metrics.items(), strict=True):
        finite = np.concatenate([m[np.isfinite(m) & (m > 0)] for m in panels.values()])
        low, high = (finite.min(), finite.max()) if finite.size else (1e-9, 1.0)
        norm = LogNorm(low, high if high > low else low * 10.0)
        for ax, (maneuver, values) in zip(row, panels.items(), strict=False):
            ax.imshow(np.where(values > 0, values, np.nan), cmap=cmap, norm=norm, aspect="auto")
            for (i, j), v in np.ndenumerate(values):
                if np.isfinite(v) and v > 0:
                    shade = cmap(norm(v))
                    dark = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] < 0.5
                    ax.text(j, i, f"{v:.1e}", ha="center", va="center", fontsize=7, color="white" if dark else "black")
                else:
                    ax.text(j, i, "failed", ha="center", va="center", fontsize=7, color="tab:red")
            for i, j in outlined:
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="tab:red", lw=1.8))
            ax.set_xticks(range(len(plants)), plants, rotation=35, ha="right", fontsize=8)
            ax.set_yticks(range(len(controllers)), controllers if ax is row[0] else [], fontsize=8)
            ax.set_title(f"{maneuver}: {label.split(' [')[0]}", fontsize=9)
            ax.set_xlabel("driven plant")
            if ax is row[0]:
                ax.set_ylabel("controller (identified on)")
        for ax in row[len(panels) :]:
            ax.set_visible(False)
        figure.colorbar(ScalarMappable(norm, cmap), ax=list(row), label=label, fraction=0.03, pad=0.01)
    if title:
        figure.suptitle(title, fontsize=10)
    return _save(figure, path, dpi)

"""Overlay recordings: many paths over one reference in one ``.rrd``, and each one's distance from it over time.

An overlay compares paths that differ by millimetres on a 2 m track, so it shows them three ways: on the map,
animated on the ``sim_time`` timeline (scrub the time cursor); magnified, each path's deviation from the reference
at the same time drawn ``magnification`` times its size around the reference (the factor, in the view's title and the
paths' labels, that draws the ``MAGNIFIED_PERCENTILE`` of the distances at ``scales.MAGNIFIED_SHARE`` of the map; 1 when
that distance is below ``DISTANCE_FLOOR_MM``); and as each path's distance from the reference at
the same time, mm, one labelled series per path. The fidelity study's open loop compares every plant's replay of a
run with the reference plant's; its closed loop every plant x controller tracking run with the reference it tracked;
sim-to-real every plant's replay of a log with the log.

A path is named ``name`` or ``panel/name`` (e.g. ``plant/controller``): the plots have one view per panel, the
colour (``testbed.outputs.figures.plant_colours``, the same on the maps and in every plot's legend, which names it)
follows the name's last part. Entity paths (``OVERLAY_PATHS``; the parts of a path's name nest and are escaped):

- ``map``: the world frame, with a static y-flip so that y points up on screen;
- ``map/reference``: the whole reference path (static, grey); ``map/reference/trail``: one segment per step (black;
  the map shows everything up to the cursor, so it grows); ``map/reference/position``: its dot;
- ``map/grid``: the map's metre grid (``testbed.outputs.rerun.scales``), static;
- ``map/<group>/<name>/path``: the whole path, static and faint; ``.../trail``: one segment per step (the map shows
  everything up to the cursor, so the trail grows); ``.../position``: a dot placed at each step by a ``Transform3D``
  (the viewer resolves transforms at the cursor, so the dot is where the path is now), its label shown on hover only
  (paths millimetres apart would stack their labels);
- ``magnified``: the magnified view's frame (a static y-flip), with ``magnified/reference`` (static), its grid and
  ``magnified/<group>/<name>/{path,trail,position}`` as on the map, at reference + N (path - reference);
- ``distance/<name>``: the distance from the reference at each step, mm (``Scalars``; a ``SeriesLines`` name);
- ``description`` (``testbed.outputs.rerun.views``): what the panels show, the paths and their scores, markdown.

The maps span the whole run up to the cursor, their bounds fitted to the paths; each plot the whole run, t = 0 to
the last step, with a y range from 0 to ``nice_ceiling`` of the largest distance in it (at least
``DISTANCE_FLOOR_MM``), and a legend naming its lines. ``read_distances`` reads the series back.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from testbed.errors import ConfigError, DataError
from testbed.outputs.figures import plant_colours
from testbed.outputs.rerun.columns import time_column
from testbed.outputs.rerun.description import describe, panels_of
from testbed.outputs.rerun.rrd_files import TIMELINE, read_chunks, read_written
from testbed.outputs.rerun.scales import log_grid, magnification, nice_ceiling
from testbed.outputs.rerun.views import description_view, log_description, series_view, up_to_cursor
from testbed.store import result_key, write_unless_current

DISTANCE_FLOOR_MM = 0.01
"""The least top of a distance plot's y axis, mm: 10 µm, a hundred-thousandth of the 1 m scale of the car's paths;
smaller distances (the float-level differences of plants that agree) are drawn on it, as the near-zero they are,
instead of magnified to fill the plot."""
MAGNIFIED_PERCENTILE = 90.0
"""The percentile of all the distances that the magnified view draws at ``MAGNIFIED_SHARE`` of the map's size: a
start's transient, larger than the rest, may reach further."""
_LAYOUT_VERSION = 2
"""Part of a recording's fingerprint: bumped when what a recording holds changes for the same inputs."""

_REFERENCE_COLOUR = (0, 0, 0)
_REFERENCE_AHEAD = (170, 170, 170)
_FAINT_ALPHA = 50
_MIN_MAP_SIZE_M = 0.5
"""The least extent of the map's frame, m (a straight run is a line)."""


@dataclasses.dataclass(frozen=True)
class OverlayPaths:
    """Entity paths of an overlay recording (stored with a leading ``/``; these omit it); see the module docstring.

    Attributes:
        map: the world frame (static y-flip). reference: the whole reference path. reference_trail: its trail.
        reference_position: its position. grid: the map's grid.
        magnified: the magnified view's frame (static y-flip). magnified_reference: the reference in it.
        distance: the root of the distance series.
    """

    map: str = "map"
    reference: str = "map/reference"
    reference_trail: str = "map/reference/trail"
    reference_position: str = "map/reference/position"
    grid: str = "map/grid"
    magnified: str = "magnified"
    magnified_reference: str = "magnified/reference"
    distance: str = "distance"

    def path(self, group: str, name: str, part: str, *, root: str = "map") -> str:
        """``<root>/<group>/<name>/<part>`` (``part``: ``path``, ``trail`` or ``position``; ``root``: ``map`` or
        ``magnified``), escaped."""
        return "/".join([root, *_escaped(group), *_escaped(name), part])

    def series(self, name: str) -> str:
        """``distance/<name>``, escaped."""
        return "/".join([self.distance, *_escaped(name)])


OVERLAY_PATHS = OverlayPaths()
"""The entity paths every overlay recording uses."""


@dataclasses.dataclass(frozen=True)
class Compared:
    """One path compared with the reference: where it was, and where the reference was, at the same times.

    Attributes:
        t: times, shape ``(m,)``, s, increasing.
        xy: positions, shape ``(m, >= 2)``, x and y first, m, world frame (stored as ``(m, 2)`` floats).
        reference_xy: the reference's positions at ``t``, the same shape (e.g. a tracking run's ``ref_x, ref_y``).

    Raises:
        ConfigError: shapes that do not fit, no rows, times not increasing or anything non-finite.
    """

    t: np.ndarray
    xy: np.ndarray
    reference_xy: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or len(t) < 1 or not np.isfinite(t).all() or np.any(np.diff(t) <= 0):
            raise ConfigError(f"Compared: t must be finite increasing times, shape (m,), got shape {t.shape}")
        for name in ("xy", "reference_xy"):
            xy = np.asarray(getattr(self, name), dtype=float)
            if xy.ndim != 2 or xy.shape[0] != len(t) or xy.shape[1] < 2:
                raise ConfigError(f"Compared: {name} must have shape ({len(t)}, >= 2), got {xy.shape}")
            if not np.isfinite(xy[:, :2]).all():
                raise ConfigError(f"Compared: {name} must be finite (a diverged path cannot be drawn)")
            object.__setattr__(self, name, xy[:, :2].copy())
        object.__setattr__(self, "t", t.copy())

    def distance_mm(self) -> np.ndarray:
        """The distance from the reference at each time, shape ``(m,)``, mm."""
        return 1e3 * np.hypot(*(self.xy - self.reference_xy).T)


def record_overlay(
    path: Path,
    t: np.ndarray,
    reference_xy: np.ndarray,
    paths: Mapping[str, Compared],
    *,
    group: str,
    reference_label: str,
    title: str,
    what: str,
) -> Path:
    """Write an overlay recording (module docstring) and read it back (``read_written``: complete, readable, and
    every distance series there with all its samples; the tests also run ``rerun rrd verify`` on it, which costs
    about 15x as much: 20 s of the fidelity study's 40 recordings).

    Args:
        path: the ``.rrd`` file to write (replaced if it exists; kept as it is if it was written from the same
            inputs by this version, which its folder's ``testbed.store.FINGERPRINTS`` file says).
        t: the reference's times, shape ``(n,)``, s, from 0.
        reference_xy: the reference's positions, shape ``(n, >= 2)``, x and y first, m, world frame.
        paths: name (``name`` or ``panel/name``) -> the path and the reference at its times.
        group: the map's group of the paths (``map/<group>/...``), e.g. ``plants`` or ``closed_loop``.
        reference_label: what the reference is, for the map's label and the description (e.g. ``log``).
        title: the description's heading (e.g. ``Closed loop, reference eight_tau0.8_r0``).
        what: the description's first sentence(s): what is compared and how the paths were made.

    Returns:
        ``path``.

    Raises:
        ConfigError: no paths, names of mixed depth or with empty parts, a reference that does not fit.
        DataError: if the file does not read back as written.
    """
    reference = Compared(t, reference_xy, reference_xy)  # validates the reference's times and positions
    _check_names(paths)
    distances = {name: p.distance_mm() for name, p in paths.items()}
    last = list(dict.fromkeys(name.split("/")[-1] for name in paths))
    rgb = np.round(plant_colours(len(last))[:, :3] * 255).astype(np.uint8)
    colours = {name: rgb[last.index(name.split("/")[-1])] for name in paths}
    t_end = max(float(reference.t[-1]), *(float(p.t[-1]) for p in paths.values()))
    extent = _extent([reference.xy, *(p.xy for p in paths.values())])
    size = max(extent[0][1] - extent[0][0], extent[1][1] - extent[1][0])
    typical_mm = float(np.percentile(np.concatenate(list(distances.values())), MAGNIFIED_PERCENTILE))
    factor = magnification(1e-3 * typical_mm, size) if typical_mm >= DISTANCE_FLOOR_MM else 1.0  # not float noise
    magnified = {name: Compared(p.t, p.reference_xy + factor * (p.xy - p.reference_xy), p.reference_xy) for
                 name, p in paths.items()}  # fmt: skip
    zoomed = _extent([reference.xy, *(p.xy for p in magnified.values())])
    options = {"reference_label": reference_label, "title": title, "what": what, "magnified": factor}
    options |= {"floor_mm": DISTANCE_FLOOR_MM}
    description = describe(distances, t_end_s=t_end, **options)
    path = Path(path)
    fingerprint = _fingerprint(reference, paths, group, reference_label, title, what, f"layout {_LAYOUT_VERSION}")

    def write() -> None:
        stream = rr.RecordingStream(f"testbed-overlay-{group}", recording_id=f"overlay-{group}-{path.stem}")
        stream.save(path)
        try:
            layout = overlay_blueprint(
                distances, t_end_s=t_end, map_bounds=_view(extent), magnified=(factor, _view(zoomed))
            )
            stream.send_blueprint(layout, make_active=True, make_default=True)
            stream.send_recording_name(title)
            log_description(stream, description)
            _log_reference(stream, reference.t, reference.xy, reference_label)
            log_grid(stream, OVERLAY_PATHS.grid, *extent)
            log_grid(stream, f"{OVERLAY_PATHS.magnified}/grid", *zoomed)
            for name, compared in paths.items():
                _log_path(stream, group, name, compared, colours[name])
                _log_path(stream, group, name, magnified[name], colours[name], magnified=factor)
                series = OVERLAY_PATHS.series(name)
                line = rr.SeriesLines(names=name.split("/")[-1], colors=[colours[name]], widths=2.0)
                stream.log(series, line, static=True)
                stream.send_columns(series, time_column(compared.t), rr.Scalars.columns(scalars=distances[name]))
            stream.flush()
        finally:
            stream.disconnect()
        logged = {name: len(values) for name, values in distances.items()}
        read = {name: len(values) for name, (_, values) in _distance_series(read_written(path)).items()}
        if read != logged:
            raise DataError(f"{path}: the recording does not read back as written (distance series {read}, "
                            f"written {logged})")  # fmt: skip

    write_unless_current(path, fingerprint, write)
    return path


def _fingerprint(reference: Compared, paths: Mapping[str, Compared], *labels: str) -> str:
    arrays = [array for c in (reference, *paths.values()) for array in (c.t, c.xy, c.reference_xy)]
    return result_key("figure", [*labels, list(paths)], *arrays)


def read_distances(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The distance series of an overlay recording, read back: name (as given to ``record_overlay``) -> (times,
    s, shape ``(m,)``; distances, mm, shape ``(m,)``).

    Raises:
        DataError: if the file is missing or is not a readable recording.
    """
    return _distance_series(read_chunks(path))


def _distance_series(chunks: list[Any]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``read_distances`` on a recording's chunks."""
    prefix = f"/{OVERLAY_PATHS.distance}/"
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for chunk in chunks:
        if chunk.is_static or not chunk.entity_path.startswith(prefix):
            continue
        batch = chunk.to_record_batch()
        name = re.sub(r"\\(.)", r"\1", chunk.entity_path.removeprefix(prefix))  # unescape the parts
        times = batch.column(TIMELINE).cast("int64").to_numpy() * 1e-9
        values = np.array([row[0] for row in batch.column("Scalars:scalars").to_pylist()], dtype=float)
        if name in out:  # a series sent in several chunks
            times, values = np.concatenate([out[name][0], times]), np.concatenate([out[name][1], values])
        order = np.argsort(times, kind="stable")
        out[name] = (times[order], values[order])
    return out


def overlay_blueprint(
    distances: Mapping[str, np.ndarray],
    *,
    t_end_s: float,
    map_bounds: tuple[tuple[float, float], ...] | None = None,
    magnified: tuple[float, tuple[tuple[float, float], ...] | None] | None = None,
) -> rrb.Blueprint:
    """The map and the magnified view (the whole run up to the cursor) above the description, beside the distance
    plots, one per panel.

    Args:
        distances: name -> distance from the reference at each step, mm (names as in ``record_overlay``).
        t_end_s: the last time, s: every plot spans [0, t_end_s].
        map_bounds: the map's visual bounds ((x_min, x_max), (y_min, y_max)) in the view's frame (y down), or None
            to let the viewer fit them.
        magnified: the magnification and the magnified view's bounds (as ``map_bounds``); None: no magnified view.
    """

    def spatial(name: str, root: str, bounds: tuple[tuple[float, float], ...] | None) -> rrb.Spatial2DView:
        visual = None if bounds is None else rrb.VisualBounds2D(x_range=bounds[0], y_range=bounds[1])
        return rrb.Spatial2DView(
            name=name, origin="/", contents=f"/{root}/**", time_ranges=up_to_cursor(), visual_bounds=visual
        )

    maps = [spatial("map, true scale (grid in m)", OVERLAY_PATHS.map, map_bounds)]
    if magnified is not None:  # the reference at true scale, the deviations from it magnified
        title = f"deviation ×{magnified[0]:g} from the reference (grid in m)"
        maps.append(spatial(title, OVERLAY_PATHS.magnified, magnified[1]))
    plots = []
    for panel, names in panels_of(distances).items():
        largest = max((float(np.max(distances[n], initial=0.0)) for n in names), default=0.0)
        plot = series_view(
            "distance from the reference [mm]" + (f", driven on {panel}" if panel else ""),
            "/" + (OVERLAY_PATHS.series(panel) if panel else OVERLAY_PATHS.distance),
            ["$origin/**"],
            t_end_s=t_end_s,
            data_range=(0.0, nice_ceiling(max(largest, DISTANCE_FLOOR_MM))),
            floor=DISTANCE_FLOOR_MM,
            legend=rrb.PlotLegend(corner="RightTop", visible=True),  # on every plot: it names the colours
        )
        plots.append(plot)
    left = rrb.Vertical(rrb.Horizontal(*maps), description_view(), row_shares=[3, 2])
    layout = rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[1, 1])
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
    )


def _log_reference(stream: rr.RecordingStream, t: np.ndarray, reference: np.ndarray, label: str) -> None:
    """The y-flip, the whole reference (static, grey), its trail up to the cursor (black) and its dot."""
    paths = OVERLAY_PATHS
    stream.log(paths.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    stream.log(paths.magnified, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    line = rr.LineStrips2D([reference], colors=[_REFERENCE_COLOUR], radii=0.002, labels=[label], show_labels=False)
    stream.log(paths.magnified_reference, line, static=True)
    stream.log(paths.reference, rr.LineStrips2D([reference], colors=[_REFERENCE_AHEAD], radii=0.003), static=True)
    stream.log(paths.reference_trail, rr.LineStrips2D.from_fields(colors=[_REFERENCE_COLOUR], radii=0.004), static=True)
    stream.send_columns(paths.reference_trail, time_column(t), rr.LineStrips2D.columns(strips=_segments(reference)))
    _log_position(stream, paths.reference_position, t, reference, _REFERENCE_COLOUR, label)


def _segments(xy: np.ndarray) -> np.ndarray:
    """(previous position, position) at each step, shape ``(m, 2, 2)`` (the first: a point)."""
    return np.stack([np.vstack([xy[:1], xy[:-1]]), xy], axis=1)


def _log_path(
    stream: rr.RecordingStream,
    group: str,
    name: str,
    compared: Compared,
    colour: np.ndarray,
    *,
    magnified: float | None = None,
) -> None:
    """The whole path (static, faint), its trail (a segment per step) and its dot, on the map or (``magnified``:
    the factor its deviation was magnified by) in the magnified view."""
    xy, paths = compared.xy, OVERLAY_PATHS
    root = paths.map if magnified is None else paths.magnified
    label = name.replace("/", " / ") + ("" if magnified is None else f", deviation ×{magnified:g}")
    faint = [*colour[:3], _FAINT_ALPHA]
    whole = rr.LineStrips2D([xy], colors=[faint], radii=0.002, labels=[label], show_labels=False)
    stream.log(paths.path(group, name, "path", root=root), whole, static=True)
    trail = paths.path(group, name, "trail", root=root)
    stream.log(trail, rr.LineStrips2D.from_fields(colors=[colour], radii=0.003), static=True)
    stream.send_columns(trail, time_column(compared.t), rr.LineStrips2D.columns(strips=_segments(xy)))
    _log_position(stream, paths.path(group, name, "position", root=root), compared.t, xy, colour, label)


def _log_position(
    stream: rr.RecordingStream, entity: str, t: np.ndarray, xy: np.ndarray, colour: object, label: str
) -> None:
    """A dot at the frame's origin (static; its label shows on hover: paths millimetres apart would stack their
    labels, so the plots' legends name the colours) and the frame at each step's position."""
    dot = rr.Points2D([[0.0, 0.0]], colors=[colour], radii=-4.0, labels=[label], show_labels=False)
    stream.log(entity, dot, static=True)
    translation = np.column_stack([xy, np.zeros(len(xy))])
    stream.send_columns(entity, time_column(t), rr.Transform3D.columns(translation=translation))


def _extent(paths: list[np.ndarray]) -> tuple[tuple[float, float], tuple[float, float]]:
    """What a map of ``paths`` (each shape ``(m, 2)``, m) shows, ((x_min, x_max), (y_min, y_max)), m, world frame: the
    paths with a margin of 8 % of their size (at least ``_MIN_MAP_SIZE_M``), centred."""
    points = np.concatenate(paths)
    low, high = points.min(axis=0), points.max(axis=0)
    centre, half = 0.5 * (low + high), 0.5 * np.maximum(high - low, _MIN_MAP_SIZE_M)
    margin = 0.08 * float(np.max(2.0 * half))
    x0, y0 = centre - half - margin
    x1, y1 = centre + half + margin
    return (float(x0), float(x1)), (float(y0), float(y1))


def _view(extent: tuple[tuple[float, float], tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    """An extent in the view's frame: the y-flip puts world y down, so the view's y is -y."""
    (x0, x1), (y0, y1) = extent
    return (x0, x1), (-y1, -y0)


def _check_names(paths: Mapping[str, Compared]) -> None:
    if not paths:
        raise ConfigError("record_overlay: no paths to compare; pass at least one")
    depths = {name.count("/") for name in paths}
    if len(depths) != 1 or depths.pop() > 1 or any(not part for name in paths for part in name.split("/")):
        raise ConfigError(f"record_overlay: path names must all be 'name' or all 'panel/name', got {list(paths)}")


def _escaped(name: str) -> list[str]:
    return [rr.escape_entity_path_part(part) for part in name.split("/")]

"""Overlay recordings: many paths over one reference in one ``.rrd``, and each one's distance from it over time.

An overlay compares paths that differ by millimetres on a 2 m track, so it shows them two ways: on the map,
animated on the ``sim_time`` timeline (scrub the time cursor), and as each path's distance from the reference
at the same time, mm, one labelled series per path. The fidelity study's open loop compares every plant's
replay of a run with the reference plant's; its closed loop every plant x controller tracking run with the
reference it tracked; sim-to-real every plant's replay of a log with the log.

A path is named ``name`` or ``panel/name`` (e.g. ``plant/controller``): the plots have one view per panel, the
colour (``testbed.outputs.figures.plant_colours``, the same on the map, in its key and in the plots' legend)
follows the name's last part. Entity paths (``OVERLAY_PATHS``; the parts of a path's name nest and are escaped):

- ``map``: the world frame, with a static y-flip so that y points up on screen;
- ``map/reference``: the whole reference path (static, grey); ``map/reference/trail``: one segment per step
  (black; the map shows everything up to the cursor, so it grows); ``map/reference/position``: its dot;
- ``map/key``: the key, a static column of labelled dots beside the paths (the reference, then each colour);
- ``map/<group>/<name>/path``: the whole path, static and faint; ``.../trail``: one segment per step (the map
  shows everything up to the cursor, so the trail grows); ``.../position``: a dot placed at each step by a
  ``Transform3D`` (the viewer resolves transforms at the cursor, so the dot is where the path is now), its
  label shown on hover only (paths millimetres apart would stack their labels);
- ``distance/<name>``: the distance from the reference at each step, mm (``Scalars``; a ``SeriesLines`` name);
- ``description`` (``testbed.outputs.rerun.views``): what the panels show, the paths and their scores, markdown.

The map view spans the whole run up to the cursor, its bounds fitted to the paths and the key; each plot the
whole run, t = 0 to the last step, with a y range from 0 to the largest distance in it, at least
``DISTANCE_FLOOR_MM``; the first plot holds the legend. ``read_distances`` reads the series back.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from testbed.errors import ConfigError
from testbed.outputs.figures import plant_colours
from testbed.outputs.rerun.columns import time_column
from testbed.outputs.rerun.rrd_files import TIMELINE, read_chunks, verify_rrd
from testbed.outputs.rerun.views import description_view, log_description, series_view, up_to_cursor
from testbed.store import result_key, write_unless_current

DISTANCE_FLOOR_MM = 1.0
"""The least y span of a distance plot, mm: smaller distances are drawn on a 1 mm axis, as the near-zero they are
on a 2 m track, instead of magnified to fill the plot."""

_REFERENCE_COLOUR = (0, 0, 0)
_REFERENCE_AHEAD = (170, 170, 170)
_FAINT_ALPHA = 50
_MIN_MAP_SIZE_M = 0.5
"""The least extent of the map's frame, m (a straight run is a line)."""
_KEY_WIDTH = 0.65
"""The map's room to the right of the paths for the key, as a fraction of the paths' extent."""


@dataclasses.dataclass(frozen=True)
class OverlayPaths:
    """Entity paths of an overlay recording (stored with a leading ``/``; these omit it); see the module docstring.

    Attributes:
        map: the world frame (static y-flip). reference: the whole reference path. reference_trail: its trail.
        reference_position: its position.
        key: the map's key. distance: the root of the distance series.
    """

    map: str = "map"
    reference: str = "map/reference"
    reference_trail: str = "map/reference/trail"
    reference_position: str = "map/reference/position"
    key: str = "map/key"
    distance: str = "distance"

    def path(self, group: str, name: str, part: str) -> str:
        """``map/<group>/<name>/<part>`` (``part``: ``path``, ``trail`` or ``position``), escaped."""
        return "/".join([self.map, *_escaped(group), *_escaped(name), part])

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
    """Write an overlay recording (module docstring) and check it with ``rerun rrd verify``.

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
        DataError: if the file fails ``rerun rrd verify``.
    """
    reference = Compared(t, reference_xy, reference_xy)  # validates the reference's times and positions
    _check_names(paths)
    distances = {name: p.distance_mm() for name, p in paths.items()}
    last = list(dict.fromkeys(name.split("/")[-1] for name in paths))
    rgb = np.round(plant_colours(len(last))[:, :3] * 255).astype(np.uint8)
    colours = {name: rgb[last.index(name.split("/")[-1])] for name in paths}
    t_end = max(float(reference.t[-1]), *(float(p.t[-1]) for p in paths.values()))
    description = describe(distances, t_end_s=t_end, reference_label=reference_label, title=title, what=what)
    keys = [(reference_label, np.array(_REFERENCE_COLOUR, np.uint8)), *zip(last, rgb, strict=True)]
    key_xy, bounds = _key_and_bounds([reference.xy, *(p.xy for p in paths.values())], len(keys))
    path = Path(path)
    fingerprint = _fingerprint(reference, paths, group, reference_label, title, what)

    def write() -> None:
        stream = rr.RecordingStream(f"testbed-overlay-{group}", recording_id=f"overlay-{group}-{path.stem}")
        stream.save(path)
        try:
            layout = overlay_blueprint(distances, t_end_s=t_end, map_bounds=bounds)
            stream.send_blueprint(layout, make_active=True, make_default=True)
            stream.send_recording_name(title)
            log_description(stream, description)
            _log_reference(stream, reference.t, reference.xy, reference_label)
            key = rr.Points2D(
                key_xy, colors=[c for _, c in keys], radii=-6.0, labels=[k for k, _ in keys], show_labels=True
            )
            stream.log(OVERLAY_PATHS.key, key, static=True)
            for name, compared in paths.items():
                _log_path(stream, group, name, compared, colours[name])
                series = OVERLAY_PATHS.series(name)
                line = rr.SeriesLines(names=name.split("/")[-1], colors=[colours[name]], widths=2.0)
                stream.log(series, line, static=True)
                stream.send_columns(series, time_column(compared.t), rr.Scalars.columns(scalars=distances[name]))
            stream.flush()
        finally:
            stream.disconnect()
        verify_rrd(path)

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
    prefix = f"/{OVERLAY_PATHS.distance}/"
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for chunk in read_chunks(path):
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
    distances: Mapping[str, np.ndarray], *, t_end_s: float, map_bounds: tuple[tuple[float, float], ...] | None = None
) -> rrb.Blueprint:
    """The map (the whole run up to the cursor) above the description, beside the distance plots, one per panel.

    Args:
        distances: name -> distance from the reference at each step, mm (names as in ``record_overlay``).
        t_end_s: the last time, s: every plot spans [0, t_end_s].
        map_bounds: the map's visual bounds ((x_min, x_max), (y_min, y_max)) in the view's frame (y down), or None
            to let the viewer fit them.
    """
    bounds = None if map_bounds is None else rrb.VisualBounds2D(x_range=map_bounds[0], y_range=map_bounds[1])
    map_view = rrb.Spatial2DView(
        name="map (up to the time cursor)",
        origin="/",
        contents=f"/{OVERLAY_PATHS.map}/**",
        time_ranges=up_to_cursor(),
        visual_bounds=bounds,
    )
    plots = []
    for i, (panel, names) in enumerate(_panels(distances).items()):
        largest = max((float(np.max(distances[n], initial=0.0)) for n in names), default=0.0)
        plot = series_view(
            "distance from the reference [mm]" + (f", driven on {panel}" if panel else ""),
            "/" + (OVERLAY_PATHS.series(panel) if panel else OVERLAY_PATHS.distance),
            ["$origin/**"],
            t_end_s=t_end_s,
            data_range=(0.0, max(largest, DISTANCE_FLOOR_MM)),
            floor=DISTANCE_FLOOR_MM,
            legend=rrb.PlotLegend(corner="LeftTop", visible=i == 0),  # one legend: the colours are shared
        )
        plots.append(plot)
    left = rrb.Vertical(map_view, description_view(), row_shares=[3, 2])
    layout = rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[1, 1])
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
    )


def describe(
    distances: Mapping[str, np.ndarray], *, t_end_s: float, reference_label: str, title: str, what: str
) -> str:
    """The description (markdown): a paragraph on what each panel shows and the closest and furthest paths, then
    each path's RMS (``rms_after_start``) and largest distance from the reference, mm."""
    panels = _panels(distances)
    nested = any(panels)
    last = list(dict.fromkeys(name.split("/")[-1] for name in distances))
    rms = {name: rms_after_start(d) for name, d in distances.items()}
    best, worst = min(rms, key=rms.__getitem__), max(rms, key=rms.__getitem__)
    plots = (
        f"one plot per driven plant ({', '.join(panels)}), one line per controller ({', '.join(last)})"
        if nested
        else f"one line per plant ({', '.join(last)})"
    )
    paragraph = (
        f"**{title}** ({t_end_s:.1f} s). {what} **Map**: the {reference_label} in black and each path in its "
        "colour (the key beside it; the same colours in the plots), solid up to the time cursor and faint (grey for "
        "the reference) beyond it, with a dot where it is at the cursor (hover for its name). **Plots**: each path's "
        f"distance from the {reference_label} at the same time, mm, {plots}; a y axis spans at least "
        f"{DISTANCE_FLOOR_MM:g} mm. Drag the time cursor to replay. Closest: {_named(best)} (RMS {rms[best]:.3g} mm "
        f"over the steps after the start); furthest: {_named(worst)} (RMS {rms[worst]:.3g} mm)."
    )
    if nested:
        header = "| RMS (max) [mm] | " + " | ".join(panels) + " |"
        lines = [header, "|---" * (len(panels) + 1) + "|"]
        for name in last:
            cells = [_score(distances.get(f"{panel}/{name}")) for panel in panels]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    else:
        lines = ["| path | RMS [mm] | max [mm] | at the end [mm] |", "|---|---|---|---|"]
        lines += [f"| {n} | {rms[n]:.3g} | {np.max(d):.3g} | {d[-1]:.3g} |" for n, d in distances.items()]
    return paragraph + "\n\n" + "\n".join(lines) + "\n"


def rms_after_start(distance: np.ndarray) -> float:
    """The RMS of a distance series over the steps after the first (the shared start), as the tracking MSEs
    (``ClosedLoopResult.errors``) are; a single step's own value."""
    tail = distance[1:] if len(distance) > 1 else distance
    return float(np.sqrt(np.mean(np.square(tail))))


def _log_reference(stream: rr.RecordingStream, t: np.ndarray, reference: np.ndarray, label: str) -> None:
    """The y-flip, the whole reference (static, grey), its trail up to the cursor (black) and its dot."""
    paths = OVERLAY_PATHS
    stream.log(paths.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    stream.log(paths.reference, rr.LineStrips2D([reference], colors=[_REFERENCE_AHEAD], radii=0.003), static=True)
    stream.log(paths.reference_trail, rr.LineStrips2D.from_fields(colors=[_REFERENCE_COLOUR], radii=0.004), static=True)
    stream.send_columns(paths.reference_trail, time_column(t), rr.LineStrips2D.columns(strips=_segments(reference)))
    _log_position(stream, paths.reference_position, t, reference, _REFERENCE_COLOUR, label)


def _segments(xy: np.ndarray) -> np.ndarray:
    """(previous position, position) at each step, shape ``(m, 2, 2)`` (the first: a point)."""
    return np.stack([np.vstack([xy[:1], xy[:-1]]), xy], axis=1)


def _log_path(stream: rr.RecordingStream, group: str, name: str, compared: Compared, colour: np.ndarray) -> None:
    """The whole path (static, faint), its trail (a segment per step) and its dot."""
    xy, paths = compared.xy, OVERLAY_PATHS
    faint = [*colour[:3], _FAINT_ALPHA]
    stream.log(paths.path(group, name, "path"), rr.LineStrips2D([xy], colors=[faint], radii=0.002), static=True)
    trail = paths.path(group, name, "trail")
    stream.log(trail, rr.LineStrips2D.from_fields(colors=[colour], radii=0.003), static=True)
    stream.send_columns(trail, time_column(compared.t), rr.LineStrips2D.columns(strips=_segments(xy)))
    _log_position(stream, paths.path(group, name, "position"), compared.t, xy, colour, name.replace("/", " / "))


def _log_position(
    stream: rr.RecordingStream, entity: str, t: np.ndarray, xy: np.ndarray, colour: object, label: str
) -> None:
    """A dot at the frame's origin (static; its label shows on hover: paths millimetres apart would stack their
    labels, so the map's key names the colours) and the frame at each step's position."""
    dot = rr.Points2D([[0.0, 0.0]], colors=[colour], radii=-4.0, labels=[label], show_labels=False)
    stream.log(entity, dot, static=True)
    translation = np.column_stack([xy, np.zeros(len(xy))])
    stream.send_columns(entity, time_column(t), rr.Transform3D.columns(translation=translation))


def _key_and_bounds(paths: list[np.ndarray], n_keys: int) -> tuple[np.ndarray, tuple[tuple[float, float], ...]]:
    """The key's dots, a column to the right of the paths, shape ``(n_keys, 2)``, m, and the map's visual bounds
    around paths and key in the view's frame (the y-flip puts world y down: the view's y is -y)."""
    points = np.concatenate(paths)
    low, high = points.min(axis=0), points.max(axis=0)
    size = max(float(np.max(high - low)), _MIN_MAP_SIZE_M)
    step = 0.07 * size
    key = np.column_stack([np.full(n_keys, high[0] + 0.3 * size), high[1] - step * np.arange(n_keys)])
    margin = 0.08 * size
    x_range = (float(low[0] - margin), float(high[0] + _KEY_WIDTH * size))
    y_low, y_high = min(float(low[1]), float(key[-1, 1])) - margin, float(high[1]) + margin
    return key, (x_range, (-y_high, -y_low))


def _panels(distances: Mapping[str, np.ndarray]) -> dict[str, list[str]]:
    """panel -> the names in it, in order; a single panel ``""`` when the names do not nest."""
    panels: dict[str, list[str]] = {}
    for name in distances:
        panels.setdefault(name.split("/")[0] if "/" in name else "", []).append(name)
    return panels


def _check_names(paths: Mapping[str, Compared]) -> None:
    if not paths:
        raise ConfigError("record_overlay: no paths to compare; pass at least one")
    depths = {name.count("/") for name in paths}
    if len(depths) != 1 or depths.pop() > 1 or any(not part for name in paths for part in name.split("/")):
        raise ConfigError(f"record_overlay: path names must all be 'name' or all 'panel/name', got {list(paths)}")


def _escaped(name: str) -> list[str]:
    return [rr.escape_entity_path_part(part) for part in name.split("/")]


def _named(name: str) -> str:
    panel, _, last = name.rpartition("/")
    return f"{last} on {panel}" if panel else name


def _score(distance: np.ndarray | None) -> str:
    """``RMS (max)`` of a distance series, mm; a dash where the path is missing (its run diverged)."""
    if distance is None:
        return "–"
    return f"{rms_after_start(distance):.3g} ({np.max(distance):.3g})"

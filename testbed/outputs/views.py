"""Viewer primitives shared by every recording's blueprint: whole-run time series, follow views, the description.

A time-series view made by ``series_view`` shows the whole run, from t = 0 to its end on the ``sim_time``
timeline (an absolute time-axis range, not a window trailing the cursor), and a y range that is the
data's range widened to at least a physical floor per signal and centred on the data, so that a steady
signal is drawn as a flat line instead of magnified float noise. ``follow_view`` is a 2-D view with fixed
visual bounds around its origin (e.g. a frame that moves with the car). The description is a markdown
``TextDocument`` at ``DESCRIPTION_PATH``, logged once (static) and shown by ``description_view``.
``read_blueprint`` reads the views of a file's last blueprint back (their ranges, bounds, origins and contents)
and ``read_description`` its description, so that tests check what a user sees without a browser.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import Chunk, RrdReader

from testbed.errors import DataError
from testbed.outputs.rrd_files import TIMELINE, read_chunks

DESCRIPTION_PATH = "description"
"""The entity path of a recording's description (a markdown ``TextDocument``, static)."""

MARGIN = 0.05
"""Fraction of the data's span added above and below it before the floor is applied."""

_MIN_T_END_S = 1e-3
"""The least time-axis span, s: a run of a single step still gets a visible axis."""


def whole_run_range(t_end_s: float) -> rr.TimeRange:
    """The absolute time range [0, t_end] on the ``sim_time`` timeline (a duration, s).

    Raises:
        ValueError: if ``t_end_s`` is not finite or negative.
    """
    t_end = float(t_end_s)
    if not math.isfinite(t_end) or t_end < 0.0:
        raise ValueError(f"whole_run_range: t_end_s must be finite and >= 0, got {t_end_s!r}")
    end = round(max(t_end, _MIN_T_END_S) * 1e9)  # ns, rounded as the time columns are
    return rr.TimeRange(start=rrb.TimeRangeBoundary.absolute(nanos=0), end=rrb.TimeRangeBoundary.absolute(nanos=end))


def data_range(values: np.ndarray | Sequence[float]) -> tuple[float, float] | None:
    """The finite values' (min, max), or None if there are none."""
    array = np.asarray(values, dtype=float).ravel()
    finite = array[np.isfinite(array)]
    if finite.size == 0:
        return None
    return float(finite.min()), float(finite.max())


def widen(span: tuple[float, float] | None, floor: float) -> tuple[float, float]:
    """A y range for data spanning ``span`` (min, max): the span plus ``MARGIN`` of it on each side, widened to
    at least ``floor`` wide, centred on the data's midpoint. No data (None) gives ``(-floor/2, floor/2)``.

    Raises:
        ValueError: if ``floor`` is not finite and > 0, or ``span`` is not finite with min <= max.
    """
    if not (math.isfinite(floor) and floor > 0.0):
        raise ValueError(f"y range: floor must be finite and > 0, got {floor!r}")
    if span is None:
        return -0.5 * floor, 0.5 * floor
    low, high = float(span[0]), float(span[1])
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise ValueError(f"y range: data range must be finite with min <= max, got {span!r}")
    centre = 0.5 * (low + high)
    half = max(0.5 * (high - low) * (1.0 + 2.0 * MARGIN), 0.5 * floor)
    return centre - half, centre + half


def series_view(
    name: str,
    origin: str,
    contents: Sequence[str],
    *,
    t_end_s: float,
    data_range: tuple[float, float] | None,
    floor: float,
    legend: rrb.PlotLegend | None = None,
) -> rrb.TimeSeriesView:
    """A time-series view of the whole run with a readable y range.

    Args:
        name: the view's title (with units).
        origin: the view's origin entity path (e.g. ``/signals``).
        contents: the entity paths it shows, absolute (``/signals/v``) or relative to the origin (``$origin/v``).
        t_end_s: the run's last time, s: the time axis spans [0, t_end_s].
        data_range: the plotted values' (min, max) over the run, or None if unknown.
        floor: the least y span, in the signal's unit (e.g. 0.05 m/s for a speed).
        legend: the plot's legend (corner, visibility); None: the viewer's default.

    Raises:
        ValueError: as ``whole_run_range`` and ``widen``.
    """
    low, high = widen(data_range, floor)
    return rrb.TimeSeriesView(
        name=name,
        origin=origin,
        contents=list(contents),
        axis_x=rrb.TimeAxis(view_range=whole_run_range(t_end_s), link="Independent", zoom_lock=False),
        axis_y=rrb.ScalarAxis(range=(low, high), zoom_lock=False),
        plot_legend=legend,
        time_ranges=rrb.VisibleTimeRange(
            TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()
        ),
    )


def up_to_cursor() -> rrb.VisibleTimeRange:
    """A 2-D view's data range: everything from the run's start up to the time cursor (a trail that grows)."""
    return rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )


def follow_view(name: str, origin: str, contents: str | Sequence[str], *, half_width_m: float) -> rrb.Spatial2DView:
    """A 2-D view with fixed visual bounds ``[-half_width_m, half_width_m]`` on both axes around ``origin``'s
    frame (so a frame that moves with the car keeps the car at the centre).

    Raises:
        ValueError: if ``half_width_m`` is not finite and > 0.
    """
    if not (math.isfinite(half_width_m) and half_width_m > 0.0):
        raise ValueError(f"follow_view: half_width_m must be finite and > 0, got {half_width_m!r}")
    bounds = rrb.VisualBounds2D(x_range=(-half_width_m, half_width_m), y_range=(-half_width_m, half_width_m))
    return rrb.Spatial2DView(name=name, origin=origin, contents=contents, visual_bounds=bounds)


def description_view(name: str = "about this recording") -> rrb.TextDocumentView:
    """The view of the recording's description (``DESCRIPTION_PATH``)."""
    return rrb.TextDocumentView(name=name, origin=f"/{DESCRIPTION_PATH}")


def log_description(stream: rr.RecordingStream, text: str) -> None:
    """Log ``text`` (markdown) as the recording's description at ``DESCRIPTION_PATH``, static."""
    document = rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN)
    stream.log(DESCRIPTION_PATH, document, static=True, strict=True)


@dataclasses.dataclass(frozen=True)
class Boundary:
    """One end of a time range as a blueprint stores it: ``kind`` is ``"absolute"``, ``"cursor"`` (relative to
    the time cursor) or ``"infinite"``; ``seconds`` is the time or offset, s (None for ``"infinite"``)."""

    kind: str
    seconds: float | None = None


@dataclasses.dataclass(frozen=True)
class ViewInfo:
    """A view of a recording's active blueprint, as read back from the file (``read_blueprint``).

    Attributes:
        kind: the view class (``"TimeSeries"``, ``"2D"``, ``"TextDocument"``, ...).
        name: its title. origin: its origin entity path. contents: its content query lines.
        time_axis: a time-series view's visible time-axis range (start, end), or None if unset.
        y_range: a time-series view's y-axis range (low, high), or None if unset.
        visual_bounds: a 2-D view's ((x_min, x_max), (y_min, y_max)), m, or None if unset.
        time_ranges: the data each entity shows, per timeline: timeline -> (start, end).
    """

    kind: str
    name: str
    origin: str
    contents: tuple[str, ...]
    time_axis: tuple[Boundary, Boundary] | None = None
    y_range: tuple[float, float] | None = None
    visual_bounds: tuple[tuple[float, float], tuple[float, float]] | None = None
    time_ranges: dict[str, tuple[Boundary, Boundary]] = dataclasses.field(default_factory=dict)


def read_blueprint(path: str | Path) -> list[ViewInfo]:
    """The views of the last blueprint sent to an ``.rrd`` file (the one the viewer makes active), in layout order
    (depth first through the containers from the viewport's root).

    Raises:
        DataError: if the file is missing, not a recording, or holds no blueprint with a layout.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        reader = RrdReader(path)
        stores = reader.blueprints()
        if not stores:
            raise DataError(f"{path}: the recording holds no blueprint")
        chunks = max((reader.stream(store=store).to_chunks() for store in stores), key=_sent_at)
    except (RuntimeError, ValueError) as error:
        raise DataError(f"{path}: not a readable Rerun recording ({error})") from None
    fields: dict[str, dict[str, Any]] = {}
    for chunk in chunks:
        batch = chunk.to_record_batch()
        entity = fields.setdefault(chunk.entity_path.removeprefix("/"), {})
        for name in batch.schema.names:
            column = batch.column(name)
            if ":" in name and len(batch) and column[len(batch) - 1].is_valid:
                entity[name] = column.slice(len(batch) - 1, 1).flatten()  # the latest row's values
    root = fields.get("viewport", {}).get("ViewportBlueprint:root_container")
    if root is None or len(root) == 0:
        raise DataError(f"{path}: the blueprint has no layout (no viewport root container)")
    views: list[ViewInfo] = []
    _collect(f"container/{uuid.UUID(bytes=bytes(root.to_pylist()[0]))}", fields, views)
    return views


def read_description(path: str | Path) -> str | None:
    """The recording's description (the markdown at ``DESCRIPTION_PATH``, its last write), or None if it has none.

    Raises:
        DataError: as ``testbed.outputs.rrd_files.read_chunks``.
    """
    writes = []  # (row id: a time-ordered TUID, text)
    for chunk in read_chunks(path):
        batch = chunk.to_record_batch()
        if chunk.entity_path == f"/{DESCRIPTION_PATH}" and "TextDocument:text" in batch.schema.names:
            ids, texts = batch.column("rerun.controls.RowId").to_pylist(), batch.column("TextDocument:text").to_pylist()
            writes += [(row, text[0]) for row, text in zip(ids, texts, strict=True) if text]
    return max(writes)[1] if writes else None


def _sent_at(chunks: list[Chunk]) -> int:
    """When a blueprint store was sent: the latest ``log_time`` of its chunks, ns (the file's stores are not
    listed in the order they were sent)."""
    latest = 0
    for chunk in chunks:
        if "log_time" in chunk.timeline_names:
            sent = pc.max(chunk.to_record_batch().column("log_time")).cast(pa.int64()).as_py()
            latest = max(latest, sent or 0)
    return latest


def _collect(entity: str, fields: dict[str, dict[str, Any]], views: list[ViewInfo]) -> None:
    """Append the views under container or view ``entity`` to ``views``, depth first."""
    own = fields.get(entity, {})
    if entity.startswith("container/"):
        for child in _values(own, "ContainerBlueprint:contents"):
            _collect(child, fields, views)
        return

    def part(name: str) -> dict[str, Any]:
        return fields.get(f"{entity}/{name.split(':')[0]}", {})

    axis = part("TimeAxis").get("TimeAxis:view_range")
    y = _values(part("ScalarAxis"), "ScalarAxis:range")
    bounds = _values(part("VisualBounds2D"), "VisualBounds2D:range")
    ranges = part("VisibleTimeRanges").get("VisibleTimeRanges:ranges")
    views.append(
        ViewInfo(
            kind=(_values(own, "ViewBlueprint:class_identifier") or [""])[0],
            name=(_values(own, "ViewBlueprint:display_name") or [""])[0],
            origin=(_values(own, "ViewBlueprint:space_origin") or [""])[0],
            contents=tuple(_values(part("ViewContents"), "ViewContents:query")),
            time_axis=None if axis is None or len(axis) == 0 else _range(axis, 0),
            y_range=tuple(float(v) for v in y[0]) if y else None,
            visual_bounds=(tuple(bounds[0]["x_range"]), tuple(bounds[0]["y_range"])) if bounds else None,
            time_ranges={}
            if ranges is None
            else {ranges.field("timeline")[i].as_py(): _range(ranges.field("range"), i) for i in range(len(ranges))},
        )
    )


def _values(entity: dict[str, Any], name: str) -> list[Any]:
    """The latest values of component ``name`` of a blueprint entity, as Python objects ([] if unset)."""
    values = entity.get(name)
    return [] if values is None else values.to_pylist()


def _range(ranges: Any, i: int) -> tuple[Boundary, Boundary]:
    """Row ``i`` of a stored ``TimeRange`` array (a struct of two dense-union boundaries) as two ``Boundary``."""
    kinds = {1: "cursor", 2: "absolute", 3: "infinite"}

    def boundary(union: Any) -> Boundary:
        code = union.type_codes[i].as_py()
        kind = kinds.get(code, "unset")
        if kind in ("infinite", "unset"):
            return Boundary(kind)
        return Boundary(kind, union.field(code)[union.offsets[i].as_py()].as_py() * 1e-9)

    return boundary(ranges.field("start")), boundary(ranges.field("end"))

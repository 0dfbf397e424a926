"""Read a recording's last blueprint back (its views' ranges, bounds, origins and contents) and its description,
so that tests check what a user sees in the viewer without a browser."""

from __future__ import annotations

import dataclasses
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from rerun.chunk import Chunk, RrdReader

from testbed.errors import DataError
from testbed.outputs.rerun.rrd_files import TIMELINE, read_chunks
from testbed.outputs.rerun.views import DESCRIPTION_PATH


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
        legend_visible: a time-series view's legend visibility, or None if unset (the viewer's default: shown).
    """

    kind: str
    name: str
    origin: str
    contents: tuple[str, ...]
    time_axis: tuple[Boundary, Boundary] | None = None
    y_range: tuple[float, float] | None = None
    visual_bounds: tuple[tuple[float, float], tuple[float, float]] | None = None
    time_ranges: dict[str, tuple[Boundary, Boundary]] = dataclasses.field(default_factory=dict)
    legend_visible: bool | None = None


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
        DataError: as ``testbed.outputs.rerun.rrd_files.read_chunks``.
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
    legend = _values(part("PlotLegend"), "PlotLegend:visible")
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
            legend_visible=bool(legend[0]) if legend else None,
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


def read_scalars(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(sim_time in s, values) of a recording's ``Scalars`` entity, in time order."""
    times, values = [], []
    for chunk in read_chunks(path):
        if chunk.entity_path == f"/{entity}" and not chunk.is_static:
            batch = chunk.to_record_batch()
            times.append(batch.column(TIMELINE).cast(pa.int64()).to_numpy() * 1e-9)
            values.append(np.array([v[0] for v in batch.column("Scalars:scalars").to_pylist()]))
    t, v = np.concatenate(times), np.concatenate(values)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]

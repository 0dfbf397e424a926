"""Viewer primitives shared by every recording's blueprint: whole-run time series, follow views, the description.

A time-series view made by ``series_view`` shows the whole run, from t = 0 to its end on the ``sim_time``
timeline (an absolute time-axis range, not a window trailing the cursor), and a y range that is the
data's range widened to at least a physical floor per signal and centred on the data, so that a steady
signal is drawn as a flat line instead of magnified float noise. ``follow_view`` is a 2-D view with fixed
visual bounds around its origin (e.g. a frame that moves with the car). The description is a markdown
``TextDocument`` at ``DESCRIPTION_PATH``, logged once (static) and shown by ``description_view``.
(The tests read a file's blueprint and description back: ``tests/support/blueprints.py``.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from testbed.outputs.rerun.rrd_files import TIMELINE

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

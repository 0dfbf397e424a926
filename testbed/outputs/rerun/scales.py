"""Scales of the views, from the 1-2-5 sequence: a map's metre grid, a plot's y axis, a deviation's magnification.

``nice_ceiling`` is the least 1, 2 or 5 times a power of ten at or above a value (a plot's top: its ticks then read
0, 1, 2 or 0, 1, ..., 5 of a decade); ``magnification`` the factor (1, 2, 5, 10, ...) that draws a deviation of a
path from another at ``MAGNIFIED_SHARE`` of the map's size. ``grid_step`` picks the spacing from a 1-2-5 sequence
(0.1 m, 0.2 m, 0.5 m, 1 m, ...) so that the larger side of the drawn area holds at most ``MAX_LINES`` lines;
``log_grid`` logs the lines (a static ``LineStrips2D``, thin and light grey, drawn below everything else; they reach
one extent beyond the area each way, so a view wider or taller than the area is still covered) and their coordinates
(a static ``Points2D`` of labels, "0.5 m", along the lowest and the leftmost line inside the area) under an entity
of the view's frame.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

MAX_LINES = 8
"""The most grid lines along the larger side of the area drawn."""
MAGNIFIED_SHARE = 0.1
"""The share of a map's size that the largest deviation takes once magnified (``magnification``)."""

_STEPS = (1.0, 2.0, 5.0)
_LINE_COLOUR = (222, 222, 222)
_LABEL_COLOUR = (150, 150, 150)


def nice_ceiling(value: float) -> float:
    """The least of 1, 2 or 5 times a power of ten that is >= ``value`` (> 0), e.g. 1.4 -> 2, 0.03 -> 0.05.

    Raises:
        ValueError: if ``value`` is not finite and > 0.
    """
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"nice_ceiling: value must be finite and > 0, got {value!r}")
    decade = 10.0 ** math.floor(math.log10(value))
    return next(f * decade for f in (*_STEPS, 10.0) if f * decade >= value * (1.0 - 1e-9))  # not 5 for 2 + noise


def magnification(largest_m: float, size_m: float) -> float:
    """The factor, 1 or more from 1, 2, 5, 10, 20, ..., that draws a deviation of ``largest_m`` (m) at no more than
    ``MAGNIFIED_SHARE`` of a map ``size_m`` (m) across: the largest such factor (1 for no deviation, or one already
    that large)."""
    if not (math.isfinite(largest_m) and largest_m > 0.0 and math.isfinite(size_m) and size_m > 0.0):
        return 1.0
    target = MAGNIFIED_SHARE * size_m / largest_m
    if target < 2.0:
        return 1.0
    ceiling = nice_ceiling(target)
    return ceiling if ceiling <= target * (1.0 + 1e-12) else _below(ceiling)


def _below(value: float) -> float:
    """The 1-2-5 value just below ``value`` (itself one)."""
    decade = 10.0 ** math.floor(math.log10(value) + 1e-12)
    factor = round(value / decade)
    return {1: 0.5, 2: 1.0, 5: 2.0}[factor] * decade


def grid_step(extent_m: float) -> float:
    """The grid spacing, m, for an area ``extent_m`` across (its larger side): the least of 0.1, 0.2, 0.5, 1, 2, 5,
    10, ... m with at most ``MAX_LINES`` spacings across it (0.1 m for anything up to 0.8 m).

    Raises:
        ValueError: if ``extent_m`` is not finite and >= 0.
    """
    extent = float(extent_m)
    if not (math.isfinite(extent) and extent >= 0.0):
        raise ValueError(f"grid_step: extent_m must be finite and >= 0, got {extent_m!r}")
    decade = 0.1
    while True:
        for factor in _STEPS:
            if extent / (factor * decade) <= MAX_LINES:
                return factor * decade
        decade *= 10.0


def grid_lines(
    x_range: tuple[float, float], y_range: tuple[float, float], step: float
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The grid for ``x_range`` x ``y_range`` (m, world frame): lines at the multiples of ``step``, reaching one
    extent (the larger side) beyond the area each way, shape ``(k, 2, 2)`` (each from one end to the other), and
    their labels' positions, shape ``(j, 2)``, and texts: each x line inside the area labelled where it crosses the
    lowest y line inside it, each y line where it crosses the leftmost x line, and that corner with both, "(x, y) m"
    (none if no grid point is inside the area)."""
    (x0, x1), (y0, y1) = x_range, y_range
    reach = max(x1 - x0, y1 - y0, step)
    xs, ys = _multiples(x0 - reach, x1 + reach, step), _multiples(y0 - reach, y1 + reach, step)
    lines = [[[x, y0 - reach], [x, y1 + reach]] for x in xs] + [[[x0 - reach, y], [x1 + reach, y]] for y in ys]
    inside_x, inside_y = _multiples(x0, x1, step), _multiples(y0, y1, step)
    if len(inside_x) and len(inside_y):
        left, low = inside_x[0], inside_y[0]
        at = [[left, low]] + [[x, low] for x in inside_x[1:]] + [[left, y] for y in inside_y[1:]]
        corner = f"({_metres(left, step)[:-2]}, {_metres(low, step)[:-2]}) m"
        texts = [corner] + [_metres(x, step) for x in inside_x[1:]] + [_metres(y, step) for y in inside_y[1:]]
    else:
        at, texts = [], []
    return np.array(lines, dtype=float).reshape(-1, 2, 2), np.array(at, dtype=float).reshape(-1, 2), texts


def _multiples(low: float, high: float, step: float) -> np.ndarray:
    """The multiples of ``step`` in [``low``, ``high``] (within rounding), increasing."""
    return step * np.arange(math.ceil(low / step - 1e-9), math.floor(high / step + 1e-9) + 1)


def log_grid(
    stream: rr.RecordingStream,
    entity: str,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    *,
    step: float | None = None,
) -> float:
    """Log the grid over ``x_range`` x ``y_range`` (m, in ``entity``'s frame) at ``entity`` (the lines) and
    ``entity/labels`` (their coordinates), static; returns the spacing, m (``grid_step`` of the larger side if
    ``step`` is None)."""
    spacing = grid_step(max(x_range[1] - x_range[0], y_range[1] - y_range[0])) if step is None else float(step)
    lines, at, texts = grid_lines(x_range, y_range, spacing)
    strips = rr.LineStrips2D(list(lines), colors=[_LINE_COLOUR], radii=-0.5, draw_order=-10.0)
    stream.log(entity, strips, static=True)
    labels = rr.Points2D(at, colors=[_LABEL_COLOUR], radii=-0.5, labels=texts, show_labels=True, draw_order=-9.0)
    stream.log(f"{entity}/labels", labels, static=True)
    return spacing


def _metres(value: float, step: float) -> str:
    """``value`` (m) with as many decimals as ``step`` needs, e.g. ``"0.5 m"``, ``"-1 m"``."""
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    text = f"{value:.{decimals}f}".rstrip("0").rstrip(".") if decimals else f"{value:.0f}"
    return f"{'0' if text in ('-0', '') else text} m"

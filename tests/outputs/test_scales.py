"""The views' 1-2-5 scales (``testbed.outputs.rerun.scales``), on hand-worked values: a plot's top, a deviation's
magnification, a map's grid spacing, and the grid's lines and labels over an area."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.outputs.rerun.scales import MAX_LINES, grid_lines, grid_step, magnification, nice_ceiling


@pytest.mark.parametrize(
    ("value", "ceiling"),
    [(1.4, 2.0), (2.0, 2.0), (2.0 + 1e-12, 2.0), (2.1, 5.0), (5.0, 5.0), (9.9, 10.0), (0.03, 0.05), (1e-3, 1e-3)],
)
def test_nice_ceiling_is_the_least_1_2_or_5_of_a_decade_at_or_above(value: float, ceiling: float) -> None:
    assert nice_ceiling(value) == pytest.approx(ceiling)


def test_nice_ceiling_refuses_what_has_no_scale() -> None:
    for bad in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="value"):
            nice_ceiling(bad)


@pytest.mark.parametrize(
    ("largest_m", "size_m", "factor"),
    [
        (3.4e-3, 2.0, 50.0),  # 0.2 m / 3.4 mm = 59: 50
        (1e-3, 1.0, 100.0),  # exactly 100
        (28e-3, 2.0, 5.0),  # 7.1: 5
        (0.1, 2.0, 2.0),
        (0.15, 2.0, 1.0),  # 1.3: not worth magnifying
        (0.0, 2.0, 1.0),
        (np.nan, 2.0, 1.0),
    ],
)
def test_magnification_draws_a_deviation_at_a_tenth_of_the_map(largest_m: float, size_m: float, factor: float) -> None:
    assert magnification(largest_m, size_m) == pytest.approx(factor)


@pytest.mark.parametrize(("extent", "step"), [(0.3, 0.1), (0.8, 0.1), (0.81, 0.2), (1.6, 0.2), (2.5, 0.5), (12, 2.0)])
def test_grid_step_keeps_at_most_max_lines_across(extent: float, step: float) -> None:
    assert grid_step(extent) == pytest.approx(step)
    assert extent / grid_step(extent) <= MAX_LINES


def test_grid_lines_cover_beyond_the_area_and_label_the_lines_inside_it() -> None:
    lines, at, texts = grid_lines((0.1, 1.2), (-0.3, 0.9), 0.5)
    vertical = lines[lines[:, 0, 0] == lines[:, 1, 0]]
    assert sorted(vertical[:, 0, 0]) == pytest.approx([-1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0]), "one extent beyond"
    assert np.all(vertical[:, 0, 1] <= -0.3 - 1.0) and np.all(vertical[:, 1, 1] >= 0.9 + 1.0)
    assert texts == ["(0.5, 0) m", "1 m", "0.5 m"]
    np.testing.assert_allclose(at, [[0.5, 0.0], [1.0, 0.0], [0.5, 0.5]])
    assert grid_lines((0.1, 0.2), (0.1, 0.2), 0.5)[2] == [], "no grid point inside: no labels"

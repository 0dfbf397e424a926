"""Overlay recordings (``testbed.outputs.rerun.overlay``), read back from the file: every path under its entity on the
map, animated on ``sim_time``, its distance from the reference equal to the one it was made from, its deviation from
the reference magnified by the factor the view's title and the paths' labels state, every plot's legend naming the
colours the maps use, a metre grid on both maps, the description's scores, and the blueprint's views (the map and the
magnified view up to the cursor, the description, a distance plot per panel spanning the whole run from 0 mm to a
1-2-5 ceiling) as the viewer gets them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from testbed.errors import ConfigError
from testbed.outputs.rerun.description import rms_after_start
from testbed.outputs.rerun.overlay import (
    DISTANCE_FLOOR_MM,
    MAGNIFIED_PERCENTILE,
    OVERLAY_PATHS,
    Compared,
    read_distances,
    record_overlay,
)
from testbed.outputs.rerun.rrd_files import TIMELINE, read_chunks, read_recording, verify_rrd
from testbed.outputs.rerun.scales import MAGNIFIED_SHARE, nice_ceiling
from testbed.outputs.rerun.views import DESCRIPTION_PATH
from tests.support.blueprints import Boundary, read_blueprint

DT = 1.0 / 30.0
N = 91  # 3 s
PLANTS = ("nigel", "nigel-mu0.2")
CONTROLLERS = ("koopman@nigel", "bicycle@nigel")


def circle(t: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """A 1 m circle driven at 0.2 m/s, shape ``(n, 2)``."""
    angle = 0.2 * t / radius
    return np.column_stack([radius * np.sin(angle), radius * (1.0 - np.cos(angle))])


def offset(t: np.ndarray, reference: np.ndarray, metres: np.ndarray) -> np.ndarray:
    """``reference`` moved outwards from the circle's centre by ``metres`` at each step (its distance from it)."""
    outward = reference - np.array([0.0, 1.0])
    return reference + outward / np.linalg.norm(outward, axis=1, keepdims=True) * metres[:, None]


def expected_mm(i: int, j: int, t: np.ndarray) -> np.ndarray:
    """The made-up distance of plant i x controller j from the reference at each step, mm: growing, and larger on
    the second plant (up to 4.5 mm)."""
    return (0.2 + 0.3 * j + 1.0 * i) * t


@pytest.fixture(scope="module")
def closed_loop(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray], np.ndarray]:
    t = DT * np.arange(N)
    reference = circle(t)
    distances = {f"{p}/{c}": expected_mm(i, j, t) for i, p in enumerate(PLANTS) for j, c in enumerate(CONTROLLERS)}
    paths = {name: Compared(t, offset(t, reference, 1e-3 * d), reference) for name, d in distances.items()}
    path = tmp_path_factory.mktemp("overlay") / "skidpad_r0.rrd"
    record_overlay(
        path,
        t,
        reference,
        paths,
        group="closed_loop",
        reference_label="reference",
        title="Closed loop, reference skidpad_r0",
        what="Made-up tracking runs.",
    )
    return path, distances, t


def test_every_path_is_animated_and_its_distance_is_the_one_it_was_made_from(closed_loop) -> None:
    path, distances, t = closed_loop
    verify_rrd(path)
    rows = read_recording(path)
    assert rows[OVERLAY_PATHS.reference] == 0 and rows[OVERLAY_PATHS.grid] == 0  # static
    assert rows[f"{OVERLAY_PATHS.magnified}/grid"] == rows[OVERLAY_PATHS.magnified_reference] == 0
    assert not any(entity.endswith("/key") for entity in rows), "no key floating on the map: the legends name colours"
    assert rows[OVERLAY_PATHS.reference_trail] == rows[OVERLAY_PATHS.reference_position] == N
    assert rows[DESCRIPTION_PATH] == 0
    for name in distances:
        assert rows[OVERLAY_PATHS.path("closed_loop", name, "path")] == 0, "the whole path, static"
        assert rows[OVERLAY_PATHS.path("closed_loop", name, "trail")] == N, "a segment per step: the trail grows"
        assert rows[OVERLAY_PATHS.path("closed_loop", name, "position")] == N, "a dot placed at each step"
        assert rows[OVERLAY_PATHS.series(name)] == N
        assert rows[OVERLAY_PATHS.path("closed_loop", name, "trail", root=OVERLAY_PATHS.magnified)] == N
    logged = read_distances(path)
    assert set(logged) == set(distances)
    for name, d in distances.items():
        times, values = logged[name]
        np.testing.assert_allclose(times, t, atol=1e-9)
        np.testing.assert_allclose(values, d, atol=1e-9)  # mm, from positions rounded to float64 metres


def test_every_plot_has_a_legend_naming_the_colours_of_the_paths(closed_loop) -> None:
    path, _, _ = closed_loop
    static = _static(path)
    plots = [v for v in read_blueprint(path) if v.kind == "TimeSeries"]
    assert len(plots) == len(PLANTS) and all(plot.legend_visible for plot in plots)
    colour_of: dict[str, list] = {}
    for plant in PLANTS:
        for controller in CONTROLLERS:
            name = f"{plant}/{controller}"
            line = static[OVERLAY_PATHS.series(name)]
            assert line["SeriesLines:names"] == [controller]
            colour_of.setdefault(controller, line["SeriesLines:colors"])
            assert line["SeriesLines:colors"] == colour_of[controller], "a controller's colour in every plot"
            for root in (OVERLAY_PATHS.map, OVERLAY_PATHS.magnified):
                trail = static[OVERLAY_PATHS.path("closed_loop", name, "trail", root=root)]
                assert trail["LineStrips2D:colors"] == colour_of[controller], root
            dot = static[OVERLAY_PATHS.path("closed_loop", name, "position")]
            assert dot["Points2D:labels"] == [f"{plant} / {controller}"], "named on hover"
    assert len({str(c) for c in colour_of.values()}) == len(CONTROLLERS)


def test_the_magnified_view_draws_each_deviation_times_the_factor_its_title_states(closed_loop) -> None:
    """The made-up deviations reach 4.5 mm on a 1 m-scale map: magnified by the largest 1-2-5 factor that keeps the
    ``MAGNIFIED_PERCENTILE`` of them within ``MAGNIFIED_SHARE`` of the map, each path at reference + N (path -
    reference), N in the view's title and in every magnified path's label; the map's grid and the magnified view's
    are labelled in metres."""
    path, distances, t = closed_loop
    (view,) = [v for v in read_blueprint(path) if v.kind == "2D" and v.contents == ("/magnified/**",)]
    factor = float(view.name.split("×")[1].split()[0])
    (x0, x1), (y0, y1) = next(v for v in read_blueprint(path) if v.kind == "2D").visual_bounds
    size = max(x1 - x0, y1 - y0)
    typical = 1e-3 * np.percentile(np.concatenate(list(distances.values())), MAGNIFIED_PERCENTILE)
    assert factor > 1 and factor * typical <= MAGNIFIED_SHARE * size < nice_ceiling(1.01 * factor) * typical
    reference = circle(t)
    static = _static(path)
    for name, d in distances.items():
        root = OVERLAY_PATHS.magnified
        whole = static[OVERLAY_PATHS.path("closed_loop", name, "path", root=root)]
        drawn = np.array(whole["LineStrips2D:strips"][0])
        expected = reference + factor * (offset(t, reference, 1e-3 * d) - reference)
        np.testing.assert_allclose(drawn, expected, atol=1e-5)
        assert whole["LineStrips2D:labels"] == [f"{name.replace('/', ' / ')}, deviation ×{factor:g}"]
    for grid in (OVERLAY_PATHS.grid, f"{OVERLAY_PATHS.magnified}/grid"):
        labels = static[f"{grid}/labels"]["Points2D:labels"]
        assert labels and all(label.endswith(" m") for label in labels), grid


def test_the_description_says_what_the_panels_show_and_scores_every_path(closed_loop) -> None:
    path, distances, _ = closed_loop
    (text,) = _static(path)[DESCRIPTION_PATH]["TextDocument:text"]
    paragraph, table = text.split("\n\n")
    assert paragraph.startswith("**Closed loop, reference skidpad_r0** (3.0 s). Made-up tracking runs. **Map**")
    assert "one plot per driven plant (nigel, nigel-mu0.2)" in paragraph
    assert "closest: koopman@nigel on nigel" in paragraph.lower() and "furthest: bicycle@nigel on nigel-mu0.2" in text
    header, _, *lines = table.strip().splitlines()
    assert header == "| RMS (max) [mm] | nigel | nigel-mu0.2 |"
    for controller, line in zip(CONTROLLERS, lines, strict=True):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[0] == controller
        for plant, cell in zip(PLANTS, cells[1:], strict=True):
            d = distances[f"{plant}/{controller}"]
            assert cell == f"{rms_after_start(d):.3g} ({d.max():.3g})"


def test_the_blueprint_shows_the_map_up_to_the_cursor_and_a_whole_run_plot_per_plant(closed_loop) -> None:
    path, distances, t = closed_loop
    views = read_blueprint(path)
    assert [v.kind for v in views] == ["2D", "2D", "TextDocument", "TimeSeries", "TimeSeries"]
    map_view, magnified, text, *plots = views
    assert magnified.time_ranges[TIMELINE] == (Boundary("infinite"), Boundary("cursor", 0.0))
    assert map_view.origin == "/" and map_view.contents == (f"/{OVERLAY_PATHS.map}/**",)
    assert map_view.time_ranges[TIMELINE] == (Boundary("infinite"), Boundary("cursor", 0.0))
    static = _static(path)
    for view, root in ((map_view, OVERLAY_PATHS.map), (magnified, OVERLAY_PATHS.magnified)):
        (x_low, x_high), (y_low, y_high) = view.visual_bounds
        drawn = [np.array(static[OVERLAY_PATHS.path("closed_loop", n, "path", root=root)]["LineStrips2D:strips"][0])
                 for n in distances]  # fmt: skip
        for xy in (circle(t), *drawn):  # the view's y is the world's -y (the map's y-flip)
            assert x_low < xy[:, 0].min() and xy[:, 0].max() < x_high, root
            assert y_low < -xy[:, 1].max() and -xy[:, 1].min() < y_high, root
        size = max(np.ptp(np.concatenate(drawn), axis=0))
        assert max(x_high - x_low, y_high - y_low) < 1.3 * size, "fitted to the paths: no room for a key"
    assert text.origin == f"/{DESCRIPTION_PATH}"
    for plant, plot in zip(PLANTS, plots, strict=True):
        assert plot.origin == f"/{OVERLAY_PATHS.distance}/{plant}" and plot.name.endswith(f"driven on {plant}")
        assert plot.time_axis == (Boundary("absolute", 0.0), Boundary("absolute", pytest.approx(t[-1])))
        low, high = plot.y_range
        largest = max(distances[f"{plant}/{c}"].max() for c in CONTROLLERS)
        top = nice_ceiling(max(largest, DISTANCE_FLOOR_MM))
        assert largest <= top < 2.5 * largest, "1, 2 or 5 of a decade: ticks 0, 1, 2 or 0 to 5, never just 0 and 1"
        assert (low, high) == pytest.approx((-0.05 * top, 1.05 * top)), "from 0 mm to the top, and a margin"


def test_plain_names_make_one_plot_that_small_distances_fill_down_to_the_floor(tmp_path: Path) -> None:
    t = DT * np.arange(N)
    reference = circle(t)
    paths = {p: Compared(t, offset(t, reference, np.full(N, 1e-5 * (k + 1))), reference) for k, p in enumerate(PLANTS)}
    path = record_overlay(
        tmp_path / "open.rrd", t, reference, paths, group="plants", reference_label="log", title="t", what="w."
    )
    rows = read_recording(path)
    assert {OVERLAY_PATHS.path("plants", p, "trail") for p in PLANTS} <= set(rows)
    (plot,) = [v for v in read_blueprint(path) if v.kind == "TimeSeries"]
    assert plot.origin == f"/{OVERLAY_PATHS.distance}" and plot.name == "distance from the reference [mm]"
    assert plot.y_range[1] == pytest.approx(0.02 * 1.05), "0.01 and 0.02 mm fill a 0.02 mm axis: its ticks say so"
    (text,) = _static(path)[DESCRIPTION_PATH]["TextDocument:text"]
    assert "| nigel-mu0.2 | 0.02 | 0.02 | 0.02 |" in text and "the log in black" in text
    same = {"nigel": Compared(t, offset(t, reference, np.full(N, 1e-15)), reference)}
    path = record_overlay(tmp_path / "same.rrd", t, reference, same, group="plants", reference_label="log", title="t",
                          what="w.")  # fmt: skip
    (plot,) = [v for v in read_blueprint(path) if v.kind == "TimeSeries"]
    assert plot.y_range[1] == pytest.approx(DISTANCE_FLOOR_MM * 1.05), "float noise is drawn as the zero it is"
    (magnified,) = [v for v in read_blueprint(path) if v.contents == ("/magnified/**",)]
    assert "×1 " in magnified.name, "nothing to magnify: no factor of 1e14"


def test_bad_inputs_are_refused(tmp_path: Path) -> None:
    t = DT * np.arange(5)
    xy = circle(t)
    good = Compared(t, xy, xy)
    options = {"group": "plants", "reference_label": "log", "title": "t", "what": "w."}
    with pytest.raises(ConfigError, match=r"reference_xy must have shape \(5, >= 2\)"):
        Compared(t, xy, xy[:4])
    with pytest.raises(ConfigError, match="increasing"):
        Compared(t[::-1], xy, xy)
    with pytest.raises(ConfigError, match="finite"):
        Compared(t, np.where(t[:, None] > 0.1, np.nan, xy), xy)
    with pytest.raises(ConfigError, match="no paths"):
        record_overlay(tmp_path / "a.rrd", t, xy, {}, **options)
    with pytest.raises(ConfigError, match="must all be 'name' or all 'panel/name'"):
        record_overlay(tmp_path / "b.rrd", t, xy, {"nigel": good, "nigel/koopman@nigel": good}, **options)
    with pytest.raises(ConfigError, match=r"t must be finite increasing"):
        record_overlay(tmp_path / "c.rrd", np.zeros(5), xy, {"nigel": good}, **options)
    assert not any(tmp_path.iterdir()), "nothing written"


def _static(path: Path) -> dict[str, dict[str, list]]:
    """Entity (no leading ``/``) -> its static components' values."""
    out: dict[str, dict[str, list]] = {}
    for chunk in read_chunks(path):
        if chunk.is_static:
            batch = chunk.to_record_batch()
            values = out.setdefault(chunk.entity_path.removeprefix("/"), {})
            values |= {n: batch.column(n)[0].as_py() for n in batch.schema.names if ":" in n}
    return out


def test_a_recording_made_from_the_same_inputs_is_kept_and_any_change_rewrites_it(tmp_path: Path) -> None:
    """Written again from the same inputs, the file is left as it is (a study's re-run); another path, a changed
    label, or a damaged file (its size no longer the one remembered) rewrites it, and the rewrite verifies."""
    t = DT * np.arange(N)
    reference = circle(t)
    paths = {"nigel": Compared(t, offset(t, reference, np.full(N, 1e-3)), reference)}
    path = tmp_path / "run.rrd"

    def write(**changes) -> None:
        labels = {"group": "plants", "reference_label": "reference", "title": "Open loop", "what": "Replays."}
        record_overlay(path, t, reference, changes.pop("paths", paths), **{**labels, **changes})

    write()
    first = path.stat().st_mtime_ns
    write()
    assert path.stat().st_mtime_ns == first  # kept
    moved = {"nigel": Compared(t, offset(t, reference, np.full(N, 2e-3)), reference)}
    for change in ({"paths": moved}, {"title": "Open loop, again"}):
        write(**change)
        assert path.stat().st_mtime_ns != first
        first = path.stat().st_mtime_ns
    with path.open("r+b") as damaged:
        damaged.truncate(path.stat().st_size // 2)
    write(title="Open loop, again")
    verify_rrd(path)
    assert read_distances(path)["nigel"][1] == pytest.approx(np.full(N, 1.0), abs=1e-9)


def test_a_recording_that_does_not_read_back_as_written_is_an_error(tmp_path: Path, monkeypatch) -> None:
    """The writer reads its file back (``read_written``); a distance series missing or short of samples there is
    a one-line DataError naming the file, not a recording left to mislead."""
    import testbed.outputs.rerun.overlay as overlay
    from testbed.errors import DataError

    t = DT * np.arange(N)
    reference = circle(t)
    paths = {"nigel": Compared(t, offset(t, reference, 1e-3 * expected_mm(0, 0, t)), reference)}
    real = overlay.read_written
    lost = f"/{OVERLAY_PATHS.distance}/"  # the distance series' chunks go missing

    def without_distances(path: Path) -> list:
        return [chunk for chunk in real(path) if not chunk.entity_path.startswith(lost)]

    monkeypatch.setattr(overlay, "read_written", without_distances)
    with pytest.raises(DataError, match=r"bad\.rrd: the recording does not read back as written"):
        record_overlay(
            tmp_path / "bad.rrd", t, reference, paths, group="plants", reference_label="r", title="t", what="w"
        )

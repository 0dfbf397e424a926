"""`testbed fidelity --quick`: the open-loop study (replays) and the closed-loop study (controllers identified on
each plant tracking the same references on every plant) write their tables, figures and recordings, and
their numbers mean what they say; the matrix, the summary and the Markdown are checked on made-up numbers."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from testbed import make_maneuver, simulate
from testbed.cli import main as cli
from testbed.control.effort import EFFORT_KEYS
from testbed.data.dataset import load_dataset
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rerun.overlay import OVERLAY_PATHS, read_distances
from testbed.outputs.rerun.rrd_files import read_recording, verify_rrd
from testbed.plants.mujoco import MujocoPlant
from testbed.studies.common import TRACKED
from testbed.studies.fidelity.cells import ALL, Cell, matrix_rows
from testbed.studies.fidelity.closed_loop import QUICK_CLOSED_LOOP_PLANTS, closed_loop_study
from testbed.studies.fidelity.open_loop import Divergence, divergence
from testbed.studies.fidelity.replays import replay
from testbed.studies.fidelity.report import matrix_markdown
from testbed.studies.fidelity.summary import findings, summarize
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import track

pytestmark = pytest.mark.integration

CONTROLLERS = [*(f"koopman@{p}" for p in QUICK_CLOSED_LOOP_PLANTS), "bicycle@nigel"]


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("fidelity") / "quick"
    printed = _run_cli(["fidelity", "--quick", "--out", str(out), "--json"])
    return out, printed


def _run_cli(argv: list[str]) -> dict:
    import contextlib
    import io

    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert cli.main(argv) == 0
    return json.loads(stdout.getvalue())


def _overall(document: dict) -> dict[tuple[str, str], dict]:
    return {(r["controller"], r["plant"]): r for r in document["closed_loop"]["rows"] if r["maneuver"] == ALL}


def test_fidelity_quick_writes_table_figure_and_recordings(quick: tuple[Path, dict]) -> None:
    out, printed = quick
    rows = {r["plant"]: r for r in printed["open_loop"]}
    assert rows["nigel"]["pos_error_end_m"] == 0.0, "the reference plant replays the recorded runs exactly"
    assert rows["nigel-dt1ms"]["pos_error_end_m"] < rows["kinematic-bicycle"]["pos_error_end_m"]
    assert rows["nigel-mu0.2"]["pos_error_end_m"] > rows["nigel-mu1.0"]["pos_error_end_m"]
    open_section = (out / "fidelity.md").read_text().split("## Open loop")[1].split("## Closed loop")[0]
    assert open_section.count("\n| ") == len(rows) + 1
    assert (out / "fidelity.png").stat().st_size > 50_000
    recordings = sorted((out / "rrd").glob("*.rrd"))
    assert [r.stem for r in recordings] == sorted(
        load_dataset(out / "campaign").split(test_fraction=0.2, seed=0)[1].run_ids
    )
    paths = set(read_recording(recordings[0]))
    others = [p for p in rows if p != "nigel"]  # nigel's replay is the reference the others are measured from
    assert {OVERLAY_PATHS.path("plants", p, "trail") for p in others} | {OVERLAY_PATHS.reference} <= paths
    assert set(read_distances(recordings[0])) == set(others)


def test_closed_loop_matrix_has_every_cell_and_its_diagonal_tracks(quick: tuple[Path, dict]) -> None:
    out, printed = quick
    closed = printed["closed_loop"]
    assert closed["plants"] == list(QUICK_CLOSED_LOOP_PLANTS)
    assert [c["name"] for c in closed["controllers"]] == CONTROLLERS
    assert [r["maneuver"] for r in closed["references"]] == list(TRACKED)
    assert len(closed["rows"]) == len(CONTROLLERS) * len(QUICK_CLOSED_LOOP_PLANTS) * (len(TRACKED) + 1)
    overall = _overall(printed)
    for (controller, plant), row in overall.items():
        assert row["n_references"] == len(TRACKED) and row["failed"] == 0, (controller, plant)
        assert row["pos_mse"] == pytest.approx(row["x_mse"] + row["y_mse"])
        assert row["diagonal"] == (controller.split("@")[1] == plant)
    own = overall[("koopman@nigel", "nigel")]
    assert own["pos_mse"] < 1e-6 and own["theta_mse"] < 1e-4, "identified on the plant it drives: under 1 mm RMS"
    assert own["max_pos_error_m"] < 0.01
    cells = sorted((out / "closed_loop" / "cells").rglob("*.json"))
    assert len(cells) == len(CONTROLLERS) * len(QUICK_CLOSED_LOOP_PLANTS) * len(TRACKED)
    assert printed["summary"] and all(s.endswith(".") for s in printed["summary"])


def test_a_cell_is_the_tracking_run_it_names(quick: tuple[Path, dict]) -> None:
    out, printed = quick
    train, test = load_dataset(out / "campaign").split(test_fraction=0.2, seed=0)
    run_id = printed["closed_loop"]["references"][1]["run_id"]
    cell = json.loads(
        (out / "closed_loop" / "cells" / "koopman@nigel" / "dynamic-bicycle" / f"{run_id}.json").read_text()
    )
    path = out / "closed_loop" / "nigel" / "koopman.npz"
    model = KoopmanEDMDc.load(path)
    assert sorted(model.train_runs_) == sorted(train.run_ids)
    assert cell["model_path"] == str(path) and cell["method"] == "koopman@nigel" and cell["plant"] == "dynamic-bicycle"
    job = TrackingJob(controller="koopman", reference=test[run_id], model_path=str(path), plant="dynamic-bicycle")
    metrics = track(job, model=model).metrics()
    assert (cell["x_mse"], cell["y_mse"], cell["theta_mse"]) == (
        metrics["x_mse"],
        metrics["y_mse"],
        metrics["theta_mse"],
    )
    assert {k: cell[k] for k in EFFORT_KEYS} == {k: metrics[k] for k in EFFORT_KEYS}
    (row,) = (
        r
        for r in printed["closed_loop"]["rows"]
        if (r["controller"], r["plant"], r["maneuver"]) == ("koopman@nigel", "dynamic-bicycle", cell["maneuver"])
    )
    assert {k: row[k] for k in EFFORT_KEYS} == {k: cell[k] for k in EFFORT_KEYS}, "one reference per maneuver"


def test_json_markdown_and_figure_agree(quick: tuple[Path, dict]) -> None:
    out, printed = quick

    def refuse(constant: str) -> None:
        raise AssertionError(f"fidelity.json holds {constant}, which is not JSON")

    stored = json.loads((out / "fidelity.json").read_text(), parse_constant=refuse)
    assert stored == {k: v for k, v in printed.items() if k != "out"}
    assert stored["closed_loop"]["rows"] == printed["closed_loop"]["rows"]
    assert stored["summary"] == printed["summary"]
    text = (out / "fidelity.md").read_text()
    table = text.split("Position MSE (x-MSE + y-MSE) [m²], mean over all references:")[1].split("\n\n")[1]
    header, _, *lines = table.strip().splitlines()
    plants = [c.strip() for c in header.strip("|").split("|")][1:]
    assert plants == list(QUICK_CLOSED_LOOP_PLANTS)
    overall = _overall(printed)
    for line in lines:
        controller, *cells = (c.strip() for c in line.strip("|").split("|"))
        for plant, cell in zip(plants, cells, strict=True):
            row = overall[(controller, plant)]
            expected = f"{row['pos_mse']:.2e}"
            assert cell == (f"**{expected}**" if row["diagonal"] else expected), (controller, plant)
    assert len(lines) == len(CONTROLLERS)
    for sentence in printed["summary"]:
        assert f"- {sentence}" in text
    assert (out / "fidelity_closed_loop.png").stat().st_size > 50_000
    run_id = printed["closed_loop"]["references"][0]["run_id"]
    recording = out / "closed_loop" / "rrd" / f"{run_id}.rrd"
    verify_rrd(recording)
    names = {f"{p}/{c}" for p in QUICK_CLOSED_LOOP_PLANTS for c in CONTROLLERS}
    assert {OVERLAY_PATHS.path("closed_loop", n, "trail") for n in names} | {OVERLAY_PATHS.reference} <= set(
        read_recording(recording)
    )
    distances = read_distances(recording)
    assert set(distances) == names
    for name, (_, mm) in distances.items():  # the plotted distance is the one the matrix scores
        plant, controller = name.split("/")
        cell = json.loads((out / "closed_loop" / "cells" / controller / plant / f"{run_id}.json").read_text())
        assert np.mean((1e-3 * mm[1:]) ** 2) == pytest.approx(cell["x_mse"] + cell["y_mse"], rel=1e-9), name


def test_closed_loop_resumes_with_identical_numbers(quick: tuple[Path, dict]) -> None:
    out, printed = quick
    folder = out / "closed_loop" / "cells"
    run_id = printed["closed_loop"]["references"][0]["run_id"]
    deleted = folder / "koopman@kinematic-bicycle" / "nigel" / f"{run_id}.json"  # killed before it finished
    deleted.unlink()
    no_parquet = folder / "bicycle@nigel" / "dynamic-bicycle" / f"{run_id}.json"
    no_parquet.with_suffix(".parquet").unlink()
    stale = folder / "koopman@nigel" / "nigel" / f"{run_id}.json"
    values = json.loads(stale.read_text())
    stale.write_text(json.dumps({**values, "key": "0" * 64, "x_mse": 1.0}))
    redone = {deleted, no_parquet, stale}
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*.json") if p not in redone}
    study = closed_loop_study(
        out / "campaign",
        out / "closed_loop",
        campaign="quick",
        plants=QUICK_CLOSED_LOOP_PLANTS,
        references_per_maneuver=1,
    )
    assert study.rows == printed["closed_loop"]["rows"], "reused and recomputed cells give the same numbers"
    assert study.to_pandas().shape[0] == len(study.rows)
    assert {p: p.stat().st_mtime_ns for p in before} == before, "finished cells are reused, not rerun"
    assert all(p.exists() and json.loads(p.read_text())["key"] != "0" * 64 for p in redone)


def test_a_rerun_with_everything_in_place_redraws_nothing(quick: tuple[Path, dict]) -> None:
    """``fidelity --quick`` again on its own folder: the same numbers, and its figures and overlay recordings are
    the files of the first run (written only when what they show changed)."""
    out, printed = quick
    drawn = [out / "fidelity.png", out / "fidelity_closed_loop.png", *sorted(out.rglob("*.rrd"))]
    before = {p: p.stat().st_mtime_ns for p in drawn}
    again = _run_cli(["fidelity", "--quick", "--out", str(out), "--json"])
    assert again["closed_loop"]["rows"] == printed["closed_loop"]["rows"]
    assert again["open_loop"] == printed["open_loop"]
    assert {p: p.stat().st_mtime_ns for p in drawn} == before


def _cell(controller: str, plant: str, maneuver: str, pos: float, theta: float = 1e-6, **changes) -> Cell:
    values = {
        "controller": controller,
        "plant": plant,
        "reference": f"{maneuver}_{pos}",
        "maneuver": maneuver,
        "status": "ok",
        "error": None,
        "x_mse": pos / 2,
        "y_mse": pos / 2,
        "theta_mse": theta,
        "v_mse": 0.0,
        "max_pos_error_m": math.sqrt(pos),
        "steer_step_rms_rad": 0.01,
        "steer_rate_rms_radps": 0.3,
        "slew_limited_fraction": 0.0,
        "drive_step_rms": 0.02,
        "steps": 100,
        "fallbacks": 0,
        "solve_ms_median": 0.5,
        "fingerprint": "f",
    }
    return Cell(**{**values, **changes})


def _divergence(plant: str, end_m: float) -> Divergence:
    zero = dict.fromkeys(("pos_error_1s_m", "pos_error_5s_m", "theta_rmse_rad", "v_rmse_mps"), 0.0)
    return Divergence(plant=plant, pos_error_end_m=end_m, runs=1, **zero)


FIT = {"koopman@a": "a", "koopman@b": "b", "bicycle@a": "a"}


def _made_up() -> list[Cell]:
    """koopman@a: 1e-8 on a, 1e-6 on b; koopman@b: 4e-8 on b, 2e-8 on a; the NMPC 3e-8 on a, 1e-8 on b."""
    cells = []
    for controller, plant, pos in (
        ("koopman@a", "a", 1e-8),
        ("koopman@a", "b", 1e-6),
        ("koopman@b", "a", 2e-8),
        ("koopman@b", "b", 4e-8),
        ("bicycle@a", "a", 3e-8),
        ("bicycle@a", "b", 1e-8),
    ):
        cells += [_cell(controller, plant, "skidpad", pos), _cell(controller, plant, "slalom", pos)]
    return cells


def test_matrix_rows_average_per_maneuver_and_overall_and_count_failures_unscored() -> None:
    cells = [
        _cell("koopman@a", "a", "skidpad", 1e-8),
        _cell("koopman@a", "a", "skidpad", 3e-8, fallbacks=4),
        _cell("koopman@a", "a", "slalom", 5e-8, max_pos_error_m=0.5, status="failed", error="lost the car: 0.5 m"),
        _cell("koopman@a", "b", "slalom", math.nan, status="failed", error="PhysicsDivergenceError: x"),
    ]
    rows = {
        (r["plant"], r["maneuver"]): r for r in matrix_rows(cells, fit_plants={"koopman@a": "a"}, plants=["a", "b"])
    }
    assert set(rows) == {(p, m) for p in "ab" for m in ("skidpad", "slalom", ALL)}
    assert rows[("a", "skidpad")]["pos_mse"] == pytest.approx(2e-8)
    assert rows[("a", "skidpad")]["fallbacks"] == 4 and rows[("a", "skidpad")]["n_references"] == 2
    assert rows[("a", ALL)]["pos_mse"] == pytest.approx(2e-8)  # the lost run is counted, not scored
    assert (rows[("a", ALL)]["failed"], rows[("a", ALL)]["lost"]) == (1, 1)
    assert rows[("a", ALL)]["diagonal"] and not rows[("b", ALL)]["diagonal"]
    assert rows[("b", "slalom")]["pos_mse"] is None and rows[("b", "slalom")]["failed"] == 1
    assert rows[("b", "skidpad")]["n_references"] == 0
    assert rows[("a", ALL)]["steer_rate_rms_radps"] == pytest.approx(0.3)
    assert rows[("b", "slalom")]["steer_step_rms_rad"] is None, "a failed run's effort, like its score, is not a mean"


def _by_key(found: list) -> dict:
    return {f.key: f.values for f in found}


def test_findings_name_the_largest_gap_the_nmpc_and_the_failures() -> None:
    rows = matrix_rows(_made_up(), fit_plants=FIT, plants=["a", "b"])
    open_loop = [_divergence("a", 0.0), _divergence("b", 0.05)]
    found = findings(open_loop, rows, reference_plant="a", spread={"a": 0.0, "b": 0.031})
    values = _by_key(found)
    assert values["open_loop_extremes"]["furthest"] == "b" and values["open_loop_extremes"]["furthest_m"] == 0.05
    assert (values["own_plant"]["best"], values["own_plant"]["worst"]) == ("a", "b")
    assert values["own_plant"]["best_mse"] == pytest.approx(1e-8) and values["own_plant"]["worst_mse"] == pytest.approx(
        4e-8
    )
    gap = values["largest_gap_pos_mse"]
    assert (gap["model_of"], gap["driving"]) == ("a", "b") and gap["ratio"] == pytest.approx(25)
    # the best model on b (4e-8) is 4x the best on a (1e-8); on one plant the models differ by x2 and x25: median x14
    plant_or_model = values["plant_or_model"]
    assert not plant_or_model["plant_matters_more"]
    assert plant_or_model["plant_ratio"] == pytest.approx(4) and plant_or_model["model_ratio"] == pytest.approx(13.5)
    off = values["off_diagonal"]
    assert off["cells"] == 2 and (off["min_ratio"], off["max_ratio"]) == (pytest.approx(2), pytest.approx(25))
    assert values["reference_model"]["against_own_models"] == {"b": pytest.approx(25)}
    assert values["nmpc"]["beats_own_koopman_on"] == ["b"] and values["nmpc"]["compared"] == ["a", "b"]
    assert values["nmpc_identification"] == {"largest_spread": 0.031, "plant": "b"}
    assert values["failures"]["runs"] == 12 and values["failures"]["failed"] == 0
    assert summarize(open_loop, rows, reference_plant="a", spread={"a": 0.0, "b": 0.031}) == [f.text for f in found]
    for finding in found:  # each sentence states the names it rests on
        names = [v for v in finding.values.values() if isinstance(v, str)]
        assert all(name in finding.text for name in names), finding
    moved = ("koopman@a", "b")  # now 5e-8 on b: near b's own 4e-8, while b stays 4x harder than a
    closer = [
        dataclasses.replace(c, x_mse=2.5e-8, y_mse=2.5e-8) if (c.controller, c.plant) == moved else c
        for c in _made_up()
    ]
    values = _by_key(findings(open_loop, matrix_rows(closer, fit_plants=FIT, plants=["a", "b"]), reference_plant="a"))
    assert values["plant_or_model"]["plant_matters_more"]
    failed = [*_made_up()[:-1], _cell("bicycle@a", "b", "slalom", math.nan, status="failed", error="x")]
    values = _by_key(findings(open_loop, matrix_rows(failed, fit_plants=FIT, plants=["a", "b"]), reference_plant="a"))
    assert values["failures"] == {"runs": 12, "failed": 1, "lost": 0, "where": ["bicycle@a on b"]}
    assert values["nmpc"]["compared"] == ["a"]  # a cell with a failed reference is compared with nothing


def test_findings_say_whether_open_and_closed_loop_rank_the_plants_alike() -> None:
    plants = ["ref", "p", "q", "r"]
    cells = [_cell("koopman@ref", p, "skidpad", pos) for p, pos in zip(plants, (1e-8, 2e-8, 3e-8, 4e-8), strict=True)]
    rows = matrix_rows(cells, fit_plants={"koopman@ref": "ref"}, plants=plants)

    def ranks(ends: tuple[float, ...]) -> dict:
        divergences = [_divergence(p, e) for p, e in zip(plants, (0.0, *ends), strict=True)]
        return _by_key(findings(divergences, rows, reference_plant="ref"))["rank_agreement"]

    alike = ranks((0.01, 0.02, 0.03))
    assert alike["rho"] == pytest.approx(1.0) and alike["plants"] == 3
    assert alike["drifts_furthest"] == alike["loses_most"] == "r"
    opposite = ranks((0.03, 0.02, 0.01))
    assert opposite["rho"] == pytest.approx(-1.0)
    assert (opposite["drifts_furthest"], opposite["loses_most"]) == ("p", "r")


def test_matrix_markdown_has_every_cell_bold_diagonal_and_failures() -> None:
    cells = [*_made_up()[:-1], _cell("bicycle@a", "b", "slalom", math.nan, status="failed", error="x")]
    text = matrix_markdown(
        matrix_rows(cells, fit_plants=FIT, plants=["a", "b"]),
        controllers=list(FIT),
        plants=["a", "b"],
        references=[("skidpad_1", "skidpad"), ("slalom_1", "slalom")],
    )
    assert "| koopman@a | **1.00e-08** | 1.00e-06 |" in text
    assert "| koopman@b | 2.00e-08 | **4.00e-08** |" in text
    assert "| bicycle@a | **3.00e-08** | 1.00e-08 † |" in text, "the overall mean of the references that ran"
    slalom = text.split("Position MSE [m²], slalom:")[1]
    assert "| bicycle@a | **3.00e-08** | failed |" in slalom
    assert "- bicycle@a on b: 1 of 2 failed" in text
    effort = text.split("Actuator effort, mean over all references")[1]
    assert "| koopman@a | a | 0.01 | 0.3 | 0.0% | 0.02 |" in effort
    assert effort.count("\n| koopman@") == 4 and effort.count("\n| bicycle@a |") == 2


def test_bad_plants_and_workers_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["fidelity", "--quick", "--out", str(tmp_path), "--plants", "nigel,nigel-wet"]) == 2
    message = capsys.readouterr().err
    assert "unknown plant 'nigel-wet'" in message and "nigel-mu0.2" in message and message.count("\n") == 1
    assert cli.main(["fidelity", "--quick", "--out", str(tmp_path), "--workers", "0"]) == 2
    assert "'workers' must be an integer >= 1, got 0" in capsys.readouterr().err
    assert not os.listdir(tmp_path), "nothing is written before the arguments are checked"


def test_replay_on_the_recording_plant_is_exact_and_divergence_is_zero() -> None:
    run = simulate(MujocoPlant(), make_maneuver("slalom", {"tau": 0.5}), duration_s=6.0)
    states = replay("nigel", run)
    np.testing.assert_array_equal(states, run.states)
    assert all(v == 0.0 for v in divergence(states, states, run.dt).values() if not np.isnan(v))
    shifted = states.copy()
    shifted[:, 0] += 0.01
    assert np.isclose(divergence(states, shifted, run.dt)["pos_error_1s_m"], 0.01)

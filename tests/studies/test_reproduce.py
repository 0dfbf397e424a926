"""The paper's reproduction: Table 2's rows are the means of the runs they list with bootstrap intervals, the
replay row is exactly 0 under ``ideal`` and not under a profile, the references are held out by condition, every
tracking run scores what it says, results are reused only while what made them is unchanged, and the
``--realism --seeds`` table writes every key it promises."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from testbed import store
from testbed.config import to_mapping
from testbed.control.effort import EFFORT_KEYS
from testbed.control.registry import load_settings_file
from testbed.data.dataset import load_dataset
from testbed.data.splits import condition
from testbed.data.trajectory import Trajectory, read_metadata
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rerun.rrd_files import read_recording, verify_rrd
from testbed.studies.common import TRACKED
from testbed.studies.reproduce import ReproduceSettings, reproduce
from testbed.studies.table2 import EFFORT_HEADERS, METHOD, METHODS, bootstrap_ci
from tests.conftest import FIXTURE_TUNE_BUDGET
from tests.support.cli import run_json

pytestmark = pytest.mark.integration

CI_KEYS = ("x_mse_ci95", "y_mse_ci95", "theta_mse_ci95")


def _runs(out: Path, row: dict) -> list[dict]:
    return [
        json.loads((out / "tracking" / row["method"] / f"{r}.seed{s}.json").read_text())
        for r in row["references"]
        for s in row["seeds"]
    ]


def _errors(frame: pd.DataFrame, true: str = "") -> np.ndarray:
    """(x, y, wrapped theta) errors of a tracking run's true state against its reference, steps 1 .. n."""
    columns = [f"{true}x", f"{true}y", f"{true}theta"]
    e = frame[columns].to_numpy()[1:] - frame[["ref_x", "ref_y", "ref_theta"]].to_numpy()[1:]
    e[:, 2] = np.remainder(e[:, 2] + np.pi, 2 * np.pi) - np.pi
    return e


def test_each_row_is_the_mean_of_the_runs_it_lists(quick_reproduction: Path) -> None:
    out = quick_reproduction
    rows = json.loads((out / "table2.json").read_text())
    assert [(r["maneuver"], r["method"]) for r in rows] == [(m, x.key) for m in TRACKED for x in METHODS]
    csv = pd.read_csv(out / "table2.csv")
    markdown = (out / "table2.md").read_text()
    for row, (_, line) in zip(rows, csv.iterrows(), strict=True):
        runs = _runs(out, row)
        assert (row["n_references"], row["n_seeds"], row["n_runs"]) == (1, 1, len(runs)) == (1, 1, 1)
        scored = [m for m in runs if not m["failed"]]
        assert row["n_failed"] == len(runs) - len(scored)
        for key in ("x_mse", "y_mse", "theta_mse", "v_mse", *EFFORT_KEYS):
            if scored:  # a failed run is counted, never scored
                assert row[key] == pytest.approx(np.mean([m[key] for m in scored]), rel=1e-12)
                assert line[key] == pytest.approx(row[key], rel=1e-12)
            else:
                assert row[key] is None and np.isnan(line[key])
        assert row["fallbacks"] == sum(m["failures"] for m in runs)
        assert row["label"] in markdown
        if scored:
            effort = (f"{row[k]:.3g}" for k in ("steer_step_rms_rad", "steer_rate_rms_radps"))
            assert f"| {' | '.join(effort)} | {row['slew_limited_fraction']:.1%} | {row['drive_step_rms']:.3g} |" in (
                markdown
            )
        assert row["controller_settings"] == runs[0]["controller_settings"]
        assert row["realism"] == "ideal" and row["seeds"] == [0] and row["split"] == "condition"
    assert markdown.count(" | ".join(EFFORT_HEADERS)) == 3, "every table has the effort columns"


def test_the_replay_is_exactly_the_reference_under_ideal(quick_reproduction: Path) -> None:
    """Its score is 0 and its effort is the effort of the reference's recorded inputs and steering."""
    rows = [r for r in json.loads((quick_reproduction / "table2.json").read_text()) if r["method"] == "replay"]
    assert [r["maneuver"] for r in rows] == list(TRACKED)
    for row in rows:
        assert row["x_mse"] == row["y_mse"] == row["theta_mse"] == 0.0, row
        (reference,) = row["references"]
        recorded = pd.read_parquet(quick_reproduction / "campaign" / "data" / f"{reference}.parquet")
        assert row["steer_step_rms_rad"] == np.sqrt(np.mean(np.diff(recorded["delta_cmd"]) ** 2))
        assert row["drive_step_rms"] == np.sqrt(np.mean(np.diff(recorded["tau"]) ** 2))
        rate = np.diff(recorded["delta"]) / np.diff(recorded["t"])
        assert row["steer_rate_rms_radps"] == pytest.approx(np.sqrt(np.mean(rate**2)), rel=1e-12)


def test_references_are_whole_conditions_held_out_of_every_fit(quick_reproduction: Path) -> None:
    out = quick_reproduction
    references = {r for row in json.loads((out / "table2.json").read_text()) for r in row["references"]}
    assert {r.split("_")[0] for r in references} == set(TRACKED)
    data = load_dataset(out / "campaign")
    by_id = {run.run_id: condition(run.meta["maneuver"], run.meta["params"]) for run in data}
    models = sorted((out / "models").glob("*.npz"))
    assert {p.stem for p in models} >= {"koopman", "koopman-linear", "lie-generic", "poly-bilinear"}
    for path in models:
        train = set(KoopmanEDMDc.load(path).train_runs_)
        assert not references & train, path
        assert not {by_id[r] for r in references} & {by_id[r] for r in train}, path  # no mirror, no repeat


def test_each_tracking_run_scores_its_own_states_against_the_true_reference(quick_reproduction: Path) -> None:
    out = quick_reproduction
    for method in METHODS:
        runs = sorted((out / "tracking" / method.key).glob("*.seed0.parquet"))
        assert len(runs) == len(TRACKED), method
        for run in runs:
            metrics = json.loads(run.with_suffix(".json").read_text())
            if not metrics["steps"]:
                continue
            frame = pd.read_parquet(run)
            reference = Trajectory.from_parquet(out / "campaign" / "data" / f"{metrics['reference']}.parquet")
            n = len(frame)
            np.testing.assert_array_equal(frame[["ref_x", "ref_y", "ref_theta", "ref_v"]], reference.states[:n, :4])
            np.testing.assert_allclose(frame[["x", "y", "theta"]].iloc[0], reference.states[0, :3], atol=1e-9)
            e = _errors(frame)
            assert (metrics["x_mse"], metrics["y_mse"], metrics["theta_mse"]) == pytest.approx(
                tuple((e**2).mean(axis=0)), rel=1e-12, abs=1e-300
            )
            assert metrics["steps"] == n == len(reference.t)
            assert metrics["failures"] == int(frame["fallback"].sum())
            meta = read_metadata(run)
            assert meta["reference"] == reference.run_id and meta["plant"] == "nigel"
            if method.key != "replay":
                counts = read_recording(run.with_suffix(".rrd"))
                assert counts["plan/predicted"] == counts["signals/v"] == len(frame)


def test_figure2_draws_a_row_of_panels_per_maneuver(quick_reproduction: Path) -> None:
    with Image.open(quick_reproduction / "figure2.png") as image:
        assert image.format == "PNG"
        assert image.size == (round(15.0 * 110), round(4.0 * len(TRACKED) * 110))
    verify_rrd(next((quick_reproduction / "tracking" / "koopman").glob("*.seed0.rrd")))


def test_reproduce_reuses_what_is_done_and_redoes_what_is_stale(quick_reproduction: Path) -> None:
    out = quick_reproduction
    before = {p: p.stat().st_mtime_ns for p in (out / "tracking").rglob("*.json")}
    run_json(["reproduce", "--quick", "--tune-budget", str(FIXTURE_TUNE_BUDGET), "--out", out])
    assert {p: p.stat().st_mtime_ns for p in (out / "tracking").rglob("*.json")} == before
    stale = sorted(before)[0]  # as if tracked with other settings (or another model, reference or seed)
    metrics = json.loads(stale.read_text())
    stale.write_text(json.dumps({**metrics, "key": "0" * 64}))
    run_json(["reproduce", "--quick", "--tune-budget", str(FIXTURE_TUNE_BUDGET), "--out", out])
    after = {p: p.stat().st_mtime_ns for p in (out / "tracking").rglob("*.json")}
    assert [p for p in before if after[p] != before[p]] == [stale]
    again = json.loads(stale.read_text())
    assert again == metrics | {k: again[k] for k in ("solve_ms", "wall_s")}


def test_a_numerics_change_recomputes_that_stage_and_says_what_it_reused(
    quick_reproduction: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After the tracking stage's numerics version is bumped, a re-run into the old folder keeps the campaign and the
    fits, tracks every run again (their keys changed), and says so."""
    out = tmp_path / "old"
    shutil.copytree(quick_reproduction, out)
    settings = ReproduceSettings(
        out=out, quick=True, methods=("koopman-linear", "replay"), rrd=False, workers=1, tune_budget=FIXTURE_TUNE_BUDGET
    )
    said: list[str] = []
    reproduce(settings, progress=said.append)
    assert any("6 tracking runs: 6 reused, 0 to compute" in line for line in said), said
    data = {p: p.stat().st_mtime_ns for p in (out / "campaign").rglob("*.parquet")}
    models = {p: p.stat().st_mtime_ns for p in (out / "models").glob("*.npz")}
    runs = {p: p.stat().st_mtime_ns for p in (out / "tracking").rglob("*.json")}
    monkeypatch.setattr(
        store, "NUMERICS_VERSION", {**store.NUMERICS_VERSION, "tracking": store.NUMERICS_VERSION["tracking"] + 1}
    )
    said.clear()
    reproduce(settings, progress=said.append)
    assert any("6 tracking runs: 0 reused, 6 to compute (6 stale)" in line for line in said), said
    assert any(f"{len(data)} runs: {len(data)} reused, 0 run" in line for line in said), said
    assert any("1 fits: 1 reused, 0 to compute" in line for line in said), said
    assert {p: p.stat().st_mtime_ns for p in data} == data and {p: p.stat().st_mtime_ns for p in models} == models
    redone = [p for p in runs if p.stat().st_mtime_ns != runs[p]]
    assert len(redone) == 6 and all(p.parent.name in ("koopman-linear", "replay") for p in redone)
    said.clear()
    reproduce(settings, progress=said.append)
    assert any("6 tracking runs: 6 reused, 0 to compute" in line for line in said), "stored under the new version"


def test_reproduce_applies_and_records_controller_settings(quick_reproduction: Path, tmp_path: Path) -> None:
    out = tmp_path / "h12"
    shutil.copytree(quick_reproduction, out)
    argv = ["reproduce", "--quick", "--out", out, "--no-rrd", "--no-tune", "--methods", "koopman,bicycle,replay"]
    run_json([*argv, "--controller-set", "horizon=12"])
    for row in json.loads((out / "table2.json").read_text()):
        if row["method"] != "replay":
            assert row["controller_settings"]["horizon"] == 12, row["method"]


def test_under_a_profile_every_cell_has_seeds_and_an_interval(tmp_path: Path) -> None:
    """The issue's command: `reproduce --quick --realism paper --seeds 3 --json` (the main rows and one of each
    other group, to keep the suite short)."""
    methods = "koopman-linear,koopman,bicycle,replay,generic-bilinear,linear-car-frame"
    result = run_json(
        [
            "reproduce",
            "--quick",
            "--realism",
            "paper",
            "--seeds",
            "3",
            "--methods",
            methods,
            "--no-tune",
            "--out",
            tmp_path / "q",
        ]
    )
    rows = result["table2"]
    assert rows == json.loads((tmp_path / "q" / "table2.json").read_text())
    assert {r["method"] for r in rows} == set(methods.split(","))
    for row in rows:
        assert row["realism"] == "paper" and row["seeds"] == [0, 1, 2] and row["n_seeds"] == 3
        assert row["n_references"] == 1 and row["n_runs"] == 3
        assert set(CI_KEYS) <= set(row) and "controller_settings" in row
        for key, ci in ((k.removesuffix("_ci95"), row[k]) for k in CI_KEYS):
            if row["n_failed"] == 3:
                assert row[key] is None and ci is None
            else:
                assert ci[0] <= row[key] <= ci[1], (row["method"], key)
        runs = _runs(tmp_path / "q", row)
        assert len({m["x_mse"] for m in runs}) == 3 or row["n_failed"], "each seed draws its own noise"
    replay = [r for r in rows if r["method"] == "replay"]
    assert all(r["x_mse"] is None or r["x_mse"] + r["y_mse"] > 0 for r in replay), "open loop costs under a profile"
    run = next((tmp_path / "q" / "tracking" / "koopman").glob("*.seed1.parquet"))
    frame = pd.read_parquet(run)
    assert {"true_x", "true_y", "true_theta"} <= set(frame.columns)
    metrics = json.loads(run.with_suffix(".json").read_text())
    e = _errors(frame, true="true_")
    assert metrics["x_mse"] == pytest.approx(float((e[:, 0] ** 2).mean()), rel=1e-12)
    assert not (tmp_path / "q" / "tracking" / "koopman" / run.name.replace("parquet", "rrd")).exists()
    train = KoopmanEDMDc.load(tmp_path / "q" / "models" / "koopman.npz").train_runs_
    assert Trajectory.from_parquet(tmp_path / "q" / "campaign" / "data" / f"{train[0]}.parquet").truth is not None


def test_bootstrap_intervals_resample_references_and_seeds() -> None:
    assert bootstrap_ci(np.full((3, 4), 2.5)) == (2.5, 2.5)
    assert bootstrap_ci(np.full((2, 2), np.nan)) is None
    values = np.array([[1.0, np.nan], [3.0, 5.0]])
    low, high = bootstrap_ci(values)
    assert 1.0 <= low < 3.0 < high <= 5.0
    assert bootstrap_ci(values) == (low, high), "seeded"
    rng = np.random.default_rng(3)
    narrow = bootstrap_ci(rng.normal(1.0, 0.1, (40, 5)))
    wide = bootstrap_ci(rng.normal(1.0, 0.1, (4, 5)))
    assert narrow[0] < 1.0 < narrow[1] and narrow[1] - narrow[0] < wide[1] - wide[0]


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--seeds", "0"], "'seeds' must be an integer >= 1"),
        (["--methods", "koopman,nope"], "unknown method 'nope'"),
        (["--split", "random"], "invalid choice: 'random'"),
    ],
)
def test_bad_reproduce_options_exit_2(extra: list[str], needle: str, tmp_path: Path, exits_2) -> None:
    exits_2(["reproduce", "--quick", "--out", tmp_path / "r", *extra], needle)
    assert not (tmp_path / "r").exists()


def test_each_controller_is_tuned_on_training_references_and_tracks_with_what_was_chosen(
    quick_reproduction: Path,
) -> None:
    rows = json.loads((quick_reproduction / "table2.json").read_text())
    held_out = {reference for row in rows for reference in row["references"]}
    for row in rows:
        if row["method"] == "replay":
            assert row["tuning"] is None
            continue
        tuning = row["tuning"]
        assert tuning["trials"] == FIXTURE_TUNE_BUDGET and tuning["best_objective"] <= tuning["baseline_objective"]
        assert not set(tuning["references"]) & held_out
        controller = METHOD[row["method"]].controller
        chosen = load_settings_file(quick_reproduction / "tuning" / f"{controller}.toml")[controller]
        written = {k: v for k, v in json.loads(json.dumps(to_mapping(chosen))).items() if k != "frame"}
        assert {k: row["controller_settings"][k] for k in written} == written, row["method"]

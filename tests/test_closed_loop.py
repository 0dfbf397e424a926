"""Closed loop and the paper's reproduction: Table 2 is the mean of the tracking runs it lists, each tracking run
scores what it says against the reference it followed (held out from the fits), results are reused only while
what made them is unchanged, controller settings reach the controllers and are recorded, the reference
continuation is exact on an arc, and bad input to `track` exits 2 with one line."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from testbed import KinematicBicyclePlant, Trajectory, make_maneuver, simulate
from testbed.cli import main as cli
from testbed.control.closed_loop import extrapolate
from testbed.control.lmpc import KoopmanLMPC, LMPCSettings
from testbed.control.nmpc import NMPCSettings
from testbed.control.registry import CONTROLLERS
from testbed.data.trajectory import read_metadata
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rrd_files import read_recording, verify_rrd
from testbed.studies.common import TRACKED, tracking_key


def _run(argv: list[str]) -> dict:
    """``testbed ARGV --json`` in this process; its printed JSON."""
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert cli.main([*map(str, argv), "--json"]) == 0
    return json.loads(stdout.getvalue())


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reproduce") / "quick"
    _run(["reproduce", "--quick", "--out", out])
    return out


def _tracked(quick: Path, controller: str) -> list[Path]:
    return sorted((quick / "tracking" / controller).glob("*.parquet"))


def _errors(frame: pd.DataFrame) -> np.ndarray:
    """(x, y, wrapped theta) errors of a tracking run's true state against its reference, steps 1 .. n."""
    e = frame[["x", "y", "theta"]].to_numpy()[1:] - frame[["ref_x", "ref_y", "ref_theta"]].to_numpy()[1:]
    e[:, 2] = np.remainder(e[:, 2] + np.pi, 2 * np.pi) - np.pi
    return e


def test_table2_is_the_mean_of_the_tracking_runs_it_lists(quick: Path) -> None:
    rows = json.loads((quick / "table2.json").read_text())
    assert [(r["maneuver"], r["controller"]) for r in rows] == [(m, c) for m in TRACKED for c in CONTROLLERS]
    csv = pd.read_csv(quick / "table2.csv")
    markdown = (quick / "table2.md").read_text()
    for row, (_, line) in zip(rows, csv.iterrows(), strict=True):
        runs = [
            json.loads((quick / "tracking" / row["controller"] / f"{r}.json").read_text()) for r in row["references"]
        ]
        assert row["n_references"] == len(runs) == 1
        scored = [m for m in runs if not m["failed"]]
        assert row["n_failed"] == len(runs) - len(scored)
        for key in ("x_mse", "y_mse", "theta_mse", "v_mse"):
            if scored:  # a failed run is counted, never scored
                assert row[key] == pytest.approx(np.mean([m[key] for m in scored]), rel=1e-12)
                assert line[key] == pytest.approx(row[key], rel=1e-12)
            else:
                assert row[key] is None and np.isnan(line[key])
        assert row["failures"] == sum(m["failures"] for m in runs)
        shown = "failed" if row["x_mse"] is None else f"{row['x_mse']:.2e}"
        assert f"{shown} ({row['paper_x_mse']:.2g})" in markdown
        assert row["controller_settings"] == runs[0]["controller_settings"]


def test_references_are_held_out_from_the_fits(quick: Path) -> None:
    references = {r for row in json.loads((quick / "table2.json").read_text()) for r in row["references"]}
    assert {r.split("_")[0] for r in references} == set(TRACKED)
    for name, inputs in (("koopman", "bilinear"), ("koopman-linear", "linear")):
        model = KoopmanEDMDc.load(quick / "models" / f"{name}.npz")
        assert model.inputs == inputs
        assert not references & set(model.train_runs_), name


def test_each_tracking_run_scores_its_own_states_against_the_reference_it_followed(quick: Path) -> None:
    for controller in CONTROLLERS:
        runs = _tracked(quick, controller)
        assert len(runs) == len(TRACKED)
        for run in runs:
            frame = pd.read_parquet(run)
            reference = Trajectory.from_parquet(quick / "campaign" / "data" / run.name)
            np.testing.assert_array_equal(frame[["ref_x", "ref_y", "ref_theta", "ref_v"]], reference.states[:, :4])
            np.testing.assert_allclose(frame[["x", "y", "theta"]].iloc[0], reference.states[0, :3], atol=1e-9)
            metrics = json.loads(run.with_suffix(".json").read_text())
            e = _errors(frame)
            assert (metrics["x_mse"], metrics["y_mse"], metrics["theta_mse"]) == pytest.approx(
                tuple((e**2).mean(axis=0)), rel=1e-12
            )
            assert metrics["steps"] == len(frame) == len(reference.t)
            assert metrics["failures"] == int(frame["fallback"].sum())
            meta = read_metadata(run)
            assert meta["reference"] == reference.run_id and meta["plant"] == "nigel"
            assert meta["controller_settings"] == metrics["controller_settings"]
            counts = read_recording(run.with_suffix(".rrd"))
            assert counts["plan/predicted"] == counts["signals/v"] == counts["signals/solve_ms"] == len(frame)


def test_figure2_draws_a_row_of_panels_per_maneuver(quick: Path) -> None:
    with Image.open(quick / "figure2.png") as image:
        assert image.format == "PNG"
        assert image.size == (round(15.0 * 110), round(4.0 * len(TRACKED) * 110))
    verify_rrd(_tracked(quick, "koopman")[0].with_suffix(".rrd"))


def test_the_koopman_ltv_mpc_and_the_nmpc_track_closely(quick: Path) -> None:
    """On the quick campaign's held-out runs: both within 1 mm RMS of the reference (MSE < 1e-6 m²)."""
    rows = json.loads((quick / "table2.json").read_text())
    for row in rows:
        if row["controller"] in ("koopman", "bicycle"):
            assert row["x_mse"] < 1e-6 and row["y_mse"] < 1e-6, row


def test_reproduce_reuses_what_is_done_and_redoes_what_is_stale(quick: Path) -> None:
    before = {p: p.stat().st_mtime_ns for p in (quick / "tracking").rglob("*.json")}
    _run(["reproduce", "--quick", "--out", quick])
    assert {p: p.stat().st_mtime_ns for p in (quick / "tracking").rglob("*.json")} == before
    stale = sorted(before)[0]  # as if tracked with other settings (or another model or reference)
    metrics = json.loads(stale.read_text())
    stale.write_text(json.dumps({**metrics, "key": "0" * 64}))
    _run(["reproduce", "--quick", "--out", quick])
    after = {p: p.stat().st_mtime_ns for p in (quick / "tracking").rglob("*.json")}
    assert [p for p in before if after[p] != before[p]] == [stale]
    assert json.loads(stale.read_text()) == metrics | {"solve_ms": json.loads(stale.read_text())["solve_ms"]}


def test_tracking_key_follows_settings_model_reference_and_plant(quick: Path) -> None:
    model = KoopmanEDMDc.load(quick / "models" / "koopman.npz")
    reference = Trajectory.from_parquet(_reference(quick, "slalom"))
    base = tracking_key(KoopmanLMPC(model), model, reference, "nigel")
    assert tracking_key(KoopmanLMPC(model), model, reference, "nigel") == base
    assert tracking_key(KoopmanLMPC(model, LMPCSettings(horizon=19)), model, reference, "nigel") != base
    assert tracking_key(KoopmanLMPC(model), model, reference, "nigel-mu0.2") != base
    other = KoopmanEDMDc.load(quick / "models" / "koopman.npz")
    other.A_[0, 0] += 1e-12
    assert tracking_key(KoopmanLMPC(other), other, reference, "nigel") != base
    shorter = Trajectory(reference.t[:30], reference.states[:30], reference.inputs[:30], reference.meta)
    assert tracking_key(KoopmanLMPC(model), model, shorter, "nigel") != base


def _reference(quick: Path, maneuver: str) -> Path:
    return next((quick / "campaign" / "data").glob(f"{maneuver}_*.parquet"))


def _track(quick: Path, out: Path, *extra: str, controller: str = "koopman") -> dict:
    model = ["--model", quick / "models" / "koopman.npz"] if controller == "koopman" else []
    argv = ["track", "--controller", controller, *model, "--reference", _reference(quick, "eight"), "--out", out]
    return _run([*argv, *extra])


def test_half_friction_closed_loop_runs_on_the_plant_it_names(quick: Path, tmp_path: Path) -> None:
    low = _track(quick, tmp_path / "low", "--set", "mu=0.2", "--rrd")
    base = _track(quick, tmp_path / "base")
    assert low["steps"] == base["steps"] > 100 and low["failures"] >= 0
    assert low["x_mse"] != base["x_mse"], "the plant setting reached the plant"
    (run,) = (tmp_path / "low").glob("*.parquet")
    meta = read_metadata(run)
    assert meta["plant"] == "nigel" and meta["settings"]["mu"] == 0.2
    assert low["x_mse"] == pytest.approx((_errors(pd.read_parquet(run))[:, 0] ** 2).mean(), rel=1e-12)
    assert {"median", "p95", "p99", "max"} == set(low["solve_ms"])
    verify_rrd(run.with_suffix(".rrd"))


def test_controller_settings_reach_the_controller_and_every_output(quick: Path, tmp_path: Path) -> None:
    shorter = _track(quick, tmp_path / "h12", "--controller-set", "horizon=12", "--controller-set", "q=1e4,1e4,300,10")
    assert shorter["controller_settings"] == {
        **dataclasses.asdict(LMPCSettings()),
        "horizon": 12,
        "q": [1e4, 1e4, 300.0, 10.0],
        "p": list(LMPCSettings().p),
        "u_min": list(LMPCSettings().u_min),
        "u_max": list(LMPCSettings().u_max),
    }
    (run,) = (tmp_path / "h12").glob("*.parquet")
    assert read_metadata(run)["controller_settings"] == shorter["controller_settings"]
    default = _track(quick, tmp_path / "default")
    assert default["controller_settings"]["horizon"] == 20 and default["x_mse"] != shorter["x_mse"]
    nmpc = _track(quick, tmp_path / "nmpc", "--controller-set", "bicycle.r=0.02,0.002", controller="bicycle")
    assert nmpc["controller_settings"]["r"] == [0.02, 0.002]
    assert nmpc["controller_settings"]["horizon"] == NMPCSettings().horizon
    assert set(nmpc["controller_settings"]["bicycle"]) >= {"speed_map_tau", "speed_map_mps", "speed_lag_s"}


def test_reproduce_applies_and_records_controller_settings(quick: Path, tmp_path: Path) -> None:
    out = tmp_path / "h12"
    shutil.copytree(quick, out)
    _run(["reproduce", "--quick", "--out", out, "--no-rrd", "--controller-set", "horizon=12"])
    for row in json.loads((out / "table2.json").read_text()):
        assert row["controller_settings"]["horizon"] == 12, row["controller"]


def test_reference_continuation_is_the_arc_a_bicycle_drives() -> None:
    plant = KinematicBicyclePlant()
    run = simulate(plant, make_maneuver("skidpad", {"tau": 0.6, "delta": 0.3}), duration_s=6.0)
    head, tail = Trajectory(run.t[:120], run.states[:120], run.inputs[:120]), run.states[120:150]
    np.testing.assert_allclose(extrapolate(head.states[-1], head.dt, 30), tail[:, :4], atol=1e-9)
    straight = extrapolate(np.array([1.0, 2.0, 0.5, 0.2, 0.0, 0.0]), 0.1, 3)
    np.testing.assert_allclose(straight[:, 0], 1.0 + 0.2 * 0.1 * np.arange(1, 4) * np.cos(0.5))


def test_bad_track_input_exits_2(quick: Path, tmp_path: Path, exits_2) -> None:
    model = str(quick / "models" / "koopman.npz")
    good = _reference(quick, "slalom")
    frame = pd.read_parquet(good)
    frame.drop(columns=["theta"]).to_parquet(tmp_path / "missing.parquet")
    frame.assign(v=frame["v"].where(frame.index != 5, np.nan)).to_parquet(tmp_path / "nan.parquet")
    out = tmp_path / "out"
    base = ["track", "--out", out]
    koopman = [*base, "--controller", "koopman", "--model", model, "--reference", good]
    exits_2(
        [*base, "--controller", "koopman", "--model", model, "--reference", tmp_path / "missing.parquet"],
        "column 'theta': missing",
    )
    exits_2(
        [*base, "--controller", "koopman", "--model", model, "--reference", tmp_path / "nan.parquet"],
        "column 'v': non-finite value nan at row 5",
    )
    exits_2([*base, "--controller", "pid", "--reference", good], "unknown controller 'pid'")
    exits_2(
        [*base, "--controller", "bicycle", "--reference", good, "--set", "control_rate_hz=60"],
        "sample period 0.0333333 s, the controller runs at 0.0166667 s",
    )
    exits_2([*base, "--controller", "koopman", "--reference", good], "needs --model")
    exits_2([*koopman, "--controller-set", "nosuchkey=1"], "unknown key 'nosuchkey'", "horizon")
    exits_2([*koopman, "--controller-set", "horizon=abc"], "'horizon'")
    exits_2([*koopman, "--controller-set", "q=1,2"], "q must be a tuple of 4")
    exits_2([*koopman, "--controller-set", "koopman.r=1,1"], "unknown key 'koopman.r'")
    exits_2([*koopman, "--controller-set", "bicycle.r=1,1"], "'bicycle' is not a controller of this run")
    arrays = dict(np.load(model, allow_pickle=False))
    meta = json.loads(str(arrays["meta"]))
    meta["state_names"] = ["x", "y", "psi", "v", "delta"]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "renamed.npz", **arrays)
    exits_2([*base, "--controller", "koopman", "--model", tmp_path / "renamed.npz", "--reference", good], "state names")
    assert not out.exists(), "nothing written"

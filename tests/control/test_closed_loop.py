"""Closed loop: `track` runs on the plant it names, controller settings reach the controllers and are recorded,
tracking keys follow what made a result, the reference continuation is exact on an arc, the replay of a reference
on its own plant is the reference, and bad input to `track` exits 2 with one line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from testbed import KinematicBicyclePlant, Trajectory, make_maneuver, make_plant, simulate
from testbed.control.closed_loop import extrapolate, replay_reference
from testbed.control.lmpc import LMPCSettings
from testbed.control.nmpc import NMPCSettings
from testbed.data.trajectory import read_metadata
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rerun.rrd_files import verify_rrd
from testbed.plants.kinematic import BicycleSettings
from testbed.realism.profile import load_profile
from testbed.tracking.job import TrackingJob
from tests.support.cli import run_json

_run = run_json


@pytest.fixture(scope="module")
def quick(quick_campaign: Path, quick_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's quick campaign and model, laid out as a reproduction lays out its own (``campaign/``,
    ``models/koopman.npz``)."""
    root = tmp_path_factory.mktemp("quick")
    (root / "campaign").symlink_to(quick_campaign, target_is_directory=True)
    (root / "models").mkdir()
    (root / "models" / "koopman.npz").symlink_to(quick_model)
    return root


def _errors(frame: pd.DataFrame) -> np.ndarray:
    """(x, y, wrapped theta) errors of a tracking run's true state against its reference, steps 1 .. n."""
    e = frame[["x", "y", "theta"]].to_numpy()[1:] - frame[["ref_x", "ref_y", "ref_theta"]].to_numpy()[1:]
    e[:, 2] = np.remainder(e[:, 2] + np.pi, 2 * np.pi) - np.pi
    return e


@pytest.mark.integration
def test_tracking_key_follows_settings_model_reference_and_plant(quick: Path, tmp_path: Path) -> None:
    path = quick / "models" / "koopman.npz"
    reference = Trajectory.from_parquet(_reference(quick, "slalom"))

    def key(**changes: Any) -> str:
        return TrackingJob(
            **{"controller": "koopman", "reference": reference, "model_path": str(path), **changes}
        ).key()

    base = key()
    assert key() == base, "the key is the job's data: the same job, the same key"
    assert key(settings=LMPCSettings()) != base, "explicit default settings are data the default None is not"
    assert key(settings=LMPCSettings(horizon=19)) != key(settings=LMPCSettings())
    assert key(plant="nigel-mu0.2") != base
    assert key(plant_settings={"mu": 0.5}) != base
    assert key(bicycle=BicycleSettings(speed_lag_s=0.3)) == base, "the LMPC reads no bicycle"
    other = KoopmanEDMDc.load(path)
    other.A_[0, 0] += 1e-12
    other.save(tmp_path / "other.npz")
    assert key(model_path=str(tmp_path / "other.npz")) != base
    shorter = Trajectory(reference.t[:30], reference.states[:30], reference.inputs[:30], reference.meta)
    assert key(reference=shorter) != base
    assert key(label={"method": "x"}, path=str(tmp_path / "a.parquet")) == base, "where and how it is filed: not"
    nmpc = TrackingJob(controller="bicycle", reference=reference, bicycle=BicycleSettings())
    assert dataclasses.replace(nmpc, bicycle=BicycleSettings(speed_lag_s=0.3)).key() != nmpc.key()


def _reference(quick: Path, maneuver: str) -> Path:
    return sorted((quick / "campaign" / "data").glob(f"{maneuver}_*.parquet"))[0]


def _track(quick: Path, out: Path, *extra: str, controller: str = "koopman") -> dict:
    model = ["--model", quick / "models" / "koopman.npz"] if controller == "koopman" else []
    argv = ["track", "--controller", controller, *model, "--reference", _reference(quick, "eight"), "--out", out]
    return _run([*argv, *extra])


@pytest.mark.integration
def test_track_replays_the_reference_through_the_registry_entry_that_has_no_controller(
    quick: Path, tmp_path: Path
) -> None:
    """``track --controller replay``: the baseline is a registry entry like the others; on the plant that drove the
    reference, under ``ideal``, it is the reference itself."""
    replay = _track(quick, tmp_path / "replay", controller="replay")
    assert replay["steps"] > 100 and replay["controller"] == "replay" and not replay["failed"]
    assert replay["x_mse"] == replay["y_mse"] == replay["theta_mse"] == 0.0
    (run,) = (tmp_path / "replay").glob("*.parquet")
    assert read_metadata(run)["track"]["controller"] == "replay"
    assert json.loads(run.with_suffix(".json").read_text())["key"] == replay["key"]


@pytest.mark.integration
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


@pytest.mark.integration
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


def test_reference_continuation_is_the_arc_a_bicycle_drives() -> None:
    plant = KinematicBicyclePlant()
    run = simulate(plant, make_maneuver("skidpad", {"tau": 0.6, "delta": 0.3}), duration_s=6.0)
    head, tail = Trajectory(run.t[:120], run.states[:120], run.inputs[:120]), run.states[120:150]
    np.testing.assert_allclose(extrapolate(head.states[-1], head.dt, 30), tail[:, :4], atol=1e-9)
    straight = extrapolate(np.array([1.0, 2.0, 0.5, 0.2, 0.0, 0.0]), 0.1, 3)
    np.testing.assert_allclose(straight[:, 0], 1.0 + 0.2 * 0.1 * np.arange(1, 4) * np.cos(0.5))


def test_the_replay_of_a_reference_on_its_own_plant_is_the_reference() -> None:
    """Open loop, the reference's recorded inputs on the plant that drove it reproduce it bit for bit (MSE 0);
    under `paper` (jitter, latency, noise) the same inputs drift, and each seed drifts its own way."""
    run = simulate(make_plant("nigel"), make_maneuver("slalom", {"tau": 0.6, "delta": 0.3}), duration_s=6.0)
    replay = replay_reference(make_plant("nigel"), run)
    np.testing.assert_array_equal(replay.trajectory.states, run.states)
    metrics = replay.metrics()
    assert metrics["x_mse"] == metrics["y_mse"] == metrics["theta_mse"] == 0.0 and not metrics["failed"]
    paper = [
        replay_reference(make_plant("nigel"), run, realism=load_profile("paper"), seed=s).metrics() for s in (0, 1)
    ]
    assert all(m["x_mse"] + m["y_mse"] > 1e-8 for m in paper) and paper[0]["x_mse"] != paper[1]["x_mse"]


@pytest.mark.integration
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

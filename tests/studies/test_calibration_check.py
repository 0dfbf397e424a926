"""The multi-step check of ``calibrate --to-logs``: the validation runs replayed as ``fidelity --logs`` replays them
(the same numbers), a calibration of the stock spec's own logs that leaves the 1 s error within 2 % of the stock
spec's, and a fitted spec whose replays are worse refused (exit 1, nothing written, a line naming what grew)
unless ``--force`` (written, a warning, exit 1)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from testbed.car.spec import VehicleSpec, load_vehicle
from testbed.cli import main as cli
from testbed.cli.commands import calibrate as calibrate_command
from testbed.data.dataset import Dataset, load_dataset
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.identify.calibrate_logs import calibrate_to_logs
from testbed.plants.registry import make_plant
from testbed.realism.profile import RealismProfile, load_profile
from testbed.studies.calibration_check import CHECK_PLANTS, check_calibration
from testbed.studies.sim_to_real import log_fidelity

MANEUVERS = [
    ("skidpad", {"tau": 0.6, "delta": 0.3}),
    ("skidpad", {"tau": 0.4, "delta": 0.2, "direction": "cw"}),
    ("slalom", {"tau": 0.8, "delta": 0.3}),
    ("straight", {"tau": 0.5}),
    ("slalom", {"tau": 0.5, "delta": 0.2, "direction": "cw"}),
    ("skidpad", {"tau": 0.8, "delta": 0.4}),
    ("eight", {"tau": 0.6}),
    ("lane-change", {"tau": 0.7}),
]
LOGGER = {"name": "logger", "sensors": {"noise_std": {"x": 0.001, "y": 0.001, "theta": 0.005, "v": 0.005}}}
"""A mocap-class logger: what a real car's logs carry on top of the car."""


def _logs(root: Path, plant: str, car: VehicleSpec, realism: RealismProfile | None = None) -> Path:
    """``MANEUVERS`` (6 s each) of ``car`` on ``plant``, logged through ``realism``'s sensors, one Parquet file each
    in ``root``."""
    root.mkdir(parents=True)
    for k, (name, params) in enumerate(MANEUVERS):
        run = simulate(
            make_plant(plant, None, car),
            make_maneuver(name, params),
            duration_s=6.0,
            seed=k,
            realism=realism,
            run_id=f"run_{k}",
        )
        run.to_parquet(root / f"run_{k}.parquet")
    return root


def _calibrate(data: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, dict, str]:
    capsys.readouterr()
    status = cli.main(["calibrate", "--to-logs", str(data), "--out", str(out), "--json"])
    captured = capsys.readouterr()
    return status, json.loads(captured.out), captured.err


def _one_second_errors(runs: Dataset, car: VehicleSpec) -> dict[str, float]:
    """Plant -> mean position error at 1 s of ``car``'s replays of ``runs``, as ``fidelity --logs`` reports it."""
    summary = log_fidelity(runs, car, plants=CHECK_PLANTS).summary
    return {plant: summary[plant]["pos_error_1s_m"] for plant in CHECK_PLANTS}


def test_the_check_scores_the_validation_runs_as_fidelity_logs_does() -> None:
    car = load_vehicle("nigel").replace(steer_gain=0.9, steer_latency_s=0.06)
    runs = Dataset(
        tuple(
            simulate(make_plant("kinematic-bicycle", None, car), make_maneuver(n, p), duration_s=4.0, run_id=f"r{k}")
            for k, (n, p) in enumerate(MANEUVERS[:5])
        )
    )
    result = calibrate_to_logs(runs, "nigel")
    check = check_calibration(runs, result, plants=("kinematic-bicycle",))
    held = Dataset(tuple(runs[r] for r in check.runs))
    study = log_fidelity(held, load_vehicle("nigel"), plants=("kinematic-bicycle",)).summary["kinematic-bicycle"]
    for metric in ("pos_error_1s_m", "theta_rmse_rad"):
        assert check.before["kinematic-bicycle"][metric] == pytest.approx(study[metric], rel=1e-12)
    assert check.accepted and check.after["kinematic-bicycle"]["pos_error_1s_m"] < 0.5 * study["pos_error_1s_m"]


def test_on_the_stock_specs_own_logs_what_calibrate_leaves_is_within_2_percent_at_1_s(tmp_path: Path, capsys) -> None:
    """The stock spec's kinematic bicycle, logged with mocap-class noise: the fit stays near the stock values, and
    what calibrate leaves (the spec it wrote, or the stock spec where it refused) replays the validation runs no
    more than 2 % worse at 1 s on any plant."""
    stock = load_vehicle("nigel")
    data = _logs(tmp_path / "logs", "kinematic-bicycle", stock, load_profile(LOGGER))
    out = tmp_path / "fit.toml"
    status, result, err = _calibrate(data, out, capsys)
    fitted = result["fitted"]
    assert fitted["steer_gain"] == pytest.approx(1.0, abs=0.01)
    assert abs(fitted["steer_latency_s"]) < 0.01 and abs(fitted["drive_latency_s"]) < 0.01
    assert fitted["speed_lag_s"] == pytest.approx(stock.speed_lag_s, rel=0.05)
    np.testing.assert_allclose(fitted["speed_table_mps"], stock.speed_table_mps, rtol=0.015)
    assert status == (0 if result["multistep"]["accepted"] else 1) and out.is_file() == result["written"]
    left = load_vehicle(out) if result["written"] else stock
    runs = load_dataset(data)
    held = Dataset(tuple(runs[r] for r in result["report"]["split"]["validation_runs"]))
    before, after = _one_second_errors(held, stock), _one_second_errors(held, left)
    for plant in CHECK_PLANTS:
        assert after[plant] <= 1.02 * before[plant], (plant, before[plant], after[plant], err)


def test_a_spec_that_replays_worse_is_refused_unless_forced(tmp_path: Path, capsys) -> None:
    """The stock MuJoCo car's own logs: the kinematic servo model reads its PD steering link's lag as latency,
    which the MuJoCo plant of the fitted spec then has twice, so its replays drift further than the stock spec's."""
    data = _logs(tmp_path / "logs", "nigel", load_vehicle("nigel"))
    out = tmp_path / "fit.toml"
    status, result, err = _calibrate(data, out, capsys)
    assert status == 1 and not out.exists() and not result["written"]
    assert result["fitted"]["steer_latency_s"] > 0.01
    (line,) = err.strip().splitlines()
    assert f"did not write {out}" in line and "--force" in line
    assert "worse than nigel on the validation runs: nigel position error" in line and "at 1 s 0 -> " in line
    assert any(w.startswith("nigel ") for w in result["multistep"]["worse"])
    args = cli.build_parser().parse_args(["calibrate", "--to-logs", str(data), "--out", str(out)])
    args.force = True
    assert calibrate_command.run(args) == 1
    captured = capsys.readouterr()
    assert out.is_file() and load_vehicle(out).steer_latency_s == pytest.approx(result["fitted"]["steer_latency_s"])
    assert "WARNING: --force: wrote" in captured.err and "validation runs: nigel position error" in captured.err
    assert f"wrote {out}" in captured.out and "worse: nigel" in captured.out

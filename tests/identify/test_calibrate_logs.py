"""Calibration to logs: a vehicle with a planted servo gain, offset, steering and drive latencies and drive lag,
driven on the project's plants, exported as a real car logs (headerless CSV, no yaw rate, no steering angle) and
imported, gives those values back through ``testbed calibrate --to-logs``; each latency is recovered on its own;
what the logs cannot identify is kept and said; the spec is written only when its multi-step error on the
validation runs did not grow (on the stock spec's own logs what it leaves is within 2 % of the stock spec), and
otherwise refused (exit 1) or, with ``--force``, written under a warning (exit 1); bad input exits 2 in one
line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed.car.spec import VehicleSpec, load_vehicle
from testbed.car.speed_map import SpeedMap
from testbed.cli import main as cli
from testbed.data.dataset import Dataset
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.errors import DataError
from testbed.identify.calibrate_logs import calibrate_to_logs, split_runs
from testbed.identify.drive_fit import knot_weights
from testbed.plants.registry import make_plant
from testbed.realism.profile import RealismProfile

PLANTED = {"steer_gain": 0.8, "steer_offset_rad": 0.02, "steer_latency_s": 0.085, "drive_latency_s": 0.05}
"""The servo and latencies planted in every synthetic car (neither a multiple of the 1/30 s period)."""
MANEUVERS = [
    ("skidpad", {"tau": 0.6, "delta": 0.3}),
    ("skidpad", {"tau": 0.4, "delta": 0.2, "direction": "cw"}),
    ("slalom", {"tau": 0.8, "delta": 0.3}),
    ("straight", {"tau": 0.5}),
    ("slalom", {"tau": 0.5, "delta": 0.2, "direction": "cw"}),
    ("skidpad", {"tau": 0.8, "delta": 0.4}),
]


def export_and_import(
    root: Path, plant: str, car: VehicleSpec, logged_as: str, *, realism: RealismProfile | None = None
) -> Path:
    """Drive ``MANEUVERS`` (6 s each) on ``plant`` with vehicle ``car`` (logged through ``realism``'s sensors, if
    given), write each run as a real car logs it (trajectory.csv: x, y, theta wrapped, v; input.csv: the drive
    input and delta_cmd; headerless) and import them as vehicle ``logged_as``; returns the dataset directory."""
    drive = car.drive_input
    for k, (name, params) in enumerate(MANEUVERS):
        plant_k = make_plant(plant, None, car)
        run = simulate(plant_k, make_maneuver(name, params), duration_s=6.0, seed=k, realism=realism)
        folder = root / f"run_{k}"
        folder.mkdir(parents=True)
        wrapped = np.remainder(run.states[:, 2] + math.pi, math.tau) - math.pi
        states = np.column_stack([run.states[:, 0], run.states[:, 1], wrapped, run.states[:, 3]])
        pd.DataFrame(states).to_csv(folder / "trajectory.csv", header=False, index=False)
        pd.DataFrame(run.inputs).to_csv(folder / "input.csv", header=False, index=False)
    (root / "mapping.toml").write_text(
        f'vehicle = "{logged_as}"\nrate_hz = 30.0\n[[files]]\nglob = "run_*/trajectory.csv"\nheader = false\n'
        'columns = ["x", "y", "theta", "v"]\n[[files]]\nglob = "run_*/input.csv"\nheader = false\n'
        f'columns = ["{drive}", "delta_cmd"]\n'
    )
    assert cli.main(["import", str(root / "mapping.toml"), "--out", str(root / "data")]) == 0
    return root / "data"


def calibrate(data: Path, out: Path, capsys: pytest.CaptureFixture[str], *extra: str, status: int = 0) -> dict:
    """``testbed calibrate --to-logs DATA --out OUT --json``, which must exit ``status``: its JSON."""
    capsys.readouterr()
    assert cli.main(["calibrate", "--to-logs", str(data), "--out", str(out), "--json", *extra]) == status
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def nigel_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Nigel with the planted servo and latency and a 0.15 s speed lag, on the kinematic bicycle."""
    car = load_vehicle("nigel").replace(**PLANTED, speed_lag_s=0.15)
    return export_and_import(tmp_path_factory.mktemp("nigel"), "kinematic-bicycle", car, "nigel")


def test_servo_latency_and_drive_are_recovered_from_imported_logs(nigel_logs, tmp_path: Path, capsys) -> None:
    out = tmp_path / "nigel-fit.toml"
    result = calibrate(nigel_logs, out, capsys)
    fitted = result["fitted"]
    assert fitted["steer_gain"] == pytest.approx(0.8, rel=0.05)
    assert fitted["steer_latency_s"] == pytest.approx(0.085, abs=0.005)
    assert fitted["drive_latency_s"] == pytest.approx(0.05, abs=0.005)
    assert fitted["steer_offset_rad"] == pytest.approx(0.02, abs=0.005)
    assert fitted["speed_lag_s"] == pytest.approx(0.15, rel=0.05)
    assert result["written"] and result["multistep"]["accepted"]
    spec = load_vehicle(out)
    assert spec.name == "nigel-fit" and "fitted to" in spec.description
    for field in ("steer_gain", "steer_offset_rad", "steer_latency_s", "drive_latency_s", "speed_lag_s"):
        assert getattr(spec, field) == pytest.approx(fitted[field], rel=1e-12)
    nigel = load_vehicle("nigel")
    np.testing.assert_allclose(spec.speed_table_mps, nigel.speed_table_mps, rtol=0.01)  # the true table
    assert spec.mu == nigel.mu and "mu" in result["report"]["not_identified"]
    assert "unreached" in " ".join(result["report"]["not_identified"])  # only 0.4, 0.5, 0.6 and 0.8 are driven
    split = result["report"]["split"]
    assert split["validation_runs"] and not set(split["validation_runs"]) & set(split["fit_runs"])
    for row in result["report"]["residuals"].values():
        assert row["after"] < 0.05 * row["before"]
    groups = result["report"]["groups"]
    assert list(groups) == ["steering gain and offset", "latencies", "drive lag and speed table", "mu bound"]
    assert groups["latencies"]["drive_latency_s"]["before"] == 0.0
    assert groups["latencies"]["drive_latency_s"]["after"] == fitted["drive_latency_s"]
    assert "kept" in groups["mu bound"]["mu"]
    before, after = result["multistep"]["before"], result["multistep"]["after"]
    for plant in after:  # the planted servo and latencies: worse before on every plant, far worse on the logs' own
        assert after[plant]["pos_error_1s_m"] < 0.5 * before[plant]["pos_error_1s_m"]
    assert after["kinematic-bicycle"]["pos_error_1s_m"] < 1e-3 * before["kinematic-bicycle"]["pos_error_1s_m"]


def test_text_output_names_the_values_the_residuals_and_the_file(nigel_logs, tmp_path: Path, capsys) -> None:
    out = tmp_path / "fit.toml"
    capsys.readouterr()
    assert cli.main(["calibrate", "--to-logs", str(nigel_logs), "--out", str(out), "--seed", "3"]) == 0
    text = capsys.readouterr().out
    assert "steer_gain" in text and "drive_latency_s" in text and "heading_rad" in text and f"wrote {out}" in text
    assert "latencies:" in text and "position error at 1 s" in text and "none worse" in text
    assert out.is_file()


def test_the_split_is_seeded_disjoint_and_never_empty() -> None:
    ids = [f"r{k}" for k in range(7)]
    fit, validation, note = split_runs(ids, seed=4, validation_fraction=0.3)
    assert (fit, validation) == split_runs(ids, seed=4, validation_fraction=0.3)[:2]
    assert set(validation) == set(split_runs(ids[::-1], seed=4, validation_fraction=0.3)[1])  # not load order
    assert len(validation) == 2 and sorted(fit + validation) == ids and not note
    assert len(split_runs(ids[:2], seed=0, validation_fraction=0.9)[0]) == 1  # at least one fit run
    only = split_runs(["only"], seed=0, validation_fraction=0.3)
    assert only[:2] == (["only"], ["only"]) and "one run" in only[2]


def test_knot_weights_reproduce_the_speed_map() -> None:
    knots, table = np.array([0.2, 0.5, 1.0]), np.array([0.05, 0.13, 0.26])
    drive = np.linspace(-1.0, 1.0, 41)
    np.testing.assert_allclose(knot_weights(drive, knots) @ table, SpeedMap(knots, table).speed(drive), atol=1e-15)
    np.testing.assert_allclose(knot_weights(np.array([1.2]), knots) @ table, SpeedMap(knots, table).speed(1.2))


def test_mujoco_logs_recover_the_servo(tmp_path: Path, capsys) -> None:
    """The MuJoCo car's steering link follows its servo target through a PD loop, about 0.03 s behind the slew
    model: the fitted latency is the planted one plus that, the gain and offset are the planted ones."""
    car = load_vehicle("nigel").replace(**PLANTED)
    data = export_and_import(tmp_path / "logs", "nigel", car, "nigel")
    fitted = calibrate(data, tmp_path / "fit.toml", capsys)["fitted"]
    assert fitted["steer_gain"] == pytest.approx(0.8, rel=0.05)
    assert fitted["steer_offset_rad"] == pytest.approx(0.02, abs=0.005)
    assert 0.085 <= fitted["steer_latency_s"] <= 0.085 + 0.05


def test_speed_car_lag_and_latency_are_recovered(tmp_path: Path, capsys) -> None:
    car = load_vehicle("f1tenth").replace(**PLANTED, speed_lag_s=0.3)
    data = export_and_import(tmp_path / "logs", "kinematic-bicycle", car, "f1tenth")
    result = calibrate(data, tmp_path / "f1tenth-fit.toml", capsys)
    fitted = result["fitted"]
    assert fitted["speed_lag_s"] == pytest.approx(0.3, rel=0.05)
    assert fitted["steer_latency_s"] == pytest.approx(0.085, abs=0.005)
    assert fitted["drive_latency_s"] == pytest.approx(0.05, abs=0.005)
    assert fitted["steer_gain"] == pytest.approx(0.8, rel=0.05)
    spec = load_vehicle(tmp_path / "f1tenth-fit.toml")
    assert spec.actuation == "speed" and spec.speed_lag_s == pytest.approx(fitted["speed_lag_s"])
    assert "mu" not in fitted  # 2.7 m/s^2 is a quarter of the F1TENTH's mu g


def test_logs_near_the_friction_limit_bound_mu_from_below(tmp_path: Path, capsys) -> None:
    """The same turns (2.7 m/s^2 at their peak) on a vehicle said to have mu 0.25 (2.45 m/s^2)."""
    car = load_vehicle("f1tenth").replace(speed_lag_s=0.3)
    data = export_and_import(tmp_path / "logs", "kinematic-bicycle", car, "f1tenth")
    slippery = tmp_path / "slippery.toml"
    slippery.write_text(load_vehicle("f1tenth").replace(name="slippery", mu=0.25).to_toml())
    result = calibrate(data, tmp_path / "fit.toml", capsys, "--vehicle", str(slippery))
    friction = result["report"]["friction"]
    assert friction["share_of_mu_g"] > 1.0
    assert result["fitted"]["mu"] == pytest.approx(friction["peak_lateral_mps2"] / 9.81)
    assert "lower bound" in result["report"]["identified"]["mu"]
    assert load_vehicle(tmp_path / "fit.toml").name == "slippery-fit"


def _runs(*maneuvers: tuple[str, dict], duration_s: float = 4.0) -> Dataset:
    """Nigel runs of ``maneuvers`` on the kinematic bicycle (in memory, the angle logged)."""
    runs = [
        simulate(make_plant("kinematic-bicycle"), make_maneuver(n, p), duration_s=duration_s, run_id=f"run_{k}")
        for k, (n, p) in enumerate(maneuvers)
    ]
    return Dataset(tuple(runs))


@pytest.mark.parametrize(("steer_s", "drive_s"), [(0.08, 0.0), (0.0, 0.08)])
def test_each_latency_is_recovered_on_its_own(steer_s: float, drive_s: float) -> None:
    """The stock vehicle's kinematic bicycle with only the steering (or only the drive) command late: each channel's
    latency comes back within 0.01 s, the other stays 0."""
    car = load_vehicle("nigel").replace(steer_latency_s=steer_s, drive_latency_s=drive_s)
    runs = [
        simulate(make_plant("kinematic-bicycle", None, car), make_maneuver(n, p), duration_s=6.0, run_id=f"run_{k}")
        for k, (n, p) in enumerate(MANEUVERS)
    ]
    fitted = calibrate_to_logs(Dataset(tuple(runs)), "nigel").fitted
    assert abs(fitted["steer_latency_s"] - steer_s) < 0.01
    assert abs(fitted["drive_latency_s"] - drive_s) < 0.01


def test_what_the_logs_cannot_time_is_kept_and_said() -> None:
    """Straights and a steady skidpad separate gain from offset but never change the command while moving."""
    data = _runs(("straight", {"tau": 0.5}), ("skidpad", {"tau": 0.5, "delta": 0.3}), ("straight", {"tau": 0.6}))
    result = calibrate_to_logs(data, "nigel")
    assert "steer_latency_s" not in result.fitted and "steer_latency_s" in result.report["not_identified"]
    assert result.spec.steer_latency_s == 0.0
    assert result.fitted["drive_latency_s"] == pytest.approx(0.0, abs=1e-3)  # the starts from rest time the drive
    assert result.fitted["steer_gain"] == pytest.approx(1.0, abs=0.01)
    text = result.to_text()
    assert result.to_dict()["vehicle"]["name"] == "nigel-fit" and "steer_latency_s    0 kept: no run's" in text


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (lambda: _runs(("straight", {"tau": 0.0})), "nothing to fit"),
        (lambda: _runs(("slalom", {"tau": 0.5}), duration_s=0.4), "runs too short"),
    ],
)
def test_logs_with_nothing_to_fit_raise_one_line(data, needle: str) -> None:
    with pytest.raises(DataError, match=needle) as error:
        calibrate_to_logs(data(), "nigel")
    assert "\n" not in str(error.value)


def test_bad_input_exits_2_in_one_line(nigel_logs, tmp_path: Path, exits_2) -> None:
    out = str(tmp_path / "fit.toml")
    exits_2(["calibrate", "--to-logs", nigel_logs, "--out", tmp_path / "fit.json"], "--out must name a .toml file")
    exits_2(["calibrate", "--to-logs", nigel_logs, "--out", tmp_path], "is a directory")
    exits_2(["calibrate", "--to-logs", nigel_logs], "needs --out")
    exits_2(["calibrate", "--out", out], "belong to --to-logs")
    (tmp_path / "empty").mkdir()
    exits_2(["calibrate", "--to-logs", tmp_path / "empty", "--out", out], "no .parquet files")
    exits_2(["calibrate", "--to-logs", nigel_logs, "--vehicle", "f1tenth", "--out", out], "speed-commanded", "nigel")
    assert not Path(out).exists()

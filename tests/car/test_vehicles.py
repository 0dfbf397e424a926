"""Vehicles as data: the spec format, the F1TENTH car built from it in MuJoCo, a speed car's plants, the
vehicle's actuators (servo gain and offset, each command's actuation latency, an older spec's single latency),
and a speed car's logs through import, fit and evaluate. Checked against what holds independently of our code:
the spec's own figures in the compiled model, the exact Ackermann angles, the speed law integrated finely, plants
fed delayed commands by hand, L / tan."""

from __future__ import annotations

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pandas as pd
import pytest

from testbed.car import vehicle
from testbed.car.spec import builtin_vehicles, load_vehicle, parse_vehicle
from testbed.car.variant import load_model, model_hash
from testbed.cli import main as cli
from testbed.data.dataset import load_dataset
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.errors import ConfigError
from testbed.plants.registry import make_plant

F1TENTH = load_vehicle("f1tenth")


def test_specs_round_trip_and_nigel_is_its_published_figures(tmp_path: Path) -> None:
    import tomllib

    assert builtin_vehicles() == ["f1tenth", "nigel"]
    for name in builtin_vehicles():
        car = load_vehicle(name)
        assert parse_vehicle(tomllib.loads(car.to_toml()), "x") == car
        path = tmp_path / f"{name}.toml"
        path.write_text(car.to_toml())
        assert load_vehicle(path) == car
    nigel = vehicle.NIGEL
    assert (nigel.wheelbase_m, nigel.track_m, nigel.mass_kg, nigel.steer_max_rad) == (0.1415, 0.153, 2.68, 0.5236)
    assert model_hash(load_model()) == model_hash(load_model(None, nigel))  # Nigel is the template, unreshaped


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('name = "a"\n[geometry]\nwheelbase_m = 1\n', "[geometry] missing 'track_m'"),
        ('name = "a"\ncolour = 1\n', "unknown key 'colour'"),
        ("[geometry]\n", "'name' must be a non-empty string"),
    ],
)
def test_bad_specs_name_the_field(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "car.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_vehicle(path)
    changed = vehicle.NIGEL.to_toml().replace("mass_kg = 2.68", "mass_kg = -1.0")
    path.write_text(changed)
    with pytest.raises(ConfigError, match="'mass_kg' must be a positive number"):
        load_vehicle(path)


def test_f1tenth_mujoco_car_has_the_specs_mass_cg_inertia_and_ackermann_geometry() -> None:
    model = load_model(None, F1TENTH)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    chassis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
    assert model.body_subtreemass[chassis] == pytest.approx(F1TENTH.mass_kg, rel=1e-12)
    cg = data.subtree_com[chassis]
    assert cg[0] == pytest.approx(F1TENTH.cg_to_rear_axle_m, abs=1e-9)
    assert cg[2] == pytest.approx(F1TENTH.cg_height_m, abs=1e-9)
    # yaw inertia of the whole car about its CG, from the compiled bodies (parallel axis theorem)
    yaw = 0.0
    for body in range(chassis, model.nbody):
        rotation = data.ximat[body].reshape(3, 3)
        inertia = rotation @ np.diag(model.body_inertia[body]) @ rotation.T
        offset = data.xipos[body] - cg
        yaw += inertia[2, 2] + model.body_mass[body] * (offset[0] ** 2 + offset[1] ** 2)
    assert yaw == pytest.approx(F1TENTH.yaw_inertia_kgm2, rel=1e-9)
    plant = make_plant("nigel", vehicle="f1tenth")
    for delta in np.linspace(-F1TENTH.steer_max_rad, F1TENTH.steer_max_rad, 41):
        left, right = plant.rig.knuckle_angles_for(delta)
        exact_left, exact_right = vehicle.ackermann_angles(delta, F1TENTH.wheelbase_m, F1TENTH.track_m)
        assert abs(left - exact_left) < 1e-3 and abs(right - exact_right) < 1e-3


def test_speed_car_kinematic_plant_follows_the_speed_law_integrated_finely() -> None:
    plant = make_plant("kinematic-bicycle", vehicle="f1tenth")
    plant.reset()
    speeds = [plant.step(5.0, 0.0).v for _ in range(30)]
    lag, limit, h = F1TENTH.speed_lag_s, F1TENTH.accel_max_mps2, plant.control_period / 4000
    v, fine = 0.0, []
    for _ in range(30):
        for _ in range(4000):
            v += h * min(max((5.0 - v) / lag, -limit), limit)
        fine.append(v)
    np.testing.assert_allclose(speeds, fine, atol=1e-4)
    assert speeds[1] == pytest.approx(2 * limit * plant.control_period, rel=1e-12)  # on the ramp: (5 - 2) / a_max


@pytest.mark.integration
def test_campaign_quick_on_f1tenth_reaches_the_commanded_speed(tmp_path: Path, capsys) -> None:
    out = tmp_path / "quick"
    assert cli.main(["campaign", "quick", "--vehicle", "f1tenth", "--out", str(out), "--json"]) == 0
    data = load_dataset(out)
    assert len(data) == 35 and data.vehicle() == F1TENTH
    straights = [run for run in data if run.meta["maneuver"] == "straight"]
    assert len(straights) == 5
    for run in straights:
        command = run.inputs[-1, 0]
        assert command == pytest.approx(run.meta["params"]["tau"] * F1TENTH.scripted_speed_mps)
        assert run.states[-15:, 3].mean() == pytest.approx(command, rel=0.01)  # tire creep: 0.4 % short
    assert pd.read_parquet(out / "data" / f"{straights[0].run_id}.parquet").columns[7] == "speed_cmd"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["spec"]["vehicle"]["name"] == "f1tenth"


def test_actuation_latency_is_the_command_delayed_exactly() -> None:
    period = 1 / 30
    commands = [(0.6, 0.3 * math.sin(0.2 * k)) for k in range(60)]
    late = make_plant(
        "kinematic-bicycle", vehicle=vehicle.NIGEL.replace(steer_latency_s=2 * period, drive_latency_s=2 * period)
    )
    late.reset()
    ideal = make_plant("kinematic-bicycle")
    ideal.reset()
    held = [(0.0, 0.0)] * 2 + commands
    for k in range(60):
        a, b = late.step(*commands[k]), ideal.step(*held[k])
        np.testing.assert_allclose(a.as_array(), b.as_array(), atol=1e-12)
        assert late.last_input == commands[k]  # what was commanded, not what arrived
    # a latency between samples: the same as a 20x faster plant fed the commands 0.045 s late (both integrating
    # the pose in RK4 steps of 1/6000 s, so that what differs is only where the commands switch)
    fast = make_plant("kinematic-bicycle", {"control_rate_hz": 600.0})
    fast.reset()
    frac = make_plant(
        "kinematic-bicycle",
        {"substeps": 200},
        vehicle=vehicle.NIGEL.replace(steer_latency_s=0.045, drive_latency_s=0.045),
    )
    frac.reset()
    fine = [(0.0, 0.0)] * 27 + [c for c in commands for _ in range(20)]
    for k in range(60):
        a = frac.step(*commands[k])
        for j in range(20):
            b = fast.step(*fine[20 * k + j])
        np.testing.assert_allclose(a.as_array(), b.as_array(), atol=1e-9)


@pytest.mark.parametrize(("steer_periods", "drive_periods"), [(2, 0), (0, 3), (1, 4)])
def test_each_command_is_delayed_by_its_own_latency(steer_periods: int, drive_periods: int) -> None:
    """A plant with a steering latency of ``steer_periods`` and a drive latency of ``drive_periods`` control periods
    equals the ideal plant fed each command that many periods late (the actuators holding 0 until then)."""
    period = 1 / 30
    commands = [(0.5 + 0.3 * math.cos(0.3 * k), 0.3 * math.sin(0.2 * k)) for k in range(60)]
    car = vehicle.NIGEL.replace(steer_latency_s=steer_periods * period, drive_latency_s=drive_periods * period)
    late = make_plant("kinematic-bicycle", vehicle=car)
    late.reset()
    ideal = make_plant("kinematic-bicycle")
    ideal.reset()
    drive = [0.0] * drive_periods + [u for u, _ in commands]
    steer = [0.0] * steer_periods + [d for _, d in commands]
    for k in range(60):
        a, b = late.step(*commands[k]), ideal.step(drive[k], steer[k])
        np.testing.assert_allclose(a.as_array(), b.as_array(), atol=1e-12)


def test_an_older_specs_single_latency_is_read_as_both(tmp_path: Path) -> None:
    text = vehicle.NIGEL.to_toml()
    assert "steer_latency_s = 0.0\ndrive_latency_s = 0.0\n" in text
    path = tmp_path / "old.toml"
    path.write_text(text.replace("steer_latency_s = 0.0\ndrive_latency_s = 0.0\n", "latency_s = 0.07\n"))
    old = load_vehicle(path)
    assert (old.steer_latency_s, old.drive_latency_s) == (0.07, 0.07)
    legacy = {k: v for k, v in vehicle.NIGEL.to_dict().items() if k not in ("steer_latency_s", "drive_latency_s")}
    from_metadata = type(old).from_dict({**legacy, "latency_s": 0.05})  # a run's metadata written before the split
    assert (from_metadata.steer_latency_s, from_metadata.drive_latency_s) == (0.05, 0.05)
    path.write_text(text.replace("steer_latency_s = 0.0\n", "steer_latency_s = 0.0\nlatency_s = 0.07\n"))
    with pytest.raises(ConfigError, match="either 'latency_s'"):
        load_vehicle(path)
    with pytest.raises(ConfigError, match="'drive_latency_s' must be in \\[0, 1\\] s"):
        vehicle.NIGEL.replace(drive_latency_s=1.5)


def test_servo_gain_and_offset_set_the_circle() -> None:
    car = vehicle.NIGEL.replace(steer_gain=0.8, steer_offset_rad=0.02)
    plant = make_plant("kinematic-bicycle", vehicle=car)
    run = simulate(plant, make_maneuver("skidpad", {"tau": 0.6, "delta": 0.3}), duration_s=10.0)
    delta = 0.8 * 0.3 + 0.02
    assert run.states[-1, 5] == pytest.approx(delta, abs=1e-12)
    radius = run.states[-1, 3] / run.states[-1, 4]
    assert radius == pytest.approx(vehicle.WHEELBASE_M / math.tan(delta), rel=1e-9)


@pytest.mark.integration
def test_speed_car_logs_without_omega_delta_or_tau_import_fit_and_evaluate(tmp_path: Path, capsys) -> None:
    root = tmp_path / "logs"
    for k, (name, params) in enumerate(
        [
            ("straight", {"tau": 0.8}),
            ("skidpad", {"tau": 0.6, "delta": 0.3}),
            ("slalom", {"tau": 0.9}),
            ("skidpad", {"tau": 0.9, "delta": 0.2, "direction": "cw"}),
            ("slalom", {"tau": 0.5, "delta": 0.2}),
        ]
    ):
        run = simulate(
            make_plant("kinematic-bicycle", vehicle="f1tenth"), make_maneuver(name, params), duration_s=6.0, seed=k
        )
        folder = root / f"run{k}"
        folder.mkdir(parents=True)
        s = run.states
        frame = pd.DataFrame({"stamp": run.t, "px": s[:, 0], "py": s[:, 1], "yaw": s[:, 2], "speed": s[:, 3]})
        frame.to_csv(folder / "odom.csv", index=False)
        pd.DataFrame({"stamp": run.t, "v_des": run.inputs[:, 0], "steer": run.inputs[:, 1]}).to_csv(
            folder / "drive.csv", index=False
        )
    (root / "mapping.toml").write_text(
        'vehicle = "f1tenth"\nrate_hz = 30.0\n[[files]]\nglob = "*/odom.csv"\n'
        'columns = { t = "stamp", x = "px", y = "py", theta = "yaw", v = "speed" }\n'
        '[[files]]\nglob = "*/drive.csv"\ncolumns = { t = "stamp", speed_cmd = "v_des", delta_cmd = "steer" }\n'
    )
    data, model = tmp_path / "data", tmp_path / "model.npz"
    assert cli.main(["import", str(root / "mapping.toml"), "--out", str(data)]) == 0
    run = load_dataset(data)["run0"]
    assert set(run.meta["import"]) >= {"omega", "delta"} and run.meta["vehicle"]["actuation"] == "speed"
    args = ["fit", str(data), "--lifting", "lie", "--inputs", "bilinear", "--split", "run", "--out", str(model)]
    assert cli.main([*args, "--json"]) == 0
    capsys.readouterr()
    meta = json.loads(np.load(model)["meta"].item())
    assert meta["dictionary"]["params"]["wheelbase"] == F1TENTH.wheelbase_m
    assert meta["settings"]["wheelbase"] == F1TENTH.wheelbase_m
    out = tmp_path / "eval"
    assert cli.main(["evaluate", str(model), str(data), "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["bicycle"]["1.0"]["pos_rmse_m"] < 0.05  # the baseline knows the car: its lag from the logs
    assert math.isfinite(result["horizons"]["1.0"]["pos_rmse_m"])


def test_plant_calibration_of_another_vehicle_is_refused_in_one_line(capsys) -> None:
    assert cli.main(["calibrate", "--vehicle", "f1tenth"]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1 and "--to-logs" in message
    assert cli.main(["simulate", "--vehicle", "tank", "--maneuver", "straight", "--out", "x.parquet"]) == 2
    assert "not a built-in vehicle (f1tenth, nigel)" in capsys.readouterr().err


def test_the_rl_environments_take_the_vehicle_and_its_inputs() -> None:
    import gymnasium

    from testbed.envs.dmc import load

    env = gymnasium.make("testbed/Nigel-v0", vehicle="f1tenth")
    np.testing.assert_array_equal(env.action_space.high, [F1TENTH.speed_max_mps, F1TENTH.steer_max_rad])
    observation, _ = env.reset(seed=0)
    for _ in range(30):
        observation, *_ = env.step(np.array([2.0, 0.0]))
    assert observation[3] > 1.5  # a speed command, held by the car's motor controller
    spec = load(vehicle="f1tenth").action_spec()
    assert spec.name == "speed_cmd,delta_cmd" and spec.minimum[0] == F1TENTH.speed_min_mps
    assert load().action_spec().name == "tau,delta_cmd"

"""The slip tire: its force law against the brush model's closed forms, the MuJoCo car against the analytic
single-track model with the same tires, low-speed and longitudinal behaviour, and the compiled substep loop
against the same arithmetic in Python."""

from __future__ import annotations

import itertools
import math

import mujoco
import numpy as np
import pytest
from scipy.optimize import fsolve

from testbed.car import slip_tires, vehicle
from testbed.car.spec import load_vehicle
from testbed.car.tire import TireParameters, fiala_force
from testbed.errors import ConfigError
from testbed.plants.calibration import cornering_at_speeds, fit_circle
from testbed.plants.registry import make_plant
from testbed.plants.tires import SpeedHold
from testbed.plants.tires import fiala_force as bicycle_fiala

G = 9.81


def textbook_fiala(alpha: float, c: float, mu: float, fz: float) -> float:
    """Fiala's lateral force, as printed in Pacejka's Tire and Vehicle Dynamics (opposing the slip)."""
    z, zs = math.tan(alpha), 3 * mu * fz / c
    if abs(z) >= zs:
        return -mu * fz * math.copysign(1.0, z)
    return -c * z + c**2 * abs(z) * z / (3 * mu * fz) - c**3 * z**3 / (27 * mu**2 * fz**2)


@pytest.mark.parametrize("alpha", [-0.6, -0.2, -0.01, 0.0, 0.003, 0.05, 0.3, 1.0])
def test_pure_cornering_is_fiala(alpha):
    fx, fy, _ = fiala_force(0.0, math.tan(alpha), 12.0, 30.0, 22.48, 0.4, 0.4)
    assert fx == 0.0
    assert fy == pytest.approx(textbook_fiala(alpha, 22.48, 0.4, 12.0), abs=1e-12)


def test_the_dynamic_bicycles_fiala_is_the_slip_tires_in_pure_cornering():
    """The MuJoCo car's tire law (``testbed.car.tire``) and the dynamic bicycle's (``testbed.plants.tires``) are two
    implementations of one curve: in pure cornering, at one friction, they give the same force."""
    alphas = np.linspace(-0.8, 0.8, 161)
    bicycle = bicycle_fiala(alphas, np.full_like(alphas, 22.48), 0.4 * 12.0)
    tire = [fiala_force(0.0, math.tan(a), 12.0, 30.0, 22.48, 0.4, 0.4)[1] for a in alphas]
    np.testing.assert_allclose(tire, bicycle, rtol=1e-12, atol=1e-12)


def test_force_law_slope_limits_and_ellipse():
    fz, c, mu_p, mu_s = 10.0, 20.0, 0.8, 0.6
    small = 1e-7
    assert fiala_force(small, 0.0, fz, 35.0, c, mu_p, mu_s)[0] / small == pytest.approx(-35.0, rel=1e-5)
    assert fiala_force(0.0, small, fz, 35.0, c, mu_p, mu_s)[1] / small == pytest.approx(-c, rel=1e-5)
    # continuous at the slide point, mu_s Fz beyond it; a peak above mu_s Fz before it
    slide = 3 * mu_p * fz / c
    below = fiala_force(0.0, slide * (1 - 1e-9), fz, 35.0, c, mu_p, mu_s)[1]
    assert -below == pytest.approx(mu_s * fz, rel=1e-6)
    assert -fiala_force(0.0, 5 * slide, fz, 35.0, c, mu_p, mu_s)[1] == pytest.approx(mu_s * fz)
    peak = max(-fiala_force(0.0, s, fz, 35.0, c, mu_p, mu_s)[1] for s in np.linspace(0, slide, 400))
    assert mu_s * fz < peak <= mu_p * fz
    # combined slip: braking takes lateral grip, the total stays inside the friction circle
    lateral_only = fiala_force(0.0, 0.2, fz, 35.0, c, mu_p, mu_p)[1]
    fx, fy, _ = fiala_force(0.1, 0.2, fz, 35.0, c, mu_p, mu_p)
    assert abs(fy) < abs(lateral_only) and math.hypot(fx, fy) <= mu_p * fz + 1e-12
    assert fiala_force(0.1, 0.2, 0.0, 35.0, c, mu_p, mu_p) == (0.0, 0.0, 0.0)


@pytest.mark.slow
def test_cornering_stiffness_does_not_grow_with_speed():
    results = cornering_at_speeds(make_plant("nigel-slip-fast"))
    for c in results:
        for axle in (c.front_npr, c.rear_npr):
            assert axle == pytest.approx(vehicle.CORNERING_STIFFNESS_NPRAD, rel=0.10)
    for axle in ("front_npr", "rear_npr"):
        assert 0.85 <= getattr(results[-1], axle) / getattr(results[0], axle) <= 1.15


def hold(plant, speed: float, delta: float, seconds: float) -> np.ndarray:
    """Drive at ``speed`` held by the PI foot with steering ``delta``; rows (t, x, y, v, omega, vy)."""
    foot = SpeedHold(plant, speed)
    state = plant.reset(v=speed)
    rows = []
    for _ in range(round(seconds / plant.control_period)):
        state = plant.step(foot(state.v), delta)
        rows.append((state.t, state.x, state.y, state.v, state.omega, state.vy))
    return np.array(rows)


def bicycle_circle(v: float, delta: float, mu: float) -> tuple[float, float]:
    """Steady circle of the single-track model with Nigel's Fiala tires at forward speed ``v``: the rear axle's
    radius and its sideslip (lateral over forward velocity)."""
    m, lf, lr = vehicle.MASS_KG, vehicle.CG_TO_FRONT_AXLE_M, vehicle.CG_TO_REAR_AXLE_M
    c = vehicle.CORNERING_STIFFNESS_NPRAD
    loads = m * G * lr / (lf + lr), m * G * lf / (lf + lr)

    def residual(x):
        vy, omega = x
        front = textbook_fiala(math.atan((vy + lf * omega) / v) - delta, c, mu, loads[0])
        rear = textbook_fiala(math.atan((vy - lr * omega) / v), c, mu, loads[1])
        return [front * math.cos(delta) + rear - m * v * omega, lf * front * math.cos(delta) - lr * rear]

    vy, omega = fsolve(residual, [0.0, v * math.tan(delta) / (lf + lr)], xtol=1e-13)
    vy_rear = vy - lr * omega
    return math.hypot(v, vy_rear) / omega, vy_rear / v


def double_track_circle(u: float, knuckles: tuple[float, float], front_share: float, mu: float) -> float:
    """Steady circle of the four-wheel (double-track) model at forward speed ``u`` with the front wheels at
    ``knuckles`` (left, right), rad: Nigel's mass, CG and track; per wheel the combined-slip Fiala tire with
    stiffness proportional to load; lateral load transfer m a_y h / t split between the axles as
    ``front_share``, and the longitudinal one m a_x h / L; the rear wheels driven by an open differential
    (equal drive force), the front ones rolling freely. Returns the rear axle's radius."""
    car = vehicle.NIGEL
    m, lf, length, track, h = car.mass_kg, car.cg_to_front_axle_m, car.wheelbase_m, car.track_m, car.cg_height_m
    lr = length - lf
    static = (m * G * lr / length, m * G * lf / length)
    wheels = ((lf, track / 2, knuckles[0], 0), (lf, -track / 2, knuckles[1], 0), (-lr, track / 2, 0.0, 1))
    wheels += ((-lr, -track / 2, 0.0, 1),)

    def residual(x):
        vy, omega, drive, *rear_slip = x
        lateral, longitudinal = m * u * omega * h / track, -m * omega * vy * h / length
        fx_body = fy_body = moment = 0.0
        rear = []
        for (xi, yi, steer, axle), sx in zip(wheels, (0.0, 0.0, *rear_slip), strict=True):
            share = front_share if axle == 0 else 1 - front_share
            fz = static[axle] / 2 - math.copysign(share * lateral, yi) + (0.5 if axle else -0.5) * longitudinal
            vx_w, vy_w = u - omega * yi, vy + omega * xi
            v_long = math.cos(steer) * vx_w + math.sin(steer) * vy_w
            v_lat = -math.sin(steer) * vx_w + math.cos(steer) * vy_w
            c = car.cornering_stiffness_nprad[axle] * fz / static[axle]
            fx, fy, _ = fiala_force(sx, v_lat / abs(v_long), fz, c, c, mu, mu)
            bx, by = fx * math.cos(steer) - fy * math.sin(steer), fx * math.sin(steer) + fy * math.cos(steer)
            fx_body, fy_body, moment = fx_body + bx, fy_body + by, moment + xi * by - yi * bx
            if axle:
                rear.append(fx)
        return [fx_body + m * omega * vy, fy_body - m * omega * u, moment, rear[0] - drive / 2, rear[1] - drive / 2]

    vy, omega, *_ = fsolve(residual, [-0.2, u * math.tan(knuckles[0]) / lr, 1.0, -0.05, -0.05], xtol=1e-12)
    return math.hypot(u, vy - lr * omega) / omega


@pytest.mark.slow
def test_steady_circle_against_the_single_and_the_double_track_model():
    """At mu = 1, 2 m/s, delta 0.15 the car runs 58 % wider than L / tan(delta) and 6.8 % wider than the
    single-track model with the same tires (the target was 5 %). The four-wheel model with the same tires, the
    car's Ackermann knuckle angles and its lateral load transfer holds the car's radius to 0.01 % (transfer split
    as the static loads) and 0.8 % (split equally): the single-track model's gap is the four wheels' physics (the
    inner wheels' larger slip on a concave tire curve under load transfer), not the tire. Lowering the CG from
    55 to 36 mm, less load transfer, brings the single-track gap to 3.1 %."""
    plant = make_plant("nigel-slip-fast", {"mu": 1.0})
    run = hold(plant, 2.0, 0.15, 20.0)
    steady = run[run[:, 0] > 10.0]
    radius = fit_circle(steady[:, 1:3])
    speed = float(steady[:, 3].mean())
    single, _ = bicycle_circle(speed, 0.15, 1.0)
    kinematic = vehicle.WHEELBASE_M / math.tan(0.15)
    assert radius == pytest.approx(single, rel=0.08)
    assert radius > single
    assert radius >= 1.2 * kinematic
    sensors = {plant.model.sensor(i).name: plant.model.sensor_adr[i] for i in range(plant.model.nsensor)}
    knuckles = tuple(float(plant.data.sensordata[sensors[f"knuckle_{side}_angle"]]) for side in ("left", "right"))
    car = vehicle.NIGEL
    static_share = 1 - car.cg_to_front_axle_m / car.wheelbase_m
    assert radius == pytest.approx(double_track_circle(speed, knuckles, static_share, 1.0), rel=0.005)
    assert radius == pytest.approx(double_track_circle(speed, knuckles, 0.5, 1.0), rel=0.015)


@pytest.mark.slow
def test_sideslip_grows_progressively_below_the_limit():
    plant = make_plant("nigel-slip-fast", {"mu": 0.4})
    limit = math.atan(0.9 * 0.4 * G * vehicle.WHEELBASE_M / 2.0**2)  # kinematic delta of 0.9 mu g
    slips = []
    for delta in np.arange(0.025, limit + 1e-9, 0.025):
        run = hold(plant, 2.0, float(delta), 12.0)
        steady = run[run[:, 0] > 8.0]
        slips.append(abs(float(np.mean(steady[:, 5] / steady[:, 3]))))
    assert len(slips) >= 2
    assert all(b / a <= 3.0 for a, b in itertools.pairwise(slips)), slips


@pytest.mark.slow
def test_rest_and_creep_are_still():
    plant = make_plant("nigel-slip")
    start = plant.reset()
    for _ in range(60 * 30):
        state = plant.step(0.0, 0.0)
    assert math.hypot(state.x - start.x, state.y - start.y) < 1e-3
    assert abs(state.theta - start.theta) < 1e-3
    tau = float(vehicle.NIGEL.speed_map().throttle(0.05))
    plant.reset(v=0.05)
    omegas = [plant.step(tau, 0.0).omega for _ in range(20 * 30)]
    assert float(np.sqrt(np.mean(np.square(omegas)))) < 1e-3


def rear_wheel_speed(plant) -> float:
    sensor = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_SENSOR, "rear_wheel_speed")
    return float(plant.data.sensordata[plant.model.sensor_adr[sensor]]) * vehicle.WHEEL_RADIUS_M


def test_launch_on_ice_spins_the_rear_wheels_and_braking_is_continuous():
    plant = make_plant("nigel-slip", {"mu": 0.2})
    plant.reset()
    slips = []
    for _ in range(30):
        state = plant.step(1.0, 0.0)
        surface = rear_wheel_speed(plant)
        slips.append((surface - state.v) / max(surface, abs(state.v), 1e-9))
    assert max(slips) > 0.1
    plant = make_plant("nigel-slip")
    plant.reset(v=0.267)
    speeds = [plant.step(-1.0, 0.0).v for _ in range(45)]
    assert min(speeds) < 0 < speeds[0]  # through v = 0 and into reverse
    steps = np.abs(np.diff(speeds))
    crossing = int(np.argmax(np.array(speeds) < 0))
    # no jump at v = 0: the step across it is no larger than the braking steps before it
    assert steps[crossing - 1] <= 1.05 * steps[: crossing - 1].max()


def test_same_spec_same_trajectory_and_state_is_in_mjdata():
    runs = []
    for _ in range(2):
        plant = make_plant("nigel-slip-fast")
        plant.reset()
        runs.append(np.array([plant.step(0.6, 0.2).as_array() for _ in range(90)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    # the tire state travels with MjData: a copy continues exactly as the original
    copy = mujoco.MjData(plant.model)
    mujoco.mj_copyData(copy, plant.model, plant.data)
    tires = slip_tires.SlipTires(
        plant.model, copy, TireParameters.of(vehicle.NIGEL, gravity_mps2=G), vehicle.WHEEL_RADIUS_M
    )
    tires.step(plant.model, 40)
    plant.tires.step(plant.model, 40)
    np.testing.assert_array_equal(copy.qpos, plant.data.qpos)
    np.testing.assert_array_equal(copy.userdata, plant.data.userdata)


def test_compiled_substeps_equal_the_python_loop():
    """The numba loop (``mj_step1``/``mj_step2`` by address) against the same kernel in Python between the
    bindings' ``mj_step1`` and ``mj_step2``: bit for bit."""
    plant = make_plant("nigel-slip-fast")
    plant.reset(v=1.0, delta=0.2)
    reference = mujoco.MjData(plant.model)
    mujoco.mj_copyData(reference, plant.model, plant.data)
    tires = plant.tires
    plant.data.ctrl[:] = reference.ctrl[:] = (0.7, 0.5)
    tires.step(plant.model, 200)
    args = (tires._bodies, tires._roots, tires._load_adr, tires._params)
    dt = float(plant.model.opt.timestep)
    for _ in range(200):
        mujoco.mj_step1(plant.model, reference)
        slip_tires._wheel_forces.py_func(
            dt,
            *args,
            reference.xpos,
            reference.xmat,
            reference.xipos,
            reference.cvel,
            reference.subtree_com,
            reference.sensordata,
            reference.userdata,
            reference.xfrc_applied,
        )
        mujoco.mj_step2(plant.model, reference)
    np.testing.assert_array_equal(reference.qpos, plant.data.qpos)
    np.testing.assert_array_equal(reference.qvel, plant.data.qvel)


def test_locked_differential_turns_both_rear_wheels_together():
    spool = vehicle.NIGEL.replace(differential="locked")
    speeds = {}
    for name, car in (("open", vehicle.NIGEL), ("locked", spool)):
        plant = make_plant("nigel-slip", vehicle=car)
        plant.reset()
        for _ in range(90):
            plant.step(1.0, 0.5)
        joints = [
            mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ("rear_left_spin", "rear_right_spin")
        ]
        left, right = (float(plant.data.qvel[plant.model.jnt_dofadr[j]]) for j in joints)
        speeds[name] = right / left
    assert speeds["open"] > 1.05  # the outer (right) wheel turns faster in a left turn
    assert speeds["locked"] == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize(
    ("field", "value"),
    [("slide_ratio", 1.5), ("slide_ratio", 0.0), ("relaxation_length_m", -0.01), ("tire_model", "magic")],
)
def test_bad_tire_fields_are_refused_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field.replace("tire_model", "model")):
        vehicle.NIGEL.replace(**{field: value})


def test_a_new_friction_keeps_the_sliding_share():
    slippery = load_vehicle("f1tenth").replace(mu=0.25)
    assert TireParameters.of(slippery, gravity_mps2=G).mu_slide == pytest.approx(0.25 * slippery.slide_ratio)

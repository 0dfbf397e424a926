"""Physics invariants and failure modes of the MuJoCo plant, and its agreement with the bicycle."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from testbed import InputError, KinematicBicyclePlant, MujocoPlant, NigelVariant, PhysicsDivergenceError, make_plant
from testbed.car import vehicle
from testbed.plants.calibration import fit_circle
from tests.support.plants import constant, drive


def test_zero_steer_drives_straight(nigel: MujocoPlant) -> None:
    """Full throttle, zero steer, 30 s (8 m): lateral drift under 1 mm, heading unchanged."""
    nigel.reset()
    states = drive(nigel, constant(1.0, 0.0, 30.0))
    assert states[-1, 0] > 7.5
    assert np.abs(states[:, 1]).max() < 1e-3
    assert np.abs(states[:, 2]).max() < 1e-4


def test_mirrored_steering_mirrors_the_path(nigel: MujocoPlant) -> None:
    t = np.arange(300) / 30.0
    inputs = np.column_stack([np.full_like(t, 0.7), 0.4 * np.sin(1.3 * t)])
    nigel.reset()
    left = drive(nigel, inputs)
    nigel.reset()
    right = drive(nigel, inputs * [1.0, -1.0])
    mirror = np.array([1.0, -1.0, -1.0, 1.0, -1.0, -1.0])  # x, y, theta, v, omega, delta
    np.testing.assert_allclose(right, left * mirror, atol=1e-7)
    assert np.abs(left[:, 1]).max() > 0.1, "the path must actually turn"


def test_car_at_rest_with_zero_throttle_stays_at_rest(nigel: MujocoPlant) -> None:
    nigel.reset(x=0.3, y=-0.2, theta=1.0)
    states = drive(nigel, constant(0.0, 0.0, 20.0))
    assert np.abs(states[:, :3] - [0.3, -0.2, 1.0]).max() < 1e-6
    assert np.abs(states[:, 3:5]).max() < 1e-6


def test_same_inputs_give_bit_identical_states() -> None:
    rng = np.random.default_rng(7)
    inputs = np.column_stack([rng.uniform(-0.2, 1.0, 200), rng.uniform(-0.6, 0.6, 200)])
    a, b = MujocoPlant(), MujocoPlant()
    first = drive(a, inputs)
    np.testing.assert_array_equal(first, drive(b, inputs))
    a.reset()
    np.testing.assert_array_equal(first, drive(a, inputs))


@pytest.mark.parametrize("bad", [(math.nan, 0.0), (0.5, math.inf), (-math.inf, math.nan)])
def test_non_finite_input_raises_and_keeps_the_state(nigel: MujocoPlant, bad: tuple[float, float]) -> None:
    nigel.reset()
    before = drive(nigel, constant(0.5, 0.1, 1.0))[-1]
    with pytest.raises(InputError, match="finite"):
        nigel.step(*bad)
    np.testing.assert_array_equal(nigel.state.as_array(), before)


def test_forced_divergence_raises() -> None:
    """A motor a million times too strong blows the simulation up within one control step."""
    plant = MujocoPlant(NigelVariant(motor_gain=1e6))
    with pytest.raises(PhysicsDivergenceError, match="diverged"):
        for _ in range(10):
            plant.step(1.0, 0.0)


def test_divergence_detected_even_after_mujoco_resets_itself(nigel: MujocoPlant) -> None:
    """MuJoCo resets the state on a bad acceleration; the plant must notice, not log the reset pose."""
    nigel.reset()
    drive(nigel, constant(0.5, 0.0, 1.0))
    nigel.data.qvel[0] = 1e12
    with pytest.raises(PhysicsDivergenceError):
        nigel.step(0.5, 0.0)


def test_inputs_saturate_like_the_actuators(nigel: MujocoPlant) -> None:
    nigel.reset()
    over = drive(nigel, constant(5.0, 3.0, 2.0))
    assert nigel.last_input == (1.0, vehicle.STEER_MAX_RAD)
    nigel.reset()
    limit = drive(nigel, constant(1.0, vehicle.STEER_MAX_RAD, 2.0))
    np.testing.assert_array_equal(over, limit)
    assert np.abs(over[:, 5]).max() <= vehicle.STEER_MAX_RAD + 1e-3


def test_steering_is_slew_limited(nigel: MujocoPlant) -> None:
    """A step command reaches the servo target at 5.51 rad/s: after one 1/30 s step the angle
    has moved at most 5.51/30 rad, and the full 0.5236 rad takes about 0.095 s."""
    nigel.reset()
    first = nigel.step(0.3, vehicle.STEER_MAX_RAD)
    assert 0.0 < first.delta <= vehicle.STEER_SLEW_RADPS / 30 + 1e-6
    states = drive(nigel, constant(0.3, vehicle.STEER_MAX_RAD, 0.3))
    assert states[-1, 5] == pytest.approx(vehicle.STEER_MAX_RAD, abs=3e-3)


def test_reset_to_pose_and_speed_starts_in_steady_motion(nigel: MujocoPlant) -> None:
    v0 = 0.2
    state = nigel.reset(x=1.0, y=2.0, theta=2.5, v=v0)
    assert (state.x, state.y, state.theta, state.t) == pytest.approx((1.0, 2.0, 2.5, 0.0), abs=1e-9)
    assert state.v == pytest.approx(v0, abs=1e-6)
    tau = float(vehicle.NIGEL.speed_map().throttle(v0))
    states = drive(nigel, constant(tau, 0.0, 1.0))
    assert np.abs(states[:, 3] - v0).max() < 0.01 * v0, "the wheels must start spinning at the car's speed"
    assert states[-1, 2] == pytest.approx(2.5, abs=1e-4)


def test_yaw_is_unwrapped_over_laps(nigel: MujocoPlant) -> None:
    nigel.reset()
    states = drive(nigel, constant(1.0, vehicle.STEER_MAX_RAD, 15.0))
    theta = states[:, 2]
    assert theta[-1] > 4 * math.pi
    assert np.all(np.diff(theta[30:]) > 0)


@pytest.mark.parametrize("delta", [0.1047, 0.3142, 0.5236])
def test_low_speed_skidpad_keeps_the_kinematic_radius_both_ways(nigel: MujocoPlant, delta: float) -> None:
    radii = []
    for sign in (1.0, -1.0):
        nigel.reset()
        states = drive(nigel, constant(0.2, sign * delta, 40.0))[600:]
        radii.append(fit_circle(states[:, :2]))
        assert np.sign(states[-1, 4]) == sign, "delta > 0 must turn left (counter-clockwise)"
    assert radii[0] == pytest.approx(radii[1], rel=1e-6)
    assert radii[0] == pytest.approx(vehicle.kinematic_radius(delta), rel=0.03)


def test_slows_down_in_tight_turns(nigel: MujocoPlant) -> None:
    """The front tires' lateral force leans back with the steering: at full lock the car is slower than straight,
    the more so the tighter the turn (0.02 % at 0.25 rad, 0.12 % at full lock at tau 0.5; the contact car's
    torsional scrub friction took 3 %, a slip tire has no spin moment)."""
    speeds = []
    for delta in (0.0, 0.25, vehicle.STEER_MAX_RAD):
        nigel.reset()
        speeds.append(drive(nigel, constant(0.5, delta, 8.0))[-30:, 3].mean())
    assert speeds[0] > speeds[1] > speeds[2]
    assert speeds[2] < 0.9995 * speeds[0]


def test_coasts_down_and_brakes(nigel: MujocoPlant) -> None:
    v0 = vehicle.SPEED_TABLE_MPS[-1]
    nigel.reset(v=v0)
    coast = drive(nigel, constant(0.0, 0.0, 2.0))
    stopped = int(np.argmax(coast[:, 3] <= 0.0))
    assert stopped > 0 and np.all(np.diff(coast[: stopped + 1, 3]) <= 1e-9), "coasting never speeds up"
    # once stopped, the tread deflection the drivetrain drag left in the rear tires unwinds: the car settles
    # back by that deflection (1.7 mm) and rests
    assert 0.0 < coast[stopped, 0] - coast[stopped:, 0].min() < 3e-3
    assert coast[0, 3] > 0.5 * v0, "released throttle coasts, it does not stop dead"
    assert abs(coast[-1, 3]) < 0.01 * v0
    nigel.reset(v=v0)
    brake = drive(nigel, constant(-1.0, 0.0, 2.0))
    stop = np.argmax(brake[:, 3] <= 0.0)
    assert 0 < stop and brake[stop, 0] < coast[-1, 0], "negative throttle stops the car"
    assert brake[stop, 0] < np.interp(-0.05 * v0, -coast[:, 3], coast[:, 0])
    assert brake[-1, 3] < 0, "held negative throttle then drives backwards"


def test_bicycle_agrees_with_mujoco_on_gentle_low_speed_skidpad(nigel: MujocoPlant) -> None:
    """tau = 0.3 (0.085 m/s), delta = 0.15 (radius 0.94 m) for 10 s: position within 4 % of the
    distance travelled, heading within 0.05 rad, speed within 4 % (measured: 2.7 %, 0.033 rad, 2.5 %;
    the MuJoCo car scrubs a little speed in the turn, which the kinematic bicycle cannot)."""
    bicycle = KinematicBicyclePlant()
    nigel.reset()
    inputs = constant(0.3, 0.15, 10.0)
    mj, kb = drive(nigel, inputs), drive(bicycle, inputs)
    distance = kb[-1, 3] * 10.0
    assert np.hypot(*(mj[:, :2] - kb[:, :2]).T).max() < 0.04 * distance
    assert np.abs(mj[:, 2] - kb[:, 2]).max() < 0.05
    assert np.abs(mj[60:, 3] / kb[60:, 3] - 1).max() < 0.04


def test_plant_registry_and_settings_from_strings() -> None:
    plant = make_plant("nigel", {"mu": "0.2", "tire": "sphere", "timestep": "0.001"})
    assert isinstance(plant, MujocoPlant)
    assert plant.settings.mu == 0.2 and plant.substeps == 33
    geom = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_GEOM, "rear_left_tire")
    assert plant.model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_SPHERE
    assert isinstance(make_plant("kinematic-bicycle", {"speed_lag_s": "0.2"}), KinematicBicyclePlant)


@pytest.mark.parametrize("name", ["nigel", "kinematic-bicycle", "dynamic-bicycle"])
def test_a_schedule_is_its_pieces_one_after_the_other(name: str) -> None:
    """advance_schedule integrates each piece exactly as advance would: the MuJoCo plant reads its sensors
    once, at the end, which must not change the dynamics (bit for bit); the clock is the sum of the pieces."""
    pieces = [(0.8, 0.3, 0.033), (0.8, -0.2, 0.0075), (0.4, -0.2, 0.041)]
    whole, parts = make_plant(name), make_plant(name)
    for plant in (whole, parts):
        plant.reset(v=0.5)
        for _ in range(30):
            plant.step(0.6, 0.25)
    for _ in range(20):
        end = whole.advance_schedule(pieces)
        for piece in pieces:
            last = parts.advance(*piece)
    assert end == last
    assert end.t == pytest.approx(1.0 + 20 * 0.0815, abs=1e-9)
    assert whole.last_input == (0.4, -0.2)


def test_advancing_one_control_period_is_a_step() -> None:
    stepped, advanced = MujocoPlant(), MujocoPlant()
    for plant in (stepped, advanced):
        plant.reset()
    for k in range(60):
        u = (0.7, 0.4 * math.sin(k / 7))
        a, b = stepped.step(*u), advanced.advance(*u, stepped.control_period)
    np.testing.assert_allclose(a.as_array(), b.as_array(), atol=1e-9)
    assert b.t == pytest.approx(a.t)


@pytest.mark.parametrize(
    ("pieces", "needle"),
    [([], "at least one"), ([(0.5, 0.0, 0.0)], "positive finite duration"), ([(0.5, math.nan, 0.01)], "finite")],
)
def test_bad_schedules_are_refused_and_keep_the_state(nigel: MujocoPlant, pieces: list, needle: str) -> None:
    nigel.reset()
    before = nigel.step(0.5, 0.1)
    with pytest.raises(InputError, match=needle):
        nigel.advance_schedule(pieces)
    with pytest.raises(InputError, match="finite force and slope"):
        nigel.advance(0.5, 0.0, 0.01, force_n=(math.inf, 0.0))
    assert nigel.state == before


def test_lateral_velocity_is_zero_without_slip_and_the_dynamic_bicycles_rear_tire_holds_the_turn() -> None:
    """vy is the rear-axle point's lateral velocity: 0 on the kinematic bicycle; on the dynamic bicycle in a steady
    turn, the rear slip angle atan2(vy, v) is what makes the rear tire carry its share of the centripetal force,
    F_r = -C alpha_r = m v omega l_f / L; on MuJoCo's car at walking pace it is small against v."""
    kinematic = make_plant("kinematic-bicycle")
    kinematic.reset(v=0.3)
    assert all(kinematic.step(0.8, 0.3).vy == 0.0 for _ in range(60))
    dynamic = make_plant("dynamic-bicycle", {"speed_lag_s": 0.1})
    dynamic.reset()
    for _ in range(600):
        state = dynamic.step(1.0, 0.2)
    s = dynamic.settings
    lf, length = s.cg_to_front_m, s.cg_to_front_m + s.cg_to_rear_m
    force = -s.rear_stiffness_nprad * math.atan2(state.vy, state.v)
    assert force == pytest.approx(s.mass_kg * state.v * state.omega * lf / length, rel=2e-3)
    assert state.vy < 0 < state.omega  # turning left, the rear slides out to the right
    nigel = make_plant("nigel")
    nigel.reset()
    states = [nigel.step(0.8, 0.3) for _ in range(150)]
    assert 0 < max(abs(st.vy) for st in states[60:]) < 0.05 * states[-1].v

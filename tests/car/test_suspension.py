"""The suspended-chassis variant against textbook physics: static sag m_s g / k, free oscillation at the
requested natural frequency with the requested damping ratio (log decrement), roll toward the outside of a
turn and squat under throttle as large as the quasi-static moment balance says; and the rigid default left
exactly as the model file makes it."""

from __future__ import annotations

import itertools
import math

import mujoco
import numpy as np
import pytest

from testbed import ConfigError, MujocoPlant, NigelVariant, load_model, make_plant
from testbed.car import vehicle
from testbed.car.rig import CarRig
from testbed.car.variant import SCENE_XML, SPRUNG_BODY, SUSPENSION_JOINTS, build_spec, model_hash
from tests.support.plants import constant, drive

HZ = 4.0
ZETA = 0.5
SUSPENDED = NigelVariant(suspension_hz=HZ, suspension_damping_ratio=ZETA)


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    index = mujoco.mj_name2id(model, kind, name)
    assert index >= 0, name
    return index


def _qpos_adr(model: mujoco.MjModel, joint: str) -> int:
    return int(model.jnt_qposadr[_id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def _stiffness(model: mujoco.MjModel, joint: str) -> float:
    return float(model.jnt_stiffness[_id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def _sprung(model: mujoco.MjModel) -> tuple[float, float]:
    """(mass, CG height above the roll and pitch axes) of the sprung body, from the compiled model."""
    body = _id(model, mujoco.mjtObj.mjOBJ_BODY, SPRUNG_BODY)
    joint = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "suspension_roll")
    return float(model.body_subtreemass[body]), float(model.body_ipos[body][2] - model.jnt_pos[joint][2])


def _body_in_frame(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Rotation of the sprung body relative to the unsprung frame, from the bodies' world orientations."""
    frame = data.xmat[_id(model, mujoco.mjtObj.mjOBJ_BODY, "chassis")].reshape(3, 3)
    body = data.xmat[_id(model, mujoco.mjtObj.mjOBJ_BODY, SPRUNG_BODY)].reshape(3, 3)
    return frame.T @ body


def test_suspended_car_keeps_mass_cg_and_yaw_inertia_and_names_its_parts() -> None:
    rigid, suspended = load_model(), load_model(SUSPENDED)
    assert suspended.nq == rigid.nq + 3 and suspended.nbody == rigid.nbody + 1
    for kind, count in ((mujoco.mjtObj.mjOBJ_BODY, "nbody"), (mujoco.mjtObj.mjOBJ_JOINT, "njnt")):
        first = 1 if kind == mujoco.mjtObj.mjOBJ_BODY else 0
        assert all(mujoco.mj_id2name(suspended, kind, i) for i in range(first, getattr(suspended, count)))
    for name in ("chassis_body", "sensor_tower"):  # the visible body rides on the springs
        geom = _id(suspended, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert suspended.geom_bodyid[geom] == _id(suspended, mujoco.mjtObj.mjOBJ_BODY, SPRUNG_BODY)

    def whole_car(model: mujoco.MjModel) -> tuple[float, np.ndarray, float]:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        chassis = _id(model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
        cg = data.subtree_com[chassis].copy()
        yaw = 0.0
        for b in range(chassis, model.nbody):
            rot = data.ximat[b].reshape(3, 3)
            r = data.xipos[b] - cg
            yaw += (rot @ np.diag(model.body_inertia[b]) @ rot.T)[2, 2] + model.body_mass[b] * (r[0] ** 2 + r[1] ** 2)
        return float(model.body_subtreemass[chassis]), cg, yaw

    mass, cg, yaw = whole_car(suspended)
    mass0, cg0, yaw0 = whole_car(rigid)
    assert mass == pytest.approx(vehicle.MASS_KG, abs=1e-9) and mass == pytest.approx(mass0, abs=1e-12)
    np.testing.assert_allclose(cg, cg0, atol=1e-12)
    assert yaw == pytest.approx(yaw0, rel=1e-12)


def test_static_sag_is_the_sprung_weight_over_the_spring_stiffness() -> None:
    """At rest the heave spring is compressed by m_s g / k from its free length (``springref``), which for
    a natural frequency f is g / (2 pi f)^2 = 15.5 mm at 4 Hz; the preload puts that rest position at the
    rigid car's ride height (heave 0)."""
    plant = MujocoPlant(SUSPENDED)
    model, data = plant.model, plant.data
    plant.reset()
    drive(plant, constant(0.0, 0.0, 1.5))
    adr = _qpos_adr(model, "suspension_heave")
    sag = float(model.qpos_spring[adr] - data.qpos[adr])
    mass, _ = _sprung(model)
    gravity = -float(model.opt.gravity[2])
    assert sag == pytest.approx(mass * gravity / _stiffness(model, "suspension_heave"), rel=1e-4)
    assert sag == pytest.approx(gravity / (2 * math.pi * HZ) ** 2, rel=1e-9 + 1e-4)
    assert abs(data.qpos[adr]) < 1e-6


def _ring(model: mujoco.MjModel, joint: str, offset: float, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, q): joint ``joint`` of the car at rest, released from ``offset`` off its rest position, minus the
    same joint left at rest, sampled every physics step."""
    data = mujoco.MjData(model)
    on_floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "chassis_free") >= 0
    rig = CarRig(model) if on_floor else None
    adr = _qpos_adr(model, joint)
    n = round(seconds / model.opt.timestep)
    runs = []
    for start in (offset, 0.0):
        if rig is None:
            mujoco.mj_resetData(model, data)
        else:
            rig.place(model, data, x=0.0, y=0.0, theta=0.0, v=0.0, delta=0.0)
        data.qpos[adr] += start
        q = np.empty(n)
        for i in range(n):
            mujoco.mj_step(model, data)
            q[i] = data.qpos[adr]
        runs.append(q)
    return np.arange(1, n + 1) * model.opt.timestep, runs[0] - runs[1]


def _natural_frequency_and_damping(t: np.ndarray, q: np.ndarray, floor: float) -> tuple[float, float]:
    """(natural frequency Hz, damping ratio) of a damped free oscillation q(t), from the half-cycles whose
    extremum exceeds ``floor``: x'' + 2 zeta w x' + w^2 x = 0 crosses zero every half damped period
    pi / (w sqrt(1 - zeta^2)), and successive extrema shrink by the log decrement
    Lambda = pi zeta / sqrt(1 - zeta^2), so zeta = Lambda / sqrt(pi^2 + Lambda^2)."""
    flips = np.flatnonzero(np.sign(q[:-1]) != np.sign(q[1:]))
    extrema = np.array([np.abs(q[a : b + 1]).max() for a, b in itertools.pairwise(flips)])
    keep = int(np.argmax(extrema < floor)) if (extrema < floor).any() else len(extrema)
    assert keep >= 3, f"the chassis must ring (under-damped); half-cycles above {floor}: {keep}"
    flips = flips[: keep + 1]
    crossings = t[flips] - q[flips] * (t[flips + 1] - t[flips]) / (q[flips + 1] - q[flips])
    damped_hz = 1.0 / (2.0 * np.diff(crossings).mean())
    decrement = float(np.log(extrema[: keep - 1] / extrema[1:keep]).mean())
    zeta = decrement / math.hypot(math.pi, decrement)
    return damped_hz / math.sqrt(1 - zeta**2), zeta


@pytest.mark.parametrize("zeta", [ZETA, 0.1])
def test_chassis_released_on_its_tires_bounces_at_the_requested_frequency_and_damping(zeta: float) -> None:
    """Heave of the car standing on the floor, the sprung body dropped 3 mm from rest. The tires (about
    60 times stiffer than the 4 Hz springs) and the light frame on them may shift the frequency by under
    1 %."""
    model = load_model(NigelVariant(suspension_hz=HZ, suspension_damping_ratio=zeta))
    t, q = _ring(model, "suspension_heave", -0.003, 1.5)
    natural_hz, measured_zeta = _natural_frequency_and_damping(t, q, floor=1e-6)
    assert natural_hz == pytest.approx(HZ, rel=0.015)
    assert measured_zeta == pytest.approx(zeta, abs=0.015)
    # never outside the linear oscillator's decay envelope: no lasting bounce, no growth
    envelope = 0.003 / math.sqrt(1 - zeta**2) * np.exp(-zeta * 2 * math.pi * HZ * t)
    assert (np.abs(q) <= 1.1 * envelope + 1e-7).all()


@pytest.mark.parametrize(
    ("joint", "offset"), [("suspension_heave", -0.003), ("suspension_roll", 0.03), ("suspension_pitch", 0.03)]
)
def test_each_mode_on_a_fixed_frame_rings_at_the_requested_frequency_and_damping(joint: str, offset: float) -> None:
    """The definition of the suspension frequency: the sprung body on its springs with the frame held still
    (free joint removed), each mode a one-degree-of-freedom damped oscillator, gravity included. Integrated
    with RK4, so that what is measured is the model's stiffness and damping: the car's first-order
    integrator at 1.67 ms reads the same oscillator 1 % slower (its error, which falls with the timestep)."""
    spec = build_spec(SUSPENDED)
    spec.delete(spec.joint("chassis_free"))
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    model = spec.compile()
    t, q = _ring(model, joint, offset, 1.0)
    natural_hz, zeta = _natural_frequency_and_damping(t, q, floor=1e-4 * abs(offset))
    assert natural_hz == pytest.approx(HZ, rel=1e-3)
    assert zeta == pytest.approx(ZETA, abs=1e-3)


@pytest.mark.parametrize("delta", [vehicle.STEER_MAX_RAD, -vehicle.STEER_MAX_RAD])
def test_chassis_rolls_toward_the_outside_of_a_turn(delta: float) -> None:
    """Steady full-lock skidpad at full throttle: the centripetal acceleration a_y = v omega at the sprung
    CG, h above the roll axis, leans the body outward by phi = m_s a_y h / (k_roll - m_s g h) (the
    spring's moment against the lateral inertial moment and gravity's on the leaning body)."""
    plant = MujocoPlant(SUSPENDED)
    model, data = plant.model, plant.data
    plant.reset()
    states = drive(plant, constant(1.0, delta, 6.0))
    v, omega = states[-30:, 3].mean(), states[-30:, 4].mean()
    mass, height = _sprung(model)
    gravity = -float(model.opt.gravity[2])
    expected = mass * v * omega * height / (_stiffness(model, "suspension_roll") - mass * gravity * height)
    lean = -_body_in_frame(model, data)[1, 2]  # the body's up axis toward the frame's right (-y) is > 0
    assert math.copysign(1.0, lean) == math.copysign(1.0, omega)  # a left turn leans right: outward
    assert lean == pytest.approx(expected, rel=0.05)
    assert abs(lean) > 1e-3  # about 0.2 degrees at 0.27 m/s on a 0.25 m circle


def test_chassis_squats_under_throttle_and_dives_under_braking() -> None:
    """A throttle step from rest pitches the nose up, a full brake pitches it down, each by about the
    quasi-static m_s a h / (k_pitch - m_s g h) at the peak acceleration a; the pitch then settles
    without bouncing."""
    plant = MujocoPlant(SUSPENDED)
    model, data = plant.model, plant.data
    mass, height = _sprung(model)
    gravity = -float(model.opt.gravity[2])
    per_acceleration = mass * height / (_stiffness(model, "suspension_pitch") - mass * gravity * height)
    plant.reset()
    speed, nose_up = [0.0], []
    for tau in [1.0] * 60 + [-1.0] * 30:
        speed.append(plant.step(tau, 0.0).v)
        nose_up.append(_body_in_frame(model, data)[2, 0])  # the body's forward axis, its frame-z part
    acceleration = np.diff(speed) / plant.control_period
    nose_up = np.array(nose_up)
    squat, dive = nose_up[:60], nose_up[60:]
    assert squat.max() > 5e-3 and squat.min() > -0.01 * squat.max()
    assert squat.max() == pytest.approx(per_acceleration * acceleration[:60].max(), rel=0.25)
    assert abs(squat[-1]) < 0.05 * squat.max()  # settled at the steady speed
    assert dive.min() < -0.5 * squat.max()
    assert dive.min() == pytest.approx(per_acceleration * acceleration[60:].min(), rel=0.25)


@pytest.mark.parametrize("tau", [0.2, 0.6, 1.0])
def test_straight_line_speed_stays_within_3_percent_of_the_rigid_car(tau: float) -> None:
    speeds = []
    for plant in (make_plant("nigel"), make_plant("nigel-suspended")):
        states = drive(plant, constant(tau, 0.0, 3.0))
        speeds.append(states[-15:, 3].mean())
        assert np.ptp(states[-15:, 3]) < 1e-3 * speeds[-1]  # steady, not bouncing
    assert speeds[1] == pytest.approx(speeds[0], rel=0.03)
    assert speeds[1] == pytest.approx(vehicle.SPEED_TABLE_MPS[round(tau * 10) - 1], rel=0.03)


def test_rigid_default_is_the_model_file_exactly() -> None:
    """With suspension_hz 0 the other suspension fields are ignored: the car (on MuJoCo's contact friction,
    the file's own tires; the slip tires are an edit of it) steps bit for bit like the model compiled straight
    from models/scene.xml (at the variant's exact divisor of the control period, which the file rounds to 17
    digits), and its model hash is the contact car's."""
    fields = {"suspension_damping_ratio": 0.9, "suspension_travel_m": 0.02, "tire_model": "contact"}
    rigid = NigelVariant(suspension_hz=0.0, **fields)
    assert model_hash(load_model(rigid)) == model_hash(load_model(NigelVariant(tire_model="contact")))
    assert model_hash(load_model(NigelVariant(suspension_hz=0.0, suspension_damping_ratio=0.9))) == model_hash(
        load_model(NigelVariant())
    )
    from_file = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    from_file.opt.timestep = rigid.physics_timestep
    inputs = np.vstack([constant(0.8, 0.25, 1.0), constant(0.3, -0.4, 1.0)])
    runs = []
    for model in (load_model(rigid), from_file):
        data = mujoco.MjData(model)
        rig = CarRig(model)
        rig.place(model, data, x=0.2, y=-0.1, theta=0.3, v=0.1, delta=0.1)
        qpos = []
        for tau, delta_cmd in inputs:
            rig.apply(data, tau, delta_cmd, rigid.control_period)
            mujoco.mj_step(model, data, nstep=rigid.substeps)
            qpos.append(data.qpos.copy())
        runs.append(np.array(qpos))
    assert runs[0].shape == runs[1].shape
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not any(mujoco.mj_name2id(load_model(rigid), mujoco.mjtObj.mjOBJ_JOINT, j) >= 0 for j in SUSPENSION_JOINTS)


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"suspension_hz": -1.0}, "suspension_hz"),
        ({"suspension_hz": math.nan}, "suspension_hz"),
        ({"suspension_hz": 100.0}, "suspension_hz"),
        ({"suspension_hz": 4.0, "timestep": 0.02}, "suspension_hz"),
        ({"suspension_damping_ratio": 0.0}, "suspension_damping_ratio"),
        ({"suspension_travel_m": 0.0}, "suspension_travel_m"),
        ({"suspension_travel_m": 0.05}, "suspension_travel_m"),
        ({"suspension_hz": 4.0, "mass_kg": 0.3}, "mass_kg"),
    ],
)
def test_bad_suspension_fields_are_refused_by_name(fields: dict, named: str) -> None:
    with pytest.raises(ConfigError, match=named):
        NigelVariant(**fields)

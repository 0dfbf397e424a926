"""Another vehicle's MuJoCo car: the Nigel model reshaped to a ``VehicleSpec`` with ``mujoco.MjSpec``.

``models/nigel.xml`` is the template: its bodies, joints, actuators and sensors (and so ``CarRig``) are every
car's. ``reshape`` moves the axles and wheels to the spec's wheelbase, track and wheel radius, scales the
wheels' mass and inertia with their size, gives the chassis the mass, centre of gravity and yaw inertia that
make the whole car's the spec's, fits the Ackermann linkage to the new geometry, sets the servo's range and
slew rate, and replaces the drive: all-wheel drive spreads the differential over four wheels, and a speed
car's motor becomes its motor controller, a velocity servo on the wheels with the spec's lag and
acceleration limit (force = m r (speed_cmd - r w) / lag, clipped to m r accel_max). Nigel itself is never
reshaped: its model is the template as calibrated (``models/README.md``).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.errors import ConfigError

WHEEL_BODIES = ("rear_left_wheel", "rear_right_wheel", "front_left_wheel", "front_right_wheel")
KNUCKLE_BODIES = ("front_left_knuckle", "front_right_knuckle")
SPIN_JOINTS = ("rear_left_spin", "rear_right_spin", "front_left_spin", "front_right_spin")
DIFFERENTIAL = "rear_differential"
"""The drive tendon's name (kept for an all-wheel drive, whose tendon spans all four wheels)."""


def ackermann_polycoef(wheelbase: float, track: float, steer_max: float) -> np.ndarray:
    """Coefficients (c0 .. c4, c0 = 0) of the quartic knuckle_left(d) = sum c_i d^i fitted by least squares to
    the exact Ackermann angle over |d| <= ``steer_max`` (Chebyshev nodes); the right knuckle's are
    (0, c1, -c2, c3, -c4)."""
    d = steer_max * np.cos(np.linspace(0.0, math.pi, 201))
    t = np.tan(d)
    exact = np.arctan2(2 * wheelbase * t, 2 * wheelbase - track * t)
    basis = np.column_stack([d, d**2, d**3, d**4])
    coef, *_ = np.linalg.lstsq(basis, exact, rcond=None)
    return np.concatenate([[0.0], coef])


def reshape(spec: mujoco.MjSpec, car: VehicleSpec) -> None:
    """Reshape the Nigel template ``spec`` (the scene, not compiled) into ``car`` (module docstring).

    Raises:
        ConfigError: the car's mass or yaw inertia is less than its wheels, knuckles and steering link take (their
            masses scale with the wheel radius cubed), naming the field, what the parts take and what the car has.
    """
    length, half_track, radius = car.wheelbase_m, car.track_m / 2, car.wheel_radius_m
    size = radius / NIGEL.wheel_radius_m
    chassis = spec.body("chassis")
    chassis.pos = [0.0, 0.0, radius]
    positions = {
        "rear_left_wheel": (0.0, half_track),
        "rear_right_wheel": (0.0, -half_track),
        "front_left_knuckle": (length, half_track),
        "front_right_knuckle": (length, -half_track),
        "steering_link": (length, 0.0),
    }
    for name, (x, y) in positions.items():
        spec.body(name).pos = [x, y, 0.0]
    for name in WHEEL_BODIES:
        body = spec.body(name)
        body.mass = body.mass * size**3
        body.inertia = [i * size**5 for i in body.inertia]
    seat = {"front_left_wheel": "front_left_knuckle", "front_right_wheel": "front_right_knuckle"}
    parts = []  # (mass, x, y, yaw inertia) of everything but the chassis
    for name in (*WHEEL_BODIES, *KNUCKLE_BODIES, "steering_link"):
        body = spec.body(name)
        x, y = positions[seat.get(name, name)]
        parts.append((body.mass, x, y, body.inertia[2]))

    mass = car.mass_kg - sum(p[0] for p in parts)
    cg_x, cg_z = car.cg_to_rear_axle_m, car.cg_height_m - radius
    x_c = (car.mass_kg * cg_x - sum(m * x for m, x, _, _ in parts)) / mass
    z_c = car.mass_kg * cg_z / mass
    yaw = car.yaw_inertia_kgm2 - sum(m * ((x - cg_x) ** 2 + y**2) + i for m, x, y, i in parts)
    yaw -= mass * (x_c - cg_x) ** 2
    parts_mass = car.mass_kg - mass
    if mass <= 0:
        raise ConfigError(
            f"vehicle {car.name}: 'mass_kg' {car.mass_kg:g} kg is no more than its wheels, knuckles and steering "
            f"link weigh ({parts_mass:.3g} kg at a wheel radius of {radius:g} m); give the whole car's mass"
        )
    if yaw <= 0:
        raise ConfigError(
            f"vehicle {car.name}: 'yaw_inertia_kgm2' {car.yaw_inertia_kgm2:g} kg m² is no more than its wheels, "
            f"knuckles and steering link take about its CG ({car.yaw_inertia_kgm2 - yaw:.3g} kg m²); give the whole "
            "car's yaw inertia"
        )
    old = np.array(chassis.inertia)
    chassis.mass = mass
    chassis.ipos = [x_c, 0.0, z_c]
    chassis.inertia = old * (yaw / old[2])
    _shape_body(spec, car)
    for name in ("rear_left_tire", "rear_right_tire", "front_left_tire", "front_right_tire"):
        spec.geom(name).size = [radius, car.tire_width_m / 2, radius]

    coef = ackermann_polycoef(length, car.track_m, car.steer_max_rad)
    spec.equality("ackermann_left").data[:5] = coef
    spec.equality("ackermann_right").data[:5] = coef * np.array([0.0, 1.0, -1.0, 1.0, -1.0])
    servo = spec.actuator("steering_servo")
    servo.ctrlrange = [-car.steer_slew_radps, car.steer_slew_radps]
    servo.actrange = [-car.steer_max_rad, car.steer_max_rad]
    if car.wheels == "all":
        _drive_all_wheels(spec)
    if car.actuation == "speed":
        _speed_controller(spec, car)


def _shape_body(spec: mujoco.MjSpec, car: VehicleSpec) -> None:
    """The visible chassis (plate, body, sensor tower) and the CG marker, sized to the spec's body."""
    length, width, height = car.body_size_m
    scale = np.array([length, width, height]) / np.array(NIGEL.body_size_m)
    middle = car.wheelbase_m / 2
    for name in ("chassis_plate", "chassis_body", "sensor_tower"):
        geom = spec.geom(name)
        geom.pos = [middle + (geom.pos[0] - NIGEL.wheelbase_m / 2) * scale[0], 0.0, geom.pos[2] * scale[2]]
        if geom.type == mujoco.mjtGeom.mjGEOM_BOX:
            geom.size = [geom.size[0] * scale[0], geom.size[1] * scale[1], geom.size[2] * scale[2]]
        else:
            geom.size = [geom.size[0] * scale[1], geom.size[1] * scale[2], 0.0]
    spec.site("cg_marker").pos = [car.cg_to_rear_axle_m, 0.0, car.cg_height_m - car.wheel_radius_m]


def _drive_all_wheels(spec: mujoco.MjSpec) -> None:
    """The differential tendon over all four spin joints (0.25 each: its velocity is the mean wheel speed)."""
    spec.delete(spec.tendon(DIFFERENTIAL))
    tendon = spec.add_tendon(name=DIFFERENTIAL)
    for joint in SPIN_JOINTS:
        tendon.wrap_joint(joint, 0.25)


def _speed_controller(spec: mujoco.MjSpec, car: VehicleSpec) -> None:
    """The drive motor as the motor controller of a speed car (module docstring): ctrl is speed_cmd, m/s."""
    motor = spec.actuator("drive_motor")
    radius = car.wheel_radius_m
    gain = car.mass_kg * radius / car.speed_lag_s
    motor.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    motor.gainprm[:3] = [gain, 0.0, 0.0]
    motor.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    motor.biasprm[:3] = [0.0, 0.0, -gain * radius]
    motor.ctrlrange = [car.speed_min_mps, car.speed_max_mps]
    if math.isfinite(car.accel_max_mps2):
        limit = car.mass_kg * radius * car.accel_max_mps2
        motor.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        motor.forcerange = [-limit, limit]

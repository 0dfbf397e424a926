"""The one loader of the Nigel MJCF model, its variants built in code, and named sensor readout.

``models/nigel.xml`` is the car, ``models/scene.xml`` the car on a floor. Variants (friction, mass,
timestep, tire shape, motor constants, a suspended chassis) are made by editing an ``mujoco.MjSpec`` of
the scene, never by copying XML. ``CarRig`` resolves the sensor addresses once, so nothing outside
this module and ``plant.py`` indexes ``sensordata`` or ``qpos``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from testbed import vehicle
from testbed.errors import ConfigError

MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
"""Folder holding ``nigel.xml`` and ``scene.xml``."""
CAR_XML = MODELS_DIR / "nigel.xml"
SCENE_XML = MODELS_DIR / "scene.xml"

TIRE_GEOMS = ("rear_left_tire", "rear_right_tire", "front_left_tire", "front_right_tire")
TIRE_SHAPES = ("ellipsoid", "sphere", "cylinder")

SUSPENSION_FIELDS = ("suspension_hz", "suspension_damping_ratio", "suspension_travel_m")
"""The variant fields of the suspended chassis; with ``suspension_hz`` 0 none of them reaches the model."""
SPRUNG_BODY = "sprung_chassis"
"""Name of the sprung body of a suspended variant (a child of the unsprung frame ``chassis``)."""
SUSPENSION_JOINTS = ("suspension_heave", "suspension_roll", "suspension_pitch")
"""The sprung body's joints: a slide along the frame's z, then hinges about its x (roll) and y (pitch)."""
FRAME_MASS_KG = 0.2
"""Of the rigid chassis' mass, what stays on the unsprung frame (axles, hubs, suspension arms), kg."""
_MIN_STEPS_PER_SUSPENSION_PERIOD = 20


@dataclasses.dataclass(frozen=True, kw_only=True)
class NigelVariant:
    """A variant of the Nigel model; the defaults are the calibrated car of DESIGN.md §2.

    Attributes:
        mu: sliding friction of tires and floor (MuJoCo takes the larger of the two), [-].
        scrub_m: torsional (contact-patch scrub) friction of tires and floor, m.
        mass_kg: total mass; the chassis' mass and inertia are scaled, wheels are kept, kg.
        timestep: requested physics timestep, s; the plant uses the nearest exact divisor of its
            control period (see ``substeps``).
        control_rate_hz: control (and logging) rate of the plant, Hz.
        tire: tire geom shape, one of ``TIRE_SHAPES``.
        tire_width_m: tire width (ellipsoid and cylinder), m.
        motor_gain: stall torque g of the drive motor at full throttle, on the differential, N m.
        motor_emf_damping: back-EMF damping b_m (acts in proportion to throttle), N m s/rad.
        motor_drag: drivetrain damping b_0 (acts always), N m s/rad.
        suspension_hz: natural frequency of the sprung chassis in heave, roll and pitch, Hz; 0 (the
            default) is the rigid car. Above 0 the chassis is split into an unsprung frame (free joint,
            wheels, steering, the rear-axle site) and a sprung body on a heave slide and roll and
            pitch hinges (models/README.md, "Suspended chassis").
        suspension_damping_ratio: damping ratio of each of the three suspension modes, [-].
        suspension_travel_m: heave travel each way from the rest position, m; the roll and pitch
            ranges are the angles that move a wheel corner by as much.
    """

    mu: float = vehicle.FRICTION_MU
    scrub_m: float = 0.002
    mass_kg: float = vehicle.MASS_KG
    timestep: float = 1.0 / 600.0
    control_rate_hz: float = 30.0
    tire: str = "ellipsoid"
    tire_width_m: float = 0.025
    motor_gain: float = 0.2406
    motor_emf_damping: float = 0.002213
    motor_drag: float = 0.02694
    suspension_hz: float = 0.0
    suspension_damping_ratio: float = 0.5
    suspension_travel_m: float = 0.01

    def __post_init__(self) -> None:
        positive = (
            "mu",
            "mass_kg",
            "timestep",
            "control_rate_hz",
            "tire_width_m",
            "motor_gain",
            "suspension_damping_ratio",
            "suspension_travel_m",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"variant field {name!r} must be a positive number, got {value!r}")
        for name in ("scrub_m", "motor_emf_damping", "motor_drag", "suspension_hz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"variant field {name!r} must be a number >= 0, got {value!r}")
        if self.tire not in TIRE_SHAPES:
            raise ConfigError(f"variant field 'tire' must be one of {', '.join(TIRE_SHAPES)}, got {self.tire!r}")
        if self.mass_kg <= _wheel_assembly_mass():
            raise ConfigError(
                f"variant field 'mass_kg' must exceed the wheels' and knuckles' {_wheel_assembly_mass():.3f} kg, "
                f"got {self.mass_kg}"
            )
        if self.timestep > self.control_period:
            raise ConfigError(
                f"variant field 'timestep' ({self.timestep} s) must not exceed the control period "
                f"{self.control_period:.6g} s"
            )
        self._check_suspension()

    def _check_suspension(self) -> None:
        if self.suspension_travel_m > vehicle.WHEEL_RADIUS_M:
            raise ConfigError(
                f"variant field 'suspension_travel_m' must not exceed the wheel radius {vehicle.WHEEL_RADIUS_M} m, "
                f"got {self.suspension_travel_m}"
            )
        if self.suspension_hz == 0:
            return
        highest = 1.0 / (_MIN_STEPS_PER_SUSPENSION_PERIOD * self.physics_timestep)
        if self.suspension_hz > highest:
            raise ConfigError(
                f"variant field 'suspension_hz' must be 0 (rigid) or at most {highest:.4g} Hz "
                f"({_MIN_STEPS_PER_SUSPENSION_PERIOD} physics steps of {self.physics_timestep:.4g} s per period), "
                f"got {self.suspension_hz}; use a smaller timestep for a stiffer suspension"
            )
        unsprung = _wheel_assembly_mass() + FRAME_MASS_KG
        if self.mass_kg <= unsprung:
            raise ConfigError(
                f"variant field 'mass_kg' must exceed the unsprung {unsprung:.3f} kg (wheels, knuckles and "
                f"frame) for a suspended chassis, got {self.mass_kg}"
            )

    @property
    def control_period(self) -> float:
        """Control period 1 / control_rate_hz, s."""
        return 1.0 / self.control_rate_hz

    @property
    def substeps(self) -> int:
        """Physics steps per control step: round(control period / timestep), at least 1."""
        return max(1, round(self.control_period / self.timestep))

    @property
    def physics_timestep(self) -> float:
        """The timestep actually used: control period / substeps, s."""
        return self.control_period / self.substeps

    def to_dict(self) -> dict[str, Any]:
        """The variant's fields, JSON-ready."""
        return dataclasses.asdict(self)


def _wheel_assembly_mass() -> float:
    return 4 * 0.04 + 2 * 0.01 + 0.001


def build_spec(variant: NigelVariant | None = None) -> mujoco.MjSpec:
    """The scene's ``MjSpec`` with ``variant`` applied (not compiled)."""
    variant = variant or NigelVariant()
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.option.timestep = variant.physics_timestep

    for name in (*TIRE_GEOMS, "floor"):
        geom = spec.geom(name)
        geom.friction = [variant.mu, variant.scrub_m, 0.0]
    radius = vehicle.WHEEL_RADIUS_M
    half_width = variant.tire_width_m / 2
    for name in TIRE_GEOMS:
        geom = spec.geom(name)
        if variant.tire == "ellipsoid":
            geom.type = mujoco.mjtGeom.mjGEOM_ELLIPSOID
            geom.size = [radius, half_width, radius]
        elif variant.tire == "sphere":
            geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
            geom.size = [radius, 0.0, 0.0]
        else:  # cylinder, its axis turned from z onto the wheel's y axis
            geom.type = mujoco.mjtGeom.mjGEOM_CYLINDER
            geom.size = [radius, half_width, 0.0]
            geom.quat = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]

    chassis = spec.body("chassis")
    default_chassis_mass = chassis.mass
    chassis_mass = variant.mass_kg - (vehicle.MASS_KG - default_chassis_mass)
    scale = chassis_mass / default_chassis_mass
    chassis.mass = chassis_mass
    chassis.inertia = [i * scale for i in chassis.inertia]

    motor = spec.actuator("drive_motor")
    motor.gainprm[0] = variant.motor_gain
    motor.gainprm[2] = -variant.motor_emf_damping
    motor.biasprm[2] = -variant.motor_drag
    if variant.suspension_hz > 0:
        _suspend_chassis(spec, variant)
    return spec


def _suspend_chassis(spec: mujoco.MjSpec, variant: NigelVariant) -> None:
    """Split ``chassis`` into the unsprung frame and a sprung body on heave, roll and pitch springs.

    Both parts keep the chassis' CG and share its inertia in proportion to their masses, so at rest the
    car's mass, CG and inertia are those of the rigid car. Each mode's stiffness and damping follow
    from its inertia M (sprung mass; roll and pitch inertia about the hinge axes, which run through the
    point at axle height below the sprung CG): k = M w^2, c = 2 zeta M w, w = 2 pi suspension_hz; the
    hinges add m_s g h to k for gravity's toppling moment about an axis h below the CG. The heave
    spring is preloaded (``springref`` = m_s g / k), so the body rests at the rigid car's ride height.
    """
    frame = spec.body("chassis")
    chassis_mass = frame.mass
    cg = np.array(frame.ipos)
    inertia = np.array(frame.inertia)  # principal, about the CG, in the chassis frame's axes
    sprung_mass = chassis_mass - FRAME_MASS_KG
    sprung_inertia = inertia * (sprung_mass / chassis_mass)
    frame.mass = FRAME_MASS_KG
    frame.inertia = inertia * (FRAME_MASS_KG / chassis_mass)
    body = frame.add_body(name=SPRUNG_BODY, childclass=frame.childclass)
    body.explicitinertial = True
    body.mass = sprung_mass
    body.ipos = cg
    body.inertia = sprung_inertia

    gravity = -float(spec.option.gravity[2])
    w = 2 * math.pi * variant.suspension_hz
    zeta = variant.suspension_damping_ratio
    travel = variant.suspension_travel_m
    pivot = [cg[0], 0.0, 0.0]  # roll and pitch axes: at axle height, below the sprung CG
    height = cg[2]  # of the sprung CG above those axes, m
    limited = mujoco.mjtLimited.mjLIMITED_TRUE
    k_heave = sprung_mass * w**2
    body.add_joint(
        name=SUSPENSION_JOINTS[0],
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=[0.0, 0.0, 1.0],
        pos=pivot,
        stiffness=[k_heave, 0.0, 0.0],
        springref=sprung_mass * gravity / k_heave,
        damping=[2 * zeta * sprung_mass * w, 0.0, 0.0],
        limited=limited,
        range=[-travel, travel],
    )
    # roll about x, pitch about y; arm: a wheel corner's distance from the axis (half track, half wheelbase)
    hinges = (
        (SUSPENSION_JOINTS[1], [1.0, 0.0, 0.0], sprung_inertia[0], vehicle.TRACK_M / 2),
        (SUSPENSION_JOINTS[2], [0.0, 1.0, 0.0], sprung_inertia[1], vehicle.WHEELBASE_M / 2),
    )
    for name, axis, about_cg, arm in hinges:
        about_axis = about_cg + sprung_mass * height**2
        body.add_joint(
            name=name,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=axis,
            pos=pivot,
            stiffness=[about_axis * w**2 + sprung_mass * gravity * height, 0.0, 0.0],
            damping=[2 * zeta * about_axis * w, 0.0, 0.0],
            limited=limited,
            range=[-travel / arm, travel / arm],
        )
    for name in ("chassis_body", "sensor_tower"):  # the visible body rides on the springs
        old = spec.geom(name)
        fields = {
            f: getattr(old, f) for f in ("type", "size", "pos", "quat", "rgba", "contype", "conaffinity", "group")
        }
        spec.delete(old)
        body.add_geom(name=name, **fields)


def load_model(variant: NigelVariant | None = None) -> mujoco.MjModel:
    """Compile the Nigel scene with ``variant`` applied (the default variant if None)."""
    return build_spec(variant).compile()


def model_hash(variant: NigelVariant | None = None) -> str:
    """SHA-256 of the model files and the variant: what a dataset's numbers depend on."""
    digest = hashlib.sha256()
    for path in (CAR_XML, SCENE_XML):
        digest.update(path.read_bytes())
    fields = (variant or NigelVariant()).to_dict()
    if fields["suspension_hz"] == 0:  # the rigid car: the other suspension fields do not reach the model
        for name in SUSPENSION_FIELDS:
            del fields[name]
    digest.update(json.dumps(fields, sort_keys=True).encode())
    return digest.hexdigest()


def steering_rate_command(delta_cmd: float, target: float, period: float) -> float:
    """Servo-rate ``ctrl`` that moves the servo target to ``delta_cmd`` within one control period.

    The ``steering_servo`` actuator integrates its ``ctrl`` (a rate, rad/s) into its target angle, and
    MuJoCo clamps the rate to the slew limit (ctrlrange) and the target to the steering range
    (actrange). So the target ramps at the slew limit until it reaches the command, exactly.

    Args:
        delta_cmd: commanded bicycle-equivalent angle, rad.
        target: the servo's current target angle (``data.act``), rad.
        period: control period, s.

    Returns:
        the rate to write to ``ctrl``, rad/s (MuJoCo applies the limits).
    """
    return (delta_cmd - target) / period


_JOINTS = (
    "chassis_free",
    "steer",
    "knuckle_left",
    "knuckle_right",
    "rear_left_spin",
    "rear_right_spin",
    "front_left_spin",
    "front_right_spin",
)
_WHEEL_JOINTS = {  # spin joint: (x, y) of the wheel centre in the body frame, knuckle (None: rear)
    "rear_left_spin": (0.0, vehicle.TRACK_M / 2, None),
    "rear_right_spin": (0.0, -vehicle.TRACK_M / 2, None),
    "front_left_spin": (vehicle.WHEELBASE_M, vehicle.TRACK_M / 2, "left"),
    "front_right_spin": (vehicle.WHEELBASE_M, -vehicle.TRACK_M / 2, "right"),
}


class CarRig:
    """The car's joints, actuators and sensors in a compiled model, resolved by name once.

    It places the car (``place``), applies inputs (``apply``) and reads the state (``read``) on any
    ``MjData`` of the model, so the plant and the dm_control environment share one implementation.

    Args:
        model: a compiled Nigel model (from ``load_model``).
    """

    def __init__(self, model: mujoco.MjModel):
        def find(kind: mujoco.mjtObj, name: str) -> int:
            index = mujoco.mj_name2id(model, kind, name)
            if index < 0:
                raise ConfigError(f"model has no {kind.name[6:].lower()} named {name!r}")
            return index

        def adr(name: str) -> int:
            return int(model.sensor_adr[find(mujoco.mjtObj.mjOBJ_SENSOR, name)])

        pos, quat, vel, gyro = adr("rear_axle_pos"), adr("rear_axle_quat"), adr("rear_axle_vel"), adr("rear_axle_gyro")
        # x, y, qw, qx, qy, qz, v_forward, v_lateral, yaw rate, delta
        self._index = np.array(
            [pos, pos + 1, quat, quat + 1, quat + 2, quat + 3, vel, vel + 1, gyro + 2, adr("steer_angle")]
        )
        self._knuckle_index = np.array([adr("knuckle_left_angle"), adr("knuckle_right_angle")])
        self.throttle_ctrl = find(mujoco.mjtObj.mjOBJ_ACTUATOR, "drive_motor")
        self.steer_ctrl = find(mujoco.mjtObj.mjOBJ_ACTUATOR, "steering_servo")
        self.steer_act = int(model.actuator_actadr[self.steer_ctrl])
        joints = {n: find(mujoco.mjtObj.mjOBJ_JOINT, n) for n in _JOINTS}
        self._qpos = {n: int(model.jnt_qposadr[j]) for n, j in joints.items()}
        self._dof = {n: int(model.jnt_dofadr[j]) for n, j in joints.items()}
        self._knuckle_poly = {
            side: model.eq_data[find(mujoco.mjtObj.mjOBJ_EQUALITY, f"ackermann_{side}")][:5].copy()
            for side in ("left", "right")
        }
        self.rest_height, self.rest_tilt = self._settle(model)

    def _settle(self, model: mujoco.MjModel) -> tuple[float, np.ndarray]:
        """Let the car come to rest on the floor once; its ride height and tilt are the reset pose."""
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        mujoco.mj_step(model, data, nstep=round(2.0 / model.opt.timestep))
        free = self._qpos["chassis_free"]
        quat = data.qpos[free + 3 : free + 7].copy()
        return float(data.qpos[free + 2]), quat / np.linalg.norm(quat)

    def knuckle_angles_for(self, delta: float) -> tuple[float, float]:
        """(left, right) knuckle angles the Ackermann equalities prescribe for ``delta``, rad."""
        left, right = (float(np.polynomial.polynomial.polyval(delta, self._knuckle_poly[s])) for s in ("left", "right"))
        return left, right

    def place(
        self, model: mujoco.MjModel, data: mujoco.MjData, *, x: float, y: float, theta: float, v: float, delta: float
    ) -> None:
        """Reset ``data`` with the car at rest height at pose (x, y, theta) [m, m, rad], rolling forward
        at ``v`` [m/s] on the kinematic circle of steering angle ``delta`` [rad] (servo target included)."""
        mujoco.mj_resetData(model, data)
        free = self._qpos["chassis_free"]
        data.qpos[free : free + 3] = (x, y, self.rest_height)
        yaw = np.array([math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)])
        quat = np.empty(4)
        mujoco.mju_mulQuat(quat, yaw, self.rest_tilt)
        data.qpos[free + 3 : free + 7] = quat
        omega = v * math.tan(delta) / vehicle.WHEELBASE_M
        dof = self._dof["chassis_free"]
        data.qvel[dof : dof + 3] = (v * math.cos(theta), v * math.sin(theta), 0.0)  # world frame
        data.qvel[dof + 3 : dof + 6] = (0.0, 0.0, omega)  # body frame

        data.qpos[self._qpos["steer"]] = delta
        data.act[self.steer_act] = delta
        knuckle = dict(zip(("left", "right"), self.knuckle_angles_for(delta), strict=True))
        data.qpos[self._qpos["knuckle_left"]] = knuckle["left"]
        data.qpos[self._qpos["knuckle_right"]] = knuckle["right"]
        for joint, (wx, wy, side) in _WHEEL_JOINTS.items():
            heading = 0.0 if side is None else knuckle[side]
            rolling = (v - omega * wy) * math.cos(heading) + omega * wx * math.sin(heading)
            data.qvel[self._dof[joint]] = rolling / vehicle.WHEEL_RADIUS_M
        mujoco.mj_forward(model, data)

    def apply(self, data: mujoco.MjData, tau: float, delta_cmd: float, period: float) -> None:
        """Write throttle ``tau`` and the servo rate that slews toward ``delta_cmd`` within ``period`` s."""
        data.ctrl[self.throttle_ctrl] = tau
        data.ctrl[self.steer_ctrl] = steering_rate_command(delta_cmd, data.act[self.steer_act], period)

    @staticmethod
    def refresh(model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Recompute position- and velocity-stage quantities and sensors for the current state.

        ``mj_step`` evaluates the sensors before it integrates, so after it ``sensordata`` lags the state
        by one timestep; this brings them up to date at about a third of the cost of a step.
        """
        mujoco.mj_fwdPosition(model, data)
        mujoco.mj_sensorPos(model, data)
        mujoco.mj_fwdVelocity(model, data)
        mujoco.mj_sensorVel(model, data)

    def read(self, data: mujoco.MjData) -> tuple[float, float, float, float, float, float, float]:
        """(x, y, yaw, v, v_lateral, omega, delta) of the rear-axle point.

        x, y in the world frame (m); yaw wrapped to (-pi, pi] (rad); v, v_lateral the forward and
        leftward velocity in the body frame (m/s); omega the body yaw rate (rad/s); delta the
        bicycle-equivalent steering angle (rad).
        """
        x, y, qw, qx, qy, qz, v, v_lat, omega, delta = data.sensordata[self._index].tolist()
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return x, y, yaw, v, v_lat, omega, delta

    def knuckles(self, data: mujoco.MjData) -> tuple[float, float]:
        """(left, right) knuckle angles, rad."""
        left, right = data.sensordata[self._knuckle_index].tolist()
        return left, right

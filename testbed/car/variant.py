"""The one loader of the Nigel MJCF model and its variants, built in code.

``models/nigel.xml`` is the car, ``models/scene.xml`` the car on a floor. Variants (friction, mass,
timestep, tire shape, motor constants, a suspended chassis) are made by editing an ``mujoco.MjSpec`` of
the scene, never by copying XML. ``model_hash`` identifies a compiled model by its contents.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from testbed.car import vehicle
from testbed.car.build import reshape
from testbed.car.slip_tires import LOAD_SENSOR, LOAD_SITE, STATE_SIZE, WHEELS
from testbed.car.spec import TIRE_MODELS, VehicleSpec
from testbed.errors import ConfigError

MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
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
    """A variant of the Nigel model; the defaults are the calibrated car of docs/design.md §2.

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
        tire_model: ``slip`` (the tangential forces from the vehicle's slip tire, ``testbed.car.slip_tires``;
            the contact is frictionless) or ``contact`` (MuJoCo's soft contact friction, as the car was first
            calibrated).
    """

    mu: float = vehicle.FRICTION_MU
    scrub_m: float = 0.002
    mass_kg: float = vehicle.MASS_KG
    timestep: float = 1.0 / 300.0
    control_rate_hz: float = 30.0
    tire: str = "ellipsoid"
    tire_width_m: float = 0.025
    motor_gain: float = 0.2406
    motor_emf_damping: float = 0.002213
    motor_drag: float = 0.02694
    suspension_hz: float = 0.0
    suspension_damping_ratio: float = 0.5
    suspension_travel_m: float = 0.01
    tire_model: str = "slip"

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
        if self.tire_model not in TIRE_MODELS:
            raise ConfigError(
                f"variant field 'tire_model' must be one of {', '.join(TIRE_MODELS)}, got {self.tire_model!r}"
            )
        if self.tire not in TIRE_SHAPES:
            raise ConfigError(f"variant field 'tire' must be one of {', '.join(TIRE_SHAPES)}, got {self.tire!r}")
        if self.mass_kg <= wheel_assembly_mass():
            raise ConfigError(
                f"variant field 'mass_kg' must exceed the wheels' and knuckles' {wheel_assembly_mass():.3f} kg, "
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
        unsprung = wheel_assembly_mass() + FRAME_MASS_KG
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


def vehicle_defaults(car: VehicleSpec) -> dict[str, Any]:
    """The variant fields that vehicle ``car`` sets (its friction, mass, tire width, tire model); none for Nigel,
    whose figures are the variant's defaults."""
    if car == vehicle.NIGEL:
        return {}
    return {"mu": car.mu, "mass_kg": car.mass_kg, "tire_width_m": car.tire_width_m, "tire_model": car.tire_model}


@functools.cache
def wheel_assembly_mass() -> float:
    """Mass of everything the chassis carries (wheels, knuckles, steering link), kg, from the compiled scene."""
    model = mujoco.MjSpec.from_file(str(SCENE_XML)).compile()
    chassis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
    return float(model.body_subtreemass[chassis] - model.body_mass[chassis])


def build_spec(variant: NigelVariant | None = None, car: VehicleSpec | None = None) -> mujoco.MjSpec:
    """The scene's ``MjSpec`` for vehicle ``car`` (Nigel if None; another is the template reshaped by
    ``testbed.car.build.reshape``) with ``variant`` applied (not compiled)."""
    car = car or vehicle.NIGEL
    variant = variant or NigelVariant(**vehicle_defaults(car))
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    if car != vehicle.NIGEL:
        reshape(spec, car)
    spec.option.timestep = variant.physics_timestep

    for name in (*TIRE_GEOMS, "floor"):
        geom = spec.geom(name)
        geom.friction = [variant.mu, variant.scrub_m, 0.0]
    radius = car.wheel_radius_m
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
    chassis_mass = variant.mass_kg - (car.mass_kg - default_chassis_mass)
    scale = chassis_mass / default_chassis_mass
    chassis.mass = chassis_mass
    chassis.inertia = [i * scale for i in chassis.inertia]

    if car.actuation == "throttle":  # a speed car's motor is its motor controller (``reshape``)
        motor = spec.actuator("drive_motor")
        motor.gainprm[0] = variant.motor_gain
        motor.gainprm[2] = -variant.motor_emf_damping
        motor.biasprm[2] = -variant.motor_drag
    if variant.suspension_hz > 0:
        _suspend_chassis(spec, variant, car)
    if car.differential == "locked":
        _lock_differential(spec, car)
    if variant.tire_model == "slip":
        _slip_tires(spec, car)
    return spec


def _slip_tires(spec: mujoco.MjSpec, car: VehicleSpec) -> None:
    """Make the tire and floor contacts frictionless (the normal force only) and give each wheel a touch sensor
    (its normal load) and ``data.userdata`` room for its tread deflection (``testbed.car.slip_tires``)."""
    for name in (*TIRE_GEOMS, "floor"):
        spec.geom(name).condim = 1
    spec.nuserdata = STATE_SIZE
    for wheel in WHEELS:
        site = spec.body(wheel).add_site(name=LOAD_SITE.format(wheel), size=[1.25 * car.wheel_radius_m, 0, 0])
        site.group = 5
        spec.add_sensor(
            name=LOAD_SENSOR.format(wheel),
            type=mujoco.mjtSensor.mjSENS_TOUCH,
            objtype=mujoco.mjtObj.mjOBJ_SITE,
            objname=site.name,
        )


def _lock_differential(spec: mujoco.MjSpec, car: VehicleSpec) -> None:
    """A spool: every driven wheel's spin equal to the first's (a hard joint equality)."""
    driven = ["rear_left_spin", "rear_right_spin"] + (
        ["front_left_spin", "front_right_spin"] if car.wheels == "all" else []
    )
    for joint in driven[1:]:
        spec.add_equality(
            name=f"spool_{joint}",
            type=mujoco.mjtEq.mjEQ_JOINT,
            name1=joint,
            name2=driven[0],
            data=[0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 7,
            solref=[0.004, 1.0],
            solimp=[0.999, 0.9999, 0.001, 0.5, 2.0],
        )


def _suspend_chassis(spec: mujoco.MjSpec, variant: NigelVariant, car: VehicleSpec) -> None:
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
    w = math.tau * variant.suspension_hz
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
        (SUSPENSION_JOINTS[1], [1.0, 0.0, 0.0], sprung_inertia[0], car.track_m / 2),
        (SUSPENSION_JOINTS[2], [0.0, 1.0, 0.0], sprung_inertia[1], car.wheelbase_m / 2),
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


def load_model(variant: NigelVariant | None = None, car: VehicleSpec | None = None) -> mujoco.MjModel:
    """Compile the scene of vehicle ``car`` (Nigel if None) with ``variant`` applied (the default if None)."""
    return build_spec(variant, car).compile()


def model_hash(model: mujoco.MjModel) -> str:
    """SHA-256 of a compiled model's binary form (MuJoCo's MJB): what its physics depends on, and nothing
    else, so an edit of the XML that leaves the compiled model as it was (a comment, layout) keeps the hash."""
    buffer = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()

"""Plants: what a controller or a maneuver drives, one control step at a time.

A plant steps at its control rate (30 Hz by default) with inputs u = (tau, delta_cmd) and returns the
``State`` (x, y, theta, v, omega, delta) of the rear-axle point (DESIGN.md §2–3). ``MujocoPlant`` is the
Nigel car in MuJoCo; analytic plants live in ``testbed.analytic``; ``make_plant`` builds any of them by
name with settings given as ``K=V`` strings or values.

Input saturation, as on the real car: the throttle is clipped to [-1, 1] (the speed controller's
range); the steering command is clipped to the steering range +-0.5236 rad and then slew-limited at
5.51 rad/s (the servo), so the actual angle ``delta`` lags ``delta_cmd``. Non-finite inputs raise
``InputError``; a diverging simulation raises ``PhysicsDivergenceError``.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import mujoco
import numpy as np

from testbed import vehicle
from testbed.config import from_mapping
from testbed.errors import ConfigError, InputError, PhysicsDivergenceError
from testbed.model import CarRig, NigelVariant, load_model, model_hash

STATE_NAMES = ("x", "y", "theta", "v", "omega", "delta")
"""Names of the state components, in ``State.as_array`` order."""

_LOG = logging.getLogger("testbed.plant")


def _route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to the ``testbed.plant`` logger instead of stdout and MUJOCO_LOG.TXT.

    The plant detects divergence from MuJoCo's warning counters and raises ``PhysicsDivergenceError``
    itself, so the printed warning only corrupts ``--json`` output and litters the working directory.
    A handler the user installed is left alone.
    """
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(lambda message: _LOG.debug("MuJoCo: %s", message))


_DIVERGENCE_WARNINGS = (
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
)


@dataclasses.dataclass(frozen=True, slots=True)
class State:
    """The car's state at time ``t``, at the rear-axle centre (DESIGN.md §2 conventions).

    Attributes:
        t: simulated time since reset, s.
        x, y: position in the world frame, m.
        theta: yaw, counter-clockwise positive, unwrapped (continuous), rad.
        v: forward speed in the body frame, m/s.
        omega: yaw rate, rad/s.
        delta: actual bicycle-equivalent steering angle, > 0 turns left, rad.
    """

    t: float
    x: float
    y: float
    theta: float
    v: float
    omega: float
    delta: float

    def as_array(self) -> np.ndarray:
        """(x, y, theta, v, omega, delta), shape ``(6,)``, ``[m, m, rad, m/s, rad/s, rad]``."""
        return np.array([self.x, self.y, self.theta, self.v, self.omega, self.delta])


class Plant(abc.ABC):
    """The plant interface: reset to a pose and speed, step with (tau, delta_cmd), read the state."""

    name: ClassVar[str]
    settings_type: ClassVar[type]
    preset: str
    """The registered name it was built by (``make_plant``); the type's name otherwise."""

    def __init__(self, settings: Any):
        self.settings = settings
        self.preset = self.name
        self.control_period = 1.0 / settings.control_rate_hz
        self._state = State(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._last_input = (0.0, 0.0)
        self._steps = 0

    @abc.abstractmethod
    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        """Place the car at pose (x, y, theta) [m, m, rad] moving forward at ``v`` [m/s] with steering
        angle ``delta`` [rad] held, at time 0, and return that state."""

    @abc.abstractmethod
    def _advance(self, tau: float, delta_cmd: float) -> State:
        """Advance one control period with saturated, finite inputs."""

    def step(self, tau: float, delta_cmd: float) -> State:
        """Apply throttle ``tau`` [-] and steering command ``delta_cmd`` [rad] for one control period.

        Raises:
            InputError: if an input is NaN or infinite.
            PhysicsDivergenceError: if the simulation diverged.
        """
        tau = float(tau)
        delta_cmd = float(delta_cmd)
        if not (math.isfinite(tau) and math.isfinite(delta_cmd)):
            raise InputError(
                f"plant {self.name}: inputs must be finite, got tau={tau!r}, delta_cmd={delta_cmd!r} "
                f"at t={self._state.t:.4f} s"
            )
        tau = min(max(tau, -vehicle.THROTTLE_MAX), vehicle.THROTTLE_MAX)
        delta_cmd = min(max(delta_cmd, -vehicle.STEER_MAX_RAD), vehicle.STEER_MAX_RAD)
        self._last_input = (tau, delta_cmd)
        self._steps += 1
        self._state = self._advance(tau, delta_cmd)
        return self._state

    def _time(self) -> float:
        """Time after the step in progress: steps x control period (no accumulated rounding), s."""
        return self._steps * self.control_period

    @property
    def state(self) -> State:
        """The current state."""
        return self._state

    @property
    def last_input(self) -> tuple[float, float]:
        """(tau, delta_cmd) applied in the last step, after saturation to the actuator ranges."""
        return self._last_input

    @property
    def t(self) -> float:
        """Simulated time since reset, s."""
        return self._state.t

    @property
    def x(self) -> float:
        """Rear-axle x in the world frame, m."""
        return self._state.x

    @property
    def y(self) -> float:
        """Rear-axle y in the world frame, m."""
        return self._state.y

    @property
    def theta(self) -> float:
        """Yaw, counter-clockwise positive, unwrapped, rad."""
        return self._state.theta

    @property
    def v(self) -> float:
        """Forward speed in the body frame, m/s."""
        return self._state.v

    @property
    def omega(self) -> float:
        """Yaw rate, rad/s."""
        return self._state.omega

    @property
    def delta(self) -> float:
        """Actual bicycle-equivalent steering angle, rad."""
        return self._state.delta

    def describe(self) -> dict[str, Any]:
        """Plant name and settings, JSON-ready (for run metadata)."""
        return {"plant": self.name, "preset": self.preset, "settings": dataclasses.asdict(self.settings)}


class MujocoPlant(Plant):
    """The Nigel car in MuJoCo, stepped at the control rate with the physics substeps inside.

    Args:
        variant: model variant (friction, mass, timestep, tire, motor, control rate); default car if None.
    """

    name = "nigel"
    settings_type = NigelVariant

    def __init__(self, variant: NigelVariant | None = None):
        variant = variant or NigelVariant()
        super().__init__(variant)
        _route_mujoco_warnings()
        self.model = load_model(variant)
        self.data = mujoco.MjData(self.model)
        self.substeps = variant.substeps
        self.timestep = float(self.model.opt.timestep)
        self.model_hash = model_hash(variant)
        self._rig = CarRig(self.model)
        self.reset()

    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        validate_reset(x=x, y=y, theta=theta, v=v, delta=delta)
        self._rig.place(self.model, self.data, x=x, y=y, theta=theta, v=v, delta=delta)
        self._warning_count = self._divergence_warnings()
        self._last_input = (0.0, delta)
        self._steps = 0
        px, py, _, fwd, _, omega, dl = self._rig.read(self.data)
        self._state = State(0.0, px, py, theta, fwd, omega, dl)
        return self._state

    def _divergence_warnings(self) -> int:
        counts = self.data.warning.number
        return int(sum(counts[i] for i in _DIVERGENCE_WARNINGS))

    def _advance(self, tau: float, delta_cmd: float) -> State:
        self._rig.apply(self.data, tau, delta_cmd, self.control_period)
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self._rig.refresh(self.model, self.data)
        x, y, yaw, v, _, omega, delta = self._rig.read(self.data)
        previous = self._state
        if self._divergence_warnings() != self._warning_count or not (
            math.isfinite(x)
            and math.isfinite(y)
            and math.isfinite(v)
            and math.isfinite(omega)
            and abs(v) < _SPEED_LIMIT_MPS
        ):
            raise PhysicsDivergenceError(
                f"plant nigel diverged at t={self._time():.4f} s "
                f"(tau={tau}, delta_cmd={delta_cmd}, variant={self.settings.to_dict()}); "
                "the simulation is unstable: use a smaller timestep or milder motor constants"
            )
        wrapped = yaw - previous.theta
        theta = previous.theta + math.remainder(wrapped, math.tau)
        self._state = State(self._time(), x, y, theta, v, omega, delta)
        return self._state

    @property
    def rig(self) -> CarRig:
        """The car's resolved joints, actuators and sensors in ``model`` (for code that drives ``data``)."""
        return self._rig

    def knuckle_angles(self) -> tuple[float, float]:
        """(left, right) front knuckle angles, rad."""
        return self._rig.knuckles(self.data)

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            "model_hash": self.model_hash,
            "timestep": self.timestep,
            "substeps": self.substeps,
        }


_SPEED_LIMIT_MPS = 100.0
"""A speed no variant of a 1:14 car reaches: beyond it the simulation has blown up."""


def validate_reset(**values: float) -> None:
    """Raise ``InputError`` unless every reset value is finite and delta is within the steering range."""
    for label, value in values.items():
        if not math.isfinite(value):
            raise InputError(f"reset: {label} must be finite, got {value!r}")
    if abs(values["delta"]) > vehicle.STEER_MAX_RAD:
        raise InputError(f"reset: delta must be within +-{vehicle.STEER_MAX_RAD} rad, got {values['delta']}")


PRESETS: dict[str, tuple[str, dict[str, Any], str]] = {
    "nigel": ("nigel", {}, "the calibrated Nigel car in MuJoCo"),
    "nigel-mu0.2": ("nigel", {"mu": 0.2}, "tire and floor friction 0.2"),
    "nigel-mu1.0": ("nigel", {"mu": 1.0}, "tire and floor friction 1.0"),
    "nigel-dt1ms": ("nigel", {"timestep": 0.001}, "physics timestep 1 ms (33 substeps of 1.0101 ms)"),
    "nigel-dt2ms": ("nigel", {"timestep": 0.002}, "physics timestep 2 ms (17 substeps of 1.96 ms)"),
    "nigel-dt5ms": ("nigel", {"timestep": 0.005}, "physics timestep 5 ms (7 substeps of 4.76 ms)"),
    "nigel-cylinder": ("nigel", {"tire": "cylinder"}, "cylinder tires instead of ellipsoids"),
    "nigel-light": ("nigel", {"mass_kg": 0.8 * vehicle.MASS_KG}, "mass -20 %"),
    "nigel-heavy": ("nigel", {"mass_kg": 1.2 * vehicle.MASS_KG}, "mass +20 %"),
    "nigel-suspended": (
        "nigel",
        {"suspension_hz": 4.0, "suspension_damping_ratio": 0.5},
        "sprung chassis on heave, roll and pitch springs: 4 Hz, damping ratio 0.5, +-10 mm travel (1:14 RC)",
    ),
    "nigel-fast": (
        "nigel",
        {"motor_gain": 11.0 * 0.2406},
        "a motor 11x stronger: about 2.9 m/s at full throttle, where the tires saturate in turns",
    ),
    "kinematic-bicycle": ("kinematic-bicycle", {}, "kinematic bicycle, tau -> v map, first-order speed lag"),
    "dynamic-bicycle": ("dynamic-bicycle", {}, "dynamic bicycle with linear tires (22.48 N/rad per axle)"),
}
"""Registered plants by name: (plant type, preset settings, description). Settings given to
``make_plant`` are applied on top of the preset."""


def plant_types() -> dict[str, type[Plant]]:
    """The plant types by name (each preset of ``PRESETS`` builds one of these)."""
    from testbed.analytic import KinematicBicyclePlant
    from testbed.dynamic import DynamicBicyclePlant

    return {cls.name: cls for cls in (MujocoPlant, KinematicBicyclePlant, DynamicBicyclePlant)}


def parse_settings(plant: str, pairs: Mapping[str, Any]) -> Any:
    """Settings of registered plant ``plant`` (a ``PRESETS`` name) with ``pairs`` applied over its preset;
    string values are converted to the field's type.

    Raises:
        ConfigError: unknown plant, unknown field, or a value of the wrong type or range.
    """
    if plant not in PRESETS:
        raise ConfigError(f"unknown plant {plant!r}; valid plants: {', '.join(PRESETS)}")
    kind, preset, _ = PRESETS[plant]
    return from_mapping(plant_types()[kind].settings_type, {**preset, **pairs}, f"plant {plant}")


def make_plant(name: str = "nigel", settings: Mapping[str, Any] | None = None) -> Plant:
    """Build the registered plant ``name`` with ``settings`` (field: value; strings are converted).

    Raises:
        ConfigError: unknown plant or invalid settings.
    """
    parsed = parse_settings(name, dict(settings or {}))
    plant = plant_types()[PRESETS[name][0]](parsed)
    plant.preset = name
    return plant

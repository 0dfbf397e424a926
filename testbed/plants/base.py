"""The plant interface: what a controller or a maneuver drives, one control step at a time.

A plant steps at its control rate (30 Hz by default) with inputs u = (tau, delta_cmd) and returns the
``State`` (x, y, theta, v, omega, delta) of the rear-axle point (DESIGN.md §2–3). The MuJoCo car is in
``testbed.plants.mujoco``, the analytic bicycles in ``kinematic`` and ``dynamic``; ``testbed.plants.registry``
builds any of them by name.

Input saturation, as on the real car: the throttle is clipped to [-1, 1] (the speed controller's
range); the steering command is clipped to the steering range +-0.5236 rad and then slew-limited at
5.51 rad/s (the servo), so the actual angle ``delta`` lags ``delta_cmd``. Non-finite inputs raise
``InputError``; a diverging simulation raises ``PhysicsDivergenceError``.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np

from testbed.car import vehicle
from testbed.errors import InputError

STATE_NAMES = ("x", "y", "theta", "v", "omega", "delta")
"""Names of the state components, in ``State.as_array`` order."""

Y = TypeVar("Y")


def rk4_step(rates: Callable[[float, Y], Y], t: float, y: Y, h: float) -> Y:
    """One classical Runge-Kutta step of y' = rates(t, y) from ``t`` over ``h``.

    ``y`` and what ``rates`` returns are numpy arrays of one shape (or anything with ``+`` and scalar
    ``*``): y + h/6 (k1 + 2 k2 + 2 k3 + k4), k1 = rates(t, y), k2 = rates(t + h/2, y + h/2 k1),
    k3 = rates(t + h/2, y + h/2 k2), k4 = rates(t + h, y + h k3).
    """
    k1 = rates(t, y)
    k2 = rates(t + h / 2, y + h / 2 * k1)
    k3 = rates(t + h / 2, y + h / 2 * k2)
    k4 = rates(t + h, y + h * k3)
    return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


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


def validate_reset(**values: float) -> None:
    """Raise ``InputError`` unless every reset value is finite and delta is within the steering range."""
    for label, value in values.items():
        if not math.isfinite(value):
            raise InputError(f"reset: {label} must be finite, got {value!r}")
    if abs(values["delta"]) > vehicle.STEER_MAX_RAD:
        raise InputError(f"reset: delta must be within +-{vehicle.STEER_MAX_RAD} rad, got {values['delta']}")

"""The plant interface: what a controller or a maneuver drives, one control step at a time.

A plant steps at its control rate (30 Hz by default) with inputs u = (tau, delta_cmd) and returns the
``State`` (x, y, theta, v, omega, delta) of the rear-axle point (docs/design.md §2–3). The MuJoCo car is in
``testbed.plants.mujoco``, the analytic bicycles in ``kinematic`` and ``dynamic``; ``testbed.plants.registry``
builds any of them by name.

Input saturation, as on the real car: the throttle is clipped to [-1, 1] (the speed controller's
range); the steering command is clipped to the steering range +-0.5236 rad and then slew-limited at
5.51 rad/s (the servo), so the actual angle ``delta`` lags ``delta_cmd``. Non-finite inputs raise
``InputError``; a diverging simulation raises ``PhysicsDivergenceError``.
"""

from __future__ import annotations

import abc
import collections
import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np

from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.errors import ConfigError, InputError

STATE_NAMES = ("x", "y", "theta", "v", "omega", "delta")
"""Names of the state components, in ``State.as_array`` order."""
GRAVITY_MPS2 = 9.81
"""Gravitational acceleration of the analytic plants (the MuJoCo scene's is the same), m/s^2."""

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


def rk4_step_floats(
    rates: Callable[[float, tuple[float, ...]], Sequence[float]], t: float, y: tuple[float, ...], h: float
) -> tuple[float, ...]:
    """``rk4_step`` on a tuple of floats, ``rates`` returning a sequence of floats: the same operations in the same
    order, component by component, so the same bits as ``rk4_step`` on an array (``tests/plants/test_dynamic.py``),
    without an array per stage (the analytic plants' substeps, where those arrays were most of the cost)."""
    half = h / 2
    k1 = rates(t, y)
    k2 = rates(t + half, tuple([a + half * b for a, b in zip(y, k1, strict=True)]))
    k3 = rates(t + half, tuple([a + half * b for a, b in zip(y, k2, strict=True)]))
    k4 = rates(t + h, tuple([a + h * b for a, b in zip(y, k3, strict=True)]))
    sixth = h / 6
    return tuple([a + sixth * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)])


@dataclasses.dataclass(frozen=True, slots=True)
class State:
    """The car's state at time ``t``, at the rear-axle centre (docs/design.md §2 conventions).

    Attributes:
        t: simulated time since reset, s.
        x, y: position in the world frame, m.
        theta: yaw, counter-clockwise positive, unwrapped (continuous), rad.
        v: forward speed in the body frame, m/s.
        omega: yaw rate, rad/s.
        delta: actual bicycle-equivalent steering angle, > 0 turns left, rad.
        vy: lateral velocity in the body frame, > 0 to the left, m/s (0 for a car that cannot slip); the
            sideslip angle is atan2(vy, v).
    """

    t: float
    x: float
    y: float
    theta: float
    v: float
    omega: float
    delta: float
    vy: float = 0.0

    def as_array(self) -> np.ndarray:
        """(x, y, theta, v, omega, delta), shape ``(6,)``, ``[m, m, rad, m/s, rad/s, rad]``."""
        return np.array([self.x, self.y, self.theta, self.v, self.omega, self.delta])


class Plant(abc.ABC):
    """The plant interface: reset to a pose and speed, step with (tau, delta_cmd), read the state."""

    name: ClassVar[str]
    settings_type: ClassVar[type]
    preset: str
    """The registered name it was built by (``make_plant``); the type's name otherwise."""

    def __init__(self, settings: Any, vehicle: VehicleSpec):
        if not isinstance(vehicle, VehicleSpec):
            raise ConfigError(
                f"a plant's vehicle must be a VehicleSpec (resolve a name or file with testbed.car.spec.load_vehicle), "
                f"got {vehicle!r}"
            )
        self.settings = settings
        self.vehicle = vehicle
        self.preset = self.name
        self.control_period = 1.0 / settings.control_rate_hz
        self._state = State(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._last_input = (0.0, 0.0)
        self._restart_clock()
        self._applied = (0.0, 0.0)
        self._pending: tuple[collections.deque[tuple[float, float]], ...] = (collections.deque(), collections.deque())
        """Per input (drive, steering): the commands in flight, (arrival time, value)."""

    @staticmethod
    def vehicle_settings(car: VehicleSpec) -> dict[str, Any]:
        """The plant settings that vehicle ``car`` sets over the settings type's defaults (which are Nigel's)."""
        return {}

    def _hold_actuators(self, delta: float) -> None:
        """At reset: nothing in flight; until its first command arrives each actuator holds its own: no drive,
        steering angle ``delta`` (the vehicle's latencies)."""
        self._applied = (0.0, delta)
        self._pending = (collections.deque(), collections.deque())

    def _actuate(self, pieces: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
        """The (drive, servo target, duration) the actuators see over the commanded ``pieces`` (starting at
        ``_clock``): the servo's gain and offset applied, each drive command taking effect ``drive_latency_s`` and
        each steering command ``steer_latency_s`` after it was issued (the pieces split where a delayed command
        arrives; two that arrive together switch at once). ``pieces`` as they are for an ideal vehicle."""
        spec = self.vehicle
        if spec.ideal_actuators:
            return pieces
        targeted = [(u, spec.servo_target(d), duration) for u, d, duration in pieces]
        if spec.drive_latency_s == spec.steer_latency_s == 0:
            return targeted
        latency = (spec.drive_latency_s, spec.steer_latency_s)
        out: list[tuple[float, float, float]] = []
        start = self._clock
        for *command, duration in targeted:
            for channel in (0, 1):
                self._pending[channel].append((start + latency[channel], command[channel]))
            end, cursor = start + duration, start
            while True:
                waiting = [c for c in (0, 1) if self._pending[c] and self._pending[c][0][0] < end - 1e-12]
                if not waiting:
                    break
                channel = min(waiting, key=lambda c: self._pending[c][0][0])
                arrival, value = self._pending[channel].popleft()
                if arrival > cursor + 1e-12:
                    out.append((*self._applied, arrival - cursor))
                    cursor = arrival
                applied = list(self._applied)
                applied[channel] = value
                self._applied = (applied[0], applied[1])
            out.append((*self._applied, end - cursor))
            start = end
        return out

    @abc.abstractmethod
    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        """Place the car at pose (x, y, theta) [m, m, rad] moving forward at ``v`` [m/s] with steering
        angle ``delta`` [rad] held, at time 0, and return that state."""

    @abc.abstractmethod
    def _advance(self, tau: float, delta_cmd: float) -> State:
        """Advance one control period with saturated, finite inputs."""

    def _advance_for(
        self, tau: float, delta_cmd: float, duration: float, force: tuple[float, float], slope: float
    ) -> tuple[float, ...]:
        """Advance ``duration`` s with saturated, finite inputs, a body-frame force (N) on the chassis and the road
        sloped ``slope`` rad uphill along +x; returns (x, y, theta, v, omega, delta[, vy]) at the end. A plant
        implements this or, to integrate a whole schedule at once, ``_advance_schedule``."""
        raise NotImplementedError(f"plant {self.name} implements neither _advance_for nor _advance_schedule")

    def saturate(self, tau: float, delta_cmd: float) -> tuple[float, float]:
        """(tau, delta_cmd) clipped to the vehicle's ranges (Nigel's: [-1, 1] and +-0.5236 rad); ``tau`` is the
        drive input of the vehicle's kind (a throttle, or a speed command in m/s).

        Raises:
            InputError: if an input is NaN or infinite.
        """
        tau = float(tau)
        delta_cmd = float(delta_cmd)
        if not (math.isfinite(tau) and math.isfinite(delta_cmd)):
            raise InputError(
                f"plant {self.name}: inputs must be finite, got tau={tau!r}, delta_cmd={delta_cmd!r} "
                f"at t={self._state.t:.4f} s"
            )
        low, high = self.vehicle.drive_range
        steer = self.vehicle.steer_max_rad
        tau = min(max(tau, low), high)
        delta_cmd = min(max(delta_cmd, -steer), steer)
        return tau, delta_cmd

    def advance(
        self,
        tau: float,
        delta_cmd: float,
        duration_s: float,
        *,
        force_n: tuple[float, float] = (0.0, 0.0),
        slope_rad: float = 0.0,
    ) -> State:
        """Apply throttle ``tau`` and steering command ``delta_cmd`` for ``duration_s`` s (any length: the
        physics or RK4 step is shortened so that the interval is integrated exactly), with the body-frame force
        ``force_n`` (longitudinal, lateral, N) on the chassis and the road sloped ``slope_rad`` uphill along +x.
        The state's time is the time before it plus ``duration_s`` (``step`` adds control periods).

        Raises:
            InputError: if an input is NaN or infinite, or ``duration_s`` is not a positive finite number.
            PhysicsDivergenceError: if the simulation diverged.
        """
        return self.advance_schedule(((tau, delta_cmd, duration_s),), force_n=force_n, slope_rad=slope_rad)

    def advance_schedule(
        self,
        pieces: Sequence[tuple[float, float, float]],
        *,
        force_n: tuple[float, float] = (0.0, 0.0),
        slope_rad: float = 0.0,
    ) -> State:
        """Apply each (tau, delta_cmd, duration_s) of ``pieces`` in turn, as ``advance`` does one, under one
        body-frame force ``force_n`` (N; turned into the world frame at the heading the schedule starts from)
        and slope ``slope_rad``; the state at the end. One call per control period of a latency schedule: the
        plant reads its state once, at the end (the MuJoCo plant skips the readouts in between).

        Raises:
            InputError: no pieces, a NaN or infinite input, a duration that is not positive and finite.
            PhysicsDivergenceError: if the simulation diverged.
        """
        checked = []
        for tau, delta_cmd, duration_s in pieces:
            tau, delta_cmd = self.saturate(tau, delta_cmd)
            duration = float(duration_s)
            if not (math.isfinite(duration) and duration > 0):
                raise InputError(f"plant {self.name}: advance needs a positive finite duration, got {duration_s!r}")
            checked.append((tau, delta_cmd, duration))
        if not checked:
            raise InputError(f"plant {self.name}: advance_schedule needs at least one (tau, delta_cmd, duration)")
        force = (float(force_n[0]), float(force_n[1]))
        slope = float(slope_rad)
        if not all(math.isfinite(v) for v in (*force, slope)):
            raise InputError(
                f"plant {self.name}: advance needs a finite force and slope, got force_n={force_n!r}, "
                f"slope_rad={slope_rad!r}"
            )
        self._clock = self._state.t
        end = self._advance_schedule(self._actuate(checked), force, slope)
        self._last_input = checked[-1][:2]
        self._origin, self._steps = self._clock, 0
        self._state = State(self._clock, *end)
        return self._state

    def _advance_schedule(
        self, pieces: list[tuple[float, float, float]], force: tuple[float, float], slope: float
    ) -> tuple[float, ...]:
        """The checked ``pieces`` one after the other, each through ``_advance_for``; advances ``_clock``;
        returns (x, y, theta, v, omega, delta[, vy]) at the end."""
        for tau, delta_cmd, duration in pieces:
            self._last_input = (tau, delta_cmd)
            self._clock += duration
            end = self._advance_for(tau, delta_cmd, duration, force, slope)
            self._state = State(self._clock, *end)
        return end

    def substeps_for(self, duration: float, nominal_step: float) -> int:
        """Integration steps for an interval of ``duration`` s: ``duration / nominal_step`` when that is a whole
        number (to 1e-9), else the next whole number above, at least 1."""
        ratio = duration / nominal_step
        whole = round(ratio)
        return max(1, whole if abs(ratio - whole) < 1e-9 else math.ceil(ratio))

    def step(self, tau: float, delta_cmd: float) -> State:
        """Apply throttle ``tau`` [-] and steering command ``delta_cmd`` [rad] for one control period.

        Raises:
            InputError: if an input is NaN or infinite.
            PhysicsDivergenceError: if the simulation diverged.
        """
        if not self.vehicle.ideal_actuators:
            t = self._state.t + self.control_period
            self.advance(tau, delta_cmd, self.control_period)
            self._state = dataclasses.replace(self._state, t=t)
            return self._state
        tau, delta_cmd = self.saturate(tau, delta_cmd)
        self._last_input = (tau, delta_cmd)
        self._steps += 1
        self._state = self._advance(tau, delta_cmd)
        return self._state

    def _restart_clock(self) -> None:
        """Time 0, no steps (at reset)."""
        self._origin = 0.0
        self._steps = 0
        self._clock = 0.0

    def _time(self) -> float:
        """Time after the step in progress: the time of the last ``advance`` (0 after reset) plus the steps since
        then x control period (no accumulated rounding), s."""
        return self._origin + self._steps * self.control_period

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
        described = {"plant": self.name, "preset": self.preset, "settings": dataclasses.asdict(self.settings)}
        if self.vehicle != NIGEL:  # Nigel's runs read as they did before vehicles were data
            described["vehicle"] = self.vehicle.to_dict()
        return described


def validate_reset(steer_max_rad: float = NIGEL.steer_max_rad, **values: float) -> None:
    """Raise ``InputError`` unless every reset value is finite and delta is within the steering range."""
    for label, value in values.items():
        if not math.isfinite(value):
            raise InputError(f"reset: {label} must be finite, got {value!r}")
    if abs(values["delta"]) > steer_max_rad:
        raise InputError(f"reset: delta must be within +-{steer_max_rad} rad, got {values['delta']}")


def slope_acceleration(slope_rad: float, theta: float) -> tuple[float, float]:
    """Gravity's body-frame (longitudinal, lateral) acceleration on a road sloped ``slope_rad`` uphill along the
    world x axis, for heading ``theta``: (-g sin(slope) cos(theta), g sin(slope) sin(theta)), m/s^2."""
    along = GRAVITY_MPS2 * math.sin(slope_rad)
    return -along * math.cos(theta), along * math.sin(theta)

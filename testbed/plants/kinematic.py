"""The kinematic bicycle behind the ``Plant`` interface.

The kinematic bicycle (rear-axle reference point) is

    x' = v cos(theta),  y' = v sin(theta),  theta' = v tan(delta) / L,
    v' = (v_ss(tau) - v) / T_v                              (first-order speed lag),

with v_ss the throttle-to-speed map (docs/design.md §2 table by default, or one identified from straight
runs) and delta the steering command, clipped to the steering range and slew-limited exactly as the
servo does (the angle ramps at the slew rate until it reaches the command). Within a control period
v(t) and delta(t) are known in closed form, so only (x, y, theta) are integrated, by RK4 substeps.
``bicycle_rollout`` is the same integration for a batch of runs (``testbed.identify.kinematic`` identifies
the tau -> v map and the speed lag from straight runs).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.car import vehicle
from testbed.car.spec import VehicleSpec
from testbed.car.speed_map import SpeedMap
from testbed.car.vehicle import NIGEL
from testbed.errors import ConfigError
from testbed.plants.base import Plant, State, rk4_step, slope_acceleration, validate_reset

RISE_FRACTION = 0.632
"""The speed lag T_v is the time to this fraction (1 - 1/e) of the steady-state speed from rest."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class BicycleSettings:
    """Settings of the kinematic-bicycle plant.

    Attributes:
        wheelbase_m: wheelbase L, m.
        speed_lag_s: time constant T_v of the first-order speed response, s.
        control_rate_hz: control rate, Hz.
        substeps: RK4 steps per control period.
        speed_map_tau: throttle points of the tau -> v_ss map, [-].
        speed_map_mps: steady-state speeds at ``speed_map_tau``, m/s.
    """

    wheelbase_m: float = vehicle.WHEELBASE_M
    speed_lag_s: float = 0.1
    control_rate_hz: float = 30.0
    substeps: int = 10
    speed_map_tau: tuple[float, ...] = tuple(vehicle.SPEED_TABLE_TAU.tolist())
    speed_map_mps: tuple[float, ...] = tuple(vehicle.SPEED_TABLE_MPS.tolist())

    def __post_init__(self) -> None:
        for name in ("wheelbase_m", "speed_lag_s", "control_rate_hz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"bicycle setting {name!r} must be a positive number, got {value!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ConfigError(f"bicycle setting 'substeps' must be an integer >= 1, got {self.substeps!r}")
        try:
            self.speed_map()
        except ValueError as error:
            raise ConfigError(f"bicycle setting speed_map: {error}") from None

    def speed_map(self) -> SpeedMap:
        """The tau <-> v_ss map of ``speed_map_tau`` and ``speed_map_mps``."""
        return SpeedMap(np.array(self.speed_map_tau, dtype=float), np.array(self.speed_map_mps, dtype=float))


class KinematicBicyclePlant(Plant):
    """The kinematic bicycle with the tau -> v map and a first-order speed lag (module docstring).

    Args:
        settings: plant settings; defaults if None.
    """

    name = "kinematic-bicycle"
    settings_type = BicycleSettings

    def __init__(self, settings: BicycleSettings | None = None, vehicle: VehicleSpec = NIGEL):
        car = vehicle
        settings = settings or BicycleSettings(**self.vehicle_settings(car))
        super().__init__(settings, car)
        self.speed_map = settings.speed_map()
        self._h = self.control_period / settings.substeps
        self.reset()

    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        validate_reset(self.vehicle.steer_max_rad, x=x, y=y, theta=theta, v=v, delta=delta)
        self._last_input = (0.0, delta)
        self._hold_actuators(delta)
        self._restart_clock()
        self._state = State(0.0, x, y, theta, v, v * math.tan(delta) / self.settings.wheelbase_m, delta)
        return self._state

    @staticmethod
    def vehicle_settings(car: VehicleSpec) -> dict[str, Any]:
        """The settings vehicle ``car`` sets (wheelbase, speed lag, its speed table; a speed car's map is the
        identity, its commands being speeds); none for Nigel, whose figures are the defaults."""
        if car == NIGEL:
            return {}
        table = (car.speed_table_tau, car.speed_table_mps) if car.actuation == "throttle" else ((1.0,), (1.0,))
        return {
            "wheelbase_m": car.wheelbase_m,
            "speed_lag_s": car.speed_lag_s,
            "speed_map_tau": table[0],
            "speed_map_mps": table[1],
        }

    def _advance(self, tau: float, delta_cmd: float) -> State:
        return State(self._time(), *self._integrate(tau, delta_cmd, self.control_period, self.settings.substeps, 0.0))

    def _advance_for(
        self, tau: float, delta_cmd: float, duration: float, force: tuple[float, float], slope: float
    ) -> tuple[float, float, float, float, float, float]:
        """The kinematic bicycle cannot slip: a lateral force does nothing; the longitudinal force and the slope
        accelerate it, a_x = F_x / m - g sin(slope) cos(theta) (theta at the interval's start), which moves the
        speed lag's target by a_x T_v."""
        along, _ = slope_acceleration(slope, self._state.theta)
        extra = force[0] / self.vehicle.mass_kg + along
        return self._integrate(tau, delta_cmd, duration, self.substeps_for(duration, self._h), extra)

    def _integrate(
        self, tau: float, delta_cmd: float, period: float, substeps: int, acceleration: float
    ) -> tuple[float, float, float, float, float, float]:
        """(x, y, theta, v, omega, delta) after ``period`` s in ``substeps`` RK4 steps, with an extra constant
        longitudinal ``acceleration`` (m/s^2) on the speed."""
        s = self._state
        inv_l = 1.0 / self.settings.wheelbase_m
        car = self.vehicle
        v_target = float(self.speed_map.speed(tau)) if car.actuation == "throttle" else tau
        if acceleration:
            v_target += acceleration * self.settings.speed_lag_s
        speed, steer = _closed_form(
            s.v, s.delta, v_target, delta_cmd, self.settings.speed_lag_s, car.steer_slew_radps, car.accel_max_mps2
        )

        h = self._h if period == self.control_period else period / substeps
        x, y, theta = _pose_rk4(speed, steer, inv_l, (s.x, s.y, s.theta), h, substeps)
        v, delta = speed(period), steer(period)
        return x, y, theta, v, v * math.tan(delta) * inv_l, delta

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "speed_map": self.speed_map.to_dict()}


def _pose_rk4(
    speed: Any, steer: Any, inv_l: float, pose: tuple[float, float, float], h: float, substeps: int
) -> tuple[float, float, float]:
    """(x, y, theta) after ``substeps`` RK4 steps of ``h`` s of x' = v cos(theta), y' = v sin(theta), theta' =
    v tan(delta) / L, with v = speed(s) and delta = steer(s) from the period's start: ``rk4_step``'s arithmetic,
    operation for operation, on floats instead of arrays (8x faster, a control step 5x: 62 against 300 us; same bits,
    ``tests/plants/test_analytic.py``), the stage functions evaluated once per distinct time (RK4's two midpoint
    stages share v and delta)."""
    x, y, theta = pose
    half, sixth = h / 2, h / 6
    for k in range(substeps):
        t = k * h
        v1, v2, v4 = speed(t), speed(t + half), speed(t + h)
        w1, w2, w4 = math.tan(steer(t)), math.tan(steer(t + half)), math.tan(steer(t + h))
        x1, y1, t1 = v1 * math.cos(theta), v1 * math.sin(theta), v1 * w1 * inv_l
        th = theta + half * t1
        x2, y2, t2 = v2 * math.cos(th), v2 * math.sin(th), v2 * w2 * inv_l
        th = theta + half * t2
        x3, y3 = v2 * math.cos(th), v2 * math.sin(th)
        th = theta + h * t2
        x4, y4, t4 = v4 * math.cos(th), v4 * math.sin(th), v4 * w4 * inv_l
        x = x + sixth * (x1 + 2 * x2 + 2 * x3 + x4)
        y = y + sixth * (y1 + 2 * y2 + 2 * y3 + y4)
        theta = theta + sixth * (t1 + 2 * t2 + 2 * t2 + t4)
    return x, y, theta


def _closed_form(
    v0: float, delta0: float, v_target: float, delta_cmd: float, lag: float, slew: float, accel_max: float = math.inf
) -> tuple[Any, Any]:
    """(v(s), delta(s)) over one control period from its start (s in seconds): the first-order speed lag, its
    acceleration clipped to ``accel_max`` (a ramp at the limit while (v_target - v) / lag exceeds it, then the
    lag), and the steering angle ramping at the slew rate until it reaches the command."""
    rate = math.copysign(slew, delta_cmd - delta0)
    reach = abs(delta_cmd - delta0) / slew
    gap = v_target - v0
    ramp = (abs(gap) - accel_max * lag) / accel_max if math.isfinite(accel_max) else 0.0

    def speed(s: float) -> float:
        if ramp <= 0:
            return v_target + (v0 - v_target) * math.exp(-s / lag)
        if s <= ramp:
            return v0 + math.copysign(accel_max, gap) * s
        return v_target - math.copysign(accel_max * lag, gap) * math.exp(-(s - ramp) / lag)

    def steer(s: float) -> float:
        return delta_cmd if s >= reach else delta0 + rate * s

    return speed, steer


def bicycle_rollout(
    initial: np.ndarray, inputs: np.ndarray, settings: BicycleSettings | None = None, car: VehicleSpec = NIGEL
) -> np.ndarray:
    """The kinematic-bicycle plant's equations for many runs at once: the same integration as
    ``KinematicBicyclePlant`` of vehicle ``car`` (its ranges, slew rate, servo gain and offset; a speed car's
    acceleration limit), elementwise over the batch; the actuation latency is not modelled here.

    Args:
        initial: initial states (x, y, theta, v, delta), shape ``(w, 5)``, ``[m, m, rad, m/s, rad]``.
        inputs: (tau, delta_cmd) per control step, shape ``(w, h, 2)``, ``[-, rad]``; saturated here as
            the plant does.
        settings: plant settings (wheelbase, speed lag, speed map, rate, substeps); defaults if None.

    Returns:
        states (x, y, theta, v, delta), shape ``(w, h + 1, 5)``; ``[:, 0]`` is ``initial``.
    """
    settings = settings or BicycleSettings()
    speed_map = settings.speed_map()
    period = 1.0 / settings.control_rate_hz
    h = period / settings.substeps
    inv_l = 1.0 / settings.wheelbase_m
    lag = settings.speed_lag_s
    slew = car.steer_slew_radps
    inputs = np.asarray(inputs, dtype=float)
    tau = np.clip(inputs[..., 0], *car.drive_range)
    command = np.clip(inputs[..., 1], -car.steer_max_rad, car.steer_max_rad)
    if not (car.steer_gain == 1.0 and car.steer_offset_rad == 0.0):
        command = np.clip(car.steer_gain * command + car.steer_offset_rad, -car.steer_max_rad, car.steer_max_rad)
    v_targets = speed_map.speed(tau) if car.actuation == "throttle" else tau
    limit = car.accel_max_mps2
    out = np.empty((inputs.shape[0], inputs.shape[1] + 1, 5))
    out[:, 0] = initial
    pose = np.array(initial[:, :3], dtype=float).T  # (3, w): x, y, theta
    v0, d0 = (np.array(initial[:, i], dtype=float) for i in (3, 4))
    for k in range(inputs.shape[1]):
        v_target, d_cmd = v_targets[:, k], command[:, k]
        rate = np.copysign(slew, d_cmd - d0)
        reach = np.abs(d_cmd - d0) / slew
        speed = _speed_law(v0, v_target, lag, limit)

        def rates(s: float, y: np.ndarray, speed=speed, d0=d0, d_cmd=d_cmd, rate=rate, reach=reach):
            v = speed(s)
            steer = np.where(s >= reach, d_cmd, d0 + rate * s)
            return np.stack([v * np.cos(y[2]), v * np.sin(y[2]), v * np.tan(steer) * inv_l])

        for j in range(settings.substeps):
            pose = rk4_step(rates, j * h, pose, h)
        v0 = speed(period)
        d0 = np.where(period >= reach, d_cmd, d0 + rate * period)
        out[:, k + 1] = np.column_stack([pose.T, v0, d0])
    return out


def _speed_law(v0: np.ndarray, v_target: np.ndarray, lag: float, limit: float) -> Any:
    """v(s) over a control period for a batch: the first-order lag, its acceleration clipped to ``limit`` (the
    elementwise form of ``_closed_form``'s speed)."""
    if not math.isfinite(limit):
        return lambda s: v_target + (v0 - v_target) * math.exp(-s / lag)
    gap = v_target - v0
    ramp = (np.abs(gap) - limit * lag) / limit
    sign = np.sign(gap)

    def speed(s: float) -> np.ndarray:
        lagging = v_target + (v0 - v_target) * math.exp(-s / lag)
        ramping = np.where(s <= ramp, v0 + sign * limit * s, v_target - sign * limit * lag * np.exp(-(s - ramp) / lag))
        return np.where(ramp > 0, ramping, lagging)

    return speed


def crossing_time(t: np.ndarray, values: np.ndarray, level: float) -> float:
    """First time ``values`` reaches ``level``, linearly interpolated between samples, s (NaN if never)."""
    above = np.nonzero(values >= level)[0]
    if len(above) == 0:
        return float("nan")
    k = above[0]
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - values[k - 1]) / (values[k] - values[k - 1]) * (t[k] - t[k - 1]))

"""Analytic plants behind the ``Plant`` interface: the kinematic bicycle.

The kinematic bicycle (rear-axle reference point) is

    x' = v cos(theta),  y' = v sin(theta),  theta' = v tan(delta) / L,
    v' = (v_ss(tau) - v) / T_v                              (first-order speed lag),

with v_ss the throttle-to-speed map (DESIGN.md §2 table by default, or one identified from straight
runs) and delta the steering command, clipped to the steering range and slew-limited exactly as the
servo does (the angle ramps at the slew rate until it reaches the command). Within a control period
v(t) and delta(t) are known in closed form, so only (x, y, theta) are integrated, by RK4 substeps.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed import vehicle
from testbed.errors import ConfigError
from testbed.plant import Plant, State, validate_reset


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
            vehicle.SpeedMap(np.array(self.speed_map_tau), np.array(self.speed_map_mps))
        except ValueError as error:
            raise ConfigError(f"bicycle setting speed_map: {error}") from None


class KinematicBicyclePlant(Plant):
    """The kinematic bicycle with the tau -> v map and a first-order speed lag (module docstring).

    Args:
        settings: plant settings; defaults if None.
    """

    name = "kinematic-bicycle"
    settings_type = BicycleSettings

    def __init__(self, settings: BicycleSettings | None = None):
        settings = settings or BicycleSettings()
        super().__init__(settings)
        self.speed_map = vehicle.SpeedMap(np.array(settings.speed_map_tau), np.array(settings.speed_map_mps))
        self._h = self.control_period / settings.substeps
        self.reset()

    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        validate_reset(x=x, y=y, theta=theta, v=v, delta=delta)
        self._last_input = (0.0, delta)
        self._steps = 0
        self._state = State(0.0, x, y, theta, v, v * math.tan(delta) / self.settings.wheelbase_m, delta)
        return self._state

    def _advance(self, tau: float, delta_cmd: float) -> State:
        s = self._state
        period = self.control_period
        lag = self.settings.speed_lag_s
        inv_l = 1.0 / self.settings.wheelbase_m
        v_target = float(self.speed_map.speed(tau))
        rate = math.copysign(vehicle.STEER_SLEW_RADPS, delta_cmd - s.delta)
        reach = abs(delta_cmd - s.delta) / vehicle.STEER_SLEW_RADPS

        def v_at(tau_s: float) -> float:
            return v_target + (s.v - v_target) * math.exp(-tau_s / lag)

        def delta_at(tau_s: float) -> float:
            return delta_cmd if tau_s >= reach else s.delta + rate * tau_s

        def rates(tau_s: float, theta: float) -> tuple[float, float, float]:
            v = v_at(tau_s)
            return v * math.cos(theta), v * math.sin(theta), v * math.tan(delta_at(tau_s)) * inv_l

        x, y, theta = s.x, s.y, s.theta
        h = self._h
        for k in range(self.settings.substeps):
            t0 = k * h
            k1 = rates(t0, theta)
            k2 = rates(t0 + h / 2, theta + h / 2 * k1[2])
            k3 = rates(t0 + h / 2, theta + h / 2 * k2[2])
            k4 = rates(t0 + h, theta + h * k3[2])
            x += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            y += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            theta += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        v = v_at(period)
        delta = delta_at(period)
        return State(self._time(), x, y, theta, v, v * math.tan(delta) * inv_l, delta)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "speed_map": self.speed_map.to_dict()}


def bicycle_rollout(initial: np.ndarray, inputs: np.ndarray, settings: BicycleSettings | None = None) -> np.ndarray:
    """The kinematic-bicycle plant's equations for many runs at once (the same integration as
    ``KinematicBicyclePlant``, vectorized over the batch; ``tests/test_analytic.py`` checks they agree).

    Args:
        initial: initial states (x, y, theta, v, delta), shape ``(w, 5)``, ``[m, m, rad, m/s, rad]``.
        inputs: (tau, delta_cmd) per control step, shape ``(w, h, 2)``, ``[-, rad]``; saturated here as
            the plant does.
        settings: plant settings (wheelbase, speed lag, speed map, rate, substeps); defaults if None.

    Returns:
        states (x, y, theta, v, delta), shape ``(w, h + 1, 5)``; ``[:, 0]`` is ``initial``.
    """
    settings = settings or BicycleSettings()
    speed_map = vehicle.SpeedMap(np.array(settings.speed_map_tau), np.array(settings.speed_map_mps))
    period = 1.0 / settings.control_rate_hz
    h = period / settings.substeps
    inv_l = 1.0 / settings.wheelbase_m
    lag = settings.speed_lag_s
    slew = vehicle.STEER_SLEW_RADPS
    inputs = np.asarray(inputs, dtype=float)
    tau = np.clip(inputs[..., 0], -vehicle.THROTTLE_MAX, vehicle.THROTTLE_MAX)
    command = np.clip(inputs[..., 1], -vehicle.STEER_MAX_RAD, vehicle.STEER_MAX_RAD)
    v_targets = speed_map.speed(tau)
    out = np.empty((inputs.shape[0], inputs.shape[1] + 1, 5))
    out[:, 0] = initial
    x, y, theta, v0, d0 = (np.array(initial[:, i], dtype=float) for i in range(5))
    for k in range(inputs.shape[1]):
        v_target, d_cmd = v_targets[:, k], command[:, k]
        rate = np.copysign(slew, d_cmd - d0)
        reach = np.abs(d_cmd - d0) / slew

        def speed_steer(s: float, v0=v0, d0=d0, v_target=v_target, d_cmd=d_cmd, rate=rate, reach=reach):
            v = v_target + (v0 - v_target) * math.exp(-s / lag)
            return v, v * np.tan(np.where(s >= reach, d_cmd, d0 + rate * s)) * inv_l

        for j in range(settings.substeps):
            (va, wa), (vm, wm), (vb, wb) = (speed_steer(j * h + f * h) for f in (0.0, 0.5, 1.0))
            th2 = theta + h / 2 * wa
            th3 = theta + h / 2 * wm
            th4 = theta + h * wm
            x = x + h / 6 * (va * np.cos(theta) + 2 * vm * np.cos(th2) + 2 * vm * np.cos(th3) + vb * np.cos(th4))
            y = y + h / 6 * (va * np.sin(theta) + 2 * vm * np.sin(th2) + 2 * vm * np.sin(th3) + vb * np.sin(th4))
            theta = theta + h / 6 * (wa + 4 * wm + wb)
        v0 = v_target + (v0 - v_target) * math.exp(-period / lag)
        d0 = np.where(period >= reach, d_cmd, d0 + rate * period)
        out[:, k + 1] = np.column_stack([x, y, theta, v0, d0])
    return out

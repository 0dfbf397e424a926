"""The dynamic bicycle with linear tires behind the ``Plant`` interface (DESIGN.md §3).

State at the centre of gravity: position, yaw theta, body velocities (v_x, v_y), yaw rate omega, and the
steering angle delta (slew-limited exactly like the servo). With slip angles
alpha_f = atan2(v_y + l_f omega, v_x) - delta and alpha_r = atan2(v_y - l_r omega, v_x), lateral tire
forces F_f = -C alpha_f and F_r = -C alpha_r (C: Nigel's cornering stiffness per axle), and the
longitudinal speed following the tau -> v map with a first-order lag:

    v_x' = (v_ss(tau) - v_x) / T_v + omega v_y
    v_y' = (F_f cos(delta) + F_r) / m - omega v_x
    omega' = (l_f F_f cos(delta) - l_r F_r) / I_z

Below ``blend_speed`` the tire model is stiff and ill-posed (the slip angles are undefined at rest), so
v_y and omega are blended into their kinematic values (v_y = l_r omega, omega = v_x tan(delta) / L), as
is usual for such models. The reported state is the rear-axle point's, like every plant's.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.car import vehicle
from testbed.errors import ConfigError
from testbed.plants.base import Plant, State, rk4_step, slope_acceleration, validate_reset


@dataclasses.dataclass(frozen=True, kw_only=True)
class DynamicBicycleSettings:
    """Settings of the dynamic-bicycle plant (DESIGN.md §2 figures by default).

    Attributes:
        mass_kg: m, kg. yaw_inertia_kgm2: I_z about the CG, kg m^2.
        cg_to_front_m: l_f, m. cg_to_rear_m: l_r, m.
        cornering_stiffness_nprad: C per axle, N/rad.
        speed_lag_s: T_v, s. control_rate_hz: Hz. substeps: RK4 steps per control period.
        blend_speed_mps: below it the lateral dynamics blend into the kinematic ones, m/s.
    """

    mass_kg: float = vehicle.MASS_KG
    yaw_inertia_kgm2: float = vehicle.YAW_INERTIA_KGM2
    cg_to_front_m: float = vehicle.CG_TO_FRONT_AXLE_M
    cg_to_rear_m: float = vehicle.CG_TO_REAR_AXLE_M
    cornering_stiffness_nprad: float = vehicle.CORNERING_STIFFNESS_NPRAD
    speed_lag_s: float = 0.1
    control_rate_hz: float = 30.0
    substeps: int = 20
    blend_speed_mps: float = 0.05

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "substeps":
                if not (isinstance(value, int) and value >= 1):
                    raise ConfigError(f"dynamic-bicycle setting 'substeps' must be an integer >= 1, got {value!r}")
            elif not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"dynamic-bicycle setting {f.name!r} must be a positive number, got {value!r}")


class DynamicBicyclePlant(Plant):
    """The dynamic bicycle with linear tires (module docstring)."""

    name = "dynamic-bicycle"
    settings_type = DynamicBicycleSettings

    def __init__(self, settings: DynamicBicycleSettings | None = None):
        settings = settings or DynamicBicycleSettings()
        super().__init__(settings)
        self.speed_map = vehicle.SpeedMap()
        self._h = self.control_period / settings.substeps
        self._wheelbase = settings.cg_to_front_m + settings.cg_to_rear_m
        self._z = np.zeros(6)  # x_cg, y_cg, theta, v_x, v_y, omega
        self._delta = 0.0
        self.reset()

    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        validate_reset(x=x, y=y, theta=theta, v=v, delta=delta)
        lr = self.settings.cg_to_rear_m
        omega = v * math.tan(delta) / self._wheelbase
        self._z = np.array([x + lr * math.cos(theta), y + lr * math.sin(theta), theta, v, lr * omega, omega])
        self._delta = delta
        self._last_input = (0.0, delta)
        self._restart_clock()
        self._state = self._observe()
        return self._state

    def _observe(self) -> State:
        xc, yc, theta, vx, vy, omega = self._z.tolist()
        lr = self.settings.cg_to_rear_m
        x, y = xc - lr * math.cos(theta), yc - lr * math.sin(theta)
        return State(self._time(), x, y, theta, vx, omega, self._delta, vy - lr * omega)  # the rear axle's v_y

    def _rates(
        self, z: np.ndarray, v_target: float, delta: float, push: tuple[float, float, float] | None = None
    ) -> np.ndarray:
        """dz/dt; ``push``: (F_x, F_y, slope) on the CG, the body-frame force (N) and the road's slope (rad)."""
        s = self.settings
        _, _, theta, vx, vy, omega = z
        c, si = math.cos(theta), math.sin(theta)
        lf, lr = s.cg_to_front_m, s.cg_to_rear_m
        dvx = (v_target - vx) / s.speed_lag_s + omega * vy
        blend = min(1.0, max(vx, 0.0) / s.blend_speed_mps)  # reversing: kinematic
        if blend > 0:
            alpha_f = math.atan2(vy + lf * omega, vx) - delta
            alpha_r = math.atan2(vy - lr * omega, vx)
            ff = -s.cornering_stiffness_nprad * alpha_f
            fr = -s.cornering_stiffness_nprad * alpha_r
            dvy_dyn = (ff * math.cos(delta) + fr) / s.mass_kg - omega * vx
            domega_dyn = (lf * ff * math.cos(delta) - lr * fr) / s.yaw_inertia_kgm2
        else:
            dvy_dyn = domega_dyn = 0.0
        # kinematic targets, approached with the speed lag's time constant where the tires cannot act
        omega_kin = vx * math.tan(delta) / self._wheelbase
        dvy_kin = (lr * omega_kin - vy) / s.speed_lag_s
        domega_kin = (omega_kin - omega) / s.speed_lag_s
        dvy = blend * dvy_dyn + (1 - blend) * dvy_kin
        domega = blend * domega_dyn + (1 - blend) * domega_kin
        if push is not None:  # the tires hold the car against a lateral push only when they roll
            along, across = slope_acceleration(push[2], theta)
            dvx += push[0] / s.mass_kg + along
            dvy += blend * (push[1] / s.mass_kg + across)
        return np.array([vx * c - vy * si, vx * si + vy * c, omega, dvx, dvy, domega])

    def _advance(self, tau: float, delta_cmd: float) -> State:
        self._integrate(tau, delta_cmd, self._h, self.settings.substeps, None)
        return self._observe()

    def _advance_for(
        self, tau: float, delta_cmd: float, duration: float, force: tuple[float, float], slope: float
    ) -> tuple[float, ...]:
        """The force acts at the centre of gravity, the slope through gravity's body-frame components."""
        n = self.substeps_for(duration, self._h)
        self._integrate(tau, delta_cmd, duration / n, n, (force[0], force[1], slope))
        state = self._observe()
        return state.x, state.y, state.theta, state.v, state.omega, state.delta, state.vy

    def _integrate(
        self, tau: float, delta_cmd: float, h: float, substeps: int, push: tuple[float, float, float] | None
    ) -> None:
        """``substeps`` RK4 steps of ``h`` s with the steering slew-limited exactly, onto ``_z`` and ``_delta``."""
        v_target = float(self.speed_map.speed(tau))
        rate = vehicle.STEER_SLEW_RADPS * h
        z = self._z
        for _ in range(substeps):
            d0 = self._delta
            d1 = d0 + min(max(delta_cmd - d0, -rate), rate)
            dm = 0.5 * (d0 + d1)

            def rates(s: float, z: np.ndarray, d0: float = d0, dm: float = dm, d1: float = d1) -> np.ndarray:
                # the slew-limited angle is linear over the substep: its start, mid and end values at RK4's stages
                return self._rates(z, v_target, d0 if s == 0.0 else dm if s < h else d1, push)

            z = rk4_step(rates, 0.0, z, h)
            self._delta = d1
        self._z = z

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "speed_map": self.speed_map.to_dict()}

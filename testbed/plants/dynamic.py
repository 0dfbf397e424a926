"""The dynamic bicycle with saturating tires behind the ``Plant`` interface (docs/design.md §3).

State at the centre of gravity: position, yaw theta, body velocities (v_x, v_y), yaw rate omega, and the
steering angle delta (slew-limited exactly like the servo). With slip angles
alpha_f = atan2(v_y + l_f omega, v_x) - delta and alpha_r = atan2(v_y - l_r omega, v_x), lateral tire
forces F = fiala(alpha, C(v_x), mu F_z) per axle (``testbed.plants.tires.fiala_force``; the rear's mu
scaled by ``rear_mu_ratio``; linear, -C alpha, when ``tire_mu`` is 0), each axle's cornering stiffness
C(v_x) = C_0 + C_1 |v_x| (MuJoCo's contact behaves like C_1 > 0, ``models/README.md``), static loads
F_z,f = m g l_r / L and F_z,r = m g l_f / L, and the longitudinal
speed following the tau -> v map with a first-order lag:

    v_x' = (v_ss(tau) - v_x) / T_v + omega v_y
    v_y' = (F_f cos(delta) + F_r) / m - omega v_x
    omega' = (l_f F_f cos(delta) - l_r F_r) / I_z

Below ``blend_speed`` the tire model is stiff and ill-posed (the slip angles are undefined at rest), so
v_y and omega are blended into their kinematic values (v_y = l_r omega, omega = v_x tan(delta) / L), as
is usual for such models. The reported state is the rear-axle point's, like every plant's. ``dynamic_rates``
is the same ODE vectorized over leading axes (the dynamic NMPC's model); ``identify_dynamic_bicycle``
(``testbed.identify.dynamic``) fits the tires and the speed map to a campaign's runs.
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
from testbed.plants.base import GRAVITY_MPS2, Plant, State, rk4_step_floats, slope_acceleration, validate_reset
from testbed.plants.tires import ARRAY_MATH, SCALAR_MATH, fiala

_NONNEGATIVE = ("front_stiffness_per_mps", "rear_stiffness_per_mps", "tire_mu")


@dataclasses.dataclass(frozen=True, kw_only=True)
class DynamicBicycleSettings:
    """Settings of the dynamic-bicycle plant (docs/design.md §2 figures and linear tires by default).

    Attributes:
        mass_kg: m, kg. yaw_inertia_kgm2: I_z about the CG, kg m^2.
        cg_to_front_m: l_f, m. cg_to_rear_m: l_r, m.
        front_stiffness_nprad, rear_stiffness_nprad: each axle's cornering stiffness at rest C_0, N/rad.
        front_stiffness_per_mps, rear_stiffness_per_mps: its growth with forward speed C_1, N/rad per m/s.
        tire_mu: the tire-road friction of the Fiala tire; 0: linear tires that never saturate.
        rear_mu_ratio: the rear axle's friction as a share of the front's (a driven axle spends some of its
            grip on traction: an identified rear tire saturates earlier).
        speed_lag_s: T_v, s. speed_map_tau, speed_map_mps: the tau -> v_ss map's points.
        control_rate_hz: Hz. substeps: RK4 steps per control period.
        blend_speed_mps: below it the lateral dynamics blend into the kinematic ones, m/s.
    """

    mass_kg: float = vehicle.MASS_KG
    yaw_inertia_kgm2: float = vehicle.YAW_INERTIA_KGM2
    cg_to_front_m: float = vehicle.CG_TO_FRONT_AXLE_M
    cg_to_rear_m: float = vehicle.CG_TO_REAR_AXLE_M
    front_stiffness_nprad: float = vehicle.CORNERING_STIFFNESS_NPRAD
    rear_stiffness_nprad: float = vehicle.CORNERING_STIFFNESS_NPRAD
    front_stiffness_per_mps: float = 0.0
    rear_stiffness_per_mps: float = 0.0
    tire_mu: float = 0.0
    rear_mu_ratio: float = 1.0
    speed_lag_s: float = 0.1
    speed_map_tau: tuple[float, ...] = tuple(vehicle.SPEED_TABLE_TAU.tolist())
    speed_map_mps: tuple[float, ...] = tuple(vehicle.SPEED_TABLE_MPS.tolist())
    control_rate_hz: float = 30.0
    substeps: int = 20
    blend_speed_mps: float = 0.05

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "substeps":
                if not (isinstance(value, int) and value >= 1):
                    raise ConfigError(f"dynamic-bicycle setting 'substeps' must be an integer >= 1, got {value!r}")
            elif f.name.startswith("speed_map"):
                continue
            elif f.name in _NONNEGATIVE or f.name.endswith("stiffness_nprad"):
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                    raise ConfigError(f"dynamic-bicycle setting {f.name!r} must be a number >= 0, got {value!r}")
            elif not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"dynamic-bicycle setting {f.name!r} must be a positive number, got {value!r}")
        for axle in ("front", "rear"):
            if getattr(self, f"{axle}_stiffness_nprad") + getattr(self, f"{axle}_stiffness_per_mps") <= 0:
                raise ConfigError(f"dynamic-bicycle: the {axle} axle needs a cornering stiffness > 0")
        try:
            self.speed_map()
        except ValueError as error:
            raise ConfigError(f"dynamic-bicycle setting speed_map: {error}") from None

    def speed_map(self) -> SpeedMap:
        """The tau <-> v_ss map of ``speed_map_tau`` and ``speed_map_mps``."""
        return SpeedMap(np.array(self.speed_map_tau, dtype=float), np.array(self.speed_map_mps, dtype=float))

    def loads(self) -> tuple[float, float]:
        """Each axle's static load F_z (front, rear), N."""
        per_m = self.mass_kg * GRAVITY_MPS2 / (self.cg_to_front_m + self.cg_to_rear_m)
        return per_m * self.cg_to_rear_m, per_m * self.cg_to_front_m

    def peaks(self) -> tuple[float, float]:
        """Each axle's peak lateral force mu F_z (front, rear), N; 0 for linear tires."""
        front, rear = self.loads()
        return self.tire_mu * front, self.tire_mu * self.rear_mu_ratio * rear


def rates(
    theta: Any,
    vx: Any,
    vy: Any,
    omega: Any,
    v_target: Any,
    delta: Any,
    settings: DynamicBicycleSettings,
    lib: Any,
    accel_max: float = math.inf,
) -> tuple[Any, ...]:
    """The module docstring's ODE and blend, written once over ``lib`` (``testbed.plants.tires.SCALAR_MATH`` on
    floats for the plant, ``ARRAY_MATH`` on arrays for ``dynamic_rates``): the six derivatives of the CG state;
    a speed car's motor controller clips the speed lag's acceleration to ``accel_max``."""
    s = settings
    lf, lr = s.cg_to_front_m, s.cg_to_rear_m
    speed = abs(vx)
    peak_f, peak_r = s.peaks()
    alpha_f = lib.atan2(vy + lf * omega, vx) - delta
    alpha_r = lib.atan2(vy - lr * omega, vx)
    ff = fiala(alpha_f, s.front_stiffness_nprad + s.front_stiffness_per_mps * speed, peak_f, lib)
    fr = fiala(alpha_r, s.rear_stiffness_nprad + s.rear_stiffness_per_mps * speed, peak_r, lib)
    cos_d = lib.cos(delta)
    blend = lib.clip(vx / s.blend_speed_mps, 0.0, 1.0)  # reversing: kinematic
    omega_kin = vx * lib.tan(delta) / (lf + lr)
    dvy = blend * ((ff * cos_d + fr) / s.mass_kg - omega * vx) + (1 - blend) * (lr * omega_kin - vy) / s.speed_lag_s
    domega = (
        blend * (lf * ff * cos_d - lr * fr) / s.yaw_inertia_kgm2 + (1 - blend) * (omega_kin - omega) / s.speed_lag_s
    )
    c, si = lib.cos(theta), lib.sin(theta)
    pull = (v_target - vx) / s.speed_lag_s
    if accel_max != math.inf:
        pull = lib.clip(pull, -accel_max, accel_max)
    dvx = pull + omega * vy
    return vx * c - vy * si, vx * si + vy * c, omega, dvx, dvy, domega


def dynamic_rates(
    z: np.ndarray, v_target: np.ndarray, delta: np.ndarray, settings: DynamicBicycleSettings
) -> np.ndarray:
    """dz/dt of the CG state z = (x, y, theta, v_x, v_y, omega), shape ``(..., 6)``, at speed target ``v_target``
    and steering angle ``delta`` (broadcast against z's leading axes): ``rates`` on arrays."""
    out = rates(z[..., 2], z[..., 3], z[..., 4], z[..., 5], v_target, delta, settings, ARRAY_MATH)
    return np.stack(np.broadcast_arrays(*out), axis=-1)


class DynamicBicyclePlant(Plant):
    """The dynamic bicycle with saturating tires (module docstring)."""

    name = "dynamic-bicycle"
    settings_type = DynamicBicycleSettings

    def __init__(self, settings: DynamicBicycleSettings | None = None, vehicle: VehicleSpec = NIGEL):
        car = vehicle
        settings = settings or DynamicBicycleSettings(**self.vehicle_settings(car))
        super().__init__(settings, car)
        self.speed_map = settings.speed_map()
        self._h = self.control_period / settings.substeps
        self._wheelbase = settings.cg_to_front_m + settings.cg_to_rear_m
        self._accel_max = self.vehicle.accel_max_mps2
        self._z = np.zeros(6)  # x_cg, y_cg, theta, v_x, v_y, omega
        self._delta = 0.0
        self.reset()

    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        validate_reset(self.vehicle.steer_max_rad, x=x, y=y, theta=theta, v=v, delta=delta)
        lr = self.settings.cg_to_rear_m
        omega = v * math.tan(delta) / self._wheelbase
        self._z = np.array([x + lr * math.cos(theta), y + lr * math.sin(theta), theta, v, lr * omega, omega])
        self._delta = delta
        self._last_input = (0.0, delta)
        self._hold_actuators(delta)
        self._restart_clock()
        self._state = self._observe()
        return self._state

    @staticmethod
    def vehicle_settings(car: VehicleSpec) -> dict[str, Any]:
        """The settings vehicle ``car`` sets (mass, inertia, CG, tires with its friction, speed lag and table; a
        speed car's map is the identity); none for Nigel, whose figures are the defaults."""
        if car == NIGEL:
            return {}
        table = (car.speed_table_tau, car.speed_table_mps) if car.actuation == "throttle" else ((1.0,), (1.0,))
        return {
            "mass_kg": car.mass_kg,
            "yaw_inertia_kgm2": car.yaw_inertia_kgm2,
            "cg_to_front_m": car.cg_to_front_axle_m,
            "cg_to_rear_m": car.cg_to_rear_axle_m,
            "front_stiffness_nprad": car.cornering_stiffness_nprad[0],
            "rear_stiffness_nprad": car.cornering_stiffness_nprad[1],
            "tire_mu": car.mu,
            "speed_lag_s": car.speed_lag_s,
            "speed_map_tau": table[0],
            "speed_map_mps": table[1],
        }

    def _observe(self) -> State:
        xc, yc, theta, vx, vy, omega = self._z.tolist()
        lr = self.settings.cg_to_rear_m
        x, y = xc - lr * math.cos(theta), yc - lr * math.sin(theta)
        return State(self._time(), x, y, theta, vx, omega, self._delta, vy - lr * omega)  # the rear axle's v_y

    def _rates(
        self, z: tuple[float, ...], v_target: float, delta: float, push: tuple[float, float, float] | None = None
    ) -> tuple[float, ...]:
        """dz/dt of the CG state as floats; ``push``: (F_x, F_y, slope) on the CG, the body-frame force (N) and the
        road's slope (rad)."""
        derivatives = rates(*z[2:], v_target, delta, self.settings, SCALAR_MATH, self._accel_max)
        if push is None:
            return derivatives
        s = self.settings  # the tires hold the car against a lateral push only when they roll
        blend = min(1.0, max(z[3], 0.0) / s.blend_speed_mps)
        along, across = slope_acceleration(push[2], z[2])
        dx, dy, dtheta, dvx, dvy, domega = derivatives
        return dx, dy, dtheta, dvx + (push[0] / s.mass_kg + along), dvy + blend * (push[1] / s.mass_kg + across), domega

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
        v_target = float(self.speed_map.speed(tau)) if self.vehicle.actuation == "throttle" else tau
        rate = self.vehicle.steer_slew_radps * h
        z = tuple(self._z.tolist())
        for _ in range(substeps):
            d0 = self._delta
            d1 = d0 + min(max(delta_cmd - d0, -rate), rate)
            dm = 0.5 * (d0 + d1)

            def rates(s: float, z: tuple[float, ...], d0: float = d0, dm: float = dm, d1: float = d1) -> tuple:
                # the slew-limited angle is linear over the substep: its start, mid and end values at RK4's stages
                return self._rates(z, v_target, d0 if s == 0.0 else dm if s < h else d1, push)

            z = rk4_step_floats(rates, 0.0, z, h)
            self._delta = d1
        self._z = np.array(z)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "speed_map": self.speed_map.to_dict()}

"""The physical bounds a vehicle spec's fields must keep (``check_bounds``, run by ``VehicleSpec``).

The bounds are wide enough for any wheeled car from a 1:28 model to a bus, and refuse what no car is: a value that
is not finite, a size beyond ``FIELD_BOUNDS``, wheels that would overlap (2 r >= wheelbase, tire width >= track), a
yaw inertia whose radius of gyration sqrt(I/m) is below a tenth of the wheelbase (a car's axles and wheels sit a
wheelbase apart) or beyond half the diagonal of its footprint (where all its mass would sit at the corners), and a
tire stiffness above ``MAX_NORMALIZED_STIFFNESS`` times its axle's static load (a road tire's is 5-30 per rad).
"""

from __future__ import annotations

import math
from typing import Any

from testbed.errors import ConfigError

FIELD_BOUNDS: dict[str, tuple[float, float, str]] = {
    "wheelbase_m": (0.0, 20.0, "m"),
    "track_m": (0.0, 5.0, "m"),
    "wheel_radius_m": (0.0, 2.0, "m"),
    "cg_to_front_axle_m": (0.0, 20.0, "m"),
    "tire_width_m": (0.0, 2.0, "m"),
    "cg_height_m": (0.0, 5.0, "m"),
    "mass_kg": (0.0, 50_000.0, "kg"),
    "steer_slew_radps": (0.0, 100.0, "rad/s"),
    "steer_gain": (0.0, 10.0, ""),
    "speed_lag_s": (0.0, 10.0, "s"),
    "mu": (0.0, 3.0, ""),
    "throttle_max": (0.0, 1.0, "(tau is normalized to [-1, 1])"),
}
"""Field -> (low, high, unit): the field must lie in (low, high]."""
MAX_SPEED_MPS = 150.0
"""The fastest speed a spec may name (speed table, speed range), m/s."""
MAX_ACCEL_MPS2 = 100.0
"""The highest finite acceleration limit, m/s² (inf: no limit)."""
MAX_NORMALIZED_STIFFNESS = 100.0
"""The highest tire stiffness per newton of its axle's static load, per rad (or per unit slip)."""


def check_bounds(spec: Any, where: str) -> None:
    """Refuse a ``VehicleSpec`` outside the module docstring's bounds.

    Raises:
        ConfigError: ``"<where>: '<field>' ..."``, naming the field, its value, the bound and why.
    """
    for field, (low, high, unit) in FIELD_BOUNDS.items():
        value = getattr(spec, field)
        if not (_finite(value) and low < value <= high):
            raise ConfigError(f"{where}: {field!r} must be in ({low:g}, {high:g}] {unit}, got {value!r}".rstrip())
    length, radius = spec.wheelbase_m, spec.wheel_radius_m
    if not 2 * radius < length:
        raise ConfigError(
            f"{where}: 'wheel_radius_m' {radius:g} m must be less than half the wheelbase {length:g} m "
            "(the front and rear wheels would overlap)"
        )
    if not spec.tire_width_m < spec.track_m:
        raise ConfigError(
            f"{where}: 'tire_width_m' {spec.tire_width_m:g} m must be less than the track {spec.track_m:g} m "
            "(the left and right tires would overlap)"
        )
    if not all(_finite(s) and s <= 20.0 for s in spec.body_size_m):
        raise ConfigError(f"{where}: 'body_size_m' must be three lengths of at most 20 m, got {list(spec.body_size_m)}")
    gyration = math.sqrt(spec.yaw_inertia_kgm2 / spec.mass_kg)
    footprint = math.hypot(max(spec.body_size_m[0], length + 2 * radius), max(spec.body_size_m[1], spec.track_m))
    if not 0.1 * length <= gyration <= footprint / 2:
        raise ConfigError(
            f"{where}: 'yaw_inertia_kgm2' {spec.yaw_inertia_kgm2:g} kg m² gives a radius of gyration sqrt(I/m) of "
            f"{gyration:.3g} m; a car's lies between a tenth of its wheelbase ({0.1 * length:.3g} m) and half its "
            f"footprint's diagonal ({footprint / 2:.3g} m)"
        )
    if not abs(spec.steer_offset_rad) < spec.steer_max_rad:
        raise ConfigError(
            f"{where}: 'steer_offset_rad' {spec.steer_offset_rad:g} must be smaller than the steering limit "
            f"{spec.steer_max_rad:g} rad"
        )
    _check_drive(spec, where)
    _check_stiffness(spec, where)


def _check_drive(spec: Any, where: str) -> None:
    speeds = (*spec.speed_table_mps, spec.speed_min_mps, spec.speed_max_mps, spec.scripted_speed_mps)
    if not all(_finite(s) and abs(s) <= MAX_SPEED_MPS for s in speeds):
        raise ConfigError(
            f"{where}: the speed table and speed range must be finite speeds of at most {MAX_SPEED_MPS:g} m/s"
        )
    if not all(_finite(t) for t in spec.speed_table_tau):
        raise ConfigError(f"{where}: 'speed_table_tau' must be finite, got {list(spec.speed_table_tau)}")
    accel = spec.accel_max_mps2
    if not (accel == math.inf or (_finite(accel) and accel <= MAX_ACCEL_MPS2)):
        raise ConfigError(
            f"{where}: 'accel_max_mps2' must be at most {MAX_ACCEL_MPS2:g} m/s² (or left out: no limit), got {accel}"
        )


def _check_stiffness(spec: Any, where: str) -> None:
    """Each axle's stiffness over its static load (front: m g l_r / L, rear: m g l_f / L)."""
    weight = spec.mass_kg * 9.81
    loads = (weight * spec.cg_to_rear_axle_m / spec.wheelbase_m, weight * spec.cg_to_front_axle_m / spec.wheelbase_m)
    for field in ("cornering_stiffness_nprad", "longitudinal_stiffness_n"):
        for axle, stiffness, load in zip(("front", "rear"), getattr(spec, field), loads, strict=True):
            if not (_finite(stiffness) and stiffness <= MAX_NORMALIZED_STIFFNESS * load):
                raise ConfigError(
                    f"{where}: {field!r} {axle} {stiffness:g} is above {MAX_NORMALIZED_STIFFNESS:g} times the "
                    f"axle's static load {load:.3g} N (a road tire's stiffness is 5-30 times its load)"
                )


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)

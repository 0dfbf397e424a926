"""A vehicle spec outside physical bounds is refused with a one-line ConfigError naming the field, from the spec
itself (``testbed.car.bounds``) or, where only the MuJoCo template knows the parts' masses, from the car's build;
the built-in vehicles keep every bound."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from testbed.car import vehicle
from testbed.car.spec import builtin_vehicles, load_vehicle
from testbed.car.variant import load_model
from testbed.errors import ConfigError

NIGEL, F1TENTH = vehicle.NIGEL, load_vehicle("f1tenth")


@pytest.mark.parametrize(
    ("car", "changes", "needle"),
    [
        (NIGEL, {"wheelbase_m": 1e6}, "'wheelbase_m' must be in (0, 20] m, got 1000000.0"),
        (NIGEL, {"yaw_inertia_kgm2": 1e-30}, "'yaw_inertia_kgm2' 1e-30 kg m² gives a radius of gyration"),
        (NIGEL, {"yaw_inertia_kgm2": 100.0}, "'yaw_inertia_kgm2' 100 kg m² gives a radius of gyration"),
        (NIGEL, {"wheel_radius_m": 0.08}, "'wheel_radius_m' 0.08 m must be less than half the wheelbase"),
        (NIGEL, {"tire_width_m": 0.2}, "'tire_width_m' 0.2 m must be less than the track"),
        (NIGEL, {"mu": 1e308}, "'mu' must be in (0, 3]"),
        (NIGEL, {"mass_kg": math.inf}, "'mass_kg' must be a positive number, got inf"),
        (NIGEL, {"cornering_stiffness_nprad": (1e9, 1e9)}, "'cornering_stiffness_nprad' front 1e+09 is above 100"),
        (NIGEL, {"body_size_m": (math.inf, 0.1, 0.1)}, "'body_size_m' must be three lengths of at most 20 m"),
        (NIGEL, {"steer_offset_rad": 0.6}, "'steer_offset_rad' 0.6 must be smaller than the steering limit"),
        (NIGEL, {"speed_table_mps": (*NIGEL.speed_table_mps[:-1], 1e308)}, "finite speeds of at most 150 m/s"),
        (F1TENTH, {"accel_max_mps2": 1e6}, "'accel_max_mps2' must be at most 100 m/s²"),
        (F1TENTH, {"steer_slew_radps": 1e4}, "'steer_slew_radps' must be in (0, 100] rad/s"),
    ],
)
def test_a_spec_beyond_physical_bounds_names_the_field(car, changes: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as error:
        car.replace(**changes)
    message = str(error.value)
    assert needle in message and message.startswith(f"vehicle {car.name}: ") and "\n" not in message, message


def test_a_vehicle_file_beyond_bounds_names_the_file_and_field(tmp_path: Path) -> None:
    path = tmp_path / "car.toml"
    path.write_text(NIGEL.to_toml().replace("wheelbase_m = 0.1415", "wheelbase_m = 1000000.0"))
    with pytest.raises(ConfigError, match=rf"^vehicle file {path}: vehicle nigel: 'wheelbase_m' must be in"):
        load_vehicle(path)


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        (
            {"mass_kg": 0.2, "yaw_inertia_kgm2": 0.0194 * 0.2 / 2.68, "wheel_radius_m": 0.034},
            "'mass_kg' 0.2 kg is no more than its wheels",
        ),
        ({"wheel_radius_m": 0.06, "yaw_inertia_kgm2": 0.003}, "'yaw_inertia_kgm2' 0.003 kg m² is no more than"),
    ],
)
def test_a_car_lighter_than_its_wheels_is_refused_when_built(changes: dict, needle: str) -> None:
    car = NIGEL.replace(name="light", **changes)  # within the spec's bounds: only the build knows its parts
    with pytest.raises(ConfigError, match=f"^vehicle light: {needle}"):
        load_model(None, car)


def test_the_built_in_vehicles_keep_every_bound() -> None:
    for name in builtin_vehicles():
        car = load_vehicle(name)
        assert car.replace() == car  # constructed again: every check of __post_init__ passes
        load_model(None, None if car == NIGEL else car)

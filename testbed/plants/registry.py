"""Every registered plant by name, and ``make_plant`` that builds one with settings applied.

``PRESETS`` names each plant: its type, the preset settings applied over the type's defaults, and a
description. Settings given to ``make_plant`` (``K=V`` strings or values, as ``--set`` takes them) are
applied on top of the preset.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from testbed.car import vehicle
from testbed.car.spec import VehicleSpec, load_vehicle
from testbed.car.variant import NigelVariant
from testbed.car.vehicle import NIGEL
from testbed.config import from_mapping
from testbed.errors import ConfigError
from testbed.plants.base import Plant
from testbed.plants.dynamic import DynamicBicyclePlant
from testbed.plants.kinematic import KinematicBicyclePlant
from testbed.plants.mujoco import MujocoPlant

FAST_MOTOR = 11.0
"""The ``-fast`` presets' motor: this many times Nigel's stall torque (about 2.9 m/s at full throttle)."""
FAST_MOTOR_GAIN = FAST_MOTOR * NigelVariant().motor_gain
"""That motor's stall torque, N m."""

PRESETS: dict[str, tuple[str, dict[str, Any], str]] = {
    "nigel": (
        "nigel",
        {},
        "the calibrated Nigel car in MuJoCo on slip tires (22.48 N/rad at every speed; with --vehicle: that car)",
    ),
    "nigel-slip": ("nigel", {"tire_model": "slip"}, "the same car as nigel, named for its slip tires"),
    "nigel-slip-fast": ("nigel", {"tire_model": "slip", "motor_gain": FAST_MOTOR_GAIN}, "the same car as nigel-fast"),
    "nigel-contact": (
        "nigel",
        {"tire_model": "contact"},
        "MuJoCo's soft contact friction as the tire (a damper on slip velocity): the default car before the slip tire",
    ),
    "mujoco": ("nigel", {}, "the vehicle's car in MuJoCo (the same plant as nigel; reads better with --vehicle)"),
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
        {"motor_gain": FAST_MOTOR_GAIN},
        "a motor 11x stronger: about 2.9 m/s at full throttle, where the tires saturate in turns",
    ),
    "kinematic-bicycle": ("kinematic-bicycle", {}, "kinematic bicycle, tau -> v map, first-order speed lag"),
    "dynamic-bicycle": ("dynamic-bicycle", {}, "dynamic bicycle with linear tires (22.48 N/rad per axle)"),
}
"""Registered plants by name: (plant type, preset settings, description). Settings given to
``make_plant`` are applied on top of the preset."""


PLANT_TYPES: Mapping[str, type[Plant]] = {
    cls.name: cls for cls in (MujocoPlant, KinematicBicyclePlant, DynamicBicyclePlant)
}
"""The plant types by name (each preset of ``PRESETS`` builds one of these)."""


def parse_settings(plant: str, pairs: Mapping[str, Any], vehicle: VehicleSpec = NIGEL) -> Any:
    """Settings of registered plant ``plant`` (a ``PRESETS`` name) for ``vehicle`` (a resolved spec): the
    vehicle's figures, then the preset, then ``pairs``; string values are converted to the field's type.

    Raises:
        ConfigError: unknown plant, unknown field, or a value of the wrong type or range.
    """
    if plant not in PRESETS:
        raise ConfigError(f"unknown plant {plant!r}; valid plants: {', '.join(PRESETS)}")
    kind, preset, _ = PRESETS[plant]
    base = PLANT_TYPES[kind].vehicle_settings(vehicle)
    return from_mapping(PLANT_TYPES[kind].settings_type, {**base, **preset, **pairs}, f"plant {plant}")


def make_plant(
    name: str = "nigel", settings: Mapping[str, Any] | None = None, vehicle: str | VehicleSpec | None = None
) -> Plant:
    """Build the registered plant ``name`` for ``vehicle`` (a built-in name, a spec file or a spec; Nigel if
    None: the API's boundary, where a vehicle is resolved once; every plant below takes the resolved
    ``VehicleSpec``) with ``settings`` (field: value; strings are converted).

    Raises:
        ConfigError: unknown plant or vehicle, or invalid settings.
    """
    car = load_vehicle(vehicle)
    parsed = parse_settings(name, dict(settings or {}), car)
    plant = PLANT_TYPES[PRESETS[name][0]](parsed, car)
    plant.preset = name
    return plant

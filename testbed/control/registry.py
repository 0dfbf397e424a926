"""The tracking controllers by name, their settings from ``KEY=VALUE`` pairs, and one tracking run (``track``).

Controllers: ``koopman`` (the LMPC on a Koopman model with bilinear inputs: an LTV-MPC), ``koopman-linear``
(the LMPC on the paper's linear-input model, eq. 18-19) and ``bicycle`` (the kinematic-bicycle NMPC on an
identified ``BicycleSettings``) and ``dynamic-bicycle`` (the NMPC on an identified dynamic bicycle,
``testbed.control.dynamic_nmpc``). ``--controller-set`` pairs reach their settings dataclasses
(``LMPCSettings``, ``NMPCSettings``): a plain ``KEY=VALUE`` sets the field on every controller of the run
that has it, ``NAME.KEY=VALUE`` on controller ``NAME`` only; tuple fields take comma lists
(``q=1e4,1e4,100,10``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from testbed.car.spec import VehicleSpec, load_vehicle
from testbed.car.vehicle import NIGEL
from testbed.config import from_mapping, settable_fields
from testbed.control.closed_loop import MOSTLY, ClosedLoopResult, PlanSink, run_closed_loop
from testbed.control.dynamic_nmpc import DynamicBicycleNMPC, DynamicNMPCSettings
from testbed.control.lmpc import KoopmanLMPC, LMPCSettings
from testbed.control.nmpc import BicycleNMPC, NMPCSettings
from testbed.control.plan import Controller
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.plants.registry import make_plant
from testbed.realism.profile import RealismProfile

CONTROLLERS = ("koopman", "koopman-linear", "bicycle", "dynamic-bicycle")
"""The controllers: LMPC on the bilinear-input Koopman model, LMPC on the paper's linear-input one (Table 2's),
the kinematic-bicycle NMPC (the paper's baseline) and the dynamic-bicycle NMPC."""
SETTINGS_TYPES: Mapping[str, type] = {
    "koopman": LMPCSettings,
    "koopman-linear": LMPCSettings,
    "bicycle": NMPCSettings,
    "dynamic-bicycle": DynamicNMPCSettings,
}
"""The settings dataclass of each controller."""
MODEL_INPUTS = {"koopman": "bilinear", "koopman-linear": "linear"}
"""The input lifting of the Koopman model each Koopman controller is meant for."""


def check_controller(name: str) -> None:
    """Raise ``ConfigError`` naming the valid controllers unless ``name`` is one."""
    if name not in CONTROLLERS:
        raise ConfigError(f"unknown controller {name!r}; valid controllers: {', '.join(CONTROLLERS)}")


def controller_settings(
    pairs: Mapping[str, Any],
    controllers: Sequence[str],
    *,
    realism: RealismProfile | None = None,
    vehicle: VehicleSpec = NIGEL,
) -> dict[str, Any]:
    """Each controller's settings with ``pairs`` applied (``--controller-set``; see the module docstring).

    Args:
        pairs: ``KEY`` or ``NAME.KEY`` -> value (strings are converted; tuple fields take comma lists).
        controllers: the controllers of the run, names of ``CONTROLLERS``.
        realism: the profile the controllers will run under: their ``delay_s`` defaults to the delay it puts
            between a measurement and its command's effect (``RealismProfile.controller_delay_s``).
        vehicle: the car they drive: the input bounds default to its ranges (Nigel's are the settings' own).

    Returns:
        controller name -> its settings (``LMPCSettings`` or ``NMPCSettings``).

    Raises:
        ConfigError: ``"--controller-set: unknown key 'K'; valid keys: ..."`` for a key no controller of the
            run has, an unknown ``NAME.``, or a value of the wrong type or range (naming the key).
    """
    for name in controllers:
        check_controller(name)
    chosen: dict[str, dict[str, Any]] = {name: {} for name in controllers}
    for key, value in pairs.items():
        target, dot, field = key.rpartition(".")
        if dot and target not in chosen:
            raise ConfigError(
                f"--controller-set: {key!r}: {target!r} is not a controller of this run ({', '.join(controllers)})"
            )
        takers = [target] if dot else [name for name in controllers if field in settable_fields(SETTINGS_TYPES[name])]
        valid = sorted({f for name in (takers if dot else controllers) for f in settable_fields(SETTINGS_TYPES[name])})
        if not takers or field not in valid:
            raise ConfigError(f"--controller-set: unknown key {key!r}; valid keys: {', '.join(valid)}")
        for name in takers:
            chosen[name][field] = value
    delay = realism.controller_delay_s() if realism is not None else 0.0
    return {
        name: from_mapping(
            SETTINGS_TYPES[name], {"delay_s": delay, **_bounds(name, vehicle), **values}, f"--controller-set ({name})"
        )
        for name, values in chosen.items()
    }


def _bounds(name: str, vehicle: VehicleSpec) -> dict[str, Any]:
    """Controller ``name``'s input bounds for ``vehicle`` (none for Nigel: the settings' defaults are its own)."""
    if vehicle == NIGEL:
        return {}
    if SETTINGS_TYPES[name] is LMPCSettings:
        low, high = vehicle.drive_range
        return {"u_min": (low, -vehicle.steer_max_rad), "u_max": (high, vehicle.steer_max_rad)}
    return {"steer_max": vehicle.steer_max_rad}


def make_controller(
    name: str,
    model: KoopmanEDMDc | None,
    bicycle: BicycleSettings | None,
    settings: Any = None,
    car: DynamicBicycleSettings | None = None,
    vehicle: VehicleSpec = NIGEL,
) -> Controller:
    """The tracking controller ``name``: an LMPC on ``model`` (``koopman``, ``koopman-linear``), the NMPC on
    the identified ``bicycle`` (``bicycle``; the published table if None) or on the identified dynamic bicycle
    ``car`` (``dynamic-bicycle``; Nigel's figures with linear tires if None), with ``settings`` (defaults if None).

    Raises:
        ConfigError: unknown controller, a Koopman controller without a model, or settings of the wrong type.
    """
    check_controller(name)
    expected = SETTINGS_TYPES[name]
    if settings is not None and not isinstance(settings, expected):
        raise ConfigError(f"controller {name}: settings must be {expected.__name__}, got {type(settings).__name__}")
    drive_max = vehicle.drive_range[1]
    if name == "bicycle":
        return BicycleNMPC(bicycle, settings, drive_max)
    if name == "dynamic-bicycle":
        return DynamicBicycleNMPC(car, settings, drive_max)
    if model is None:
        raise ConfigError(f"--controller {name} needs --model MODEL.npz")
    return KoopmanLMPC(model, settings, name=name)


def track(
    controller_name: str,
    model: KoopmanEDMDc | None,
    bicycle: BicycleSettings | None,
    reference: Trajectory,
    *,
    settings: Any = None,
    plant_name: str = "nigel",
    plant_settings: Mapping[str, Any] | None = None,
    realism: RealismProfile | None = None,
    seed: int = 0,
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    recorder: PlanSink | None = None,
    car: DynamicBicycleSettings | None = None,
    vehicle: VehicleSpec | None = None,
    max_fallback_share: float = MOSTLY,
) -> ClosedLoopResult:
    """Track ``reference`` with controller ``controller_name`` (``make_controller``) on the registered plant
    ``plant_name`` of ``vehicle`` (Nigel if None) with ``plant_settings``, under ``realism`` seeded by ``seed``,
    starting ``start_offset`` off the reference's first pose (``run_closed_loop``); ``recorder`` receives every
    step and plan; the run failed if more than ``max_fallback_share`` of its steps fell back.

    Raises:
        ConfigError: as ``make_controller`` and ``make_plant``; a controller planning at another period than
            the plant's; ``max_fallback_share`` not in [0, 1].
        DataError: a reference at another sample period than the plant's.
        PhysicsDivergenceError: the plant diverged.
    """
    car_spec = load_vehicle(vehicle)
    controller = make_controller(controller_name, model, bicycle, settings, car, car_spec)
    plant = make_plant(plant_name, plant_settings, car_spec)
    return run_closed_loop(
        plant,
        controller,
        reference,
        realism=realism,
        seed=seed,
        start_offset=start_offset,
        recorder=recorder,
        max_fallback_share=max_fallback_share,
    )

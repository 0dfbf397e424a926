"""The tracking controllers, one table: ``REGISTRY`` holds one ``ControllerEntry`` per controller (its name, settings
type, factory and the model inputs it needs), the replay baseline included; a new controller is one entry.

Controllers: ``koopman`` (the LMPC on a Koopman model with bilinear inputs: an LTV-MPC), ``koopman-linear``
(the LMPC on the paper's linear-input model, eq. 18-19), ``bicycle`` (the kinematic-bicycle NMPC on an
identified ``BicycleSettings``), ``dynamic-bicycle`` (the NMPC on an identified dynamic bicycle,
``testbed.control.dynamic_nmpc``) and ``replay`` (no controller: the reference's recorded inputs played open
loop, the trivial baseline). ``--controller-set`` pairs reach their settings dataclasses (``LMPCSettings``,
``NMPCSettings``, ``DynamicNMPCSettings``): a plain ``KEY=VALUE`` sets the field on every controller of the run
that has it, ``NAME.KEY=VALUE`` on controller ``NAME`` only; tuple fields take comma lists
(``q=1e4,1e4,100,10``). A settings file (``--controller-settings FILE``, ``read_settings_file``) holds one TOML
table ``[NAME]`` per controller with its keys; ``write_settings_file`` writes every settable field of each
controller's settings, so that ``load_settings_file`` reads back equal settings. A tracking run is built and run by
``testbed.tracking``.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.config import from_mapping, settable_fields, to_mapping, toml_text
from testbed.control.dynamic_nmpc import DynamicBicycleNMPC, DynamicNMPCSettings
from testbed.control.lmpc import KoopmanLMPC, LMPCSettings
from testbed.control.nmpc import BicycleNMPC, NMPCSettings
from testbed.control.plan import Controller
from testbed.errors import ConfigError
from testbed.files import write_text_atomic
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.realism.profile import RealismProfile


@dataclasses.dataclass(frozen=True, kw_only=True)
class Given:
    """What a controller is built from: the Koopman model, the identified kinematic bicycle, the identified
    dynamic bicycle, its settings and the car it drives (each factory reads what it needs)."""

    model: Any = None
    bicycle: BicycleSettings | None = None
    car: DynamicBicycleSettings | None = None
    settings: Any = None
    vehicle: VehicleSpec = NIGEL


@dataclasses.dataclass(frozen=True, kw_only=True)
class ControllerEntry:
    """One controller of the registry.

    Attributes:
        name: its name (``--controller``). summary: one line for the help text.
        settings_type: its settings dataclass (None: it takes none, the replay).
        build: ``Given`` -> the controller (None: the replay, which plays the reference's inputs).
        model_inputs: the input lifting of the Koopman model it needs (None: it needs no model).
        uses: which of ``Given``'s identified models (``"bicycle"``, ``"car"``) it reads, so that a run's key
            holds those and only those.
    """

    name: str
    summary: str
    settings_type: type | None
    build: Callable[[Given], Controller] | None
    model_inputs: str | None = None
    uses: tuple[str, ...] = ()


def _lmpc(name: str) -> Callable[[Given], Controller]:
    def build(given: Given) -> Controller:
        if given.model is None:
            raise ConfigError(f"--controller {name} needs --model MODEL.npz")
        return KoopmanLMPC(given.model, given.settings, name=name)

    return build


REGISTRY: Mapping[str, ControllerEntry] = {
    entry.name: entry
    for entry in (
        ControllerEntry(
            name="koopman",
            summary="the LTV-MPC on a Koopman model with bilinear inputs",
            settings_type=LMPCSettings,
            build=_lmpc("koopman"),
            model_inputs="bilinear",
        ),
        ControllerEntry(
            name="koopman-linear",
            summary="the LMPC on the paper's linear-input Koopman model (Table 2's)",
            settings_type=LMPCSettings,
            build=_lmpc("koopman-linear"),
            model_inputs="linear",
        ),
        ControllerEntry(
            name="bicycle",
            summary="the kinematic-bicycle NMPC (the paper's baseline)",
            settings_type=NMPCSettings,
            build=lambda given: BicycleNMPC(given.bicycle, given.settings, given.vehicle.drive_range[1]),
            uses=("bicycle",),
        ),
        ControllerEntry(
            name="dynamic-bicycle",
            summary="the NMPC on an identified dynamic bicycle",
            settings_type=DynamicNMPCSettings,
            build=lambda given: DynamicBicycleNMPC(given.car, given.settings, given.vehicle.drive_range[1]),
            uses=("car",),
        ),
        ControllerEntry(
            name="replay",
            summary="no controller: the reference's recorded inputs played open loop (the trivial baseline)",
            settings_type=None,
            build=None,
        ),
    )
}
"""Every controller by name, in the order help texts list them."""

CONTROLLERS = tuple(name for name, entry in REGISTRY.items() if entry.build is not None)
"""The controllers that plan (every entry but the replay)."""


def entry_of(name: str) -> ControllerEntry:
    """The registry entry of ``name``.

    Raises:
        ConfigError: naming the valid controllers, unless ``name`` is one.
    """
    entry = REGISTRY.get(name)
    if entry is None:
        raise ConfigError(f"unknown controller {name!r}; valid controllers: {', '.join(REGISTRY)}")
    return entry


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
        controller name -> its settings (its entry's ``settings_type``; None for the replay, which takes none).

    Raises:
        ConfigError: ``"--controller-set: unknown key 'K'; valid keys: ..."`` for a key no controller of the
            run has, an unknown ``NAME.``, or a value of the wrong type or range (naming the key).
    """
    types = {name: entry_of(name).settings_type for name in controllers}
    chosen: dict[str, dict[str, Any]] = {name: {} for name in controllers}
    for key, value in pairs.items():
        target, dot, field = key.rpartition(".")
        if dot and target not in chosen:
            raise ConfigError(
                f"--controller-set: {key!r}: {target!r} is not a controller of this run ({', '.join(controllers)})"
            )
        takers = [target] if dot else [name for name in controllers if field in _fields(types[name])]
        valid = sorted({f for name in (takers if dot else controllers) for f in _fields(types[name])})
        if not takers or field not in valid:
            raise ConfigError(f"--controller-set: unknown key {key!r}; valid keys: {', '.join(valid)}")
        for name in takers:
            chosen[name][field] = value
    delay = realism.controller_delay_s() if realism is not None else 0.0
    return {
        name: None
        if types[name] is None
        else from_mapping(
            types[name], {"delay_s": delay, **_bounds(types[name], vehicle), **values}, f"--controller-set ({name})"
        )
        for name, values in chosen.items()
    }


def read_settings_file(path: str | Path, *, option: str = "--controller-settings") -> dict[str, dict[str, Any]]:
    """The tables of a controller settings file: controller name -> {field: value}, each value converted to its
    field's type (tuples as tuples) and each table checked by building its controller's settings from it.

    Args:
        path: the TOML file, one table ``[NAME]`` per controller of ``REGISTRY`` that takes settings.
        option: how messages name the file's option.

    Raises:
        ConfigError: one line, ``"<option> <path>: ..."``: a missing or unreadable file, invalid TOML, a key outside
            a table, an unknown controller (or the replay, which takes no settings), and, naming the table and the
            key, an unknown key or a value of the wrong type or range.
    """
    where = f"{option} {path}"
    try:
        document = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{where}: cannot read it ({error})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{where}: invalid TOML ({error})") from None
    tables: dict[str, dict[str, Any]] = {}
    for name, table in document.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: {name!r} is not a table; write a [NAME] table per controller")
        settings_type = REGISTRY[name].settings_type if name in REGISTRY else None
        if settings_type is None:
            takers = ", ".join(n for n, entry in REGISTRY.items() if entry.settings_type is not None)
            raise ConfigError(f"{where}: [{name}] is not a controller that takes settings; valid tables: {takers}")
        built = from_mapping(settings_type, table, f"{where}: [{name}]")
        tables[name] = {key: getattr(built, key) for key in table}
    return tables


def load_settings_file(path: str | Path, *, option: str = "--controller-settings") -> dict[str, Any]:
    """Each controller's settings in a settings file (``read_settings_file``): its table over the settings'
    defaults. The inverse of ``write_settings_file``.

    Raises:
        ConfigError: as ``read_settings_file``.
    """
    return {
        name: from_mapping(REGISTRY[name].settings_type, table, f"{option} {path}: [{name}]")  # type: ignore[arg-type]
        for name, table in read_settings_file(path, option=option).items()
    }


def write_settings_file(path: str | Path, settings: Mapping[str, Any]) -> Path:
    """Write controller name -> settings as a settings file (atomically): a table per controller with every
    settable field, so that ``load_settings_file`` reads back equal settings.

    Raises:
        ConfigError: an unknown controller, or settings that are not its entry's ``settings_type``.
    """
    for name, value in settings.items():
        expected = entry_of(name).settings_type
        if expected is None or type(value) is not expected:
            raise ConfigError(
                f"controller {name}: settings must be {getattr(expected, '__name__', 'None')}, got "
                f"{type(value).__name__}"
            )
    write_text_atomic(Path(path), toml_text({name: to_mapping(value) for name, value in settings.items()}))
    return Path(path)


def settings_file_pairs(tables: Mapping[str, Mapping[str, Any]], controllers: Sequence[str]) -> dict[str, Any]:
    """``NAME.KEY`` -> value (``controller_settings``'s pairs) of the tables of ``controllers``, the controllers of
    a run (a file's tables of other controllers are checked on reading but not used)."""
    return {f"{name}.{key}": value for name in controllers for key, value in tables.get(name, {}).items()}


def _fields(settings_type: type | None) -> tuple[str, ...]:
    return () if settings_type is None else tuple(settable_fields(settings_type))


def _bounds(settings_type: type, vehicle: VehicleSpec) -> dict[str, Any]:
    """The input bounds of a controller with settings ``settings_type`` for ``vehicle`` (none for Nigel: the
    settings' defaults are its own)."""
    if vehicle == NIGEL:
        return {}
    if settings_type is LMPCSettings:
        low, high = vehicle.drive_range
        return {"u_min": (low, -vehicle.steer_max_rad), "u_max": (high, vehicle.steer_max_rad)}
    return {"steer_max": vehicle.steer_max_rad}


def make_controller(name: str, given: Given) -> Controller:
    """The controller ``name`` of ``REGISTRY``, built from ``given`` (its settings default if None; the NMPCs
    fall back to the published bicycle and to Nigel's dynamic figures with linear tires).

    Raises:
        ConfigError: unknown controller, the replay (it plays the reference's inputs and has no controller), a
            Koopman controller without a model, or settings of the wrong type.
    """
    entry = entry_of(name)
    if entry.build is None:
        raise ConfigError(f"{name} is not a controller: it plays the reference's recorded inputs (testbed.tracking)")
    expected = entry.settings_type
    if given.settings is not None and expected is not None and not isinstance(given.settings, expected):
        raise ConfigError(
            f"controller {name}: settings must be {expected.__name__}, got {type(given.settings).__name__}"
        )
    return entry.build(given)

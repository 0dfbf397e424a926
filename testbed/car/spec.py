"""Vehicles as data: a vehicle spec (TOML) with the car's geometry, mass, steering, drive and tires.

Built-ins by name are in ``testbed/car/vehicles`` (``nigel``, ``f1tenth``); any other vehicle is a TOML file of
the same sections::

    name = "mycar"
    [geometry]   wheelbase_m, track_m, wheel_radius_m, body_size_m = [l, w, h], cg_to_front_axle_m,
                 tire_width_m, cg_height_m
    [mass]       mass_kg, yaw_inertia_kgm2
    [steering]   max_rad, slew_radps, (gain = 1.0, offset_rad = 0.0: a calibration's findings)
    [actuation]  (steer_latency_s = 0.0, drive_latency_s = 0.0: how late each command reaches its actuator, a
                 calibration's finding; an older file's single latency_s is read as both)
    [drive]      wheels = "rear" | "all", actuation = "throttle" | "speed", speed_lag_s, and
                 throttle: throttle_max, speed_table_tau, speed_table_mps (steady speed per throttle);
                 speed: speed_min_mps, speed_max_mps, accel_max_mps2, scripted_speed_mps
    [drive]      (differential = "open" | "locked": how the driven wheels of an axle share the drive)
    [tires]      mu, cornering_stiffness_nprad = [front, rear], (model = "slip" | "contact",
                 longitudinal_stiffness_n = [front, rear] (default: the cornering stiffness, a brush tire's with
                 an isotropic tread), relaxation_length_m (default: the wheel radius),
                 slide_ratio (default 1: the sliding friction as a share of mu))

The tires: ``model = "slip"`` (the default) gives the MuJoCo car a slip tire (``testbed.car.tire``):
stiffness per axle at the static load, a relaxation length, a peak (``mu``) and a sliding (``slide_ratio * mu``)
friction; ``"contact"`` leaves the tangential forces to MuJoCo's soft contact friction, which acts as a damper
on slip velocity, so that its cornering stiffness grows with speed (``models/README.md``, "Tires").

The actuation names the drive input: ``tau`` (normalized throttle in [-1, 1], mapped to a steady speed by the
table) or ``speed_cmd`` (a desired speed in m/s, held by a motor controller: v' = clip((speed_cmd - v) / lag,
+-accel_max)). A scripted maneuver's ``tau`` is the normalized drive of either kind: a speed car commands
``tau * scripted_speed_mps``. The steering ``gain`` and ``offset_rad`` describe how a real car's servo answers
its command (it steers toward gain * delta_cmd + offset), ``steer_latency_s`` and ``drive_latency_s`` how late
each command arrives (every plant applies the steering command issued steer_latency_s earlier and the drive
command issued drive_latency_s earlier); the built-ins have ideal actuators, and ``testbed calibrate --to-logs``
writes a spec with the values it finds.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from testbed.car.bounds import check_bounds
from testbed.car.speed_map import SpeedMap
from testbed.errors import ConfigError

LATENCY_FIELDS = ("steer_latency_s", "drive_latency_s")
"""The per-channel actuation latencies (a spec written before they were split had one ``latency_s`` for both)."""
BUILTIN_DIR = Path(__file__).resolve().parent / "vehicles"
"""Folder of the built-in vehicle specs (``<name>.toml``)."""
ACTUATIONS = ("throttle", "speed")
DRIVE_INPUTS = {"throttle": "tau", "speed": "speed_cmd"}
"""The drive input's name for each actuation kind."""
WHEELS = ("rear", "all")
TIRE_MODELS = ("slip", "contact")
DIFFERENTIALS = ("open", "locked")

_SECTIONS: dict[str, dict[str, Any]] = {
    "geometry": {
        "wheelbase_m": None,
        "track_m": None,
        "wheel_radius_m": None,
        "body_size_m": None,
        "cg_to_front_axle_m": None,
        "tire_width_m": None,
        "cg_height_m": None,
    },
    "mass": {"mass_kg": None, "yaw_inertia_kgm2": None},
    "steering": {"max_rad": None, "slew_radps": None, "gain": 1.0, "offset_rad": 0.0},
    "actuation": {"steer_latency_s": 0.0, "drive_latency_s": 0.0},
    "drive": {
        "wheels": None,
        "actuation": None,
        "speed_lag_s": None,
        "throttle_max": 1.0,
        "speed_table_tau": (),
        "speed_table_mps": (),
        "speed_min_mps": 0.0,
        "speed_max_mps": 0.0,
        "accel_max_mps2": math.inf,
        "scripted_speed_mps": 0.0,
        "differential": "open",
    },
    "tires": {
        "mu": None,
        "cornering_stiffness_nprad": None,
        "model": "slip",
        "longitudinal_stiffness_n": (),
        "relaxation_length_m": 0.0,
        "slide_ratio": 1.0,
    },
}
"""Each section's keys and defaults (None: required)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class VehicleSpec:
    """A vehicle (module docstring); lengths in m, angles in rad, the field names say the unit.

    Attributes:
        name, description: what it is called.
        wheelbase_m, track_m, wheel_radius_m, body_size_m (length, width, height), cg_to_front_axle_m,
            tire_width_m, cg_height_m.
        mass_kg, yaw_inertia_kgm2 (about the CG).
        steer_max_rad, steer_slew_radps; steer_gain, steer_offset_rad (the servo's answer).
        steer_latency_s, drive_latency_s: how late the steering and the drive command reach their actuators, s.
        wheels ("rear" or "all"), actuation ("throttle" or "speed"), speed_lag_s.
        throttle_max, speed_table_tau, speed_table_mps: a throttle car's drive.
        speed_min_mps, speed_max_mps, accel_max_mps2, scripted_speed_mps: a speed car's drive.
        differential: "open" or "locked" (a spool: the driven wheels turn together).
        mu: tire-road (peak) friction. cornering_stiffness_nprad: (front, rear) per axle, N/rad.
        tire_model: "slip" or "contact". longitudinal_stiffness_n: (front, rear) per axle, N per unit slip.
        relaxation_length_m: the slip tire's relaxation length, m. slide_ratio: its sliding friction over mu.
        source: the file it was read from ("" for one made in code).
    """

    name: str
    description: str = ""
    wheelbase_m: float
    track_m: float
    wheel_radius_m: float
    body_size_m: tuple[float, float, float]
    cg_to_front_axle_m: float
    tire_width_m: float
    cg_height_m: float
    mass_kg: float
    yaw_inertia_kgm2: float
    steer_max_rad: float
    steer_slew_radps: float
    steer_gain: float = 1.0
    steer_offset_rad: float = 0.0
    steer_latency_s: float = 0.0
    drive_latency_s: float = 0.0
    wheels: str
    actuation: str
    speed_lag_s: float
    throttle_max: float = 1.0
    speed_table_tau: tuple[float, ...] = ()
    speed_table_mps: tuple[float, ...] = ()
    speed_min_mps: float = 0.0
    speed_max_mps: float = 0.0
    accel_max_mps2: float = math.inf
    scripted_speed_mps: float = 0.0
    mu: float
    cornering_stiffness_nprad: tuple[float, float]
    differential: str = "open"
    tire_model: str = "slip"
    longitudinal_stiffness_n: tuple[float, ...] = ()
    relaxation_length_m: float = 0.0
    slide_ratio: float = 1.0
    source: str = dataclasses.field(default="", compare=False)

    def __post_init__(self) -> None:
        where = f"vehicle {self.name}"
        positive = (
            "wheelbase_m",
            "track_m",
            "wheel_radius_m",
            "cg_to_front_axle_m",
            "tire_width_m",
            "cg_height_m",
            "mass_kg",
            "yaw_inertia_kgm2",
            "steer_max_rad",
            "steer_slew_radps",
            "steer_gain",
            "speed_lag_s",
            "mu",
        )
        for field in positive:
            value = getattr(self, field)
            if not (_is_number(value) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{where}: {field!r} must be a positive number, got {value!r}")
        if not self.cg_to_front_axle_m < self.wheelbase_m:
            raise ConfigError(f"{where}: 'cg_to_front_axle_m' must be less than the wheelbase {self.wheelbase_m} m")
        if self.steer_max_rad >= math.pi / 2:
            raise ConfigError(f"{where}: 'steer_max_rad' must be below pi/2, got {self.steer_max_rad}")
        for field in ("steer_offset_rad", *LATENCY_FIELDS):
            if not (_is_number(getattr(self, field)) and math.isfinite(getattr(self, field))):
                raise ConfigError(f"{where}: {field!r} must be a finite number, got {getattr(self, field)!r}")
        for field in LATENCY_FIELDS:
            if not 0 <= getattr(self, field) <= 1.0:
                raise ConfigError(f"{where}: {field!r} must be in [0, 1] s, got {getattr(self, field)}")
        if len(self.body_size_m) != 3 or not all(_is_number(s) and s > 0 for s in self.body_size_m):
            raise ConfigError(f"{where}: 'body_size_m' must be three positive lengths, got {list(self.body_size_m)}")
        stiffness = self.cornering_stiffness_nprad
        if len(stiffness) != 2 or not all(_is_number(c) and c > 0 for c in stiffness):
            raise ConfigError(f"{where}: 'cornering_stiffness_nprad' must be [front, rear] > 0, got {list(stiffness)}")
        self._resolve_tires(where)
        if self.wheels not in WHEELS:
            raise ConfigError(f"{where}: 'wheels' must be one of {', '.join(WHEELS)}, got {self.wheels!r}")
        if self.actuation not in ACTUATIONS:
            raise ConfigError(f"{where}: 'actuation' must be one of {', '.join(ACTUATIONS)}, got {self.actuation!r}")
        if self.actuation == "throttle":
            self._check_throttle(where)
        else:
            self._check_speed(where)
        check_bounds(self, where)

    def _resolve_tires(self, where: str) -> None:
        """Fill the slip tire's derived defaults (module docstring) and check its fields."""
        if self.tire_model not in TIRE_MODELS:
            raise ConfigError(f"{where}: 'model' must be one of {', '.join(TIRE_MODELS)}, got {self.tire_model!r}")
        if self.differential not in DIFFERENTIALS:
            raise ConfigError(
                f"{where}: 'differential' must be one of {', '.join(DIFFERENTIALS)}, got {self.differential!r}"
            )
        if self.longitudinal_stiffness_n == ():
            object.__setattr__(self, "longitudinal_stiffness_n", tuple(self.cornering_stiffness_nprad))
        if self.relaxation_length_m == 0.0:
            object.__setattr__(self, "relaxation_length_m", self.wheel_radius_m)
        stiffness = self.longitudinal_stiffness_n
        if len(stiffness) != 2 or not all(_is_number(c) and math.isfinite(c) and c > 0 for c in stiffness):
            raise ConfigError(f"{where}: 'longitudinal_stiffness_n' must be [front, rear] > 0, got {list(stiffness)}")
        length = self.relaxation_length_m
        if not (_is_number(length) and math.isfinite(length) and 0 < length <= 10 * self.wheel_radius_m):
            raise ConfigError(
                f"{where}: 'relaxation_length_m' must be in (0, 10 wheel radii], got {self.relaxation_length_m!r}"
            )
        if not (_is_number(self.slide_ratio) and 0 < self.slide_ratio <= 1):
            raise ConfigError(f"{where}: 'slide_ratio' must be in (0, 1], got {self.slide_ratio!r}")

    def _check_throttle(self, where: str) -> None:
        tau, speed = self.speed_table_tau, self.speed_table_mps
        if not (len(tau) == len(speed) >= 1 and all(map(_is_number, (*tau, *speed)))):
            raise ConfigError(f"{where}: 'speed_table_tau' and 'speed_table_mps' must be equal-length arrays")
        increasing = all(b > a for a, b in zip((0.0, *tau), tau, strict=False)) and all(
            b > a for a, b in zip((0.0, *speed), speed, strict=False)
        )
        if not increasing or not 0 < self.throttle_max:
            raise ConfigError(f"{where}: the speed table must be positive and strictly increasing")

    def _check_speed(self, where: str) -> None:
        if not (self.speed_min_mps <= 0 < self.speed_max_mps and self.accel_max_mps2 > 0):
            raise ConfigError(
                f"{where}: a speed car needs speed_min_mps <= 0 < speed_max_mps and accel_max_mps2 > 0, got "
                f"{self.speed_min_mps}, {self.speed_max_mps}, {self.accel_max_mps2}"
            )
        if not 0 < self.scripted_speed_mps <= self.speed_max_mps:
            raise ConfigError(
                f"{where}: 'scripted_speed_mps' must be in (0, speed_max_mps], got {self.scripted_speed_mps}"
            )

    @property
    def drive_input(self) -> str:
        """The drive input's name: ``tau`` or ``speed_cmd``."""
        return DRIVE_INPUTS[self.actuation]

    @property
    def input_names(self) -> tuple[str, str]:
        """(drive input, ``delta_cmd``)."""
        return self.drive_input, "delta_cmd"

    @property
    def drive_range(self) -> tuple[float, float]:
        """(lowest, highest) drive input the actuator takes: [-throttle_max, throttle_max] or the speed range."""
        if self.actuation == "throttle":
            return -self.throttle_max, self.throttle_max
        return self.speed_min_mps, self.speed_max_mps

    @property
    def cg_to_rear_axle_m(self) -> float:
        """l_r = L - l_f, m."""
        return self.wheelbase_m - self.cg_to_front_axle_m

    def scripted_drive(self, tau: float) -> float:
        """The drive input of a scripted maneuver's normalized drive ``tau``: the throttle itself, or
        ``tau * scripted_speed_mps`` m/s."""
        return tau if self.actuation == "throttle" else tau * self.scripted_speed_mps

    def steady_speed(self, drive: float) -> float:
        """The speed drive input ``drive`` settles at on flat ground, m/s (a throttle car: its table)."""
        if self.actuation == "speed":
            return min(max(drive, self.speed_min_mps), self.speed_max_mps)
        return float(self.speed_map().speed(drive))

    def speed_map(self) -> SpeedMap:
        """A throttle car's tau <-> v_ss map (its speed table); a speed car's is the identity."""
        if self.actuation == "speed":
            return SpeedMap(np.array([1.0]), np.array([1.0]))
        return SpeedMap(np.array(self.speed_table_tau), np.array(self.speed_table_mps))

    @property
    def ideal_actuators(self) -> bool:
        """Whether the servo steers to the command itself, with no latency (gain 1, offset 0, both latencies 0)."""
        return (
            self.steer_gain == 1.0
            and self.steer_offset_rad == 0.0
            and self.steer_latency_s == self.drive_latency_s == 0
        )

    def servo_target(self, delta_cmd: float) -> float:
        """The angle the servo steers toward for command ``delta_cmd``: gain * delta_cmd + offset, clipped to
        the range (``delta_cmd`` itself for an ideal servo), rad."""
        if self.steer_gain == 1.0 and self.steer_offset_rad == 0.0:
            return delta_cmd
        target = self.steer_gain * delta_cmd + self.steer_offset_rad
        return min(max(target, -self.steer_max_rad), self.steer_max_rad)

    def to_dict(self) -> dict[str, Any]:
        """The spec's fields, JSON-ready (without ``source``; an infinite limit as None)."""
        values = dataclasses.asdict(self)
        del values["source"]
        return {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in values.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "vehicle") -> VehicleSpec:
        """The spec ``to_dict`` wrote (e.g. a run's metadata ``vehicle``).

        Raises:
            ConfigError: naming ``where`` and the field.
        """
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: a vehicle must be an object of spec fields, got {type(data).__name__}")
        values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        _read_legacy_latency(values, where)
        if values.get("accel_max_mps2", 0.0) is None:
            values["accel_max_mps2"] = math.inf
        try:
            return cls(**values)
        except TypeError as error:
            raise ConfigError(f"{where}: {error}") from None

    def replace(self, **changes: Any) -> VehicleSpec:
        """A copy with ``changes`` applied (checked)."""
        return dataclasses.replace(self, **changes)

    def to_toml(self) -> str:
        """The spec as a TOML document ``load_vehicle`` reads back to an equal spec."""
        lines = [f"name = {_toml(self.name)}", f"description = {_toml(self.description)}"]
        for section, keys in _SECTIONS.items():
            lines += ["", f"[{section}]"]
            for key in keys:
                value = getattr(self, _FIELD.get((section, key), key))
                if isinstance(value, float) and math.isinf(value):
                    continue
                lines.append(f"{key} = {_toml(value)}")
        return "\n".join(lines) + "\n"


_FIELD = {
    ("steering", "max_rad"): "steer_max_rad",
    ("steering", "slew_radps"): "steer_slew_radps",
    ("steering", "gain"): "steer_gain",
    ("steering", "offset_rad"): "steer_offset_rad",
    ("tires", "model"): "tire_model",
}
"""Spec fields whose name differs from their key in the TOML section."""


def _read_legacy_latency(values: dict[str, Any], where: str) -> None:
    """Replace an older spec's single ``latency_s`` in ``values`` by both per-channel fields (``ConfigError``: beside
    one of them)."""
    if "latency_s" not in values:
        return
    if any(field in values for field in LATENCY_FIELDS):
        raise ConfigError(
            f"{where}: give either 'latency_s' (an older spec's, for both commands) or 'steer_latency_s' and "
            "'drive_latency_s', not both"
        )
    legacy = values.pop("latency_s")
    values.update(dict.fromkeys(LATENCY_FIELDS, legacy))


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _toml(value: Any) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(float(value)) if _is_number(value) else str(value)


def builtin_vehicles() -> list[str]:
    """Names of the built-in vehicles."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def parse_vehicle(document: dict[str, Any], where: str) -> VehicleSpec:
    """A spec from a parsed TOML document (``ConfigError`` names ``where`` and the key)."""
    known = {"name", "description", *_SECTIONS}
    unknown = set(document) - known
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r}; valid keys: {', '.join(sorted(known))}")
    name = document.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: 'name' must be a non-empty string, got {name!r}")
    fields: dict[str, Any] = {"name": name, "description": str(document.get("description", ""))}
    for section, keys in _SECTIONS.items():
        table = document.get(section, {} if None not in keys.values() else None)
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: missing section [{section}]")
        if section == "actuation":
            table = dict(table)
            _read_legacy_latency(table, f"{where}: [actuation]")
        bad = set(table) - set(keys)
        if bad:
            raise ConfigError(f"{where}: [{section}] unknown key {sorted(bad)[0]!r}; valid keys: {', '.join(keys)}")
        for key, default in keys.items():
            if key not in table and default is None:
                raise ConfigError(f"{where}: [{section}] missing {key!r}")
            value = table.get(key, default)
            fields[_FIELD.get((section, key), key)] = tuple(value) if isinstance(value, list) else value
    try:
        return VehicleSpec(**fields)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None
    except TypeError as error:
        raise ConfigError(f"{where}: {error}") from None


def load_vehicle(source: str | Path | VehicleSpec | None = None) -> VehicleSpec:
    """A vehicle by built-in name (``builtin_vehicles``) or from a TOML file; None is ``nigel``; a spec is
    returned as it is.

    Raises:
        ConfigError: one line naming the file and the key that is wrong.
    """
    if isinstance(source, VehicleSpec):
        return source
    text = "nigel" if source is None else str(source)
    return _load(text)


def _load(text: str) -> VehicleSpec:
    path = Path(text)
    if not path.suffix and (BUILTIN_DIR / f"{text}.toml").is_file():
        path = BUILTIN_DIR / f"{text}.toml"
    if not path.is_file():
        raise ConfigError(
            f"vehicle {text!r}: no such file, and not a built-in vehicle ({', '.join(builtin_vehicles())})"
        )
    try:
        document = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"vehicle file {path}: invalid TOML ({error})") from None
    spec = parse_vehicle(document, f"vehicle file {path}")
    return dataclasses.replace(spec, source=str(path))

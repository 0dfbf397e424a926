"""The import mapping's format (``testbed import MAPPING.toml``, ``testbed.data.importer``): the canonical signals,
their units and the values a log of them may hold, and the checked reading of a mapping document.

Every check names the mapping, the field and what was expected, as a one-line ``ConfigError``. A log's values are
checked against ``signal_limits``: finite, and within bounds no car of the mapping's vehicle can exceed, so that a
unit mistake (degrees read as radians, mm/s as m/s) or a corrupt cell is refused instead of imported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from testbed.car.spec import VehicleSpec
from testbed.errors import ConfigError

SIGNALS = ("t", "x", "y", "theta", "v", "omega", "delta", "vy", "tau", "speed_cmd", "delta_cmd")
"""The canonical signals a mapping may name (``tau`` for a throttle car, ``speed_cmd`` for a speed car)."""
REQUIRED_STATES = ("x", "y", "theta", "v")
"""The states every run must have; with the vehicle's inputs (``VehicleSpec.input_names``), all it must have."""
STATE_SIGNALS = ("x", "y", "theta", "v", "omega", "delta", "vy")
INPUT_SIGNALS = ("tau", "speed_cmd", "delta_cmd")
KINDS = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
    "length": {"m": 1.0, "mm": 1e-3, "cm": 1e-2},
    "angle": {"rad": 1.0, "deg": math.pi / 180},
    "speed": {"m/s": 1.0, "km/h": 1 / 3.6, "mm/s": 1e-3},
    "angular rate": {"rad/s": 1.0, "deg/s": math.pi / 180},
    "unitless": {"1": 1.0},
}
"""Unit names by the kind of quantity they measure, and their factor to the canonical unit (s, m, rad, m/s, rad/s)."""
UNITS = {unit: factor for units in KINDS.values() for unit, factor in units.items()}
"""Every unit name and its factor to the canonical unit (tau is unitless)."""
SIGNAL_KINDS = {
    "t": "time",
    "x": "length",
    "y": "length",
    "theta": "angle",
    "delta": "angle",
    "delta_cmd": "angle",
    "v": "speed",
    "vy": "speed",
    "speed_cmd": "speed",
    "omega": "angular rate",
    "tau": "unitless",
}
"""The kind of quantity each signal is: its ``units`` must be of that kind."""
MAX_RATE_HZ = 10_000.0
"""The highest ``rate_hz``: no car's control loop or log runs faster."""
MAX_ROWS = 10_000_000
"""The most rows one imported run may have: 10 million rows of a run's columns hold about 1 GB, before the copies
that writing and fitting make (a grid that long is a wrong rate or a stamp far off, not a log)."""
MAX_GAP_S = 1.0
"""The longest gap between a file's consecutive stamps that is interpolated over, s, unless ten of the file's median
periods are longer: across a longer gap the motion would be invented, not resampled."""
_FILE_KEYS = {"glob", "header", "columns", "units", "delimiter", "topic", "stamp"}
_TOP_KEYS = {"vehicle", "rate_hz", "files"}
_FORBIDDEN_DELIMITERS = ('"', "\n", "\r")


def check_mapping(
    document: Mapping[str, Any], where: str, stamps: tuple[str, ...]
) -> tuple[float | None, list[dict[str, Any]]]:
    """(rate_hz or None, the file entries) of a mapping document, checked (module docstring).

    Args:
        document: the parsed TOML. where: how messages name the mapping (``"mapping <path>"``).
        stamps: the values a topic entry's ``stamp`` may take (``testbed.data.rosbag.STAMPS``).

    Raises:
        ConfigError: naming ``where``, the field and what was expected.
    """
    unknown = set(document) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r}; valid keys: {', '.join(sorted(_TOP_KEYS))}")
    rate = document.get("rate_hz")
    if rate is not None and not (_is_number(rate) and 0 < rate <= MAX_RATE_HZ):
        raise ConfigError(f"{where}: 'rate_hz' must be a number in (0, {MAX_RATE_HZ:g}] Hz, got {rate!r}")
    files = document.get("files")
    if not isinstance(files, list) or not files or not all(isinstance(f, dict) for f in files):
        raise ConfigError(f"{where}: 'files' must be a non-empty array of tables ([[files]])")
    for k, entry in enumerate(files):
        _check_entry(entry, f"{where}: files[{k}]", stamps)
    return (float(rate) if rate is not None else None), files


def _check_entry(entry: Mapping[str, Any], field: str, stamps: tuple[str, ...]) -> None:
    bad = set(entry) - _FILE_KEYS
    if bad:
        raise ConfigError(f"{field}: unknown key {sorted(bad)[0]!r}; valid keys: {', '.join(sorted(_FILE_KEYS))}")
    if not isinstance(entry.get("glob"), str) or not entry["glob"]:
        raise ConfigError(f"{field}: 'glob' must be a non-empty string")
    columns = entry.get("columns")
    if "topic" in entry or "stamp" in entry:  # a ROS bag's topic (testbed.data.rosbag)
        if not isinstance(entry.get("topic"), str) or not entry["topic"]:
            raise ConfigError(f"{field}: 'topic' must be a non-empty string (the bag's topic, e.g. \"/odom\")")
        if entry.get("stamp", "header") not in stamps:
            raise ConfigError(f"{field}: 'stamp' must be one of {', '.join(stamps)}, got {entry['stamp']!r}")
        if "header" in entry or "delimiter" in entry:
            raise ConfigError(f"{field}: 'header' and 'delimiter' are for tables, not for a topic")
        if not isinstance(columns, dict) or not columns or not all(isinstance(c, str) for c in columns.values()):
            raise ConfigError(f"{field}: 'columns' must be a table signal -> field path (a topic's fields)")
        if "t" in columns or (isinstance(entry.get("units"), dict) and "t" in entry["units"]):
            raise ConfigError(f"{field}: a topic's time is its stamp (s); leave 't' out of columns and units")
    header = entry.get("header", True)
    if not isinstance(header, bool):
        raise ConfigError(f"{field}: 'header' must be true or false, got {header!r}")
    names = columns if isinstance(columns, list) else list(columns) if isinstance(columns, dict) else None
    named = columns.values() if isinstance(columns, dict) else columns if isinstance(columns, list) else ()
    if (
        not names
        or not all(isinstance(c, str) and c for c in named)
        or (isinstance(columns, list) and header)
        or (isinstance(columns, dict) and not header)
    ):
        kind = "a table signal -> column name" if header else "an array of signals by position"
        raise ConfigError(f"{field}: 'columns' must be {kind} (header = {str(header).lower()}), got {columns!r}")
    for name in names:
        if name != "_" and name not in SIGNALS:
            raise ConfigError(f"{field}.columns: unknown signal {name!r}; valid signals: {', '.join(SIGNALS)}")
    repeated = sorted({n for n in names if n != "_" and names.count(n) > 1})
    if repeated:
        raise ConfigError(f"{field}.columns: signal {repeated[0]!r} is named more than once")
    _check_units(entry.get("units"), field)
    delimiter = entry.get("delimiter")
    if delimiter is not None and not (
        isinstance(delimiter, str) and delimiter and not any(c in delimiter for c in _FORBIDDEN_DELIMITERS)
    ):
        raise ConfigError(
            f"{field}: 'delimiter' must be a non-empty string without quotes or line breaks, got {delimiter!r}"
        )


def _check_units(units: Any, field: str) -> None:
    if units is None:
        return
    if not isinstance(units, dict):
        raise ConfigError(f"{field}: 'units' must be a table signal -> unit (units = {{ t = \"ms\" }}), got {units!r}")
    for signal, unit in units.items():
        if signal not in SIGNALS or unit not in UNITS:
            raise ConfigError(
                f"{field}.units: {signal!r} = {unit!r}: a signal of {', '.join(SIGNALS)} and a unit of "
                f"{', '.join(UNITS)}"
            )
        kind = SIGNAL_KINDS[signal]
        if unit not in KINDS[kind]:
            raise ConfigError(
                f"{field}.units: {signal!r} is {'an' if kind[0] in 'aeiou' else 'a'} {kind}: its unit must be one "
                f"of {', '.join(KINDS[kind])}, got {unit!r}"
            )


def signal_limits(car: VehicleSpec) -> dict[str, tuple[float, str]]:
    """Per signal (``t`` aside), the bound ``|value| <= limit`` every sample of a log of ``car`` must keep, and why.

    Steering angles: twice the car's steering limit, at most pi/2 (no servo turns a wheel past it). Drive inputs:
    twice the actuator's range (a throttle is normalized to [-1, 1]). Speeds: ten times the car's top speed, at
    least 10 m/s. Yaw rate: ten turns a second. Positions: 1000 km from the origin. Heading: 10^4 rad (1600
    turns, a wound-up yaw included). Beyond these a value is a unit mistake, a corrupt cell or another car.
    """
    low, high = car.drive_range
    top = car.steady_speed(high)
    steer = min(2 * car.steer_max_rad, math.pi / 2)
    speed = max(10 * top, 10.0)
    return {
        "x": (1e6, "more than 1000 km from the origin: shift the positions to a local origin"),
        "y": (1e6, "more than 1000 km from the origin: shift the positions to a local origin"),
        "theta": (1e4, "more than 1600 turns: not a heading in rad (check its units)"),
        "v": (speed, f"more than ten times {car.name}'s top speed {top:.3g} m/s (check its units and the vehicle)"),
        "vy": (speed, f"more than ten times {car.name}'s top speed {top:.3g} m/s (check its units and the vehicle)"),
        "omega": (20 * math.pi, "more than ten turns a second: not a yaw rate in rad/s (check its units)"),
        "delta": (steer, f"beyond twice {car.name}'s steering limit {car.steer_max_rad:.3g} rad (check the units)"),
        "delta_cmd": (steer, f"beyond twice {car.name}'s steering limit {car.steer_max_rad:.3g} rad (check the units)"),
        "tau": (2 * car.throttle_max, f"beyond twice {car.name}'s throttle range ±{car.throttle_max:g}"),
        "speed_cmd": (
            max(2 * max(abs(low), abs(high)), 10.0),
            f"beyond twice {car.name}'s speed command range [{low:g}, {high:g}] m/s",
        ),
    }


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)

"""Building frozen settings dataclasses from user-given mappings (CLI ``K=V`` pairs, TOML tables).

One place converts and checks: unknown keys are refused with the valid ones listed, strings are
converted to the field's type, other values must already have it (an int is accepted for a float).
The dataclass's own ``__post_init__`` then checks ranges.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from testbed.errors import ConfigError

T = TypeVar("T")

_SCALARS = (bool, int, float, str)


def settable_fields(cls: type) -> dict[str, type]:
    """``{field: type}`` of the scalar (bool, int, float, str) fields of dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if hints[f.name] in _SCALARS and f.init}


def convert(value: Any, kind: type, where: str) -> Any:
    """``value`` as a ``kind`` (bool, int, float or str); strings are parsed.

    Raises:
        ConfigError: ``"<where> must be a <kind>, got <value>"``.
    """
    if isinstance(value, str) and kind is not str:
        text = value.strip()
        try:
            if kind is bool:
                if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(text)
                return text.lower() in ("true", "1", "yes")
            return kind(text)
        except ValueError:
            raise ConfigError(f"{where} must be a {kind.__name__}, got {value!r}") from None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, kind) and (kind is bool or not isinstance(value, bool)):
        return value
    raise ConfigError(f"{where} must be a {kind.__name__}, got {value!r}")


def from_mapping(cls: type[T], values: Mapping[str, Any], what: str) -> T:
    """An instance of dataclass ``cls`` from ``values``; ``what`` names it in messages.

    Raises:
        ConfigError: unknown key (valid ones listed), wrong type, or what ``cls.__post_init__`` refuses.
    """
    fields = settable_fields(cls)
    kwargs = {}
    for key, raw in values.items():
        if key not in fields:
            raise ConfigError(f"{what}: unknown key {key!r}; valid keys: {', '.join(sorted(fields)) or 'none'}")
        kwargs[key] = convert(raw, fields[key], f"{what}: {key!r}")
    try:
        return cls(**kwargs)
    except ConfigError as error:
        raise ConfigError(f"{what}: {error}") from None

"""Building frozen settings dataclasses from user-given mappings (CLI ``K=V`` pairs, TOML tables).

One place converts and checks: unknown keys are refused with the valid ones listed, strings are
converted to the field's type, other values must already have it (an int is accepted for a float).
Tuple fields (``tuple[float, ...]``, ``tuple[int, ...]``) take a comma-separated string
(``"1e4,1e4,100,10"``) or a sequence, each item converted like a scalar. The dataclass's own
``__post_init__`` then checks ranges and lengths.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from testbed.errors import ConfigError

T = TypeVar("T")

_SCALARS = (bool, int, float, str)


def _item_type(hint: Any) -> type | None:
    """The item type of a homogeneous tuple hint (``tuple[float, ...]`` -> float), else None."""
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis and args[0] in _SCALARS:
            return args[0]
    return None


def settable_fields(cls: type) -> dict[str, Any]:
    """``{field: type}`` of the fields of dataclass ``cls`` a mapping may set: scalars (bool, int, float, str)
    and homogeneous tuples of them (the type is then the tuple hint, e.g. ``tuple[float, ...]``)."""
    hints = typing.get_type_hints(cls)
    return {
        f.name: hints[f.name]
        for f in dataclasses.fields(cls)
        if f.init and (hints[f.name] in _SCALARS or _item_type(hints[f.name]) is not None)
    }


def type_name(kind: Any) -> str:
    """A field type in words: ``float``, or ``comma list of float`` for a tuple field."""
    item = _item_type(kind)
    return f"comma list of {item.__name__}" if item is not None else kind.__name__


def convert(value: Any, kind: Any, where: str) -> Any:
    """``value`` as a ``kind`` (bool, int, float, str, or a tuple hint of one of them); strings are parsed.

    Raises:
        ConfigError: ``"<where> must be a <kind>, got <value>"``.
    """
    item = _item_type(kind)
    if item is not None:
        if isinstance(value, str):
            parts = [p for p in (s.strip() for s in value.split(",")) if p]
        elif isinstance(value, Sequence) and not isinstance(value, bytes):
            parts = list(value)
        else:
            raise ConfigError(f"{where} must be a {type_name(kind)}, got {value!r}")
        if not parts:
            raise ConfigError(f"{where} must be a {type_name(kind)}, got an empty list")
        return tuple(convert(part, item, where) for part in parts)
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


def from_mapping(cls: type[T], values: Mapping[str, Any], what: str, *, base: T | None = None) -> T:
    """An instance of dataclass ``cls`` from ``values``; ``what`` names it in messages.

    Args:
        cls: the settings dataclass.
        values: field -> value (strings are converted).
        what: how messages name the settings (``"plant nigel"``).
        base: an instance whose other fields are kept (``dataclasses.replace``); the defaults if None.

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
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError as error:
        raise ConfigError(f"{what}: {error}") from None

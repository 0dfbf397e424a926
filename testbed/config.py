"""Building frozen settings dataclasses from user-given mappings (CLI ``K=V`` pairs, TOML tables), and writing
them back (``to_mapping``, ``toml_text``).

One place converts and checks: unknown keys are refused with the valid ones listed, strings are
converted to the field's type, other values must already have it (an int is accepted for a float).
Tuple fields (``tuple[float, ...]``, ``tuple[int, ...]``) take a comma-separated string
(``"1e4,1e4,100,10"``) or a sequence, each item converted like a scalar. The dataclass's own
``__post_init__`` then checks ranges and lengths.
"""

from __future__ import annotations

import dataclasses
import json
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


def to_mapping(instance: Any) -> dict[str, Any]:
    """The settable fields of dataclass ``instance`` (``settable_fields``) as plain values, tuples as lists:
    ``from_mapping(type(instance), to_mapping(instance), ...)`` gives back an equal instance."""
    return {
        name: list(value) if isinstance(value := getattr(instance, name), tuple) else value
        for name in settable_fields(type(instance))
    }


def toml_text(document: Mapping[str, Any]) -> str:
    """TOML text of ``document``: its scalar (bool, int, float, str) and list values first, then each mapping value
    as a ``[table]`` whose own mapping values are inline tables; None values are left out, keys keep their order.
    ``tomllib.loads`` reads back the same values (floats by ``repr``, so exactly).

    Raises:
        ConfigError: a key that is not a bare TOML key, or a value of another type or a non-finite float.
    """
    top = {k: v for k, v in document.items() if v is not None and not isinstance(v, Mapping)}
    lines = [f"{_bare_key(key)} = {_toml_value(value, key)}" for key, value in top.items()]
    for table, values in document.items():
        if isinstance(values, Mapping):
            lines += [*([""] if lines else []), f"[{_bare_key(table)}]"]
            lines += [
                f"{_bare_key(key)} = {_toml_value(value, f'{table}.{key}')}"
                for key, value in values.items()
                if value is not None
            ]
    return "\n".join(lines) + "\n"


def _bare_key(key: str) -> str:
    if not key or not all(c.isalnum() or c in "-_" for c in key):
        raise ConfigError(f"TOML key {key!r}: only letters, digits, '-' and '_' are written")
    return key


def _toml_value(value: Any, where: str) -> str:
    if isinstance(value, Mapping):
        items = (f"{_bare_key(k)} = {_toml_value(v, f'{where}.{k}')}" for k, v in value.items() if v is not None)
        return "{ " + ", ".join(items) + " }" if value else "{}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(item, where) for item in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"{where}: a non-finite float ({value}) is not written")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON's escapes are TOML's
    raise ConfigError(f"{where}: {type(value).__name__} values are not written to TOML")

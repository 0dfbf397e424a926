"""Options the subcommands share, parsed: ``KEY=VALUE`` lists (``--set``, ``--param``, ``--controller-set``),
``--controller-settings`` and ``--start-offset``."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import Any

from testbed.errors import ConfigError


def parse_assignments(pairs: Sequence[str], option: str = "--set") -> dict[str, str]:
    """``["K=V", ...]`` to ``{K: V}``.

    Raises:
        ConfigError: if an item has no ``=`` or an empty key.
    """
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option} expects KEY=VALUE, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def controller_pairs(args: argparse.Namespace, controllers: Sequence[str]) -> dict[str, str]:
    """The controller settings a command's ``--controller-settings FILE`` and ``--controller-set`` pairs ask for, as
    ``testbed.control.registry.controller_settings`` pairs: the file's tables of ``controllers`` as ``NAME.KEY`` (their
    values as ``K=V`` text: tuples as comma lists, floats exactly), then the pairs, which override them.

    Raises:
        ConfigError: a bad file (``read_settings_file``: one line naming the table and key) or pair.
    """
    pairs = parse_assignments(args.controller_set, "--controller-set")
    if args.controller_settings is None:
        return pairs
    from testbed.control.registry import read_settings_file, settings_file_pairs  # loads the controllers

    from_file = settings_file_pairs(read_settings_file(args.controller_settings), controllers)
    return {key: _as_text(value) for key, value in from_file.items() if key not in pairs} | pairs


def _as_text(value: Any) -> str:
    """A setting's value as ``K=V`` text that converts back to it (``testbed.config.convert``)."""
    if isinstance(value, tuple):
        return ",".join(_as_text(item) for item in value)
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def parse_offset(text: str | None) -> tuple[float, float, float]:
    """``--start-offset DX,DY,DTHETA`` as numbers ((0, 0, 0) if not given).

    Raises:
        ConfigError: not three numbers.
    """
    if text is None:
        return 0.0, 0.0, 0.0
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--start-offset expects DX,DY,DTHETA (three numbers, m, m, rad), got {text!r}")
    return values  # type: ignore[return-value]

"""Options the subcommands share, parsed: ``KEY=VALUE`` lists (``--set``, ``--param``, ``--controller-set``) and
``--start-offset``."""

from __future__ import annotations

import math
from collections.abc import Sequence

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

"""Train/test splits of a dataset's runs: by run, or by condition (whole conditions held out).

``"run"``: for each maneuver with k >= 2 runs, round(test_fraction * k) runs (at least 1, at most k - 1) go to
the test set, drawn with a generator seeded by (seed, maneuver name) from the maneuver's runs sorted by id. A
held-out run then usually has its mirror image (the same skidpad clockwise) or a repeat (the same eight with
another driver's seed) in the training set: the test checks interpolation between near-copies.

``"condition"``: whole throttle levels are held out, every run at such a level (every maneuver, both turn
directions, every repeat) goes to the test set, so no test run has a training run with the same
(maneuver, tau, |delta|) (``condition``). The levels are those of the runs' ``params["tau"]``;
max(1, round(test_fraction * L)) of the L levels that every multi-level maneuver shares are held out, drawn
(seeded) from those inside every such maneuver's range where there are any (so the test interpolates in speed
rather than extrapolating). Runs without a throttle parameter (imported logs, replays) are split by run.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from testbed.errors import ConfigError

SPLITS = ("run", "condition")
"""How ``split`` holds runs out: by run, or by condition (module docstring)."""
_ROUND = 6
"""Decimals to which parameter values are compared (grid values are written with at most 4)."""

Condition = tuple[str, float | None, float | None]


def condition(maneuver: str, params: Mapping[str, Any]) -> Condition:
    """(maneuver, tau, |delta|) of a run: what its mirror image and its repeats share (None where absent)."""
    tau, delta = _number(params.get("tau")), _number(params.get("delta"))
    return maneuver, tau, None if delta is None else abs(delta)


def _number(value: Any) -> float | None:
    real = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    return round(float(value), _ROUND) if real else None


def check_split(by: str, test_fraction: float, seed: Any) -> None:
    """Raise ``ConfigError`` on an unknown split, a fraction outside (0, 1) or a seed that is not an integer >= 0."""
    if by not in SPLITS:
        raise ConfigError(f"split: by must be one of {', '.join(SPLITS)}, got {by!r}")
    if not (isinstance(test_fraction, int | float) and 0.0 < test_fraction < 1.0):
        raise ConfigError(f"split: test_fraction must be in (0, 1), got {test_fraction!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"split: seed must be a non-negative integer, got {seed!r}")


def held_out_run_ids(
    run_ids: Sequence[str],
    maneuvers: Sequence[str],
    params: Sequence[Mapping[str, Any]],
    *,
    by: str,
    test_fraction: float,
    seed: int,
) -> set[str]:
    """The ids of the runs that ``by`` holds out (module docstring); the rest is the training set.

    Raises:
        ConfigError: as ``check_split``.
    """
    check_split(by, test_fraction, seed)
    if by == "run":
        return _by_run(run_ids, maneuvers, test_fraction, seed)
    conditions = [condition(m, p) for m, p in zip(maneuvers, params, strict=True)]
    levels = held_out_levels(conditions, test_fraction=test_fraction, seed=seed)
    test = {r for r, c in zip(run_ids, conditions, strict=True) if c[1] is not None and c[1] in levels}
    loose = [(r, m) for r, m, c in zip(run_ids, maneuvers, conditions, strict=True) if c[1] is None]
    if loose:
        test |= _by_run([r for r, _ in loose], [m for _, m in loose], test_fraction, seed)
    return test


def held_out_levels(conditions: Sequence[Condition], *, test_fraction: float, seed: int) -> set[float]:
    """The throttle levels a condition split holds out of these runs' conditions (module docstring)."""
    per_maneuver: dict[str, set[float]] = {}
    for maneuver, tau, _ in conditions:
        if tau is not None:
            per_maneuver.setdefault(maneuver, set()).add(tau)
    graded = [levels for levels in per_maneuver.values() if len(levels) >= 2]
    if not graded:
        return set()
    shared = set.intersection(*graded)
    if not shared:
        raise ConfigError(
            "split by condition: the maneuvers share no throttle level to hold out "
            f"({', '.join(f'{m}: {sorted(v)}' for m, v in sorted(per_maneuver.items()))}); use --split run"
        )
    inside = {t for t in shared if all(min(levels) < t < max(levels) for levels in graded)}
    candidates = sorted(inside or shared)
    count = min(max(1, math.floor(test_fraction * len(shared) + 0.5)), len(candidates))
    rng = np.random.default_rng([int(seed), zlib.crc32(b"condition")])
    return {float(t) for t in rng.permutation(candidates)[:count]}


def _by_run(run_ids: Sequence[str], maneuvers: Sequence[str], test_fraction: float, seed: int) -> set[str]:
    by_maneuver: dict[str, list[str]] = {}
    for run_id, maneuver in zip(run_ids, maneuvers, strict=True):
        by_maneuver.setdefault(maneuver, []).append(run_id)
    test_ids: set[str] = set()
    for maneuver, ids in by_maneuver.items():
        if len(ids) < 2:
            continue
        n_test = min(max(math.floor(test_fraction * len(ids) + 0.5), 1), len(ids) - 1)
        rng = np.random.default_rng([int(seed), zlib.crc32(maneuver.encode())])
        test_ids.update(rng.permutation(sorted(ids))[:n_test].tolist())
    return test_ids

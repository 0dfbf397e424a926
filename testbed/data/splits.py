"""Train/test splits of a dataset's runs: by run, by condition (whole conditions held out), or from lists of ids.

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

``test_fraction=0`` holds nothing out (every run trains). ``listed`` splits by lists of run ids instead. Each
split comes with a one-line description of what it held out and why (``HeldOut.description``).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import zlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from testbed.errors import ConfigError

SPLITS = ("run", "condition")
"""How ``split`` holds runs out: by run, or by condition (module docstring)."""
_ROUND = 6
"""Decimals to which parameter values are compared (grid values are written with at most 4)."""
_NAMED = 5
"""Up to this many run ids a description names; more are counted."""

Condition = tuple[str, float | None, float | None]


@dataclasses.dataclass(frozen=True)
class HeldOut:
    """The runs a split puts in each set, and why.

    Attributes:
        train: the ids of the training runs.
        test: the ids of the held-out runs.
        description: one line, e.g. ``"held out 11 of 25 runs: the whole throttle level tau=0.8, every maneuver
            and direction (split by condition, test_fraction 0.2, seed 0)"``.
    """

    train: frozenset[str]
    test: frozenset[str]
    description: str


def condition(maneuver: str, params: Mapping[str, Any]) -> Condition:
    """(maneuver, tau, |delta|) of a run: what its mirror image and its repeats share (None where absent)."""
    tau, delta = _number(params.get("tau")), _number(params.get("delta"))
    return maneuver, tau, None if delta is None else abs(delta)


def _number(value: Any) -> float | None:
    real = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    return round(float(value), _ROUND) if real else None


def check_split(by: str, test_fraction: float, seed: Any) -> None:
    """Raise ``ConfigError`` on an unknown split, a fraction outside [0, 1) or a seed that is not an integer >= 0."""
    if by not in SPLITS:
        raise ConfigError(f"split: by must be one of {', '.join(SPLITS)}, got {by!r}")
    real = isinstance(test_fraction, int | float) and not isinstance(test_fraction, bool)
    if not (real and 0.0 <= test_fraction < 1.0):
        raise ConfigError(f"split: test_fraction must be in [0, 1) (0: every run trains), got {test_fraction!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"split: seed must be a non-negative integer, got {seed!r}")


def hold_out(
    run_ids: Sequence[str],
    maneuvers: Sequence[str],
    params: Sequence[Mapping[str, Any]],
    *,
    by: str,
    test_fraction: float,
    seed: int,
) -> HeldOut:
    """The runs that ``by`` holds out (module docstring), the rest trains.

    Raises:
        ConfigError: as ``check_split``; by condition, maneuvers that share no throttle level.
    """
    check_split(by, test_fraction, seed)
    how = f"split by {by}, test_fraction {test_fraction:g}, seed {seed}"
    if test_fraction == 0:
        return _held_out(run_ids, set(), f"test_fraction 0, every run trains ({how})")
    if by == "run":
        test = _by_run(run_ids, maneuvers, test_fraction, seed)
        return _held_out(run_ids, test, f"{_per_maneuver(test_fraction)} ({how})")
    conditions = [condition(m, p) for m, p in zip(maneuvers, params, strict=True)]
    levels = held_out_levels(conditions, test_fraction=test_fraction, seed=seed)
    test = {r for r, c in zip(run_ids, conditions, strict=True) if c[1] is not None and c[1] in levels}
    if levels:
        names = ", ".join(f"{level:g}" for level in sorted(levels))
        why = f"the whole throttle level{'s' if len(levels) > 1 else ''} tau={names}, every maneuver and direction"
    elif any(c[1] is not None for c in conditions):
        why = "no maneuver has two throttle levels, so no level is held out"
    else:
        why = "no run has a throttle level"
    loose = [(r, m) for r, m, c in zip(run_ids, maneuvers, conditions, strict=True) if c[1] is None]
    if loose:
        drawn = _by_run([r for r, _ in loose], [m for _, m in loose], test_fraction, seed)
        test |= drawn
        why += f"; of the {len(loose)} runs without a throttle level, {len(drawn)}: {_per_maneuver(test_fraction)}"
    return _held_out(run_ids, test, f"{why} ({how})")


def listed(
    run_ids: Sequence[str], *, train_runs: str | Iterable[str] | None, test_runs: str | Iterable[str] | None
) -> HeldOut:
    """The split that lists of run ids give: ``test_runs`` held out and the rest trains, or ``train_runs`` trains
    and the rest is held out, or, with both, each list its set (a run in neither is in neither set). A string is
    one id.

    Raises:
        ConfigError: neither list given, an id that is no run of ``run_ids`` (naming it and the closest ids), an
            id in both lists, or no run left to train on. One line.
    """
    if train_runs is None and test_runs is None:
        raise ConfigError("split: pass train_runs or test_runs (lists of run ids), or neither and by=...")
    known = set(run_ids)
    train = None if train_runs is None else _checked_ids(train_runs, "train_runs", run_ids, known)
    test = None if test_runs is None else _checked_ids(test_runs, "test_runs", run_ids, known)
    if train is not None and test is not None:
        both = [r for r in run_ids if r in train and r in test]
        if both:
            raise ConfigError(
                f"split: run {both[0]!r} is in both train_runs and test_runs; a run trains or is tested, not both"
            )
        neither = len(known) - len(train) - len(test)
        left = f"; {neither} run{'s' if neither != 1 else ''} in neither list left out" if neither else ""
        why = f"the test_runs given{_named(test, run_ids)}, trained on the train_runs given{left}"
    elif test is not None:
        train, why = known - test, f"the test_runs given{_named(test, run_ids)}, every other run trains"
    else:
        assert train is not None
        test, why = known - train, f"every run not in the train_runs given{_named(known - train, run_ids)}"
    if not train:
        raise ConfigError(f"split: no run left to train on ({len(test)} of {len(known)} runs held out)")
    return HeldOut(frozenset(train), frozenset(test), f"held out {len(test)} of {len(known)} runs: {why}")


def _checked_ids(ids: str | Iterable[str], name: str, run_ids: Sequence[str], known: set[str]) -> set[str]:
    chosen = {ids} if isinstance(ids, str) else set(ids)
    for run_id in sorted(chosen, key=str):
        if run_id not in known:
            close = difflib.get_close_matches(str(run_id), run_ids, n=3)
            hint = (
                f"closest: {', '.join(close)}" if close else f"the {len(known)} runs include {', '.join(run_ids[:3])}"
            )
            raise ConfigError(f"split: {name} names run {run_id!r}, which is not in the dataset ({hint})")
    return chosen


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


def _held_out(run_ids: Sequence[str], test: set[str], why: str) -> HeldOut:
    train = frozenset(run_ids) - test
    return HeldOut(train, frozenset(test), f"held out {len(test)} of {len(set(run_ids))} runs: {why}")


def _per_maneuver(test_fraction: float) -> str:
    return f"round({test_fraction:g} k) of each maneuver's k runs, drawn (at least 1, at most k - 1)"


def _named(ids: set[str], run_ids: Sequence[str]) -> str:
    ordered = [r for r in run_ids if r in ids]
    return f" ({', '.join(ordered)})" if 0 < len(ordered) <= _NAMED else ""

"""The references a controller is tuned on: training runs only, none of them a held-out run, its mirror image or a
repeat of it.

A held-out run's mirror image (the same skidpad clockwise) and its repeats share its condition (maneuver, tau,
|delta|; ``testbed.data.splits.condition``). A split by condition holds whole conditions out, so none of its training
runs shares one with a held-out run; a split by run may put a held-out run's mirror in training, and that run is not
tuned on. Runs without a throttle parameter (imported logs) have no condition: they are compared by run id.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from testbed.data.dataset import Dataset
from testbed.data.splits import Condition, condition
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError


def _condition(run: Trajectory) -> Condition | None:
    """The run's condition, or None when it has no throttle level (then only its id identifies it)."""
    chosen = condition(run.maneuver, run.meta.get("params") or {})
    return chosen if chosen[1] is not None else None


def held_out_conditions(held_out: Iterable[Trajectory]) -> tuple[set[str], set[Condition]]:
    """The run ids and the conditions of the held-out runs."""
    runs = list(held_out)
    return {r.run_id for r in runs}, {c for r in runs if (c := _condition(r)) is not None}


def shares_held_out(run: Trajectory, held_out: tuple[set[str], set[Condition]]) -> bool:
    """Whether ``run`` is a held-out run, or its mirror image or repeat (``held_out_conditions``)."""
    ids, conditions = held_out
    return run.run_id in ids or _condition(run) in conditions


def training_references(
    train: Dataset, held_out: Dataset, maneuvers: Sequence[str], *, per_maneuver: int
) -> list[Trajectory]:
    """Up to ``per_maneuver`` training runs of each of ``maneuvers``, none sharing a condition with a held-out run
    (module docstring), spread over the training conditions (``spread``): the first of each maneuver is the run at
    the centre of its throttle levels and steering amplitudes (the ``table1`` campaign's tau 0.6, |delta| 0.31
    skidpad), the second its most demanding corner (tau 1, |delta| 0.52), so that settings tuned on them carry to
    the conditions around and between them.

    Raises:
        ConfigError: ``per_maneuver`` < 1, or a maneuver with no such run.
    """
    if isinstance(per_maneuver, bool) or not isinstance(per_maneuver, int) or per_maneuver < 1:
        raise ConfigError(f"--per-maneuver must be an integer >= 1, got {per_maneuver!r}")
    held = held_out_conditions(held_out)
    chosen: list[Trajectory] = []
    for maneuver in maneuvers:
        runs = sorted(
            (r for r in train.select(maneuvers=maneuver) if not shares_held_out(r, held)), key=lambda r: r.run_id
        )
        if not runs:
            raise ConfigError(
                f"no training {maneuver} run to tune on that is not a held-out run's mirror or repeat; the campaign "
                f"needs more {maneuver} runs"
            )
        chosen += spread(runs, min(per_maneuver, len(runs)))
    return chosen


def spread(runs: Sequence[Trajectory], count: int) -> list[Trajectory]:
    """``count`` of ``runs`` spread over their conditions: each run a point (tau, |delta|), each coordinate scaled to
    [0, 1] over the runs' range (0 where it is constant or absent); first the run nearest the centre of that box,
    then each next the run farthest from every run chosen (maximin). Ties (within 1e-3) go to the more demanding
    run, the larger tau^2 tan|delta| (the lateral acceleration's proxy; tau alone without delta), then to the first
    in ``runs``' order: the second of a grid's runs is its fastest, tightest corner. The runs in the order
    chosen."""
    points = np.array([[c[1] or 0.0, c[2] or 0.0] if (c := _condition(r)) else [0.0, 0.0] for r in runs], float)
    demand = points[:, 0] ** 2 * np.where(points[:, 1] > 0, np.tan(points[:, 1]), 1.0)
    low, span = points.min(axis=0), np.ptp(points, axis=0)
    scaled = np.divide(points - low, span, out=np.zeros_like(points), where=span > 0)
    picks = [_best(-np.linalg.norm(scaled - np.where(span > 0, 0.5, 0.0), axis=1), demand)]
    while len(picks) < count:
        nearest = np.min(np.linalg.norm(scaled[:, None, :] - scaled[None, picks, :], axis=2), axis=1)
        nearest[picks] = -np.inf
        picks.append(_best(nearest, demand))
    return [runs[i] for i in picks]


def _best(score: np.ndarray, demand: np.ndarray) -> int:
    """The index of the highest ``score``, ties (within 1e-3: grid levels rounded to 4 digits) to the highest
    ``demand``, then to the first."""
    tied = np.flatnonzero(score >= score.max() - 1e-3)
    return int(tied[np.argmax(demand[tied])])


def check_disjoint(references: Sequence[Trajectory], held_out: Iterable[Trajectory]) -> None:
    """Raise ``ConfigError`` naming the first reference that is a held-out run, or its mirror image or repeat."""
    held = held_out_conditions(held_out)
    for run in references:
        if shares_held_out(run, held):
            raise ConfigError(
                f"reference {run.run_id} is held out, or the mirror image or a repeat of a held-out run: tuning uses "
                "training runs only"
            )

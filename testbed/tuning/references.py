"""The references a controller is tuned on: training runs only, none of them a held-out run, its mirror image or a
repeat of it.

A held-out run's mirror image (the same skidpad clockwise) and its repeats share its condition (maneuver, tau,
|delta|; ``testbed.data.splits.condition``). A split by condition holds whole conditions out, so none of its training
runs shares one with a held-out run; a split by run may put a held-out run's mirror in training, and that run is not
tuned on. Runs without a throttle parameter (imported logs) have no condition: they are compared by run id.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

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
    (module docstring): the runs sorted by id (so by throttle level, then steering) split into ``per_maneuver``
    equal parts, and the middle run of each. One per maneuver is the middle of the training conditions (a
    campaign over tau 0.2 .. 1 gives a tau 0.6 run), not the slowest, so that settings tuned on it carry to the
    faster and slower ones.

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
        parts = min(per_maneuver, len(runs))
        chosen += [runs[int((i + 0.5) * len(runs) / parts)] for i in range(parts)]
    return chosen


def check_disjoint(references: Sequence[Trajectory], held_out: Iterable[Trajectory]) -> None:
    """Raise ``ConfigError`` naming the first reference that is a held-out run, or its mirror image or repeat."""
    held = held_out_conditions(held_out)
    for run in references:
        if shares_held_out(run, held):
            raise ConfigError(
                f"reference {run.run_id} is held out, or the mirror image or a repeat of a held-out run: tuning uses "
                "training runs only"
            )

"""Which training runs a controller is tuned on: the centre of the training conditions first, then the most
demanding corner, then the run farthest from those chosen; never a held-out run or its mirror."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.tuning.references import spread, training_references

TAUS = (0.2, 0.4, 0.6, 0.8, 1.0)
DELTAS = (0.1047, 0.2094, 0.3142, 0.4189, 0.5236)


def _run(maneuver: str, tau: float, delta: float | None = None, direction: str = "ccw") -> Trajectory:
    params = {"tau": tau, "direction": direction} | ({} if delta is None else {"delta": delta})
    run_id = f"{maneuver}_tau{tau:g}" + ("" if delta is None else f"_delta{delta}") + f"_{direction}"
    meta = {"run_id": run_id, "maneuver": maneuver, "params": params}
    return Trajectory(np.arange(2) / 30.0, np.zeros((2, 6)), np.zeros((2, 2)), meta)


def _grid(taus: tuple[float, ...]) -> Dataset:
    runs = [
        _run("skidpad", tau, delta, direction)
        for tau, delta, direction in itertools.product(taus, DELTAS, ("ccw", "cw"))
    ]
    return Dataset(tuple(runs + [_run("eight", tau, None, d) for tau in taus for d in ("ccw", "cw")]))


def test_the_centre_of_the_training_conditions_comes_first_then_the_most_demanding_corner() -> None:
    full = _grid(TAUS)
    train = full.select(run_ids=[r.run_id for r in full if r.meta["params"]["tau"] != 0.8])
    held = full.select(run_ids=[r.run_id for r in full if r.meta["params"]["tau"] == 0.8])
    one = training_references(train, held, ("skidpad", "eight"), per_maneuver=1)
    assert [r.run_id for r in one] == ["skidpad_tau0.6_delta0.3142_ccw", "eight_tau0.6_ccw"]
    two = training_references(train, held, ("skidpad",), per_maneuver=2)
    assert [r.run_id for r in two] == ["skidpad_tau0.6_delta0.3142_ccw", "skidpad_tau1_delta0.5236_ccw"]
    # the third is farthest from both: a corner at the gentlest steering
    three = spread(sorted(train.select(maneuvers="skidpad"), key=lambda r: r.run_id), 3)
    assert three[2].meta["params"]["delta"] == 0.1047 and len({r.run_id for r in three}) == 3
    assert not {r.run_id for r in [*one, *two, *three]} & set(held.run_ids)


def test_more_references_than_runs_gives_every_run_once_and_a_bad_count_is_refused() -> None:
    runs = sorted(_grid((0.2, 1.0)).select(maneuvers="eight"), key=lambda r: r.run_id)
    assert sorted(r.run_id for r in spread(runs, len(runs))) == [r.run_id for r in runs]
    empty = Dataset(tuple(runs)).select(run_ids=[])
    with pytest.raises(ConfigError, match="--per-maneuver must be an integer >= 1, got 0"):
        training_references(Dataset(tuple(runs)), empty, ("eight",), per_maneuver=0)

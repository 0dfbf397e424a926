"""Splits say what they held out and why; ``test_fraction=0`` trains on every run; lists of run ids split as
given, and a bad list is refused in one line naming the id; the splits of the existing arguments are the ones
the studies' tables were made with."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from testbed.data.dataset import Dataset, DatasetSplit, split
from testbed.data.splits import listed
from testbed.data.trajectory import Trajectory
from testbed.driving.spec import load_spec
from testbed.errors import ConfigError
from tests.support.paths import GOLDENS

SPLITS_GOLDEN = GOLDENS / "splits_table1_quick.json"
"""Per ``spec/by/test_fraction/seed``: the count and SHA-256 of the sorted held-out ids of the built-in spec's runs,
as ``held_out_run_ids`` chose them before splits were described, could be listed or hold out nothing (750b302)."""


def spec_dataset(name: str) -> Dataset:
    """The runs of a built-in campaign spec as two-step runs with their ids, maneuvers and parameters (all a
    split reads); ``quick-25`` is the quick campaign as it was when the goldens were written (before its skidpads
    and slaloms at tau 1 and eights at tau 0.4 were added, so that its held-out tau 0.8 lies inside every
    maneuver's training levels)."""
    t = np.arange(2) / 30.0
    specs = load_spec("quick" if name == "quick-25" else name).runs
    if name == "quick-25":
        added = {("skidpad", 1.0), ("slalom", 1.0), ("eight", 0.4)}
        specs = [r for r in specs if (r.maneuver, r.params.get("tau")) not in added]
    runs = [
        Trajectory(
            t, np.zeros((2, 6)), np.zeros((2, 2)), {"run_id": r.run_id, "maneuver": r.maneuver, "params": r.params}
        )
        for r in specs
    ]
    return Dataset(tuple(runs))


@pytest.fixture(scope="module")
def quick() -> Dataset:
    return spec_dataset("quick")


def digest(ids: tuple[str, ...]) -> dict:
    return {"n": len(ids), "sha256": hashlib.sha256("\n".join(sorted(ids)).encode()).hexdigest()}


def test_the_existing_arguments_split_as_before() -> None:
    golden = json.loads(SPLITS_GOLDEN.read_text())
    datasets = {name: spec_dataset(name) for name in ("table1", "quick-25")}
    assert len(golden) == 24 and len(datasets["quick-25"]) == 25
    for key, expected in golden.items():
        name, by, fraction, seed = key.split("/")
        name = "quick-25" if name == "quick" else name
        train, test = datasets[name].split(test_fraction=float(fraction), seed=int(seed), by=by)
        assert digest(test.run_ids) == expected, key
        assert len(train) + len(test) == len(datasets[name])
    table1 = datasets["table1"]  # the defaults: by condition, 0.2
    assert digest(table1.split(seed=0).test.run_ids) == golden["table1/condition/0.2/0"]


def test_a_split_unpacks_and_indexes_as_train_and_test(quick: Dataset) -> None:
    result = quick.split(seed=0)
    assert isinstance(result, DatasetSplit) and len(result) == 2
    train, test = result
    assert train is result.train is result[0] and test is result.test is result[1]
    assert set(train.run_ids).isdisjoint(test.run_ids) and len(train) + len(test) == 35


def test_the_description_says_what_was_held_out_and_why(quick: Dataset) -> None:
    by_condition = quick.split(seed=0)
    assert by_condition.description == (
        "held out 11 of 35 runs: the whole throttle level tau=0.8, every maneuver and direction "
        "(split by condition, test_fraction 0.2, seed 0)"
    )
    assert {run.meta["params"]["tau"] for run in by_condition.test} == {0.8} and len(by_condition.test) == 11
    by_run = split(quick, seed=0, by="run")
    assert by_run.description == (
        f"held out {len(by_run.test)} of 35 runs: round(0.2 k) of each maneuver's k runs, drawn "
        "(at least 1, at most k - 1) (split by run, test_fraction 0.2, seed 0)"
    )
    two = spec_dataset("table1").split(seed=1, test_fraction=0.5)
    assert two.description.startswith(f"held out {len(two.test)} of 160 runs: the whole throttle levels tau=")
    for described in (by_condition, by_run, two):
        assert "\n" not in described.description


def test_runs_without_a_throttle_level_are_described_as_split_by_run() -> None:
    t = np.arange(2) / 30.0
    logs = [
        Trajectory(t, np.zeros((2, 6)), np.zeros((2, 2)), {"run_id": f"log{k}", "maneuver": "real"}) for k in range(5)
    ]
    only_logs = Dataset(tuple(logs)).split(seed=0)
    assert len(only_logs.test) == 1
    assert only_logs.description == (
        "held out 1 of 5 runs: no run has a throttle level; of the 5 runs without a throttle level, 1: "
        "round(0.2 k) of each maneuver's k runs, drawn (at least 1, at most k - 1) "
        "(split by condition, test_fraction 0.2, seed 0)"
    )


@pytest.mark.parametrize("by", ["condition", "run"])
def test_test_fraction_zero_trains_on_every_run(quick: Dataset, by: str) -> None:
    train, test = result = quick.split(test_fraction=0, seed=0, by=by)
    assert train.run_ids == quick.run_ids and len(test) == 0
    assert result.description == f"held out 0 of 35 runs: test_fraction 0, every run trains (split by {by}, " + (
        "test_fraction 0, seed 0)"
    )


def test_test_fraction_zero_needs_no_shared_throttle_level() -> None:
    t = np.arange(2) / 30.0
    runs = [
        Trajectory(
            t, np.zeros((2, 6)), np.zeros((2, 2)), {"run_id": f"{m}{tau}", "maneuver": m, "params": {"tau": tau}}
        )
        for m, levels in (("straight", (0.2, 0.4)), ("skidpad", (0.6, 0.8)))
        for tau in levels
    ]
    dataset = Dataset(tuple(runs))
    with pytest.raises(ConfigError, match="share no throttle level"):
        dataset.split(seed=0)
    assert len(dataset.split(seed=0, test_fraction=0).train) == 4


def test_listed_test_runs_are_held_out_and_the_rest_trains(quick: Dataset) -> None:
    chosen = ["straight_tau1", "eight_tau0.8_r0"]
    train, test = result = quick.split(test_runs=chosen)
    assert test.run_ids == tuple(r for r in quick.run_ids if r in chosen)  # in the dataset's order
    assert train.run_ids == tuple(r for r in quick.run_ids if r not in chosen)
    assert result.description == (
        "held out 2 of 35 runs: the test_runs given (straight_tau1, eight_tau0.8_r0), every other run trains"
    )
    assert quick.split(test_runs="straight_tau1").test.run_ids == ("straight_tau1",)  # a string is one id
    assert len(quick.split(test_runs=[]).test) == 0


def test_listed_train_runs_train_and_both_lists_give_each_set(quick: Dataset) -> None:
    straights = [r for r in quick.run_ids if r.startswith("straight")]
    train, test = result = quick.split(train_runs=straights)
    assert train.run_ids == tuple(straights) and len(test) == 30
    assert result.description == "held out 30 of 35 runs: every run not in the train_runs given"
    train, test = result = quick.split(train_runs=straights[:3], test_runs=straights[3:], seed=4)  # seed unused
    assert train.run_ids == tuple(straights[:3]) and test.run_ids == tuple(straights[3:])
    assert result.description == (
        f"held out 2 of 35 runs: the test_runs given ({', '.join(straights[3:])}), trained on the train_runs given; "
        "30 runs in neither list left out"
    )


@pytest.mark.parametrize(
    ("options", "needles"),
    [
        ({"test_runs": ["straight_tau1", "nope"]}, ("test_runs", "'nope'", "not in the dataset")),
        ({"train_runs": ["straight_tau"]}, ("train_runs", "'straight_tau'", "closest: straight_tau1")),
        ({"train_runs": ["straight_tau1"], "test_runs": ["slalom_tau0.4_delta0.2094_cw", "straight_tau1"]},
         ("'straight_tau1'", "both train_runs and test_runs")),
        ({"test_runs": ["straight_tau1"], "by": "run"}, ("train_runs/test_runs", "by='run'")),
        ({"test_runs": ["straight_tau1"], "test_fraction": 0.2}, ("test_fraction=0.2",)),
        ({"train_runs": []}, ("no run left to train on",)),
        ({}, ("seed must be given",)),
    ],
)  # fmt: skip
def test_bad_lists_are_refused_in_one_line_naming_the_id(quick: Dataset, options: dict, needles: tuple) -> None:
    with pytest.raises(ConfigError) as caught:
        quick.split(**options)
    message = str(caught.value)
    assert "\n" not in message and message.startswith("split: "), message
    for needle in needles:
        assert needle in message, (needle, message)


def test_listed_needs_a_list() -> None:
    with pytest.raises(ConfigError, match="pass train_runs or test_runs"):
        listed(("a", "b"), train_runs=None, test_runs=None)
    assert listed(("a", "b"), train_runs=None, test_runs=("b",)).train == frozenset({"a"})

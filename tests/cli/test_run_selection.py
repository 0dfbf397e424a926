"""Splits you choose: `fit --split none`, run lists and globs, split files shared by `fit` and `evaluate`, and
`evaluate` scoring what it is given (a new file as it is, a training run refused), on the quick campaign."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from testbed.car.vehicle import NIGEL
from testbed.cli import main as cli
from testbed.cli.commands.fit import stability
from testbed.cli.selection import expand_runs, read_split_file
from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError
from testbed.identify.kinematic import identify_bicycle
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.evaluate import bootstrap_rmse
from testbed.koopman.fit import training_bicycle

FIT = ["--lifting", "identity", "--ridge", "1e-6"]
"""The cheapest fit: the state only, a fixed ridge."""


def _json(argv: list[object], capsys: pytest.CaptureFixture[str]) -> dict:
    capsys.readouterr()
    assert cli.main([str(a) for a in [*argv, "--json"]]) == 0
    return json.loads(capsys.readouterr().out)


def test_run_lists_take_ids_and_globs_in_the_datasets_order() -> None:
    ids = ("eight_r0", "skidpad_a", "skidpad_b", "straight_1")
    assert expand_runs("skidpad_*, eight_r0", ids, "--test-runs") == ["skidpad_a", "skidpad_b", "eight_r0"]
    assert expand_runs("straight_1,straight_1", ids, "--test-runs") == ["straight_1"]
    with pytest.raises(ConfigError, match=r"^--train-runs: 'slalom_\*' matches none of the 4 runs$"):
        expand_runs("slalom_*", ids, "--train-runs")
    with pytest.raises(ConfigError, match="no run ids given"):
        expand_runs(" , ", ids, "--test-runs")


def test_split_files_are_json_or_text_and_bad_ones_are_refused_naming_the_line(tmp_path: Path) -> None:
    (tmp_path / "s.json").write_text('{"train": ["a", "b"], "test": ["c"]}')
    assert read_split_file(tmp_path / "s.json") == (["a", "b"], ["c"])
    (tmp_path / "s.txt").write_text("# chosen by hand\ntrain a\ntest c  # the held-out one\n\ntrain b\n")
    assert read_split_file(tmp_path / "s.txt") == (["a", "b"], ["c"])
    (tmp_path / "bad.txt").write_text("train a\nvalidate b\n")
    with pytest.raises(ConfigError, match=r"bad.txt: line 2: expected 'train ID' or 'test ID', got 'validate b'$"):
        read_split_file(tmp_path / "bad.txt")
    (tmp_path / "both.json").write_text('{"train": ["a"], "test": ["a"]}')
    with pytest.raises(ConfigError, match="run 'a' is listed as both train and test"):
        read_split_file(tmp_path / "both.json")
    (tmp_path / "broken.json").write_text('{"train": ["a",')
    with pytest.raises(ConfigError, match=r"broken\.json: not valid JSON"):
        read_split_file(tmp_path / "broken.json")


def test_fit_split_none_fits_every_run(quick_campaign: Path, tmp_path: Path, capsys, exits_2) -> None:
    model = tmp_path / "all.npz"
    fitted = _json(["fit", quick_campaign, *FIT, "--split", "none", "--out", model], capsys)
    every = set(load_dataset(quick_campaign).run_ids)
    assert fitted["test_runs"] == 0 and set(KoopmanEDMDc.load(model).train_runs_) == every
    exits_2(["evaluate", model, quick_campaign, "--out", tmp_path / "e"], "no held-out runs", "same id and samples")


def test_fit_and_evaluate_with_one_split_file_use_exactly_its_runs(
    quick_campaign: Path, tmp_path: Path, capsys
) -> None:
    split = tmp_path / "split.json"
    made = _json(
        ["split", quick_campaign, "--train-runs", "straight_*,skidpad_*", "--test-runs", "slalom_*", "--out", split],
        capsys,
    )
    listed = json.loads(split.read_text())
    assert made["train"] == len(listed["train"]) == 17 and made["test"] == len(listed["test"]) == 12
    assert "6 runs in neither list left out" in listed["description"], "the eights"
    model = tmp_path / "m.npz"
    _json(["fit", quick_campaign, *FIT, "--split-file", split, "--out", model], capsys)
    fitted = KoopmanEDMDc.load(model)
    assert fitted.train_runs_ == listed["train"] and fitted.training_["split"]["test"] == listed["test"]
    report = _json(["evaluate", model, quick_campaign, "--split-file", split, "--out", tmp_path / "e"], capsys)
    assert report["test_runs"] == listed["test"] and "split file" in report["selection"]
    for block in report["horizons"].values():
        low, high = block["pos_rmse_ci95_m"]
        assert low <= block["pos_rmse_m"] <= high and block["runs"] == 12


def test_evaluate_scores_a_new_file_as_it_is_and_refuses_a_training_runs_file(
    quick_campaign: Path, quick_model: Path, tmp_path: Path, capsys, exits_2
) -> None:
    model = KoopmanEDMDc.load(quick_model)
    new = tmp_path / "new" / "other.parquet"
    assert (
        cli.main(["simulate", "--maneuver", "skidpad", "--param", "tau=0.6", "--duration", "5", "--out", str(new)]) == 0
    )
    report = _json(["evaluate", quick_model, new, "--out", tmp_path / "e", "--horizon", "1"], capsys)
    assert report["test_runs"] == ["other"] and report["horizons"]["1.0"]["windows"] > 0
    trained = model.train_runs_[0]
    copied = tmp_path / "copied"
    copied.mkdir()
    shutil.copy(quick_campaign / "data" / f"{trained}.parquet", copied)
    exits_2(["evaluate", quick_model, copied, "--out", tmp_path / "e2"], "no held-out runs", f"run {trained!r}")


def test_the_model_file_records_the_bicycle_of_its_training_runs_and_evaluate_uses_it(
    quick_campaign: Path, tmp_path: Path, capsys
) -> None:
    model = tmp_path / "m.npz"
    _json(["fit", quick_campaign, *FIT, "--out", model], capsys)
    fitted = KoopmanEDMDc.load(model)
    train = load_dataset(quick_campaign).select(run_ids=fitted.train_runs_)
    assert training_bicycle(fitted) == identify_bicycle(train)
    report = _json(["evaluate", model, quick_campaign, "--out", tmp_path / "e"], capsys)
    assert "recorded in the file" in report["selection"]
    straights = tmp_path / "straights"
    straights.mkdir()
    for path in (quick_campaign / "data").glob("straight_tau0.[24]*.parquet"):
        shutil.copy(path, straights)
    other = _json(["evaluate", model, quick_campaign, "--bicycle-data", straights, "--out", tmp_path / "e3"], capsys)
    assert f"identified on {straights}" in other["selection"]
    assert other["bicycle"]["1.0"]["pos_rmse_m"] != report["bicycle"]["1.0"]["pos_rmse_m"]
    assert other["horizons"] == report["horizons"], "only the baseline changed"


def test_the_spectral_radius_is_said_with_what_it_does_to_a_long_prediction() -> None:
    dt = 1 / 30
    assert stability(0.9, dt).startswith("stable: its slowest free mode decays x")
    assert stability(1.0, dt).startswith("marginally stable") and "x1 over 10 s" in stability(1.0, dt)
    assert stability(1.00041, dt).startswith("slightly unstable") and "x1.13 over 10 s" in stability(1.00041, dt)
    assert stability(1.01, dt).startswith("unstable") and f"x{1.01**300:.3g}" in stability(1.01, dt)


def test_the_bootstrap_over_runs_spans_the_runs_own_errors() -> None:
    """Two runs of equal window counts: the resamples are (a, a), (a, b), (b, a), (b, b), so the 2.5 and 97.5
    percentiles of 1000 draws are run a's RMSE and run b's; one run gives its RMSE twice."""
    a, b = np.full(10, 1.0), np.full(10, 9.0)
    low, high = bootstrap_rmse(np.concatenate([a, b]), np.repeat([0, 1], 10), seed=3)
    assert (low, high) == pytest.approx((1.0, 3.0))
    one = np.array([1.0, 4.0, 4.0])
    assert bootstrap_rmse(one, np.zeros(3, int)) == pytest.approx((math.sqrt(3.0), math.sqrt(3.0)))


def test_fit_says_what_it_holds_out_and_what_its_spectral_radius_means(
    quick_campaign: Path, tmp_path: Path, capsys
) -> None:
    capsys.readouterr()
    assert cli.main(["fit", str(quick_campaign), *FIT, "--out", str(tmp_path / "m.npz")]) == 0
    out, err = capsys.readouterr()
    assert "fit: 35 runs" in err and "held out" in err and "split by condition, test_fraction 0.2, seed 0" in err
    assert f"lifting {len(KoopmanEDMDc.load(tmp_path / 'm.npz').train_runs_)} runs with identity" in err
    radius = KoopmanEDMDc.load(tmp_path / "m.npz").spectral_radius()
    assert f"spectral radius {radius:.5f}: {stability(radius, 1 / 30)}" in out


def test_lifting_lists_the_parameters_as_fit_sets_them_for_a_vehicle(capsys) -> None:
    assert cli.main(["lifting", "--vehicle", "f1tenth"]) == 0
    text = capsys.readouterr().out
    assert "on f1tenth's data (wheelbase 0.3302 m" in text and "(wheelbase=0.3302)" in text
    assert cli.main(["lifting", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    lie = next(d for d in listed["dictionaries"] if d["name"] == "lie")
    assert listed["vehicle"] == "nigel" and lie["parameters"]["wheelbase"]["default"] == NIGEL.wheelbase_m

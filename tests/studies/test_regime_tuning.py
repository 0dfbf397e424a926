"""The regime map's tuning stage without running it: what it refuses to tune on, which pairs reach which method,
and a bad budget or pair refused before anything is computed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from testbed.cli import main as cli
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.realism.profile import load_profile
from testbed.studies.regime import RegimeConfig
from testbed.studies.regime_tuning import (
    QUICK_TUNE_BUDGET,
    TUNE_BUDGET,
    check_training,
    given_pairs,
    given_settings,
    planner,
    speed_of,
)


def _run(run_id: str, speed: float | None) -> Trajectory:
    n = 5
    params = {"delta": 0.15} if speed is None else {"delta": 0.15, "speed_mps": speed}
    return Trajectory(np.arange(n) / 30.0, np.zeros((n, 6)), np.zeros((n, 2)), {"run_id": run_id, "params": params})


def test_a_reference_held_out_or_at_a_held_out_speed_is_refused_and_a_training_one_passes() -> None:
    held = [_run("skidpad_v1.5_ccw", 1.5), _run("slalom_v2_cw", 2.0)]
    check_training([_run("skidpad_v1.25_ccw", 1.25), _run("straight_tau0.6", None)], held)
    with pytest.raises(ConfigError, match=r"reference skidpad_v1\.5_ccw is held out"):
        check_training([held[0]], held)
    # the held-out run's mirror image (the other direction) is at its speed: refused too
    with pytest.raises(ConfigError, match="reference skidpad_v2_ccw is held out, or at the speed of a held-out run"):
        check_training([_run("skidpad_v2_ccw", 2.0)], held)
    assert speed_of(_run("a", None)) is None and speed_of(_run("b", 1.75)) == 1.75


def test_each_method_gets_only_its_planners_pairs_and_a_koopman_method_its_own_frame() -> None:
    pairs = {"horizon": "15", "koopman.frame": "world", "bicycle.r": "[0.1, 0.01]", "r": "[1, 1]"}
    assert planner("koopman-lateral") == "koopman" and planner("dynamic-bicycle") == "dynamic-bicycle"
    assert given_pairs(pairs, "koopman-lateral") == {"horizon": "15", "frame": "car"}
    assert given_pairs(pairs, "koopman") == {"horizon": "15", "frame": "world"}
    # a bare key reaches every planner whose settings have it; NAME.KEY only its own
    assert given_pairs(pairs, "bicycle") == {"horizon": "15", "bicycle.r": "[0.1, 0.01]", "r": "[1, 1]"}
    assert given_pairs(pairs, "dynamic-bicycle") == {"horizon": "15", "r": "[1, 1]"}
    settings = given_settings(pairs, "koopman-lateral", load_profile("ideal"))
    assert settings.horizon == 15 and settings.frame == "car"


def test_the_budget_is_the_stated_default_or_the_one_given(tmp_path: Path) -> None:
    assert RegimeConfig(out=tmp_path).budget() == TUNE_BUDGET == 14
    assert RegimeConfig(out=tmp_path, quick=True).budget() == QUICK_TUNE_BUDGET == 3
    assert RegimeConfig(out=tmp_path, quick=True, tune_budget=7).budget() == 7


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--tune-budget", "0"], "--tune-budget must be an integer >= 1, got 0"),
        (["--controller-set", "horizon=-3"], "horizon"),
        (["--controller-set", "bicycle.no_such_key=1"], "no_such_key"),
    ],
)
def test_a_bad_budget_or_pair_exits_2_with_one_line_naming_it_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    out = tmp_path / "out"
    assert cli.main(["regime", "--quick", "--no-rrd", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (out / "campaign").exists() and not (out / "tuning").exists()

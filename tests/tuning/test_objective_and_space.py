"""The tuning objective and search space: a failed run scores as failed, never by its errors; the steering effort is
the RMS of the command's steps; the space sets the fields it names and, under inexact sensing, searches the
estimator."""

from __future__ import annotations

import math

import optuna
import pytest

from testbed.control.registry import controller_settings
from testbed.errors import ConfigError
from testbed.realism.profile import load_profile
from testbed.tuning import objective, space


def test_a_run_scores_its_position_error_plus_the_weighted_efforts_of_its_metrics() -> None:
    metrics = {"steps": 4, "failed": False, "x_mse": 1e-4, "y_mse": 2e-4}
    scored = objective.run_score({**metrics, "steer_step_rms_rad": 0.03, "drive_step_rms": 0.04}, 0.01)
    assert scored["score"] == pytest.approx(3e-4 + 0.01 * (0.03**2 + 0.04**2))  # inside the limits
    assert (scored["steer_step_rms"], scored["drive_step_rms"]) == (0.03, 0.04)
    value = objective.trial_value(
        [scored, objective.run_score({**metrics, "steer_step_rms_rad": 0.0, "drive_step_rms": 0.3}, 0.01)]
    )
    assert value["steer_step_rms"] == pytest.approx(math.sqrt(0.03**2 / 2))
    assert value["drive_step_rms"] == pytest.approx(math.sqrt((0.04**2 + 0.3**2) / 2))


def test_a_failed_run_scores_failed_whatever_its_errors() -> None:
    lost = {"steps": 200, "failed": True, "failure": "lost the car", "x_mse": 1e-9, "y_mse": 1e-9}
    never = {"steps": 0, "failed": True, "x_mse": None, "y_mse": None}
    for metrics in (lost, never):
        assert objective.run_score(metrics, 1e-3)["score"] == objective.FAILED_SCORE
    good = {"score": 2e-4, "failed": False, "pos_mse": 1e-4, "steer_step_rms": 0.1, "drive_step_rms": 0.2}
    failed = objective.run_score(lost, 1e-3)
    value = objective.trial_value([good, failed])
    assert value["objective"] == pytest.approx((2e-4 + objective.FAILED_SCORE) / 2)
    assert (value["failed_runs"], value["pos_mse"], value["steer_step_rms"]) == (1, 1e-4, 0.1)
    assert objective.trial_value([failed])["pos_mse"] is None
    assert objective.FAILED_SCORE > 10 * 0.3**2  # worse than any run that did not fail


PARAMS = {"q_xy": 2e3, "q_theta": 50.0, "q_v": 3.0, "rate_drive": 0.2, "rate_steer": 0.1, "horizon": 15}


@pytest.mark.parametrize(("controller", "rates"), [("bicycle", "r"), ("dynamic-bicycle", "r"), ("koopman", "p")])
def test_a_trials_parameters_set_the_weights_and_horizon_and_nothing_else(controller: str, rates: str) -> None:
    paper = load_profile("paper")
    settings = space.trial_settings(controller, PARAMS, paper, base={"eps_abs": "1e-4"})
    assert settings.q == (2e3, 2e3, 50.0, 3.0) and getattr(settings, rates) == (0.2, 0.1) and settings.horizon == 15
    base = controller_settings({"eps_abs": "1e-4"}, [controller], realism=paper)[controller]
    assert settings.eps_abs == 1e-4 and settings.delay_s == base.delay_s == paper.controller_delay_s()
    assert space.base_params(controller, base, paper) == {
        "q_xy": 1e4,
        "q_theta": 100.0,
        "q_v": 10.0,
        "rate_drive": base.r[0] if rates == "r" else base.p[0],
        "rate_steer": 1e-3,
        "horizon": 20,
        "estimator": "none",
    }


def test_the_estimator_is_searched_under_inexact_sensing_the_profiles_own_choice_first() -> None:
    harsh, paper, ideal = load_profile("harsh"), load_profile("paper"), load_profile("ideal")
    assert space.describe("bicycle", harsh)["parameters"]["estimator"] == {"choices": ["ekf", "none"]}
    assert space.describe("bicycle", paper)["parameters"]["estimator"] == {"choices": ["none", "ekf"]}
    assert "estimator" not in space.describe("bicycle", ideal)["parameters"]
    assert "estimator" not in space.suggest(optuna.trial.FixedTrial(PARAMS), ideal)
    drawn = space.suggest(optuna.trial.FixedTrial({**PARAMS, "estimator": "none"}), harsh)
    off = space.trial_realism(harsh, drawn)
    assert off.estimator.kind == "none" and off.name == "harsh-estimator-none" and off.sensors == harsh.sensors
    assert space.trial_realism(harsh, {**drawn, "estimator": "ekf"}) is harsh
    # without the estimator the controller compensates the sensing latency too
    assert space.trial_settings("bicycle", drawn, harsh).delay_s == pytest.approx(0.07 + 0.03)
    assert space.trial_settings("bicycle", {**drawn, "estimator": "ekf"}, harsh).delay_s == pytest.approx(0.07)
    # under paper (measurements, no estimator) the search may turn the EKF on; the sensors stay the profile's
    on = space.trial_realism(paper, {**PARAMS, "estimator": "ekf"})
    assert on.estimator.kind == "ekf" and on.name == "paper-estimator-ekf" and on.sensors == paper.sensors
    assert space.trial_realism(paper, {**PARAMS, "estimator": "none"}) is paper
    assert (
        space.base_params("bicycle", controller_settings({}, ["bicycle"], realism=paper)["bicycle"], paper)["estimator"]
        == "none"
    )


def test_the_replay_has_nothing_to_tune() -> None:
    with pytest.raises(ConfigError, match="nothing to tune"):
        space.rate_field("replay")


def test_a_run_over_an_effort_limit_pays_the_stated_penalty_and_one_inside_pays_none() -> None:
    metrics = {"steps": 4, "failed": False, "x_mse": 1e-5, "y_mse": 1e-5}
    inside = objective.run_score(
        {**metrics, "steer_step_rms_rad": objective.STEER_STEP_LIMIT, "drive_step_rms": objective.DRIVE_STEP_LIMIT}, 0.0
    )
    assert inside["score"] == pytest.approx(2e-5)
    steer_over = objective.run_score(
        {**metrics, "steer_step_rms_rad": 1.1 * objective.STEER_STEP_LIMIT, "drive_step_rms": 0.0}, 0.0
    )
    assert steer_over["score"] == pytest.approx(2e-5 + objective.LIMIT_PENALTY * 0.1**2)
    drive_over = objective.run_score(
        {**metrics, "steer_step_rms_rad": 0.0, "drive_step_rms": 2 * objective.DRIVE_STEP_LIMIT}, 0.0
    )
    assert drive_over["score"] == pytest.approx(2e-5 + objective.LIMIT_PENALTY)
    # 10 % over a limit costs more than a good run's whole position error under the paper profile
    assert objective.LIMIT_PENALTY * 0.1**2 > 5e-5
    assert (objective.STEER_STEP_LIMIT, objective.DRIVE_STEP_LIMIT) == (
        pytest.approx(0.8 * 0.05),
        pytest.approx(0.8 * 0.1),
    )
    # the penalty stops at half a failed run: a run that kept the car, however hard it worked, scores below one lost
    wild = {"steps": 4, "failed": False, "x_mse": 0.045, "y_mse": 0.045, "steer_step_rms_rad": 0.5, "drive_step_rms": 2}
    capped = objective.run_score(wild, 1e-3)["score"]
    assert capped == pytest.approx(0.09 + 1e-3 * (0.5**2 + 2**2) + objective.PENALTY_CAP)
    assert capped < objective.FAILED_SCORE == objective.run_score({"failed": True}, 1e-3)["score"]
    described = objective.describe(1e-3)
    assert described["version"] == objective.OBJECTIVE_VERSION == 4 and described["steer_step_limit"] == 0.04
    assert described["penalty_cap"] == objective.PENALTY_CAP == 0.5

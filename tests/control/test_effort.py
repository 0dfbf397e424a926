"""Actuator effort: every tracking run's steering-command steps, true steering rate, share of steps at the slew
limit and drive-input steps equal their analytic values on command sequences whose answer is known (alternating,
sinusoidal, constant, a step larger than one step's slew), are computed from the true states under a profile,
and are None for a run that never ran."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed import Trajectory, make_maneuver, make_plant, simulate
from testbed.control.closed_loop import replay_reference
from testbed.control.effort import EFFORT_KEYS, SLEW_TOLERANCE, actuator_effort
from testbed.realism.profile import load_profile
from testbed.tracking.run import failed_metrics

DT = 1 / 30


def _commanded(plant: str, drive: np.ndarray, steer: np.ndarray, vehicle: str | None = None) -> Trajectory:
    """A reference whose recorded commands are (``drive``, ``steer``), its states a straight run of ``plant``
    (the replay plays the commands; its states only start the car and score it)."""
    run = simulate(
        make_plant(plant, vehicle=vehicle), make_maneuver("straight", {"tau": 0.6}), duration_s=len(steer) * DT
    )
    assert len(run.t) == len(steer)
    return Trajectory(run.t, run.states, np.column_stack([drive, steer]), dict(run.meta))


def _effort(result) -> dict:
    return {k: result.metrics()[k] for k in EFFORT_KEYS}


def test_the_effort_of_known_sequences_is_their_analytic_rms() -> None:
    n, a = 61, 0.05
    t = DT * np.arange(n)
    alternating = a * (-1.0) ** np.arange(n)
    omega = 2 * np.pi / (20 * DT)  # three whole periods of 20 steps over the 60 differences
    drive = 0.5 + 0.1 * np.sin(omega * t)
    effort = actuator_effort(np.column_stack([drive, alternating]), t, alternating, 5.51)
    assert effort["steer_step_rms_rad"] == pytest.approx(2 * a, rel=1e-12)
    assert effort["steer_rate_rms_radps"] == pytest.approx(2 * a / DT, rel=1e-12)
    assert effort["drive_step_rms"] == pytest.approx(math.sqrt(2) * 0.1 * math.sin(omega * DT / 2), rel=1e-12)
    assert effort["slew_limited_fraction"] == 0.0  # 2a = 0.1 rad per step, the slew allows 0.184
    ramp = np.minimum(5.51 * t, 0.5)  # at the limit for floor(0.5 / (5.51 dt)) = 2 intervals, then still
    slewed = actuator_effort(np.zeros((n, 2)), t, ramp, 5.51)
    assert slewed["slew_limited_fraction"] == pytest.approx(2 / (n - 1), rel=1e-12)
    assert slewed["steer_step_rms_rad"] == slewed["drive_step_rms"] == 0.0
    assert actuator_effort(np.ones((n, 2)), t, np.full(n, 0.3), 5.51) == dict.fromkeys(EFFORT_KEYS, 0.0)
    assert actuator_effort(np.ones((1, 2)), t[:1], t[:1], 5.51) == dict.fromkeys(EFFORT_KEYS, None)
    just = SLEW_TOLERANCE * 5.51 * DT  # the tolerance is inclusive
    edge = actuator_effort(np.zeros((3, 2)), t[:3], np.array([0.0, just, just + 0.999 * just]), 5.51)
    assert edge["slew_limited_fraction"] == 0.5


@pytest.mark.parametrize("plant", ["kinematic-bicycle", "nigel"])
def test_a_replayed_alternating_and_sinusoidal_command_has_the_analytic_effort(plant: str) -> None:
    """The commands are played as given (steps of 2a, a sampled sinusoid); on the bicycle, whose servo reaches a
    command inside the period, the true angle alternates too: a, then 2a per step."""
    n, a = 90, 0.05
    k = np.arange(n)
    omega = 2 * np.pi / (30 * DT)
    drive, steer = 0.5 + 0.2 * np.sin(omega * DT * k), a * (-1.0) ** k
    effort = _effort(replay_reference(make_plant(plant), _commanded(plant, drive, steer)))
    assert effort["steer_step_rms_rad"] == pytest.approx(2 * a, rel=1e-12)
    sampled = 0.2 * np.sqrt(np.mean(np.diff(np.sin(omega * DT * k)) ** 2))
    assert effort["drive_step_rms"] == pytest.approx(sampled, rel=1e-12)
    assert sampled == pytest.approx(math.sqrt(2) * 0.2 * math.sin(omega * DT / 2), rel=0.02)  # 3 periods of 89
    assert effort["slew_limited_fraction"] == 0.0
    rate = math.sqrt((a**2 + (n - 2) * (2 * a) ** 2) / (n - 1)) / DT
    if plant == "kinematic-bicycle":
        assert effort["steer_rate_rms_radps"] == pytest.approx(rate, rel=1e-9)
    else:  # the joint lags its servo's target: it swings less than the command
        assert 0.3 * rate < effort["steer_rate_rms_radps"] < rate


@pytest.mark.parametrize("plant", ["kinematic-bicycle", "dynamic-bicycle", "nigel"])
def test_a_step_larger_than_a_steps_slew_runs_at_the_limit_for_the_steps_it_takes(plant: str) -> None:
    """0 -> 0.5 -> -0.5 rad: the servo slews 5.51 rad/s x dt = 0.184 rad per step, so the ramps take
    floor(0.5 / 0.184) = 2 and floor(1.0 / 0.184) = 5 whole steps at the limit. The bicycles ramp exactly; MuJoCo's
    joint lags its servo's target by about a third of a step, so each ramp's first step moves less (not counted)."""
    n = 60
    steer = np.where(np.arange(n) >= 30, -0.5, np.where(np.arange(n) >= 10, 0.5, 0.0))
    result = replay_reference(make_plant(plant), _commanded(plant, np.full(n, 0.6), steer))
    slew = result.steer_slew_radps * DT
    assert result.steer_slew_radps == 5.51
    whole = math.floor(0.5 / slew) + math.floor(1.0 / slew)
    assert whole == 7
    effort = _effort(result)
    if plant == "nigel":
        assert effort["slew_limited_fraction"] == pytest.approx((whole - 2) / (n - 1), rel=1e-12)
    else:
        assert effort["slew_limited_fraction"] == pytest.approx(whole / (n - 1), rel=1e-12)
    assert effort["steer_step_rms_rad"] == pytest.approx(math.sqrt((0.5**2 + 1.0**2) / (n - 1)), rel=1e-12)
    assert effort["drive_step_rms"] == 0.0


def test_a_constant_command_has_no_effort_and_a_speed_cars_drive_is_its_speed_command() -> None:
    n = 60
    held = _effort(replay_reference(make_plant("nigel"), _commanded("nigel", np.full(n, 0.6), np.zeros(n))))
    assert held == pytest.approx(dict.fromkeys(EFFORT_KEYS, 0.0), abs=1e-9)  # the joint holds to 1e-11 rad/s
    assert held["steer_step_rms_rad"] == held["drive_step_rms"] == held["slew_limited_fraction"] == 0.0
    speed = 1.0 + 0.5 * (-1.0) ** np.arange(n)  # speed_cmd alternating 0.5, 1.5 m/s: steps of 1 m/s
    reference = _commanded("kinematic-bicycle", speed, np.zeros(n), vehicle="f1tenth")
    effort = _effort(replay_reference(make_plant("kinematic-bicycle", vehicle="f1tenth"), reference))
    assert effort["drive_step_rms"] == pytest.approx(1.0, rel=1e-12) and effort["steer_step_rms_rad"] == 0.0


def test_under_a_profile_the_effort_is_the_commands_and_the_true_steering_and_the_replays_is_its_inputs() -> None:
    """Under ``paper`` (jitter, latency, noise) the rate and the slew share come from the true angle over true
    time, not the noisy measured one; under ``ideal`` the replay's effort is its reference's recorded inputs'."""
    run = simulate(make_plant("nigel"), make_maneuver("slalom", {"tau": 0.6, "delta": 0.5}), duration_s=6.0)
    replay = replay_reference(make_plant("nigel"), run)
    effort = _effort(replay)
    assert effort["steer_step_rms_rad"] == np.sqrt(np.mean(np.diff(run.inputs[:, 1]) ** 2))
    assert effort["drive_step_rms"] == np.sqrt(np.mean(np.diff(run.inputs[:, 0]) ** 2))
    assert effort["steer_rate_rms_radps"] == pytest.approx(np.sqrt(np.mean((np.diff(run.states[:, 5]) / DT) ** 2)))
    paper = replay_reference(make_plant("nigel"), run, realism=load_profile("paper"), seed=0)
    frame = paper.to_pandas()
    rate = np.diff(frame["true_delta"]) / np.diff(frame["true_t"])
    measured = np.diff(frame["delta"]) / np.diff(frame["t"])
    effort = _effort(paper)
    assert effort["steer_rate_rms_radps"] == pytest.approx(np.sqrt(np.mean(rate**2)), rel=1e-12)
    assert effort["steer_rate_rms_radps"] != pytest.approx(np.sqrt(np.mean(measured**2)), rel=1e-3)
    limited = np.abs(np.diff(frame["true_delta"])) >= 0.99 * 5.51 * np.diff(frame["true_t"])
    assert effort["slew_limited_fraction"] == pytest.approx(limited.mean(), rel=1e-12) and limited.any()
    assert effort["steer_step_rms_rad"] == pytest.approx(np.sqrt(np.mean(np.diff(frame["delta_cmd"]) ** 2)))


def test_a_run_that_never_ran_has_no_effort() -> None:
    metrics = failed_metrics("koopman", "PhysicsDivergenceError: diverged")
    assert all(metrics[k] is None for k in EFFORT_KEYS) and metrics["x_mse"] is None

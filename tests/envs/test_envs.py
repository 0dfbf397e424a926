"""The reinforcement-learning environments: the dm_env contract (checked by dm_env's own test mixin) and
Gymnasium's (``check_env``, rendering included), equality with the plant under ``ideal``, the realism loop's noise
and timing under ``paper`` with rewards on the true speed, seeding, bad input, the step limit of
``gymnasium.make`` and the wrapped heading (rendering itself: ``test_render``)."""

from __future__ import annotations

import itertools
import math
import unittest

import gymnasium
import numpy as np
import pytest
from dm_env import test_utils
from gymnasium.utils.env_checker import check_env

from testbed import ConfigError, InputError, MujocoPlant
from testbed.angles import wrap_angle
from testbed.envs import dmc, registration
from testbed.envs import gym as nigel_gym
from testbed.realism.profile import CHANNELS, builtin_profiles, load_profile

PAPER_NOISE = np.array([load_profile("paper").sensors.noise_std[c] for c in CHANNELS])


@pytest.fixture(scope="module", autouse=True)
def registered() -> None:
    """``testbed/Nigel-v0`` registered with Gymnasium."""
    registration.register()


class CruiseEnvironmentContract(test_utils.EnvironmentTestMixin):
    """dm_env's reference checks: specs, reset/step sequencing, observation and reward shapes."""

    realism = "ideal"

    def make_object_under_test(self):
        return dmc.load(time_limit=0.5, realism=self.realism, random=0)


# pytest collects unittest.TestCase subclasses; the mixin needs one.
class TestCruiseContract(CruiseEnvironmentContract, unittest.TestCase):
    pass


class TestCruiseContractPaper(CruiseEnvironmentContract, unittest.TestCase):
    realism = "paper"


def episode(env: dmc.CruiseEnvironment, action=(1.0, 0.2)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seen observations, true states, rewards) of one episode of ``env`` under a constant action, shapes
    ``(n, 6)``, ``(n, 6)``, ``(n,)`` (the reset's observation first, its reward NaN)."""
    timestep = env.reset()
    seen, truth, reward = [], [], []
    while True:
        seen.append([float(v) for v in timestep.observation.values()])
        truth.append(env.truth.as_array())
        reward.append(math.nan if timestep.first() else timestep.reward)
        if timestep.last():
            return np.array(seen), np.array(truth), np.array(reward)
        timestep = env.step(list(action))


def test_environment_steps_exactly_like_the_plant() -> None:
    env = dmc.load(time_limit=3.0)
    plant = MujocoPlant()
    timestep = env.reset()
    rng = np.random.default_rng(3)
    steps = 0
    while not timestep.last():
        action = [rng.uniform(-0.5, 1.0), rng.uniform(-0.6, 0.6)]
        timestep = env.step(action)
        state = plant.step(*action)
        np.testing.assert_array_equal(np.array(list(timestep.observation.values())), state.as_array())
        steps += 1
    assert steps == 90


def test_physics_reads_the_plant_it_shares() -> None:
    env = dmc.load(time_limit=1.0, realism="paper", random=0)
    episode(env)
    x, y, _ = env.physics.rear_axle_pose()
    truth = env.truth
    assert (x, y, env.physics.forward_speed(), env.physics.steering_angle()) == (truth.x, truth.y, truth.v, truth.delta)
    assert env.physics.time() == pytest.approx(truth.t, abs=1e-12)


def test_action_spec_is_the_actuator_range() -> None:
    spec = dmc.load().action_spec()
    np.testing.assert_array_equal(spec.minimum, [-1.0, -0.5236])
    np.testing.assert_array_equal(spec.maximum, [1.0, 0.5236])


def test_reward_is_one_at_the_target_speed() -> None:
    env = dmc.load(time_limit=5.0, target_speed=0.26)
    env.reset()
    for _ in range(120):
        timestep = env.step([1.0, 0.0])
    assert timestep.reward == pytest.approx(1.0)
    env.reset()
    assert env.step([0.0, 0.0]).reward == pytest.approx(0.0, abs=1e-6)


def test_paper_observation_is_the_truth_plus_the_profile_noise_and_the_period_jitters() -> None:
    seen, truth, _ = episode(dmc.load(time_limit=4.0, realism="paper", random=1))
    error = seen - truth
    np.testing.assert_array_less(0.7 * PAPER_NOISE, error.std(axis=0))
    np.testing.assert_array_less(error.std(axis=0), 1.4 * PAPER_NOISE)
    np.testing.assert_array_less(np.abs(error.mean(axis=0)), 0.4 * PAPER_NOISE)
    steps = len(seen) - 1
    assert 4.0 * 23 <= steps <= 4.0 * 26 + 1  # the profile's 23-26 Hz, not the plant's 30 Hz


def test_paper_ends_at_the_first_instant_past_the_time_limit() -> None:
    env = dmc.load(time_limit=1.0, realism="paper", random=2)
    env.reset()
    times = []
    while True:
        timestep = env.step([0.5, 0.0])
        times.append(env.truth.t)
        if timestep.last():
            break
        assert timestep.mid() and timestep.discount == 1.0
    assert times[-2] < 1.0 <= times[-1]
    assert timestep.discount == 1.0
    assert env.step([0.5, 0.0]).first()


def test_paper_reward_is_on_the_true_speed() -> None:
    seen, truth, reward = episode(dmc.load(time_limit=2.0, target_speed=0.5, realism="paper", random=3))
    on_truth = [dmc.cruise_reward(v, 0.5) for v in truth[1:, 3]]
    on_seen = np.array([dmc.cruise_reward(v, 0.5) for v in seen[1:, 3]])
    np.testing.assert_array_equal(reward[1:], on_truth)
    assert np.all(on_seen != reward[1:])  # the reward is linear in v here, and every reading is noisy


def test_same_random_seed_same_episodes() -> None:
    first, second = (dmc.load(time_limit=1.0, realism="paper", random=7) for _ in range(2))
    for _ in range(2):  # the second episode too: the seeds of successive episodes follow from ``random``
        for a, b in zip(episode(first), episode(second), strict=True):
            np.testing.assert_array_equal(a, b)
    seen_7 = episode(dmc.load(time_limit=1.0, realism="paper", random=7))[0]
    seen_8 = episode(dmc.load(time_limit=1.0, realism="paper", random=8))[0]
    assert not np.array_equal(seen_7[:20], seen_8[:20])


@pytest.mark.parametrize(
    "make", [dmc.load, nigel_gym.NigelEnv, lambda realism: gymnasium.make(registration.ENV_ID, realism=realism)]
)
def test_unknown_profile_raises_config_error(make) -> None:
    with pytest.raises(ConfigError, match="no-such-profile"):
        make(realism="no-such-profile")


def test_dm_bad_inputs_raise() -> None:
    env = dmc.load()
    env.reset()
    with pytest.raises(InputError):
        env.step([math.nan, 0.0])
    with pytest.raises(InputError, match="two numbers"):
        env.step([1.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="target_speed"):
        dmc.load(target_speed=0.0)
    with pytest.raises(ConfigError, match="time_limit"):
        dmc.load(time_limit=-1.0)


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
@pytest.mark.parametrize("realism", builtin_profiles())
def test_gym_env_passes_check_env(realism: str, render_mode: str | None) -> None:
    env = gymnasium.make(registration.ENV_ID, realism=realism, time_limit_s=1.0, render_mode=render_mode)
    check_env(env.unwrapped)  # its warnings are errors here
    env.close()


def test_gym_env_under_paper_is_noisy_and_truncated_at_the_time_limit() -> None:
    env = gymnasium.make(registration.ENV_ID, realism="paper", time_limit_s=3.0)
    observation, info = env.reset(seed=0)
    seen, truth = [observation], [info["truth"]]
    truncated = False
    while not truncated:
        assert info["t"] < 3.0
        observation, reward, terminated, truncated, info = env.step(np.array([1.0, 0.3]))
        assert terminated is False
        assert reward == dmc.cruise_reward(info["truth"][3], 0.2)
        seen.append(observation)
        truth.append(info["truth"])
    assert info["t"] >= 3.0
    error = np.array(seen) - np.array(truth)
    np.testing.assert_array_less(0.7 * PAPER_NOISE, error.std(axis=0))
    np.testing.assert_array_less(error.std(axis=0), 1.4 * PAPER_NOISE)
    assert truth[-1][0] > 0.3  # the car drove


def gym_episode(env: gymnasium.Env, seed: int | None, steps: int = 20) -> np.ndarray:
    """Observations of ``steps`` steps after ``reset(seed=seed)`` under a fixed action sequence, ``(steps + 1, 6)``."""
    observation, _ = env.reset(seed=seed)
    actions = np.random.default_rng(0).uniform([-0.5, -0.5], [1.0, 0.5], size=(steps, 2))
    return np.array([observation] + [env.step(a)[0] for a in actions])


def test_gym_same_seed_same_episode_other_seed_other_episode() -> None:
    env = gymnasium.make(registration.ENV_ID, realism="paper")
    first, next_one = gym_episode(env, 5), gym_episode(env, None)
    np.testing.assert_array_equal(gym_episode(env, 5), first)
    np.testing.assert_array_equal(gym_episode(env, None), next_one)
    np.testing.assert_array_equal(gym_episode(gymnasium.make(registration.ENV_ID, realism="paper"), 5), first)
    assert not np.array_equal(gym_episode(env, 6), first)
    assert not np.array_equal(next_one, first)


def test_gym_env_under_ideal_steps_exactly_like_the_plant() -> None:
    env = nigel_gym.NigelEnv(time_limit_s=1.0)
    plant = MujocoPlant()
    env.reset(seed=1)
    rng = np.random.default_rng(4)
    truncated = False
    while not truncated:
        action = rng.uniform([-0.5, -0.6], [1.0, 0.6])
        observation, _, _, truncated, info = env.step(action)
        state = plant.step(*action)
        seen = state.as_array()
        seen[2] = wrap_angle(state.theta)
        np.testing.assert_array_equal(observation, seen)
        np.testing.assert_array_equal(info["truth"], state.as_array())
        assert info["t"] == state.t


def test_gym_reset_options_move_the_start() -> None:
    env = nigel_gym.NigelEnv()
    observation, info = env.reset(seed=0, options={"x": 1.0, "y": -2.0, "theta": 0.5, "v": 0.1})
    np.testing.assert_allclose(info["truth"][:4], [1.0, -2.0, 0.5, 0.1], atol=1e-9)
    np.testing.assert_array_equal(observation, info["truth"])
    with pytest.raises(ConfigError, match="speed"):
        env.reset(options={"speed": 0.1})


def test_gym_bad_inputs_raise() -> None:
    env = nigel_gym.NigelEnv(realism="paper")
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(InputError):
        env.step(np.array([math.nan, 0.0]))
    with pytest.raises(InputError):
        env.step(np.array([0.0, math.inf]))
    with pytest.raises(ConfigError, match="render_mode"):
        nigel_gym.NigelEnv(render_mode="human")
    with pytest.raises(ConfigError, match="renderer"):
        nigel_gym.NigelEnv(render_mode="rgb_array", renderer="opengl")
    with pytest.raises(ConfigError, match="no-such-plant"):
        nigel_gym.NigelEnv(plant="no-such-plant")
    with pytest.raises(ConfigError, match="time_limit"):
        nigel_gym.NigelEnv(time_limit_s=0.0)


def test_register_is_idempotent() -> None:
    registration.register()  # again, after the fixture: no error, and no warning (warnings are errors here)
    spec = gymnasium.spec(registration.ENV_ID)
    assert spec.entry_point == "testbed.envs.gym:NigelEnv"
    assert spec.max_episode_steps == registration.MAX_EPISODE_STEPS == 900
    assert isinstance(gymnasium.make(registration.ENV_ID, plant="kinematic-bicycle").unwrapped, nigel_gym.NigelEnv)


def steps_until_truncated(env: gymnasium.Env, action=(1.0, 0.0)) -> tuple[int, dict]:
    """(steps from the reset to the first truncation, the last info); fails on termination."""
    env.reset(seed=0)
    for steps in itertools.count(1):
        _, _, terminated, truncated, info = env.step(np.array(action))
        assert not terminated
        if truncated:
            return steps, info
    raise AssertionError("unreachable")


def test_make_truncates_at_max_episode_steps() -> None:
    # The environment's own limit off: only gymnasium.make's TimeLimit wrapper truncates.
    steps, info = steps_until_truncated(gymnasium.make(registration.ENV_ID, time_limit_s=math.inf))
    assert steps == registration.MAX_EPISODE_STEPS
    assert info["t"] == pytest.approx(30.0)
    steps, _ = steps_until_truncated(gymnasium.make(registration.ENV_ID, time_limit_s=math.inf, max_episode_steps=7))
    assert steps == 7
    # Under paper's 23-26 Hz the environment's 30 s come first.
    steps, info = steps_until_truncated(gymnasium.make(registration.ENV_ID, realism="paper"))
    assert steps < registration.MAX_EPISODE_STEPS and info["t"] >= 30.0


@pytest.mark.parametrize("realism", builtin_profiles())
def test_heading_observation_stays_wrapped_while_the_car_spins(realism: str) -> None:
    env = gymnasium.make(registration.ENV_ID, realism=realism, time_limit_s=60.0, max_episode_steps=None)
    observation, info = env.reset(seed=0)
    headings, truths = [observation[2]], [info["truth"][2]]
    truncated = False
    while not truncated:
        observation, _, _, truncated, info = env.step(np.array([1.0, 0.5]))  # full throttle, near full lock left
        assert observation in env.observation_space
        headings.append(observation[2])
        truths.append(info["truth"][2])
    headings, truths = np.array(headings), np.array(truths)
    assert truths[-1] > 8 * math.pi  # more than four turns, unwrapped in info
    assert np.all((-math.pi <= headings) & (headings < math.pi))
    assert np.ptp(headings) > 6.0  # every heading visited, not stuck at a bound
    if realism == "ideal":
        np.testing.assert_array_equal(headings, wrap_angle(truths))
    else:  # the noisy reading, wrapped: within a few noise deviations of the true heading on the circle
        assert np.max(np.abs(wrap_angle(headings - truths))) < 0.5
    np.testing.assert_array_equal(env.observation_space.high[2], math.pi)

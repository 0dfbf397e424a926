"""The dm_control environment: the dm_env contract (checked by dm_env's own test mixin) and
equality with the plant it wraps."""

from __future__ import annotations

import math
import unittest

import numpy as np
import pytest
from dm_env import test_utils

from testbed import InputError, MujocoPlant
from testbed.plants import dmc


class CruiseEnvironmentContract(test_utils.EnvironmentTestMixin):
    """dm_env's reference checks: specs, reset/step sequencing, observation and reward shapes."""

    def make_object_under_test(self):
        return dmc.load(time_limit=2.0)


# pytest collects unittest.TestCase subclasses; the mixin needs one.
class TestCruiseContract(CruiseEnvironmentContract, unittest.TestCase):
    pass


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


def test_nan_action_raises() -> None:
    env = dmc.load()
    env.reset()
    with pytest.raises(InputError):
        env.step([math.nan, 0.0])

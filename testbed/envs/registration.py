"""The Gymnasium id of the testbed's environment, registered when ``testbed`` is imported.

Only Gymnasium is imported here: the environment itself (``testbed.envs.gym.NigelEnv``, with the MuJoCo car and
the realism stage) is imported by ``gymnasium.make`` when one is made.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "testbed/Nigel-v0"
"""``gymnasium.make(ENV_ID, realism="paper")`` makes ``testbed.envs.gym.NigelEnv``."""
MAX_EPISODE_STEPS = 900
"""``gymnasium.make``'s step limit (its ``TimeLimit`` wrapper). 900 control periods are the environment's own 30 s
at the built-in cars' nominal 30 Hz, the dm_env task's episode length too. Nigel reaches its top speed (0.27 m/s)
within 0.4 s and in 30 s drives 8 m, five laps of its tightest circle (0.25 m radius): time for the cruise task
and for many steering reversals of a random policy, about a skidpad or slalom run (23 s, 25 s), and short enough
for many episodes. Under a slower control rate (``paper``: 23-26 Hz) the 30 s limit comes first;
pass ``max_episode_steps=`` to ``gymnasium.make`` to change it."""


def register() -> None:
    """Register ``NigelEnv`` as ``ENV_ID`` with Gymnasium; a no-op when the id is registered already."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="testbed.envs.gym:NigelEnv", max_episode_steps=MAX_EPISODE_STEPS)

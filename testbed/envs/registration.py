"""The Gymnasium id of the testbed's environment, registered when ``testbed`` is imported.

Only Gymnasium is imported here: the environment itself (``testbed.envs.gym.NigelEnv``, with the MuJoCo car and
the realism stage) is imported by ``gymnasium.make`` when one is made.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "testbed/Nigel-v0"
"""``gymnasium.make(ENV_ID, realism="paper")`` makes ``testbed.envs.gym.NigelEnv``."""


def register() -> None:
    """Register ``NigelEnv`` as ``ENV_ID`` with Gymnasium; a no-op when the id is registered already."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="testbed.envs.gym:NigelEnv")

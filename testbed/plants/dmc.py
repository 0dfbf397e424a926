"""The Nigel car as a dm_control environment (``dm_env`` interface), for reinforcement learning.

``load()`` returns a ``dm_control.rl.control.Environment`` whose action is (tau, delta_cmd) and whose
observation is the state (x, y, theta, v, omega, delta), stepped at the variant's control rate with the
same saturation and steering slew limit as ``MujocoPlant`` (both go through ``testbed.car.rig.CarRig``):

    env = testbed.dmc.load(time_limit=20.0)
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step([0.5, 0.2])

The task, "cruise", rewards holding a target forward speed: reward 1 within 10 % of it, falling
linearly to 0 at zero speed (``dm_control.utils.rewards.tolerance``).
"""

from __future__ import annotations

import collections
import math

import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import rewards
from dm_env import specs

from testbed.angles import unwrap_next
from testbed.car import vehicle
from testbed.car.rig import CarRig
from testbed.car.variant import NigelVariant, load_model
from testbed.errors import InputError

OBSERVATION_NAMES = ("x", "y", "theta", "v", "omega", "delta")


class NigelPhysics(dm_mujoco.Physics):
    """dm_control ``Physics`` of the Nigel scene with named, unit-bearing accessors."""

    _rig: CarRig

    def rig(self) -> CarRig:
        """The car's resolved joints, actuators and sensors (built on first use)."""
        if not hasattr(self, "_rig"):
            self._rig = CarRig(self.model.ptr)
        return self._rig

    def rear_axle_pose(self) -> tuple[float, float, float]:
        """(x, y, yaw wrapped to (-pi, pi]) of the rear-axle centre in the world frame, [m, m, rad]."""
        read = self.rig().read(self.data.ptr)
        return read.x, read.y, read.yaw

    def forward_speed(self) -> float:
        """Forward speed of the rear-axle centre in the body frame, m/s."""
        return self.rig().read(self.data.ptr).v

    def yaw_rate(self) -> float:
        """Body yaw rate, rad/s."""
        return self.rig().read(self.data.ptr).omega

    def steering_angle(self) -> float:
        """Actual bicycle-equivalent steering angle, rad."""
        return self.rig().read(self.data.ptr).delta


class Cruise(base.Task):
    """Drive the car from rest at the origin; reward holding ``target_speed``.

    Args:
        target_speed: forward speed to hold, m/s.
        control_period: the environment's control timestep, s (the steering slew spans it).
        random: seed or ``np.random.RandomState`` (dm_control's convention); the episode start is
            fixed, so it only seeds what a subclass randomizes.
    """

    def __init__(
        self,
        target_speed: float = 0.2,
        control_period: float = 1.0 / 30.0,
        random: int | np.random.RandomState | None = None,
    ):
        super().__init__(random=random)
        self.target_speed = float(target_speed)
        self._period = float(control_period)
        self._theta = 0.0

    def initialize_episode(self, physics: NigelPhysics) -> None:
        physics.rig().place(physics.model.ptr, physics.data.ptr, x=0.0, y=0.0, theta=0.0, v=0.0, delta=0.0)
        self._theta = 0.0
        super().initialize_episode(physics)

    def action_spec(self, physics: NigelPhysics) -> specs.BoundedArray:
        return specs.BoundedArray(
            shape=(2,),
            dtype=np.float64,
            name="tau,delta_cmd",
            minimum=[-vehicle.THROTTLE_MAX, -vehicle.STEER_MAX_RAD],
            maximum=[vehicle.THROTTLE_MAX, vehicle.STEER_MAX_RAD],
        )

    def before_step(self, action: np.ndarray, physics: NigelPhysics) -> None:
        tau, delta_cmd = (float(a) for a in np.asarray(action, dtype=float).reshape(2))
        if not (math.isfinite(tau) and math.isfinite(delta_cmd)):
            raise InputError(f"action must be finite, got tau={tau!r}, delta_cmd={delta_cmd!r}")
        tau = min(max(tau, -vehicle.THROTTLE_MAX), vehicle.THROTTLE_MAX)
        delta_cmd = min(max(delta_cmd, -vehicle.STEER_MAX_RAD), vehicle.STEER_MAX_RAD)
        physics.rig().apply(physics.data.ptr, tau, delta_cmd, self._period)

    def after_step(self, physics: NigelPhysics) -> None:
        _, _, yaw = physics.rear_axle_pose()
        self._theta = unwrap_next(self._theta, yaw)

    def get_observation(self, physics: NigelPhysics) -> collections.OrderedDict:
        read = physics.rig().read(physics.data.ptr)
        values = (read.x, read.y, self._theta, read.v, read.omega, read.delta)
        return collections.OrderedDict((n, np.array(value)) for n, value in zip(OBSERVATION_NAMES, values, strict=True))

    def get_reward(self, physics: NigelPhysics) -> float:
        band = (0.9 * self.target_speed, 1.1 * self.target_speed)
        return float(
            rewards.tolerance(
                physics.forward_speed(), bounds=band, margin=band[0], sigmoid="linear", value_at_margin=0.0
            )
        )


def load(
    variant: NigelVariant | None = None,
    *,
    time_limit: float = 30.0,
    target_speed: float = 0.2,
    random: int | np.random.RandomState | None = None,
) -> control.Environment:
    """The Nigel "cruise" environment.

    Args:
        variant: model variant (its control rate is the environment's control rate); default car if None.
        time_limit: episode length, s.
        target_speed: speed the reward asks for, m/s.
        random: seed for the task.

    Returns:
        a ``dm_control.rl.control.Environment`` (the ``dm_env.Environment`` interface).
    """
    variant = variant or NigelVariant()
    physics = NigelPhysics.from_model(dm_mujoco.wrapper.MjModel(load_model(variant)))
    task = Cruise(target_speed=target_speed, control_period=variant.control_period, random=random)
    return control.Environment(physics, task, time_limit=time_limit, control_timestep=variant.control_period)

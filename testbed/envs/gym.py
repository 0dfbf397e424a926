"""The Nigel car as a Gymnasium environment under a realism profile, for reinforcement learning.

``NigelEnv`` is the "cruise" task of ``testbed.envs.dmc`` behind ``gymnasium.Env``: a registered plant stepped by
a ``RealismLoop`` (docs/design.md §10), action (tau, delta_cmd), observation what the car's computer sees of
(x, y, theta, v, omega, delta) (``Observation.seen``), reward ``cruise_reward`` of the true speed:

    testbed.envs.gym.register()
    env = gymnasium.make("testbed/Nigel-v0", realism="paper")
    observation, info = env.reset(seed=0)
    observation, reward, terminated, truncated, info = env.step(np.array([0.5, 0.1]))

An episode starts from rest at the origin (``reset`` options ``x``, ``y``, ``theta``, ``v``, ``delta`` move the
start). It has no terminal state (``terminated`` is always False) and is truncated at the first control instant at
or after ``time_limit_s``. ``info`` holds ``"t"`` (the instant's true time, s) and ``"truth"`` (the true state
(x, y, theta, v, omega, delta), shape ``(6,)``).

Seeding, as Gymnasium expects: ``reset(seed=s)`` reseeds ``np_random``; every reset draws its episode's realism
seed from ``np_random``, so the same seed gives the same episode bit for bit, and a reset without a seed goes on
to the next episode of the seeded sequence.

The observation's heading is wrapped to [-pi, pi) (``testbed.angles.wrap_angle``), so every channel of the
observation space is bounded; ``info["truth"]`` keeps the plant's unwrapped heading, which counts the turns.

Rendering: ``render_mode="rgb_array"`` makes ``render()`` return the true car and its path since the reset as an
RGB array, shape ``(240, 320, 3)``, uint8 (``testbed.envs.render``). ``renderer`` picks how: ``"auto"`` (the
default) uses MuJoCo's offscreen renderer (``mujoco.Renderer``, a camera following the car from above) when the
plant is a MuJoCo car and MuJoCo has an OpenGL backend, and otherwise draws the car from above with numpy. MuJoCo
takes its backend from ``MUJOCO_GL`` when it is first imported and ``import testbed`` sets that to ``disabled``
unless it is set, so by default the frame is the top-down drawing and ``MUJOCO_GL=egl`` (headless) gives MuJoCo's
picture.
``"mujoco"`` insists on MuJoCo's (``ConfigError`` without a backend) and ``"top-down"`` on the drawing;
``env.unwrapped.renderer.name`` and ``.why`` say which one was used and why.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from testbed.angles import wrap_angle
from testbed.car.spec import VehicleSpec
from testbed.envs.dmc import OBSERVATION_NAMES, TIME_TOLERANCE_S, as_action, check_task, cruise_reward
from testbed.envs.render import RENDERERS, make_renderer
from testbed.errors import ConfigError
from testbed.plants.base import State
from testbed.plants.registry import make_plant
from testbed.realism.loop import Observation, RealismLoop
from testbed.realism.profile import RealismProfile, load_profile

OBSERVATION_HIGH = (1e6, 1e6, np.pi, 1e3, 1e3, 10.0)
"""Bounds of the observation space, +- these, per channel (x, y, theta, v, omega, delta), ``[m, m, rad, m/s, rad/s,
rad]``: theta is wrapped to [-pi, pi); the others are wide enough for hours of driving of a car that has not
diverged (the plant raises beyond 100 m/s), not limits the car meets."""
START_KEYS = ("x", "y", "theta", "v", "delta")
"""The ``reset`` options that move the episode's start (``Plant.reset``'s arguments)."""
_SEED_BOUND = 2**63 - 1
_THETA = OBSERVATION_NAMES.index("theta")


class NigelEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """The "cruise" task on a registered plant under a realism profile (module docstring).

    Args:
        plant: a registered plant (``testbed.plants.registry.PRESETS``).
        vehicle: the car (a built-in name, a spec file or a ``VehicleSpec``; Nigel if None): the plant's and the
            action space's (its drive input and steering range).
        realism: realism profile: a built-in name (``ideal``, ``paper``, ``harsh``), a TOML file, a mapping or a
            ``RealismProfile``; None is ``ideal``.
        target_speed: speed the reward asks for, m/s.
        time_limit_s: episode length, s (``inf``: never truncated by the environment itself).
        render_mode: None, or ``"rgb_array"``: ``render()`` returns a frame (module docstring).
        vehicle: see ``plant``.
        renderer: with ``"rgb_array"``, how frames are made: ``"auto"``, ``"mujoco"`` or ``"top-down"``
            (``testbed.envs.render.RENDERERS``).

    Raises:
        ConfigError: an unknown plant, profile or renderer, a non-positive target speed or time limit, a render
            mode other than None and ``"rgb_array"``, ``renderer="mujoco"`` without a MuJoCo car or OpenGL backend.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        plant: str = "nigel",
        realism: str | Path | Mapping[str, Any] | RealismProfile | None = "ideal",
        target_speed: float = 0.2,
        time_limit_s: float = 30.0,
        render_mode: str | None = None,
        vehicle: str | Path | VehicleSpec | None = None,
        renderer: str = "auto",
    ):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if renderer not in RENDERERS:
            raise ConfigError(f"renderer must be one of {', '.join(RENDERERS)}, got {renderer!r}")
        self.time_limit_s, self.target_speed = check_task(time_limit_s, target_speed)
        self.profile = load_profile(realism)
        self.plant = make_plant(plant, vehicle=vehicle)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.plant.control_period}
        self.renderer = None if render_mode is None else make_renderer(self.plant, renderer)
        car = self.plant.vehicle
        low, high = car.drive_range
        self.action_space = spaces.Box(
            low=np.array([low, -car.steer_max_rad]), high=np.array([high, car.steer_max_rad]), dtype=np.float64
        )
        bound = np.array(OBSERVATION_HIGH)
        self.observation_space = spaces.Box(low=-bound, high=bound, dtype=np.float64)
        self._loop: RealismLoop | None = None
        self._path: list[tuple[float, float]] = []
        self._truth: State | None = None
        self._closed = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode (from rest at the origin, or at ``options``' start) with a realism seed drawn from
        ``np_random`` (reseeded by ``seed``); the first observation and info.

        Raises:
            ConfigError: an option other than ``START_KEYS``.
            InputError: a non-finite start or a steering angle out of range.
        """
        super().reset(seed=seed)
        start = dict(options or {})
        unknown = sorted(set(start) - set(START_KEYS))
        if unknown:
            raise ConfigError(f"unknown reset option {unknown[0]!r}; valid options: {', '.join(START_KEYS)}")
        episode_seed = int(self.np_random.integers(_SEED_BOUND))
        self._loop = RealismLoop(self.plant, self.profile, seed=episode_seed)
        observed = self._loop.reset(**{k: float(v) for k, v in start.items()})
        self._path = []
        self._remember(observed.truth)
        return self._seen(observed), self._info(observed)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (tau, delta_cmd) [-, rad] for one control period (values outside the action space are
        clipped to the actuators' ranges).

        Raises:
            InputError: an action that is not two finite numbers.
            PhysicsDivergenceError: the simulation diverged.
            gymnasium.error.ResetNeeded: before the first ``reset``.
        """
        if self._loop is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        observed = self._loop.step(*as_action(action))
        self._remember(observed.truth)
        reward = cruise_reward(observed.truth.v, self.target_speed)
        truncated = observed.t >= self.time_limit_s - TIME_TOLERANCE_S
        return self._seen(observed), reward, False, bool(truncated), self._info(observed)

    def render(self) -> np.ndarray | None:
        """The frame of the true car and its path since the reset, shape ``(240, 320, 3)``, uint8, under
        ``render_mode="rgb_array"``; None under ``render_mode=None``.

        Raises:
            gymnasium.error.ResetNeeded: before the first ``reset``.
            gymnasium.error.ClosedEnvironmentError: after ``close``.
        """
        if self.renderer is None:
            return None
        if self._closed:
            raise gymnasium.error.ClosedEnvironmentError("render() after close(): make a new environment")
        if self._truth is None:
            raise gymnasium.error.ResetNeeded("call reset() before render()")
        truth = self._truth
        return self.renderer.frame(np.array(self._path), (truth.x, truth.y, truth.theta, truth.delta))

    def close(self) -> None:
        """Release the renderer (its OpenGL context, if MuJoCo's); closing twice is allowed."""
        if self.renderer is not None and not self._closed:
            self.renderer.close()
        self._closed = True

    def _remember(self, truth: State) -> None:
        self._truth = truth
        if self.render_mode is not None:
            self._path.append((truth.x, truth.y))

    @staticmethod
    def _seen(observed: Observation) -> np.ndarray:
        seen = np.array(observed.seen, dtype=np.float64)
        seen[_THETA] = wrap_angle(seen[_THETA])
        return seen

    @staticmethod
    def _info(observed: Observation) -> dict[str, Any]:
        return {"t": float(observed.t), "truth": observed.truth.as_array()}

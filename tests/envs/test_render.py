"""Rendering of the Gymnasium environment (``render_mode="rgb_array"``): frames are ``(H, W, 3)`` uint8 pictures
of the car that change as it moves and show its path the right way up, rendering never changes the episode, the
renderer is chosen as documented, and MuJoCo's offscreen renderer works under ``MUJOCO_GL=egl`` where EGL exists."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium
import numpy as np
import pytest

from testbed import ConfigError
from testbed.envs import gym as nigel_gym
from testbed.envs import registration, render
from testbed.plants.registry import make_plant

BODY, PATH, AXES = (np.array(render.COLOURS[name], dtype=np.uint8) for name in ("body", "path", "axes"))


def pixels(frame: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """(row, col) of the pixels of ``frame`` that are exactly ``colour``, shape ``(n, 2)``."""
    return np.argwhere(np.all(frame == colour, axis=-1))


def drive(env: gymnasium.Env, steps: int, action=(1.0, 0.4)) -> None:
    for _ in range(steps):
        env.step(np.array(action))


@pytest.mark.parametrize("renderer", ["auto", "top-down"])
@pytest.mark.parametrize("plant", ["nigel", "kinematic-bicycle"])
def test_frame_is_an_rgb_picture_that_changes_as_the_car_moves(plant: str, renderer: str) -> None:
    env = gymnasium.make(registration.ENV_ID, plant=plant, render_mode="rgb_array", renderer=renderer)
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (*render.FRAME_SHAPE, 3) and first.dtype == np.uint8
    assert len(np.unique(first.reshape(-1, 3), axis=0)) >= 4  # background, grid or floor, the car's colours
    np.testing.assert_array_equal(env.render(), first)  # a picture of the state, not of the calls
    drive(env, 30)
    moved = env.render()
    assert np.mean(np.any(moved != first, axis=-1)) > 0.01
    env.close()
    env.close()  # allowed twice
    with pytest.raises(gymnasium.error.ClosedEnvironmentError):
        env.unwrapped.render()


@pytest.mark.parametrize("plant", ["nigel", "kinematic-bicycle"])
def test_top_down_shows_the_car_and_its_path_the_right_way_up(plant: str) -> None:
    for steer, above in ((0.4, True), (-0.4, False)):
        env = nigel_gym.NigelEnv(plant=plant, render_mode="rgb_array", renderer="top-down")
        env.reset(seed=0)
        assert len(pixels(env.render(), BODY)) > 200 and len(pixels(env.render(), PATH)) == 0  # the dot is under it
        drive(env, 60, (1.0, steer))
        frame = env.render()
        path = pixels(frame, PATH)
        assert len(path) > 100
        on_axes = np.all(frame == AXES, axis=-1)
        (x_axis,) = np.flatnonzero(on_axes.mean(axis=1) > 0.5)  # the world's y = 0 row, where the car started
        (y_axis,) = np.flatnonzero(on_axes.mean(axis=0) > 0.5)  # x = 0
        # Two seconds on a circle from the origin at heading 0: x >= 0, and y >= 0 turning left, y <= 0 right; in
        # the picture x grows to the right and y upwards, and the path starts on the axes.
        assert path[:, 1].min() >= y_axis - 2 and abs(path[:, 1].min() - y_axis) <= 2
        if above:
            assert abs(path[:, 0].max() - x_axis) <= 2
        else:
            assert abs(path[:, 0].min() - x_axis) <= 2
        assert len(pixels(frame, BODY)) > 50


def test_rendering_does_not_change_the_episode() -> None:
    plain = nigel_gym.NigelEnv(realism="paper")
    drawn = nigel_gym.NigelEnv(realism="paper", render_mode="rgb_array", renderer="top-down")
    actions = np.random.default_rng(1).uniform([-0.5, -0.5], [1.0, 0.5], size=(40, 2))
    np.testing.assert_array_equal(plain.reset(seed=3)[0], drawn.reset(seed=3)[0])
    for action in actions:
        drawn.render()
        a, b = plain.step(action), drawn.step(action)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:4] == b[1:4]


def test_render_before_reset_and_without_a_render_mode() -> None:
    env = nigel_gym.NigelEnv(render_mode="rgb_array", renderer="top-down")
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.render()
    quiet = nigel_gym.NigelEnv()
    quiet.reset(seed=0)
    assert quiet.render() is None and quiet.renderer is None
    assert nigel_gym.NigelEnv.metadata["render_modes"] == ["rgb_array"]


def test_renderer_choice() -> None:
    bicycle = make_plant("kinematic-bicycle")
    drawing = render.make_renderer(bicycle, "auto")
    assert drawing.name == "top-down" and "kinematic-bicycle" in drawing.why
    with pytest.raises(ConfigError, match="MuJoCo plant"):
        render.make_renderer(bicycle, "mujoco")
    with pytest.raises(ConfigError, match="renderer must be one of"):
        render.make_renderer(bicycle, "opengl")
    assert render.make_renderer(make_plant("nigel"), "top-down").name == "top-down"


@pytest.mark.skipif(
    os.environ.get("MUJOCO_GL", "disabled") != "disabled", reason="this process's MuJoCo may have an OpenGL backend"
)
def test_auto_draws_top_down_when_mujoco_has_no_opengl_backend() -> None:
    # import testbed sets MUJOCO_GL=disabled unless it was set: MuJoCo then has no backend, and "auto" says so.
    chosen = render.make_renderer(make_plant("nigel"), "auto")
    assert chosen.name == "top-down" and "no OpenGL backend" in chosen.why
    with pytest.raises(ConfigError, match="MUJOCO_GL=egl"):
        render.make_renderer(make_plant("nigel"), "mujoco")


_MUJOCO_FRAMES = """
import json, gymnasium, numpy as np, testbed
from testbed.errors import ConfigError
try:
    env = gymnasium.make("testbed/Nigel-v0", render_mode="rgb_array", renderer="mujoco")
except ConfigError as error:
    print(json.dumps({"unavailable": str(error)}))
    raise SystemExit(0)
auto = gymnasium.make("testbed/Nigel-v0", render_mode="rgb_array").unwrapped.renderer.name
env.reset(seed=0)
first = env.render()
for _ in range(30):
    env.step(np.array([1.0, 0.4]))
moved = env.render()
from gymnasium.utils.env_checker import check_env
check_env(env.unwrapped)
env.close()
colours = len(np.unique(first.reshape(-1, 3), axis=0))
changed = float(np.mean(np.any(moved != first, axis=-1)))
shape, dtype = first.shape, str(first.dtype)
print(json.dumps({"shape": shape, "dtype": dtype, "colours": colours, "changed": changed, "auto": auto}))
"""


def test_mujoco_renderer_under_egl() -> None:
    environment = {**os.environ, "MUJOCO_GL": "egl"}
    done = subprocess.run(
        [sys.executable, "-W", "error::UserWarning", "-c", _MUJOCO_FRAMES],
        capture_output=True,
        text=True,
        env=environment,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    if "unavailable" in seen:
        pytest.skip(f"no EGL here: {seen['unavailable']}")
    assert seen["shape"] == [*render.FRAME_SHAPE, 3] and seen["dtype"] == "uint8"
    assert seen["colours"] > 20  # a shaded 3-D scene, not a blank buffer
    assert seen["changed"] > 0.01
    assert seen["auto"] == "mujoco"  # with a backend, "auto" picks MuJoCo's renderer

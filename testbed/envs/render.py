"""Frames of the car for ``render_mode="rgb_array"``: MuJoCo's offscreen renderer where an OpenGL backend exists,
else a top-down drawing in numpy.

Two renderers, one interface (``frame(path, pose)`` returns an RGB array, shape ``(height, width, 3)``, uint8):

- ``MujocoView`` ("mujoco"): ``mujoco.Renderer`` on the plant's own ``MjModel``/``MjData``, a free camera that
  follows the car from above at a fixed azimuth (it looks along +y, so the car's heading shows), the car's
  path drawn on the floor. It needs an OpenGL backend, which MuJoCo picks from ``MUJOCO_GL`` when ``mujoco`` is
  first imported: ``egl`` (headless, GPU or Mesa's software renderer), ``osmesa`` or ``glfw`` (a display).
  ``import testbed`` sets ``MUJOCO_GL=disabled`` unless it is set already, so ``MUJOCO_GL=egl python ...`` turns
  it on.
- ``TopDownDrawing`` ("top-down"): the car (body, wheels, steered front wheels, an orange front bumper) and its
  path from above on a metric grid, drawn with numpy alone; the view holds the whole path and the car. It works
  everywhere and for every plant, the analytic ones included.

``make_renderer`` picks one: ``"mujoco"`` or ``"top-down"`` as asked, or ``"auto"``: MuJoCo's when the plant is
a MuJoCo car and an offscreen context can be made, the drawing otherwise. The renderer's ``why`` says which
reason decided.
"""

from __future__ import annotations

import itertools
import math
import os
from types import MappingProxyType

import mujoco
import numpy as np
from mujoco import gl_context

from testbed.car.spec import VehicleSpec
from testbed.errors import ConfigError
from testbed.plants.base import Plant
from testbed.plants.mujoco import MujocoPlant

RENDERERS = ("auto", "mujoco", "top-down")
"""The renderer choices of ``make_renderer``."""
FRAME_SHAPE = (240, 320)
"""(height, width) of a frame, px."""
MIN_SPAN_M = 1.0
"""The top-down view's smallest side, m: a car at rest fills about a third of it."""
MIN_CAR_PX = 12.0
"""The drawn car's smallest length, px: on a long path the car symbol is enlarged to this, not shrunk to a dot."""
PATH_POINTS = 300
"""At most this many points of the path are drawn by ``MujocoView`` (a longer path is subsampled evenly)."""
PATH_LINE_PX = 3.0
"""Width of ``MujocoView``'s path, px (drawn as OpenGL lines, which cost far less than capsules)."""

COLOURS = MappingProxyType(
    {
        "background": (236, 236, 230),
        "grid": (205, 205, 200),
        "axes": (160, 160, 155),
        "path": (40, 90, 200),
        "body": (38, 115, 217),
        "wheel": (30, 30, 30),
        "front": (250, 140, 20),
    }
)
"""The top-down drawing's colours, RGB 0-255: the world's x and y axes are drawn in ``axes``, the grid lines in
``grid``, the car's front bumper in ``front``; MuJoCo's frame draws the path in ``path`` too."""


def _gl_setting() -> str:
    """``MUJOCO_GL`` as it is now, for messages (MuJoCo read it when first imported)."""
    return f"MUJOCO_GL is {os.environ.get('MUJOCO_GL', '')!r} now; MuJoCo reads it when first imported"


def _grid_spacing(scale: float) -> float:
    """The smallest spacing of 1, 2, 5 x 10^k m that is at least 30 px at ``scale`` px/m."""
    spacing = 10.0 ** math.floor(math.log10(30.0 / scale))
    for step in (1.0, 2.0, 5.0, 10.0):
        if step * spacing * scale >= 30.0:
            return step * spacing
    return 10.0 * spacing


def _rectangle(centre: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    """Corners of a ``length`` x ``width`` rectangle about ``centre`` turned by ``heading``, shape ``(4, 2)``, m."""
    forward = np.array([math.cos(heading), math.sin(heading)])
    left = np.array([-forward[1], forward[0]])
    return np.array(
        [centre + sx * length / 2 * forward + sy * width / 2 * left for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    )


class TopDownDrawing:
    """The car and its path seen from above, drawn with numpy (module docstring).

    Args:
        vehicle: the car whose body, wheelbase, track and wheels are drawn.
        height, width: frame size, px.
        why: why this renderer was chosen (``make_renderer``); "asked for" if empty.
    """

    name = "top-down"

    def __init__(
        self, vehicle: VehicleSpec, *, height: int = FRAME_SHAPE[0], width: int = FRAME_SHAPE[1], why: str = ""
    ):
        self.vehicle, self.height, self.width = vehicle, int(height), int(width)
        self.why = why or "asked for"
        rows, cols = np.mgrid[0:height, 0:width]
        self._pixels = np.stack([cols + 0.5, rows + 0.5], axis=-1)  # pixel centres, (col, row)

    def car_outline(self, pose: tuple[float, float, float, float], size: float = 1.0) -> list[np.ndarray]:
        """The car's parts at ``pose`` (x, y, theta, delta) [m, m, rad, rad], ``size`` times true size: body,
        four wheels and the front bumper, each a ``(4, 2)`` array of corners in the world frame, m."""
        car = self.vehicle
        x, y, theta, delta = pose
        forward = np.array([math.cos(theta), math.sin(theta)])
        left = np.array([-forward[1], forward[0]])
        rear = np.array([x, y])
        length, body_width = car.body_size_m[0] * size, car.body_size_m[1] * size
        centre = rear + car.wheelbase_m * size / 2 * forward
        parts = [_rectangle(centre, theta, length, body_width)]
        wheel = (2 * car.wheel_radius_m * size, car.tire_width_m * size)
        for axle, heading in ((rear, theta), (rear + car.wheelbase_m * size * forward, theta + delta)):
            for side in (1, -1):
                parts.append(_rectangle(axle + side * car.track_m * size / 2 * left, heading, *wheel))
        bumper = centre + (length / 2 - length / 20) * forward
        parts.append(_rectangle(bumper, theta, length / 10, body_width))
        return parts

    def frame(self, path: np.ndarray, pose: tuple[float, float, float, float]) -> np.ndarray:
        """The frame of the car at ``pose`` (x, y, theta, delta) [m, m, rad, rad] that drove ``path`` (rear-axle
        positions, shape ``(n, 2)``, m), shape ``(height, width, 3)``, uint8."""
        image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        image[:] = COLOURS["background"]
        parts = self.car_outline(pose)
        points = np.concatenate([np.asarray(path, dtype=float).reshape(-1, 2), *parts])
        low, high = points.min(axis=0), points.max(axis=0)
        span = np.maximum(1.2 * (high - low), MIN_SPAN_M)
        scale = min(self.width / span[0], self.height / span[1])
        corner = (low + high) / 2 + np.array([-self.width, self.height]) / (2 * scale)  # world (x, y) of pixel (0, 0)

        def to_pixels(world: np.ndarray) -> np.ndarray:
            return np.stack([(world[..., 0] - corner[0]) * scale, (corner[1] - world[..., 1]) * scale], axis=-1)

        self._grid(image, corner, scale)
        self._polyline(image, to_pixels(np.asarray(path, dtype=float).reshape(-1, 2)), COLOURS["path"])
        car_px = self.vehicle.body_size_m[0] * scale
        if car_px < MIN_CAR_PX:
            parts = self.car_outline(pose, size=MIN_CAR_PX / car_px)
        colours = [COLOURS["body"]] + [COLOURS["wheel"]] * 4 + [COLOURS["front"]]
        for part, colour in zip(parts, colours, strict=True):
            self._fill(image, to_pixels(part), colour)
        return image

    def _grid(self, image: np.ndarray, corner: np.ndarray, scale: float) -> None:
        """Grid lines every ``_grid_spacing`` m, the world's axes darker."""
        spacing = _grid_spacing(scale)
        for k in range(math.ceil(corner[0] / spacing), math.floor((corner[0] + self.width / scale) / spacing) + 1):
            col = int((k * spacing - corner[0]) * scale)
            if 0 <= col < self.width:
                image[:, col] = COLOURS["axes"] if k == 0 else COLOURS["grid"]
        for k in range(math.ceil((corner[1] - self.height / scale) / spacing), math.floor(corner[1] / spacing) + 1):
            row = int((corner[1] - k * spacing) * scale)
            if 0 <= row < self.height:
                image[row, :] = COLOURS["axes"] if k == 0 else COLOURS["grid"]

    def _polyline(self, image: np.ndarray, points: np.ndarray, colour: tuple[int, int, int]) -> None:
        if len(points) == 0:
            return
        if len(points) > 1:
            start, step = points[:-1], np.diff(points, axis=0)
            counts = np.ceil(np.linalg.norm(step, axis=1)).astype(int) + 1
            segment = np.repeat(np.arange(len(start)), counts)
            within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
            fraction = within / np.repeat(np.maximum(counts - 1, 1), counts)
            points = start[segment] + fraction[:, None] * step[segment]
        cols, rows = np.floor(points[:, 0]).astype(int), np.floor(points[:, 1]).astype(int)
        for dr in (0, 1):
            for dc in (0, 1):
                r, c = rows + dr, cols + dc
                inside = (r >= 0) & (r < self.height) & (c >= 0) & (c < self.width)
                image[r[inside], c[inside]] = colour

    def _fill(self, image: np.ndarray, corners: np.ndarray, colour: tuple[int, int, int]) -> None:
        """Fill the convex polygon ``corners`` (px, shape ``(k, 2)``, (col, row)) on ``image``."""
        c0, r0 = np.clip(np.floor(corners.min(axis=0)).astype(int), 0, None)
        c1, r1 = np.ceil(corners.max(axis=0)).astype(int) + 1
        c1, r1 = min(c1, self.width), min(r1, self.height)
        if c0 >= c1 or r0 >= r1:
            return
        pixels = self._pixels[r0:r1, c0:c1]
        edges = np.roll(corners, -1, axis=0) - corners
        offset = pixels[:, :, None, :] - corners  # (rows, cols, k, 2)
        cross = edges[:, 0] * offset[..., 1] - edges[:, 1] * offset[..., 0]
        inside = np.all(cross >= 0, axis=-1) | np.all(cross <= 0, axis=-1)
        image[r0:r1, c0:c1][inside] = colour

    def close(self) -> None:
        """Nothing to release."""


class MujocoView:
    """The MuJoCo car through ``mujoco.Renderer`` and a camera that follows it (module docstring).

    Args:
        plant: the MuJoCo car (its ``MjData`` is read, never advanced).
        height, width: frame size, px (at most the model's offscreen buffer, 640 x 480 by default).
        why: why this renderer was chosen (``make_renderer``); "asked for" if empty.

    Raises:
        RuntimeError: no OpenGL backend (``MUJOCO_GL`` disabled when ``mujoco`` was imported), or MuJoCo could not
            make an offscreen context with the one it has.
    """

    name = "mujoco"

    def __init__(self, plant: MujocoPlant, *, height: int = FRAME_SHAPE[0], width: int = FRAME_SHAPE[1], why: str = ""):
        if getattr(gl_context, "GLContext", None) is None:
            raise RuntimeError(f"MuJoCo has no OpenGL backend ({_gl_setting()})")
        try:
            self._renderer = mujoco.Renderer(plant.model, int(height), int(width))
        except (mujoco.FatalError, ImportError, OSError) as error:
            raise RuntimeError(f"MuJoCo could not make an offscreen context ({_gl_setting()}): {error}") from error
        self.why = why or "asked for"
        self._data = plant.data
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.distance = 4.0 * plant.vehicle.body_size_m[0]
        self._camera.elevation, self._camera.azimuth = -50.0, 90.0

    def frame(self, path: np.ndarray, pose: tuple[float, float, float, float]) -> np.ndarray:
        """The frame of the car (at ``pose``, its ``MjData``'s state) and of ``path`` (rear-axle positions, shape
        ``(n, 2)``, m) on the floor, shape ``(height, width, 3)``, uint8."""
        self._camera.lookat[:] = (pose[0], pose[1], 0.05)
        self._renderer.update_scene(self._data, camera=self._camera)
        scene = self._renderer.scene
        path = np.asarray(path, dtype=float).reshape(-1, 2)
        path = path[np.unique(np.linspace(0, len(path) - 1, min(len(path), PATH_POINTS)).round().astype(int))]
        for a, b in itertools.pairwise(path):
            if scene.ngeom >= scene.maxgeom or np.array_equal(a, b):
                continue
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(
                geom,
                mujoco.mjtGeom.mjGEOM_LINE,
                np.zeros(3),
                np.zeros(3),
                np.eye(3).ravel(),
                np.array([*np.array(COLOURS["path"]) / 255, 1.0], dtype=np.float32),
            )
            mujoco.mjv_connector(
                geom, mujoco.mjtGeom.mjGEOM_LINE, PATH_LINE_PX, np.array([*a, 0.002]), np.array([*b, 0.002])
            )
            scene.ngeom += 1
        return self._renderer.render()

    def close(self) -> None:
        """Release the OpenGL context."""
        self._renderer.close()


def make_renderer(
    plant: Plant, choice: str = "auto", *, height: int = FRAME_SHAPE[0], width: int = FRAME_SHAPE[1]
) -> TopDownDrawing | MujocoView:
    """The renderer ``choice`` (``RENDERERS``) for ``plant``: ``"mujoco"``, ``"top-down"``, or ``"auto"``, MuJoCo's
    where the plant is a MuJoCo car and an offscreen context can be made, else the top-down drawing (its ``why``
    says why).

    Raises:
        ConfigError: an unknown choice, ``"mujoco"`` for a plant that is not a MuJoCo car, or ``"mujoco"`` where
            MuJoCo has no working OpenGL backend (the message says how to set ``MUJOCO_GL``).
    """
    if choice not in RENDERERS:
        raise ConfigError(f"renderer must be one of {', '.join(RENDERERS)}, got {choice!r}")
    if choice == "top-down":
        return TopDownDrawing(plant.vehicle, height=height, width=width)
    if not isinstance(plant, MujocoPlant):
        if choice == "mujoco":
            raise ConfigError(f"renderer 'mujoco' needs a MuJoCo plant; {plant.name!r} is not one (use 'top-down')")
        return TopDownDrawing(
            plant.vehicle, height=height, width=width, why=f"plant {plant.name!r} is not a MuJoCo car"
        )
    try:
        return MujocoView(
            plant, height=height, width=width, why="MuJoCo made an offscreen OpenGL context" if choice == "auto" else ""
        )
    except RuntimeError as error:
        if choice == "mujoco":
            raise ConfigError(
                f"renderer 'mujoco': {error}; set MUJOCO_GL=egl (or osmesa, glfw) before starting Python"
            ) from error
        return TopDownDrawing(plant.vehicle, height=height, width=width, why=str(error))

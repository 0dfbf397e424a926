"""The Nigel car in MuJoCo behind the ``Plant`` interface (DESIGN.md §2–3).

``MujocoPlant`` compiles the scene with a ``NigelVariant`` applied, steps it at the control rate with the
physics substeps inside, and reads the state through the car's ``CarRig``. MuJoCo's divergence warnings
(bad qpos, qvel or qacc) and a non-finite or absurd state raise ``PhysicsDivergenceError``.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import mujoco

from testbed.angles import unwrap_next
from testbed.car.rig import CarRig
from testbed.car.variant import NigelVariant, load_model, model_hash
from testbed.errors import PhysicsDivergenceError
from testbed.plants.base import Plant, State, validate_reset

_LOG = logging.getLogger("testbed.plants.mujoco")


def _route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to the ``testbed.plants.mujoco`` logger instead of stdout and MUJOCO_LOG.TXT.

    The plant detects divergence from MuJoCo's warning counters and raises ``PhysicsDivergenceError``
    itself, so the printed warning only corrupts ``--json`` output and litters the working directory.
    A handler the user installed is left alone.
    """
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(lambda message: _LOG.debug("MuJoCo: %s", message))


_DIVERGENCE_WARNINGS = (
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
)
_SPEED_LIMIT_MPS = 100.0
"""A speed no variant of a 1:14 car reaches: beyond it the simulation has blown up."""


class MujocoPlant(Plant):
    """The Nigel car in MuJoCo, stepped at the control rate with the physics substeps inside.

    Args:
        variant: model variant (friction, mass, timestep, tire, motor, control rate); default car if None.
    """

    name = "nigel"
    settings_type = NigelVariant

    def __init__(self, variant: NigelVariant | None = None):
        variant = variant or NigelVariant()
        super().__init__(variant)
        _route_mujoco_warnings()
        self.model = load_model(variant)
        self.data = mujoco.MjData(self.model)
        self.substeps = variant.substeps
        self.timestep = float(self.model.opt.timestep)
        self.model_hash = model_hash(self.model)
        self._rig = CarRig(self.model)
        self.reset()

    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        validate_reset(x=x, y=y, theta=theta, v=v, delta=delta)
        self._rig.place(self.model, self.data, x=x, y=y, theta=theta, v=v, delta=delta)
        self._warning_count = self._divergence_warnings()
        self._last_input = (0.0, delta)
        self._steps = 0
        read = self._rig.read(self.data)
        self._state = State(0.0, read.x, read.y, theta, read.v, read.omega, read.delta)
        return self._state

    def _divergence_warnings(self) -> int:
        counts = self.data.warning.number
        return int(sum(counts[i] for i in _DIVERGENCE_WARNINGS))

    def _advance(self, tau: float, delta_cmd: float) -> State:
        self._rig.apply(self.data, tau, delta_cmd, self.control_period)
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self._rig.refresh(self.model, self.data)
        read = self._rig.read(self.data)
        if self._divergence_warnings() != self._warning_count or not (
            math.isfinite(read.x)
            and math.isfinite(read.y)
            and math.isfinite(read.v)
            and math.isfinite(read.omega)
            and abs(read.v) < _SPEED_LIMIT_MPS
        ):
            raise PhysicsDivergenceError(
                f"plant nigel diverged at t={self._time():.4f} s "
                f"(tau={tau}, delta_cmd={delta_cmd}, variant={self.settings.to_dict()}); "
                "the simulation is unstable: use a smaller timestep or milder motor constants"
            )
        theta = unwrap_next(self._state.theta, read.yaw)
        self._state = State(self._time(), read.x, read.y, theta, read.v, read.omega, read.delta)
        return self._state

    @property
    def rig(self) -> CarRig:
        """The car's resolved joints, actuators and sensors in ``model`` (for code that drives ``data``)."""
        return self._rig

    def knuckle_angles(self) -> tuple[float, float]:
        """(left, right) front knuckle angles, rad."""
        return self._rig.knuckles(self.data)

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            "model_hash": self.model_hash,
            "timestep": self.timestep,
            "substeps": self.substeps,
        }

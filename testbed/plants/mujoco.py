"""The Nigel car in MuJoCo behind the ``Plant`` interface (docs/design.md §2–3).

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
from testbed.car.rig import CarReadout, CarRig
from testbed.car.slip_tires import SlipTires
from testbed.car.spec import VehicleSpec
from testbed.car.tire import TireParameters
from testbed.car.variant import NigelVariant, load_model, model_hash, vehicle_defaults
from testbed.car.vehicle import NIGEL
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


def implausible(read: CarReadout) -> bool:
    """Whether a readout shows a simulation that blew up: a non-finite position, speed or yaw rate, or a speed
    no variant of the car reaches (100 m/s)."""
    return not (
        math.isfinite(read.x)
        and math.isfinite(read.y)
        and math.isfinite(read.v)
        and math.isfinite(read.omega)
        and abs(read.v) < _SPEED_LIMIT_MPS
    )


class MujocoPlant(Plant):
    """The Nigel car in MuJoCo, stepped at the control rate with the physics substeps inside.

    Args:
        variant: model variant (friction, mass, timestep, tire, motor, control rate); default car if None.
    """

    name = "nigel"
    settings_type = NigelVariant

    def __init__(self, variant: NigelVariant | None = None, vehicle: VehicleSpec = NIGEL):
        car = vehicle
        variant = variant or NigelVariant(**vehicle_defaults(car))
        super().__init__(variant, car)
        _route_mujoco_warnings()
        self.model = load_model(variant, self.vehicle)
        self.data = mujoco.MjData(self.model)
        self.substeps = variant.substeps
        self.timestep = float(self.model.opt.timestep)
        self.model_hash = model_hash(self.model)
        self._rig = CarRig(self.model)
        self._chassis = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
        self._gravity = self.model.opt.gravity.copy()
        self.tires: SlipTires | None = None
        if variant.tire_model == "slip":
            gravity = float(-self.model.opt.gravity[2])
            parameters = TireParameters.of(self.vehicle, gravity_mps2=gravity, mu=variant.mu)
            self.tires = SlipTires(self.model, self.data, parameters, self.vehicle.wheel_radius_m)
        self.reset()

    @staticmethod
    def vehicle_settings(car: VehicleSpec) -> dict[str, Any]:
        """The variant fields vehicle ``car`` sets (``vehicle_defaults``)."""
        return vehicle_defaults(car)

    def reset(self, *, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, delta: float = 0.0) -> State:
        validate_reset(self.vehicle.steer_max_rad, x=x, y=y, theta=theta, v=v, delta=delta)
        self._rig.place(self.model, self.data, x=x, y=y, theta=theta, v=v, delta=delta)
        self._warning_count = self._divergence_warnings()
        self._last_input = (0.0, delta)
        self._hold_actuators(delta)
        self._restart_clock()
        read = self._rig.read(self.data)
        self._state = State(0.0, read.x, read.y, theta, read.v, read.omega, read.delta, read.v_lateral)
        return self._state

    def _divergence_warnings(self) -> int:
        counts = self.data.warning.number
        return int(sum(counts[i] for i in _DIVERGENCE_WARNINGS))

    def _advance(self, tau: float, delta_cmd: float) -> State:
        self._rig.apply(self.data, tau, delta_cmd, self.control_period)
        self._physics(self.substeps)
        self._rig.refresh(self.model, self.data)
        read = self._check(self._rig.read(self.data), tau, delta_cmd)
        theta = unwrap_next(self._state.theta, read.yaw)
        self._state = State(self._time(), read.x, read.y, theta, read.v, read.omega, read.delta, read.v_lateral)
        return self._state

    def _advance_schedule(
        self, pieces: list[tuple[float, float, float]], force: tuple[float, float], slope: float
    ) -> tuple[float, ...]:
        """Each piece in substeps of at most the variant's physics timestep (the timestep shortened so that
        they fill the piece exactly); the force acts at the chassis' centre of mass, turned into the world
        frame at the schedule's start heading; the slope tilts gravity. The sensors are brought up to date and
        read once, at the end (divergence is checked there too: MuJoCo's warning counters keep count)."""
        model, data, rig = self.model, self.data, self._rig
        pushed = force != (0.0, 0.0)
        if pushed:
            c, s = math.cos(self._state.theta), math.sin(self._state.theta)
            data.xfrc_applied[self._chassis, :3] = (c * force[0] - s * force[1], s * force[0] + c * force[1], 0.0)
        if slope:
            g = -float(self._gravity[2])
            model.opt.gravity[:] = (-g * math.sin(slope), 0.0, -g * math.cos(slope))
        try:
            for tau, delta_cmd, duration in pieces:
                n = self.substeps_for(duration, self.timestep)
                rig.apply(data, tau, delta_cmd, duration)
                exact = n * self.timestep == duration
                if not exact:
                    model.opt.timestep = duration / n
                try:
                    self._physics(n)
                finally:
                    if not exact:
                        model.opt.timestep = self.timestep
                self._clock += duration
        finally:
            if slope:
                model.opt.gravity[:] = self._gravity
            if pushed:
                data.xfrc_applied[self._chassis, :3] = 0.0
        rig.refresh(model, data)
        read = self._check(rig.read(data), tau, delta_cmd)
        theta = unwrap_next(self._state.theta, read.yaw)
        return read.x, read.y, theta, read.v, read.omega, read.delta, read.v_lateral

    def _physics(self, n: int) -> None:
        """``n`` physics steps: MuJoCo's ``mj_step``, or the slip tires' substeps (tire forces each)."""
        if self.tires is None:
            mujoco.mj_step(self.model, self.data, nstep=n)
        else:
            self.tires.step(self.model, n)

    def _check(self, read: CarReadout, tau: float, delta_cmd: float) -> CarReadout:
        """``read``, unless the simulation diverged (MuJoCo's warnings, a non-finite or absurd state).

        Raises:
            PhysicsDivergenceError: naming the time, the inputs and the variant.
        """
        if self._divergence_warnings() != self._warning_count or implausible(read):
            raise PhysicsDivergenceError(
                f"plant {self.name} ({self.vehicle.name}) diverged at t={max(self._time(), self._clock):.4f} s "
                f"(tau={tau}, delta_cmd={delta_cmd}, variant={self.settings.to_dict()}); "
                "the simulation is unstable: use a smaller timestep or milder motor constants"
            )
        return read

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

"""The car's joints, actuators and sensors in a compiled Nigel model, resolved by name once (``CarRig``).

``CarRig`` places the car, applies inputs and reads its state through named accessors, on any ``MjData``
of the model, so the MuJoCo plant and the dm_control environment share one implementation and nothing
else indexes ``sensordata`` or ``qpos``. ``read`` returns a ``CarReadout`` with named, unit-bearing fields.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import mujoco
import numpy as np

from testbed.errors import ConfigError


@dataclasses.dataclass(frozen=True, slots=True)
class CarReadout:
    """The car's sensors at the rear-axle point, read at one instant.

    Attributes:
        x, y: position in the world frame, m.
        yaw: heading, counter-clockwise positive, wrapped to (-pi, pi], rad.
        v: forward velocity in the body frame, m/s.
        v_lateral: leftward velocity in the body frame, m/s.
        omega: body yaw rate, rad/s.
        delta: bicycle-equivalent steering angle, > 0 turns left, rad.
    """

    x: float
    y: float
    yaw: float
    v: float
    v_lateral: float
    omega: float
    delta: float


def steering_rate_command(delta_cmd: float, target: float, period: float) -> float:
    """Servo-rate ``ctrl`` that moves the servo target to ``delta_cmd`` within one control period.

    The ``steering_servo`` actuator integrates its ``ctrl`` (a rate, rad/s) into its target angle, and
    MuJoCo clamps the rate to the slew limit (ctrlrange) and the target to the steering range
    (actrange). So the target ramps at the slew limit until it reaches the command, exactly.

    Args:
        delta_cmd: commanded bicycle-equivalent angle, rad.
        target: the servo's current target angle (``data.act``), rad.
        period: control period, s.

    Returns:
        the rate to write to ``ctrl``, rad/s (MuJoCo applies the limits).
    """
    return (delta_cmd - target) / period


def _readout(
    x: float, y: float, qw: float, qx: float, qy: float, qz: float, v: float, v_lat: float, omega: float, delta: float
) -> CarReadout:
    """The readout of the rig's sensor values (``CarRig._index`` order)."""
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return CarReadout(x=x, y=y, yaw=yaw, v=v, v_lateral=v_lat, omega=omega, delta=delta)


def _servo_limits(model: mujoco.MjModel, actuator: int) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """(rate range, target range) of the steering servo as MuJoCo applies them (infinite where not limited);
    None unless it is a one-state integrator actuator (what ``CarRig.steering_schedule`` models)."""
    if model.actuator_dyntype[actuator] != mujoco.mjtDyn.mjDYN_INTEGRATOR or model.actuator_actnum[actuator] != 1:
        return None
    unlimited = (-math.inf, math.inf)
    clamp_off = model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL
    clamped = model.actuator_ctrllimited[actuator] and not clamp_off
    rate = model.actuator_ctrlrange[actuator] if clamped else unlimited
    target = model.actuator_actrange[actuator] if model.actuator_actlimited[actuator] else unlimited
    return (float(rate[0]), float(rate[1])), (float(target[0]), float(target[1]))


_JOINTS = (
    "chassis_free",
    "steer",
    "knuckle_left",
    "knuckle_right",
    "rear_left_spin",
    "rear_right_spin",
    "front_left_spin",
    "front_right_spin",
)
_WHEEL_JOINTS = {  # spin joint: the body whose position is the wheel centre's in the car's frame, knuckle (None: rear)
    "rear_left_spin": ("rear_left_wheel", None),
    "rear_right_spin": ("rear_right_wheel", None),
    "front_left_spin": ("front_left_knuckle", "left"),
    "front_right_spin": ("front_right_knuckle", "right"),
}


class CarRig:
    """The car's joints, actuators and sensors in a compiled model, resolved by name once.

    It places the car (``place``), applies inputs (``apply``) and reads the state (``read``) on any
    ``MjData`` of the model, so the plant and the dm_control environment share one implementation.

    Args:
        model: a compiled Nigel model (from ``load_model``).
    """

    def __init__(self, model: mujoco.MjModel):
        def find(kind: mujoco.mjtObj, name: str) -> int:
            index = mujoco.mj_name2id(model, kind, name)
            if index < 0:
                raise ConfigError(f"model has no {kind.name[6:].lower()} named {name!r}")
            return index

        def adr(name: str) -> int:
            return int(model.sensor_adr[find(mujoco.mjtObj.mjOBJ_SENSOR, name)])

        pos, quat, vel, gyro = adr("rear_axle_pos"), adr("rear_axle_quat"), adr("rear_axle_vel"), adr("rear_axle_gyro")
        # x, y, qw, qx, qy, qz, v_forward, v_lateral, yaw rate, delta
        self._index = np.array(
            [pos, pos + 1, quat, quat + 1, quat + 2, quat + 3, vel, vel + 1, gyro + 2, adr("steer_angle")]
        )
        self._knuckle_index = np.array([adr("knuckle_left_angle"), adr("knuckle_right_angle")])
        self.throttle_ctrl = find(mujoco.mjtObj.mjOBJ_ACTUATOR, "drive_motor")
        self.steer_ctrl = find(mujoco.mjtObj.mjOBJ_ACTUATOR, "steering_servo")
        self.steer_act = int(model.actuator_actadr[self.steer_ctrl])
        self._servo_limits = _servo_limits(model, self.steer_ctrl)
        joints = {n: find(mujoco.mjtObj.mjOBJ_JOINT, n) for n in _JOINTS}
        self._qpos = {n: int(model.jnt_qposadr[j]) for n, j in joints.items()}
        self._dof = {n: int(model.jnt_dofadr[j]) for n, j in joints.items()}
        self._knuckle_poly = {
            side: model.eq_data[find(mujoco.mjtObj.mjOBJ_EQUALITY, f"ackermann_{side}")][:5].copy()
            for side in ("left", "right")
        }
        self._wheels = {
            joint: (*(float(c) for c in model.body_pos[find(mujoco.mjtObj.mjOBJ_BODY, body)][:2]), side)
            for joint, (body, side) in _WHEEL_JOINTS.items()
        }
        self.wheelbase = float(model.body_pos[find(mujoco.mjtObj.mjOBJ_BODY, "steering_link")][0])
        self.wheel_radius = float(model.geom_size[find(mujoco.mjtObj.mjOBJ_GEOM, "rear_left_tire")][0])
        self.rest_height, self.rest_tilt = self._settle(model)

    def _settle(self, model: mujoco.MjModel) -> tuple[float, np.ndarray]:
        """Let the car come to rest on the floor once; its ride height and tilt are the reset pose."""
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        mujoco.mj_step(model, data, nstep=round(2.0 / model.opt.timestep))
        free = self._qpos["chassis_free"]
        quat = data.qpos[free + 3 : free + 7].copy()
        return float(data.qpos[free + 2]), quat / np.linalg.norm(quat)

    def knuckle_angles_for(self, delta: float) -> tuple[float, float]:
        """(left, right) knuckle angles the Ackermann equalities prescribe for ``delta``, rad."""
        left, right = (float(np.polynomial.polynomial.polyval(delta, self._knuckle_poly[s])) for s in ("left", "right"))
        return left, right

    def place(
        self, model: mujoco.MjModel, data: mujoco.MjData, *, x: float, y: float, theta: float, v: float, delta: float
    ) -> None:
        """Reset ``data`` with the car at rest height at pose (x, y, theta) [m, m, rad], rolling forward
        at ``v`` [m/s] on the kinematic circle of steering angle ``delta`` [rad] (servo target included)."""
        mujoco.mj_resetData(model, data)
        free = self._qpos["chassis_free"]
        data.qpos[free : free + 3] = (x, y, self.rest_height)
        yaw = np.array([math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)])
        quat = np.empty(4)
        mujoco.mju_mulQuat(quat, yaw, self.rest_tilt)
        data.qpos[free + 3 : free + 7] = quat
        omega = v * math.tan(delta) / self.wheelbase
        dof = self._dof["chassis_free"]
        data.qvel[dof : dof + 3] = (v * math.cos(theta), v * math.sin(theta), 0.0)  # world frame
        data.qvel[dof + 3 : dof + 6] = (0.0, 0.0, omega)  # body frame

        data.qpos[self._qpos["steer"]] = delta
        data.act[self.steer_act] = delta
        knuckle = dict(zip(("left", "right"), self.knuckle_angles_for(delta), strict=True))
        data.qpos[self._qpos["knuckle_left"]] = knuckle["left"]
        data.qpos[self._qpos["knuckle_right"]] = knuckle["right"]
        for joint, (wx, wy, side) in self._wheels.items():
            heading = 0.0 if side is None else knuckle[side]
            rolling = (v - omega * wy) * math.cos(heading) + omega * wx * math.sin(heading)
            data.qvel[self._dof[joint]] = rolling / self.wheel_radius
        mujoco.mj_forward(model, data)

    def apply(self, data: mujoco.MjData, tau: float, delta_cmd: float, period: float) -> None:
        """Write throttle ``tau`` and the servo rate that slews toward ``delta_cmd`` within ``period`` s."""
        data.ctrl[self.throttle_ctrl] = tau
        data.ctrl[self.steer_ctrl] = steering_rate_command(delta_cmd, data.act[self.steer_act], period)

    def steering_schedule(
        self, delta_cmds: Sequence[float], target: float, period: float, substeps: int, timestep: float
    ) -> tuple[list[float], list[float]]:
        """The steering ``ctrl`` that ``apply`` writes in each of consecutive control periods under the commands
        ``delta_cmds`` [rad], and the servo target at the start of each, without stepping the physics.

        The servo's target depends on the commands alone: each period ``apply`` writes
        ``steering_rate_command(delta_cmd, target, period)``, and each of the ``substeps`` physics steps of
        ``timestep`` s integrates it as MuJoCo integrates an integrator actuator (``mj_nextActivation``: the
        rate clamped to ``ctrlrange``, ``target + rate * timestep``, clamped to ``actrange``) in the same
        floating-point operations, which give MuJoCo's values bit for bit (``tests/test_rollout.py`` checks it,
        and ``testbed.plants.rollout`` checks every batched run against the targets MuJoCo integrated).

        Args:
            delta_cmds: steering commands, one per period, already clipped to the steering range, rad.
            target: the servo target (``data.act``) at the start of the first period, rad.
            period: control period, s.
            substeps: physics steps per period.
            timestep: the model's physics timestep (``model.opt.timestep``), s.

        Returns:
            (rates, targets): the ``ctrl`` of each period, rad/s (before MuJoCo's clamp), and the target at the
            start of each period and after the last, rad (one more than ``delta_cmds``).

        Raises:
            ConfigError: the model's servo is not a one-state integrator actuator.
        """
        if self._servo_limits is None:
            raise ConfigError("actuator 'steering_servo' must be an integrator (dyntype='integrator') with one state")
        (low, high), (act_low, act_high) = self._servo_limits
        rates, targets = [], [float(target)]
        a = float(target)
        for delta_cmd in delta_cmds:
            rate = steering_rate_command(delta_cmd, a, period)
            rates.append(rate)
            clamped = min(max(rate, low), high)
            for _ in range(substeps):
                a = min(max(a + clamped * timestep, act_low), act_high)
            targets.append(a)
        return rates, targets

    @staticmethod
    def refresh(model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Recompute position- and velocity-stage quantities and sensors for the current state.

        ``mj_step`` evaluates the sensors before it integrates, so after it ``sensordata`` lags the state
        by one timestep; this brings them up to date at about a third of the cost of a step.
        """
        mujoco.mj_fwdPosition(model, data)
        mujoco.mj_sensorPos(model, data)
        mujoco.mj_fwdVelocity(model, data)
        mujoco.mj_sensorVel(model, data)

    def read(self, data: mujoco.MjData) -> CarReadout:
        """The rear-axle point's pose, velocities and the steering angle, from the sensors of ``data``."""
        return _readout(*data.sensordata[self._index].tolist())

    def readouts(self, sensordata: np.ndarray) -> list[CarReadout]:
        """``read`` of each row of ``sensordata``, shape ``(m, nsensordata)`` (e.g. what ``mujoco.rollout``
        returns), computed as ``read`` computes it, bit for bit."""
        return [_readout(*row) for row in sensordata[:, self._index].tolist()]

    def knuckles(self, data: mujoco.MjData) -> tuple[float, float]:
        """(left, right) knuckle angles, rad."""
        left, right = data.sensordata[self._knuckle_index].tolist()
        return left, right

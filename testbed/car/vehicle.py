"""The Nigel car's published figures (DESIGN.md §2) and the exact kinematics built on them.

These numbers are the targets the MuJoCo model is calibrated to and the parameters of the analytic
plants; they are facts about the vehicle, not settings of the testbed.
"""

from __future__ import annotations

import numpy as np

WHEELBASE_M = 0.1415
"""Wheelbase L (rear-axle to front-axle distance), m."""
TRACK_M = 0.153
"""Track width W (distance between left and right wheel centres), m."""
WHEEL_RADIUS_M = 0.0325
"""Wheel radius, m."""
MASS_KG = 2.68
"""Mass of the whole car, kg."""
YAW_INERTIA_KGM2 = 0.0194
"""Yaw inertia about the centre of gravity, kg m^2."""
CG_TO_FRONT_AXLE_M = 0.0623
"""Distance from the centre of gravity to the front axle (l_f), m."""
CG_TO_REAR_AXLE_M = WHEELBASE_M - CG_TO_FRONT_AXLE_M
"""Distance from the centre of gravity to the rear axle (l_r = L - l_f = 0.0792 m; §2 rounds to 0.0793)."""
CORNERING_STIFFNESS_NPRAD = 22.48
"""Cornering stiffness per axle, N/rad (Nigel system-identification README)."""
FRICTION_MU = 0.4
"""Tire-ground friction coefficient measured on the real car (polished concrete)."""
STEER_MAX_RAD = 0.5236
"""Bicycle-equivalent steering range: delta in [-STEER_MAX_RAD, STEER_MAX_RAD], rad."""
STEER_SLEW_RADPS = 5.51
"""Steering slew-rate limit, rad/s."""
THROTTLE_MAX = 1.0
"""Normalized throttle range: tau in [-1, 1]."""

SPEED_TABLE_TAU = np.round(np.arange(1, 11) / 10, 1)
"""Throttle values of the steady-state speed table, shape ``(10,)``, [-]."""
SPEED_TABLE_MPS = np.array([0.02867, 0.05685, 0.08457, 0.11185, 0.13871, 0.16516, 0.19122, 0.21688, 0.24215, 0.26703])
"""Steady-state speed on flat ground v_ss(tau) for ``SPEED_TABLE_TAU``, shape ``(10,)``, m/s."""
SPEED_TABLE_MPS.flags.writeable = False
SPEED_TABLE_TAU.flags.writeable = False


def ackermann_angles(delta: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Exact Ackermann wheel angles for a bicycle-equivalent steering angle.

    delta_L = atan(2L tan(delta) / (2L - W tan(delta))),
    delta_R = atan(2L tan(delta) / (2L + W tan(delta))); delta > 0 turns left, so the left (inner)
    wheel turns more.

    Args:
        delta: bicycle-equivalent steering angle, any shape, rad, |delta| < pi/2.

    Returns:
        (delta_left, delta_right), each the shape of ``delta``, rad.
    """
    t = np.tan(np.asarray(delta, dtype=float))
    two_l = 2.0 * WHEELBASE_M
    left = np.arctan2(two_l * t, two_l - TRACK_M * t)
    right = np.arctan2(two_l * t, two_l + TRACK_M * t)
    return left, right


def kinematic_radius(delta: float, wheelbase: float = WHEELBASE_M) -> float:
    """Turning radius of the rear-axle centre of a kinematic bicycle, L / tan(delta), m."""
    return wheelbase / np.tan(abs(delta))


class SpeedMap:
    """Monotone map between throttle tau and steady-state speed v_ss(tau).

    Piecewise-linear through (0, 0) and the given points, odd-symmetric for reverse
    (v_ss(-tau) = -v_ss(tau)), extrapolated linearly past the last point.

    Args:
        tau: throttle values, shape ``(n,)``, strictly increasing, in (0, 1].
        v_mps: steady-state speeds for ``tau``, shape ``(n,)``, strictly increasing and positive, m/s.

    Raises:
        ValueError: if the points are not strictly increasing and positive.
    """

    def __init__(self, tau: np.ndarray = SPEED_TABLE_TAU, v_mps: np.ndarray = SPEED_TABLE_MPS):
        tau = np.asarray(tau, dtype=float)
        v_mps = np.asarray(v_mps, dtype=float)
        if tau.ndim != 1 or tau.shape != v_mps.shape or tau.size < 1:
            raise ValueError(f"speed map: tau and v_mps must be 1-D of equal length, got {tau.shape} and {v_mps.shape}")
        if not (np.all(np.diff(tau) > 0) and tau[0] > 0 and np.all(np.diff(v_mps) > 0) and v_mps[0] > 0):
            raise ValueError("speed map: tau and v_mps must be positive and strictly increasing")
        self.tau = np.concatenate([[0.0], tau])
        self.v_mps = np.concatenate([[0.0], v_mps])

    def speed(self, tau: np.ndarray | float) -> np.ndarray:
        """Steady-state speed for throttle ``tau`` (any shape), m/s."""
        tau = np.asarray(tau, dtype=float)
        a = np.abs(tau)
        v = np.interp(a, self.tau, self.v_mps)
        slope = (self.v_mps[-1] - self.v_mps[-2]) / (self.tau[-1] - self.tau[-2])
        v = np.where(a > self.tau[-1], self.v_mps[-1] + slope * (a - self.tau[-1]), v)
        return np.sign(tau) * v

    def throttle(self, v_mps: np.ndarray | float) -> np.ndarray:
        """Throttle whose steady-state speed is ``v_mps`` (any shape), the inverse of ``speed``."""
        v_mps = np.asarray(v_mps, dtype=float)
        a = np.abs(v_mps)
        tau = np.interp(a, self.v_mps, self.tau)
        slope = (self.tau[-1] - self.tau[-2]) / (self.v_mps[-1] - self.v_mps[-2])
        tau = np.where(a > self.v_mps[-1], self.tau[-1] + slope * (a - self.v_mps[-1]), tau)
        return np.sign(v_mps) * tau

    def to_dict(self) -> dict[str, list[float]]:
        """The map's points (without the origin), JSON-ready."""
        return {"tau": self.tau[1:].tolist(), "v_mps": self.v_mps[1:].tolist()}

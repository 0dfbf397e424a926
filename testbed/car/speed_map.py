"""The monotone map between a throttle car's throttle and its steady-state speed (``SpeedMap``)."""

from __future__ import annotations

import numpy as np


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

    def __init__(self, tau: np.ndarray, v_mps: np.ndarray):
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
        return _odd_linear(tau, self.tau, self.v_mps)

    def throttle(self, v_mps: np.ndarray | float) -> np.ndarray:
        """Throttle whose steady-state speed is ``v_mps`` (any shape), the inverse of ``speed``."""
        return _odd_linear(v_mps, self.v_mps, self.tau)

    def to_dict(self) -> dict[str, list[float]]:
        """The map's points (without the origin), JSON-ready."""
        return {"tau": self.tau[1:].tolist(), "v_mps": self.v_mps[1:].tolist()}


def _odd_linear(x: np.ndarray | float, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """The piecewise-linear map through (``xs``, ``ys``) (from the origin, increasing) at |x|, extrapolated along
    its last segment past ``xs[-1]``, with the sign of x."""
    x = np.asarray(x, dtype=float)
    a = np.abs(x)
    y = np.interp(a, xs, ys)
    slope = (ys[-1] - ys[-2]) / (xs[-1] - xs[-2])
    y = np.where(a > xs[-1], ys[-1] + slope * (a - xs[-1]), y)
    return np.sign(x) * y

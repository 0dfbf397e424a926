"""Disturbances on the car: band-limited force gusts on the chassis and a constant road slope.

Each gust component (longitudinal, lateral: body x and y) is a first-order low-pass of white noise with
standard deviation ``std`` and corner frequency ``f_c``, the exact discretization of an Ornstein-Uhlenbeck
process: F_k+1 = a F_k + std sqrt(1 - a^2) e_k, a = exp(-2 pi f_c dt), started from its stationary law, held
over each control period. The plants apply the force and the road's slope (``Plant.advance``).
"""

from __future__ import annotations

import math

import numpy as np

from testbed.realism.profile import DisturbanceSettings


class Gusts:
    """The gust forces of one run (module docstring).

    Args:
        settings: the profile's disturbance section.
        rng: where the noise comes from (the run's generator).
    """

    def __init__(self, settings: DisturbanceSettings, rng: np.random.Generator):
        self._std = np.array([settings.longitudinal_force_std_n, settings.lateral_force_std_n])
        self._omega = math.tau * settings.bandwidth_hz
        self._rng = rng
        self._force = np.zeros(2)
        self.active = bool(settings.gusts)

    def reset(self) -> None:
        """Draw the first force from the stationary law."""
        if self.active:
            self._force = self._std * self._rng.standard_normal(2)

    def advance(self, dt: float) -> tuple[float, float]:
        """The (longitudinal, lateral) body-frame force over the next ``dt`` s, N."""
        if not self.active:
            return 0.0, 0.0
        force = self._force
        a = math.exp(-self._omega * dt)
        self._force = a * force + self._std * math.sqrt(1.0 - a * a) * self._rng.standard_normal(2)
        return float(force[0]), float(force[1])

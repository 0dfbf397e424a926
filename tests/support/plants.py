"""Driving a plant by hand: constant inputs and a loop that steps through them."""

from __future__ import annotations

import numpy as np

from testbed import Plant


def drive(plant: Plant, inputs: np.ndarray) -> np.ndarray:
    """Step ``plant`` through ``inputs`` (shape ``(n, 2)``: tau, delta_cmd); states shape ``(n, 6)``."""
    return np.array([plant.step(tau, delta).as_array() for tau, delta in inputs])


def constant(tau: float, delta: float, seconds: float, rate_hz: float = 30.0) -> np.ndarray:
    """Constant inputs for ``seconds`` at ``rate_hz``, shape ``(n, 2)``."""
    return np.tile([tau, delta], (round(seconds * rate_hz), 1))

"""Shared fixtures and helpers for the test suite."""

from __future__ import annotations

import numpy as np
import pytest

from testbed import MujocoPlant, Plant


def drive(plant: Plant, inputs: np.ndarray) -> np.ndarray:
    """Step ``plant`` through ``inputs`` (shape ``(n, 2)``: tau, delta_cmd); states shape ``(n, 6)``."""
    return np.array([plant.step(tau, delta).as_array() for tau, delta in inputs])


def constant(tau: float, delta: float, seconds: float, rate_hz: float = 30.0) -> np.ndarray:
    """Constant inputs for ``seconds`` at ``rate_hz``, shape ``(n, 2)``."""
    return np.tile([tau, delta], (round(seconds * rate_hz), 1))


@pytest.fixture(scope="module")
def nigel() -> MujocoPlant:
    """The default MuJoCo plant (reset it before use)."""
    return MujocoPlant()

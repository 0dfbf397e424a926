"""The campaign overview's axes: a steady speed or yaw rate is drawn flat on an axis at least ``Y_FLOORS`` wide,
centred on it (a straight run's yaw rate of float noise, +-4e-14 rad/s, is not magnified to fill the plot), and a
signal that varies more keeps the range matplotlib gives it."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.outputs.figures import Y_FLOORS, overview_figure

N = 90


def run(run_id: str, maneuver: str, v: np.ndarray, omega: np.ndarray) -> Trajectory:
    t = np.arange(N) / 30.0
    x = np.cumsum(v) / 30.0
    states = np.column_stack([x, np.zeros(N), np.zeros(N), v, omega, np.zeros(N)])
    return Trajectory(t, states, np.full((N, 2), [0.4, 0.0]), {"run_id": run_id, "maneuver": maneuver})


def test_steady_signals_get_at_least_the_floor_centred_on_them() -> None:
    noise = 4e-14 * np.sin(np.arange(N))
    straight = run("straight_tau0.4", "straight", np.full(N, 0.15) + 1e-9 * noise, noise)
    figure = overview_figure(Dataset((straight,)))
    _, speed, yaw = figure.axes[:3]
    for ax, floor, centre in ((speed, Y_FLOORS["v"], 0.15), (yaw, Y_FLOORS["omega"], 0.0)):
        low, high = ax.get_ylim()
        assert high - low == pytest.approx(floor), ax.get_ylabel()
        assert 0.5 * (low + high) == pytest.approx(centre, abs=1e-9), ax.get_ylabel()
    assert Y_FLOORS["omega"] >= 0.1, "at least +-0.05 rad/s"


def test_signals_that_vary_keep_their_own_range() -> None:
    turning = run("skidpad", "skidpad", np.linspace(0.0, 0.25, N), np.linspace(0.0, 0.6, N))
    _, speed, yaw = overview_figure(Dataset((turning,))).axes[:3]
    for ax, (low, high) in ((speed, (0.0, 0.25)), (yaw, (0.0, 0.6))):
        shown = ax.get_ylim()
        assert shown[0] <= low and shown[1] >= high
        assert shown[1] - shown[0] < 1.3 * (high - low), "not widened"

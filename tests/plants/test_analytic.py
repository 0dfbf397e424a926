"""The kinematic-bicycle plant against closed-form solutions of its own equations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed import BicycleSettings, ConfigError, KinematicBicyclePlant
from testbed.car import vehicle
from testbed.plants.calibration import fit_circle
from testbed.plants.kinematic import bicycle_rollout
from tests.support.plants import constant, drive


def test_speed_follows_first_order_lag_to_the_speed_map() -> None:
    plant = KinematicBicyclePlant()
    states = drive(plant, constant(0.7, 0.0, 1.0))
    t = np.arange(1, 31) / 30.0
    v_ss = vehicle.SPEED_TABLE_MPS[6]
    np.testing.assert_allclose(states[:, 3], v_ss * (1 - np.exp(-t / 0.1)), rtol=1e-12)
    # straight line: x is the integral of v
    x_exact = v_ss * (t - 0.1 * (1 - np.exp(-t / 0.1)))
    np.testing.assert_allclose(states[:, 0], x_exact, rtol=1e-7)  # RK4, 10 substeps


@pytest.mark.parametrize("delta", [0.1047, -0.3142, 0.5236])
def test_skidpad_radius_is_exactly_l_over_tan_delta(delta: float) -> None:
    plant = KinematicBicyclePlant()
    plant.reset(v=0.1, delta=delta)
    states = drive(plant, constant(float(vehicle.NIGEL.speed_map().throttle(0.1)), delta, 20.0))
    assert fit_circle(states[:, :2]) == pytest.approx(vehicle.kinematic_radius(delta), rel=1e-7)
    assert states[-1, 4] == pytest.approx(0.1 * math.tan(delta) / vehicle.WHEELBASE_M, rel=1e-9)


def test_steering_ramps_at_the_slew_rate() -> None:
    plant = KinematicBicyclePlant()
    deltas = drive(plant, constant(0.0, 0.5, 0.2))[:, 5]
    expected = np.minimum(np.arange(1, 7) * vehicle.STEER_SLEW_RADPS / 30, 0.5)
    np.testing.assert_allclose(deltas, expected, atol=1e-12)


def test_speed_map_round_trips_and_is_odd() -> None:
    speed_map = vehicle.NIGEL.speed_map()
    tau = np.linspace(-1.2, 1.2, 49)
    np.testing.assert_allclose(speed_map.throttle(speed_map.speed(tau)), tau, atol=1e-12)
    np.testing.assert_allclose(speed_map.speed(vehicle.SPEED_TABLE_TAU), vehicle.SPEED_TABLE_MPS)
    np.testing.assert_allclose(speed_map.speed(-tau), -speed_map.speed(tau))


def test_bad_settings_are_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="speed_lag_s"):
        BicycleSettings(speed_lag_s=0.0)
    with pytest.raises(ConfigError, match="speed_map"):
        BicycleSettings(speed_map_mps=(0.1, 0.05, *vehicle.SPEED_TABLE_MPS[2:]))


def test_batch_rollout_equals_the_plant_step_by_step() -> None:
    """The vectorized rollout used for prediction against the plant, run by run."""
    rng = np.random.default_rng(4)
    settings = BicycleSettings(speed_lag_s=0.15)
    initial = np.column_stack([rng.normal(size=(6, 3)), rng.uniform(0, 0.2, 6), rng.uniform(-0.5, 0.5, 6)])
    inputs = np.stack([np.column_stack([rng.uniform(-1.2, 1.2, 40), rng.uniform(-0.7, 0.7, 40)]) for _ in range(6)])
    batch = bicycle_rollout(initial, inputs, settings)
    for w in range(6):
        plant = KinematicBicyclePlant(settings)
        x, y, theta, v, delta = initial[w]
        plant.reset(x=x, y=y, theta=theta, v=v, delta=delta)
        states = drive(plant, inputs[w])[:, [0, 1, 2, 3, 5]]
        np.testing.assert_allclose(batch[w, 1:], states, rtol=1e-12, atol=1e-12)


def test_float_rk4_of_the_pose_has_the_bits_of_the_generic_rk4_step() -> None:
    """The plant's float RK4 (``_pose_rk4``) against ``rk4_step`` on arrays, the slow reference it replaced: the
    same IEEE operations in the same order, so equal to the last bit, over lags, ramps and slews."""
    from testbed.plants.base import rk4_step
    from testbed.plants.kinematic import _closed_form, _pose_rk4

    rng = np.random.default_rng(7)
    for _ in range(200):
        v0, target = rng.uniform(-2, 2, 2)
        d0, d_cmd = rng.uniform(-0.5, 0.5, 2)
        accel = rng.choice([math.inf, rng.uniform(0.5, 5)])
        speed, steer = _closed_form(v0, d0, target, d_cmd, rng.uniform(0.05, 0.3), 5.51, accel)
        inv_l, h, n = 1 / 0.1415, rng.choice([1 / 300, 1 / 600, 0.004]), int(rng.integers(1, 12))
        pose = tuple(rng.normal(size=3))

        def rates(s: float, p: np.ndarray, speed=speed, steer=steer, inv_l=inv_l) -> np.ndarray:
            v = speed(s)
            return np.array([v * math.cos(p[2]), v * math.sin(p[2]), v * math.tan(steer(s)) * inv_l])

        slow = np.array(pose)
        for k in range(n):
            slow = rk4_step(rates, k * h, slow, h)
        assert _pose_rk4(speed, steer, inv_l, pose, h, n) == tuple(slow.tolist())

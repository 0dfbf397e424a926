"""The state estimator: the EKF equals a textbook Kalman filter on linear systems, its bicycle model is the
plant's, its Jacobian is the derivative of that model, and on a simulated run it beats the raw sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.angles import wrap_angle
from testbed.errors import ConfigError, InputError
from testbed.plants.kinematic import BicycleSettings, KinematicBicyclePlant
from testbed.realism.estimator import BicycleEKF, EKFSettings, ExtendedKalmanFilter

ALL_STD = {"x": 0.02, "y": 0.02, "theta": 0.05, "v": 0.02, "omega": 0.02, "delta": 0.01}


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    m = rng.normal(size=(n, n))
    return m @ m.T + n * np.eye(n)


def test_linear_ekf_equals_the_textbook_kalman_filter() -> None:
    rng = np.random.default_rng(0)
    A = 0.9 * np.linalg.qr(rng.normal(size=(3, 3)))[0] + 0.05 * rng.normal(size=(3, 3))
    H = rng.normal(size=(2, 3))
    Q, R = 0.01 * _random_spd(rng, 3), 0.1 * _random_spd(rng, 2)
    x0, P0 = rng.normal(size=3), _random_spd(rng, 3)
    given = (x0.copy(), P0.copy())
    ekf = ExtendedKalmanFilter(x0, P0)
    x, P = x0.copy(), P0.copy()
    truth = rng.normal(size=3)
    for _ in range(50):
        truth = A @ truth + rng.multivariate_normal(np.zeros(3), Q)
        z = H @ truth + rng.multivariate_normal(np.zeros(2), R)
        # textbook: predict, then the standard-form update with an explicit inverse
        x, P = A @ x, A @ P @ A.T + Q
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        x, P = x + K @ (z - H @ x), (np.eye(3) - K @ H) @ P
        prior = ekf.x
        ekf.predict(A @ prior, A, Q)
        ekf.update(z - H @ ekf.x, H, R)
        np.testing.assert_allclose(ekf.x, x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(ekf.P, P, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(ekf.P, ekf.P.T)
        assert np.all(np.linalg.eigvalsh(ekf.P) > 0)
    np.testing.assert_array_equal(x0, given[0])  # the caller's arrays are not modified
    np.testing.assert_array_equal(P0, given[1])


def test_process_model_is_the_kinematic_plant() -> None:
    """Predicting over the plant's control period with its substeps reproduces its steps, saturation included."""
    plant = KinematicBicyclePlant()
    start = {"x": 0.1, "y": -0.2, "theta": 0.3, "v": 0.05, "delta": 0.1}
    plant.reset(**start)
    ekf = BicycleEKF(measurement_std={}, settings=EKFSettings(substeps=plant.settings.substeps))
    ekf.reset(np.array(list(start.values())))
    t = np.arange(120) / 30.0
    tau = 0.3 + 0.9 * np.sin(0.7 * t)  # exceeds 1 and goes negative
    delta_cmd = 0.7 * np.sin(1.3 * t) * (t > 0.5)  # exceeds the steering range; starts held
    for u, d in zip(tau, delta_cmd, strict=True):
        truth = plant.step(u, d).as_array()
        ekf.predict(u, d, plant.control_period)
        np.testing.assert_allclose(ekf.estimate(), truth, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("state", "tau", "delta_cmd", "dt"),
    [
        ((0.1, -0.2, 0.4, 0.15, 0.1), 0.7, 0.5, 1 / 30),  # steering ramps through the whole step
        ((0.0, 0.3, -2.0, 0.2, -0.1), 0.9, -0.05, 1 / 30),  # ramp ends within the step
        ((0.5, 0.5, 3.5, 0.1, 0.2), -0.4, 0.2, 1 / 30),  # steering held, braking to reverse
        ((0.0, 0.0, 1.0, 0.25, 0.3), 0.6, -0.5, 0.25),  # a long step: the ramp is most of it
    ],
)
def test_jacobian_is_the_derivative_of_the_process_map(state, tau, delta_cmd, dt) -> None:
    ekf = BicycleEKF(measurement_std={})
    s0 = np.array(state)
    _, F = ekf.transition(s0, tau, delta_cmd, dt)
    eps = 1e-6
    numeric = np.empty((5, 5))
    for j in range(5):
        step = eps * np.eye(5)[j]
        plus, _ = ekf.transition(s0 + step, tau, delta_cmd, dt)
        minus, _ = ekf.transition(s0 - step, tau, delta_cmd, dt)
        numeric[:, j] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(F, numeric, rtol=0, atol=1e-7)


def test_filter_beats_the_raw_sensors_on_a_slalom() -> None:
    """60 s of slalom on the plant; pose at 10 Hz, speed and yaw rate at 30 Hz, all noisy."""
    rng = np.random.default_rng(1)
    std = {"x": 0.02, "y": 0.02, "theta": 0.05, "v": 0.02, "omega": 0.02}
    plant = KinematicBicyclePlant()
    plant.reset()
    ekf = BicycleEKF(measurement_std=std)
    ekf.reset(np.zeros(5))
    errors, raw = [], []
    for k in range(1800):
        u = (0.6, 0.3 * math.sin(k / 30.0))
        truth = plant.step(*u).as_array()
        ekf.predict(*u, plant.control_period)
        channels = ("x", "y", "theta", "v", "omega") if k % 3 == 2 else ("v", "omega")
        index = {"x": 0, "y": 1, "theta": 2, "v": 3, "omega": 4}
        z = {c: truth[index[c]] + std[c] * rng.normal() for c in channels}
        if "x" in z:
            raw.append([z["x"] - truth[0], z["y"] - truth[1], z["theta"] - truth[2]])
        ekf.update(z)
        errors.append(ekf.estimate()[:3] - truth[:3])
    errors, raw = np.array(errors), np.array(raw)
    position_rmse = math.sqrt(np.mean(np.sum(errors[:, :2] ** 2, axis=1)))
    raw_position_rmse = math.sqrt(np.mean(np.sum(raw[:, :2] ** 2, axis=1)))
    heading_rmse = math.sqrt(np.mean(errors[:, 2] ** 2))
    raw_heading_rmse = math.sqrt(np.mean(raw[:, 2] ** 2))
    assert position_rmse < 0.6 * raw_position_rmse
    assert heading_rmse < raw_heading_rmse


def test_update_linearizes_the_measurements_at_the_mean() -> None:
    """An update on every channel is the generic EKF update with H the finite-difference Jacobian of h(s)."""
    ekf = BicycleEKF(measurement_std=ALL_STD)
    s = np.array([0.3, -0.1, 2.0, 0.18, -0.25])
    ekf.reset(s)
    ekf.predict(0.7, -0.3, 0.1)
    mean, probe = ekf.state, ekf.copy()
    h = ekf.estimate()
    H = np.empty((6, 5))
    for j in range(5):
        step = 1e-6 * np.eye(5)[j]
        probe.reset(mean + step)
        plus = probe.estimate()
        probe.reset(mean - step)
        H[:, j] = (plus - probe.estimate()) / 2e-6
    z = h + np.array([0.01, -0.02, 0.04, 0.01, -0.03, 0.005])
    reference = ExtendedKalmanFilter(mean, ekf.covariance)
    reference.update(z - h, H, np.diag([ALL_STD[c] ** 2 for c in ("x", "y", "theta", "v", "omega", "delta")]))
    ekf.update(dict(zip(("x", "y", "theta", "v", "omega", "delta"), z, strict=True)))
    np.testing.assert_allclose(ekf.state, reference.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ekf.covariance, reference.P, rtol=0, atol=1e-9)


def test_heading_measurement_counts_modulo_a_turn() -> None:
    ekf = BicycleEKF(measurement_std={"theta": 0.05, "omega": 0.02})
    ekf.reset(np.array([0.2, 0.1, 7.0, 0.15, 0.2]))  # unwrapped: more than a turn
    ekf.predict(0.5, 0.2, 1 / 30)
    theta = 7.0 + 0.03
    updates = []
    for z in (theta, theta + math.tau, theta - 2 * math.tau, float(wrap_angle(theta))):
        other = ekf.copy()
        other.update({"theta": z, "omega": 0.2})
        updates.append((other.state, other.covariance))
    for state, covariance in updates[1:]:
        np.testing.assert_allclose(state, updates[0][0], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(covariance, updates[0][1])
    assert 6.9 < updates[0][0][2] < 7.2  # the estimate stays unwrapped


def test_estimate_heading_stays_continuous_over_many_turns() -> None:
    """Driving circles with the yaw measured wrapped into [-pi, pi): the estimate follows the unwrapped truth."""
    rng = np.random.default_rng(2)
    plant = KinematicBicyclePlant()
    plant.reset()
    ekf = BicycleEKF(measurement_std={"x": 0.02, "y": 0.02, "theta": 0.05, "omega": 0.02})
    ekf.reset(np.zeros(5))
    headings, truths = [], []
    for k in range(1500):
        truth = plant.step(0.8, 0.5).as_array()
        ekf.predict(0.8, 0.5, plant.control_period)
        z = {"omega": truth[4] + 0.02 * rng.normal()}
        if k % 3 == 2:
            z |= {"x": truth[0] + 0.02 * rng.normal(), "y": truth[1] + 0.02 * rng.normal()}
            z["theta"] = float(wrap_angle(truth[2] + 0.05 * rng.normal()))
        ekf.update(z)
        headings.append(ekf.state[2])
        truths.append(truth[2])
    headings, truths = np.array(headings), np.array(truths)
    assert truths[-1] > 4 * math.tau  # several turns
    assert np.max(np.abs(headings - truths)) < 0.1
    assert np.max(np.abs(np.diff(headings))) < 0.1


def test_zero_step_and_empty_update_change_nothing_and_copies_are_independent() -> None:
    ekf = BicycleEKF(measurement_std=ALL_STD)
    ekf.reset(np.array([0.1, 0.2, 0.3, 0.1, 0.05]))
    state, covariance = ekf.state, ekf.covariance
    ekf.predict(0.5, 0.1, 0.0)
    ekf.update({})
    np.testing.assert_array_equal(ekf.state, state)
    np.testing.assert_array_equal(ekf.covariance, covariance)
    other = ekf.copy()
    other.predict(0.5, 0.1, 0.1)
    other.update({"x": 0.5})
    np.testing.assert_array_equal(ekf.state, state)
    np.testing.assert_array_equal(ekf.covariance, covariance)
    assert not np.array_equal(other.state, state)


def test_bad_configuration_is_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="compass"):
        BicycleEKF(measurement_std={"compass": 0.1})
    with pytest.raises(ConfigError, match="'v'"):
        BicycleEKF(measurement_std={"v": 0.0})
    with pytest.raises(ConfigError, match="'omega'"):
        BicycleEKF(measurement_std={"omega": math.inf})
    with pytest.raises(ConfigError, match="heading_noise_density"):
        EKFSettings(heading_noise_density=-0.1)
    with pytest.raises(ConfigError, match="initial_speed_std_mps"):
        EKFSettings(initial_speed_std_mps=math.nan)
    with pytest.raises(ConfigError, match="substeps"):
        EKFSettings(substeps=0)


def test_bad_inputs_are_refused_by_name() -> None:
    ekf = BicycleEKF(BicycleSettings(), measurement_std={"x": 0.02, "y": 0.02})
    with pytest.raises(ConfigError, match="'theta' is not fused"):
        ekf.update({"x": 0.0, "theta": 0.1})
    with pytest.raises(ConfigError, match="compass"):
        ekf.update({"compass": 0.1})
    with pytest.raises(InputError, match="'y'"):
        ekf.update({"y": math.nan})
    with pytest.raises(InputError, match="dt"):
        ekf.predict(0.5, 0.0, -0.01)
    with pytest.raises(InputError, match="tau"):
        ekf.predict(math.nan, 0.0, 0.01)
    with pytest.raises(InputError, match="delta_cmd"):
        ekf.predict(0.5, math.inf, 0.01)
    with pytest.raises(InputError, match="state"):
        ekf.reset(np.zeros(6))
    with pytest.raises(InputError, match="shape"):
        ExtendedKalmanFilter(np.zeros(3), np.eye(2))

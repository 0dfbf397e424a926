"""State estimation: an extended Kalman filter on the kinematic bicycle.

The filter's state is s = (x, y, theta, v, delta) [m, m, rad, m/s, rad] at the rear-axle centre, with
theta unwrapped (continuous). Its process model over a duration dt with the input (tau, delta_cmd) held
(tau clipped to [-1, 1], delta_cmd to +-STEER_MAX_RAD) is the kinematic bicycle of
``testbed.plants.kinematic``:

    v(t)     = v_ss(tau) + (v0 - v_ss(tau)) exp(-t / T_v)           (first-order speed lag),
    delta(t) = delta0 + sign(delta_cmd - delta0) r t  until it reaches delta_cmd, then delta_cmd
                                                                   (r = STEER_SLEW_RADPS),
    x' = v cos(theta),  y' = v sin(theta),  theta' = v tan(delta) / L,

with v and delta in closed form and (x, y, theta) integrated by RK4 substeps. Its Jacobian F = ds1/ds0 is
that of the discrete map itself: RK4 applied to the variational equations J' = (df/dp) J + df/ds0 of the
pose p = (x, y, theta), which is exactly the derivative of the RK4 steps. The process noise is white in
continuous time with amplitude densities q (``EKFSettings``), Q = diag(q_p^2, q_p^2, q_theta^2, q_v^2,
q_delta^2) dt.

Sensors measure any subset of h(s) = (x, y, theta, v, omega, delta) with omega = v tan(delta) / L, each
with independent Gaussian noise (R diagonal); the heading innovation is wrapped to [-pi, pi).

The filter equations (``ExtendedKalmanFilter``):

    predict:  x <- f(x),  P <- F P F' + Q,
    update:   y = z - h(x),  S = H P H' + R,  K = P H' S^-1,  x <- x + K y,
              P <- (I - K H) P (I - K H)' + K R K'     (Joseph form: symmetric positive definite).
"""

from __future__ import annotations

import copy as _copy
import dataclasses
import math
import types
from collections.abc import Mapping

import numpy as np

from testbed.angles import wrap_angle
from testbed.car import vehicle
from testbed.errors import ConfigError, InputError
from testbed.plants.base import rk4_step
from testbed.plants.kinematic import BicycleSettings

CHANNELS = ("x", "y", "theta", "v", "omega", "delta")
"""Measurable channels, in the order of ``testbed.plants.base.STATE_NAMES``: [m, m, rad, m/s, rad/s, rad]."""


class ExtendedKalmanFilter:
    """A discrete extended Kalman filter: the mean ``x`` and covariance ``P`` of a Gaussian belief.

    The caller linearizes; the filter applies the equations of the module docstring. ``P`` is kept
    symmetric (its mean with its transpose after every step) and, by the Joseph form, positive definite.
    Arrays passed in are copied, never modified.

    Args:
        x: initial mean, shape ``(n,)``.
        P: initial covariance, shape ``(n, n)``, symmetric positive definite.
    """

    def __init__(self, x: np.ndarray, P: np.ndarray):
        self._x = _array("x", x, (-1,))
        self._P = _array("P", P, (self._x.size, self._x.size))

    @property
    def x(self) -> np.ndarray:
        """The mean, shape ``(n,)`` (a copy)."""
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        """The covariance, shape ``(n, n)`` (a copy)."""
        return self._P.copy()

    def predict(self, f: np.ndarray, F: np.ndarray, Q: np.ndarray) -> None:
        """x <- f, P <- F P F' + Q.

        Args:
            f: predicted mean f(x), shape ``(n,)``.
            F: Jacobian of the process map at x, shape ``(n, n)``.
            Q: process noise covariance over the step, shape ``(n, n)``.
        """
        n = self._x.size
        f, F, Q = _array("f", f, (n,)), _array("F", F, (n, n)), _array("Q", Q, (n, n))
        P = F @ self._P @ F.T + Q
        self._x, self._P = f, (P + P.T) / 2

    def update(self, innovation: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """Fuse a measurement: S = H P H' + R, K = P H' S^-1, x <- x + K y, P <- Joseph form.

        Args:
            innovation: y = z - h(x), shape ``(n_z,)``.
            H: Jacobian of the measurement function at x, shape ``(n_z, n)``.
            R: measurement noise covariance, shape ``(n_z, n_z)``.

        Raises:
            numpy.linalg.LinAlgError: if S is not positive definite.
        """
        n = self._x.size
        y = _array("innovation", innovation, (-1,))
        H, R = _array("H", H, (y.size, n)), _array("R", R, (y.size, y.size))
        P = self._P
        S = H @ P @ H.T + R
        L = np.linalg.cholesky(S)  # S = L L'; refuses an S that is not positive definite
        K = np.linalg.solve(L.T, np.linalg.solve(L, H @ P)).T  # K' = S^-1 H P (S and P symmetric)
        A = np.eye(n) - K @ H
        P = A @ P @ A.T + K @ R @ K.T
        self._x, self._P = self._x + K @ y, (P + P.T) / 2

    def copy(self) -> ExtendedKalmanFilter:
        """An independent filter with the same mean and covariance."""
        return ExtendedKalmanFilter(self._x, self._P)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EKFSettings:
    """Noise model and integration of ``BicycleEKF``.

    Attributes:
        position_noise_density: process noise amplitude density on x and y, m/sqrt(s).
        heading_noise_density: process noise amplitude density on theta, rad/sqrt(s).
        speed_noise_density: process noise amplitude density on v, m/s/sqrt(s).
        steering_noise_density: process noise amplitude density on delta, rad/sqrt(s).
        initial_position_std_m: standard deviation of x and y after ``reset``, m.
        initial_heading_std_rad: standard deviation of theta after ``reset``, rad.
        initial_speed_std_mps: standard deviation of v after ``reset``, m/s.
        initial_steering_std_rad: standard deviation of delta after ``reset``, rad.
        substeps: RK4 steps per ``predict``.
    """

    position_noise_density: float = 0.01
    heading_noise_density: float = 0.02
    speed_noise_density: float = 0.05
    steering_noise_density: float = 0.05
    initial_position_std_m: float = 0.01
    initial_heading_std_rad: float = 0.02
    initial_speed_std_mps: float = 0.02
    initial_steering_std_rad: float = 0.01
    substeps: int = 4

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "substeps":
                if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                    raise ConfigError(f"EKF setting 'substeps' must be an integer >= 1, got {value!r}")
            elif not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"EKF setting {field.name!r} must be a positive finite number, got {value!r}")

    def process_density(self) -> np.ndarray:
        """Amplitude densities on (x, y, theta, v, delta), shape ``(5,)``, ``[m, m, rad, m/s, rad]/sqrt(s)``."""
        p = self.position_noise_density
        return np.array([p, p, self.heading_noise_density, self.speed_noise_density, self.steering_noise_density])

    def initial_std(self) -> np.ndarray:
        """Standard deviations of (x, y, theta, v, delta) after ``reset``, shape ``(5,)``, ``[m, m, rad, m/s, rad]``."""
        p = self.initial_position_std_m
        return np.array([p, p, self.initial_heading_std_rad, self.initial_speed_std_mps, self.initial_steering_std_rad])


class BicycleEKF:
    """An extended Kalman filter on the kinematic bicycle with the tau -> v map (module docstring).

    Starts at the zero state with the covariance of ``reset``.

    Args:
        bicycle: the model's wheelbase, speed lag and speed map; defaults if None.
        measurement_std: standard deviation of each fused sensor's noise, by channel (``CHANNELS``), SI units.
            Only these channels may be passed to ``update``.
        settings: process noise, initial uncertainty and substeps; defaults if None.

    Raises:
        ConfigError: if a channel is unknown or its standard deviation is not a positive finite number.
    """

    def __init__(
        self,
        bicycle: BicycleSettings | None = None,
        *,
        measurement_std: Mapping[str, float],
        settings: EKFSettings | None = None,
    ):
        self.bicycle = bicycle or BicycleSettings()
        self.settings = settings or EKFSettings()
        stds = {}
        for channel, std in measurement_std.items():
            if channel not in CHANNELS:
                raise ConfigError(f"measurement_std: unknown channel {channel!r}; expected some of {CHANNELS}")
            if not (isinstance(std, (int, float)) and math.isfinite(std) and std > 0):
                raise ConfigError(f"measurement_std[{channel!r}] must be a positive finite number, got {std!r}")
            stds[channel] = float(std)
        self.measurement_std: Mapping[str, float] = types.MappingProxyType(stds)
        """Standard deviation of each fused channel's noise, SI units."""
        self._speed_map = self.bicycle.speed_map()
        self._ekf = ExtendedKalmanFilter(np.zeros(5), np.diag(self.settings.initial_std() ** 2))

    def reset(self, state: np.ndarray) -> None:
        """Set the mean to ``state`` and the covariance to diag(``settings.initial_std()``^2).

        Args:
            state: (x, y, theta, v, delta), shape ``(5,)``, ``[m, m, rad, m/s, rad]``.

        Raises:
            InputError: if ``state`` is not of shape ``(5,)`` or not finite.
        """
        state = np.array(state, dtype=float)
        if state.shape != (5,) or not np.all(np.isfinite(state)):
            raise InputError(f"reset: state must be 5 finite numbers (x, y, theta, v, delta), got {state!r}")
        self._ekf = ExtendedKalmanFilter(state, np.diag(self.settings.initial_std() ** 2))

    def predict(self, tau: float, delta_cmd: float, dt: float) -> None:
        """Advance the belief by ``dt`` with the input held: x <- f(x) (``transition``), P <- F P F' + Q.

        Args:
            tau: throttle, [-]; clipped to [-1, 1].
            delta_cmd: steering command, rad; clipped to +-STEER_MAX_RAD.
            dt: duration, s, >= 0 (0 leaves the belief unchanged).

        Raises:
            InputError: if an argument is not finite or ``dt`` is negative.
        """
        mean, F = self.transition(self._ekf.x, tau, delta_cmd, dt)
        if dt > 0:
            self._ekf.predict(mean, F, np.diag(self.settings.process_density() ** 2 * dt))

    def transition(self, state: np.ndarray, tau: float, delta_cmd: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The process model: the state after ``dt`` with the input held, and its Jacobian.

        v and delta follow their closed forms (module docstring); (x, y, theta) and F's pose rows are
        integrated together by ``settings.substeps`` RK4 steps (RK4 on the pose and its variational
        equations, so F is the exact derivative of the discrete map wherever it is differentiable).

        Args:
            state: (x, y, theta, v, delta) at the start, shape ``(5,)``, ``[m, m, rad, m/s, rad]``.
            tau: throttle, [-]; clipped to [-1, 1].
            delta_cmd: steering command, rad; clipped to +-STEER_MAX_RAD.
            dt: duration, s, >= 0.

        Returns:
            (s1, F): the state after ``dt``, shape ``(5,)``, and F = d s1 / d state, shape ``(5, 5)``.

        Raises:
            InputError: if an argument is not finite, ``state`` is not of shape ``(5,)`` or ``dt`` is negative.
        """
        s0 = np.array(state, dtype=float)
        if s0.shape != (5,) or not np.all(np.isfinite(s0)):
            raise InputError(f"BicycleEKF: state must be 5 finite numbers (x, y, theta, v, delta), got {s0!r}")
        for name, value in (("tau", tau), ("delta_cmd", delta_cmd), ("dt", dt)):
            if not math.isfinite(value):
                raise InputError(f"BicycleEKF: {name} must be finite, got {value!r}")
        if dt < 0:
            raise InputError(f"BicycleEKF: dt must be >= 0 s, got {dt!r}")
        tau = min(max(float(tau), -vehicle.THROTTLE_MAX), vehicle.THROTTLE_MAX)
        delta_cmd = min(max(float(delta_cmd), -vehicle.STEER_MAX_RAD), vehicle.STEER_MAX_RAD)
        if dt == 0:
            return s0, np.eye(5)
        return self._process(s0, float(self._speed_map.speed(tau)), delta_cmd, float(dt))

    def update(self, measurement: Mapping[str, float]) -> None:
        """Fuse the channels measured now (an empty mapping changes nothing).

        The heading innovation is wrap(z_theta - theta) into [-pi, pi), so a measured yaw in any range
        (wrapped or not) corrects the unwrapped estimate by the short way round.

        Args:
            measurement: measured value by channel, SI units (theta in any range).

        Raises:
            ConfigError: if a channel is unknown or has no ``measurement_std`` (it is not fused).
            InputError: if a value is not finite.
        """
        channels = [c for c in CHANNELS if c in measurement]
        for channel in measurement:
            if channel not in CHANNELS:
                raise ConfigError(f"update: unknown channel {channel!r}; expected some of {CHANNELS}")
            if channel not in self.measurement_std:
                raise ConfigError(
                    f"update: channel {channel!r} is not fused; pass its std in measurement_std to fuse it "
                    f"(fused: {tuple(self.measurement_std)})"
                )
            if not math.isfinite(measurement[channel]):
                raise InputError(f"update: measurement {channel!r} must be finite, got {measurement[channel]!r}")
        if not channels:
            return
        rows = [CHANNELS.index(c) for c in channels]
        s = self._ekf.x
        innovation = np.array([float(measurement[c]) for c in channels]) - self._measure(s)[rows]
        if "theta" in channels:
            k = channels.index("theta")
            innovation[k] = float(wrap_angle(innovation[k]))
        R = np.diag([self.measurement_std[c] ** 2 for c in channels])
        self._ekf.update(innovation, self._measurement_jacobian(s)[rows], R)

    def copy(self) -> BicycleEKF:
        """An independent filter with the same settings and belief."""
        other = _copy.copy(self)
        other._ekf = self._ekf.copy()
        return other

    @property
    def state(self) -> np.ndarray:
        """The mean (x, y, theta, v, delta), shape ``(5,)``, ``[m, m, rad, m/s, rad]``, theta unwrapped (a copy)."""
        return self._ekf.x

    @property
    def covariance(self) -> np.ndarray:
        """The covariance of (x, y, theta, v, delta), shape ``(5, 5)`` (a copy)."""
        return self._ekf.P

    def estimate(self) -> np.ndarray:
        """(x, y, theta, v, omega, delta) of the mean with omega = v tan(delta) / L, shape ``(6,)``,
        ``[m, m, rad, m/s, rad/s, rad]``: the order of ``testbed.plants.base.STATE_NAMES``."""
        return self._measure(self._ekf.x)

    def _measure(self, s: np.ndarray) -> np.ndarray:
        """h(s) = (x, y, theta, v, v tan(delta) / L, delta), shape ``(6,)``."""
        x, y, theta, v, delta = s
        return np.array([x, y, theta, v, v * math.tan(delta) / self.bicycle.wheelbase_m, delta])

    def _measurement_jacobian(self, s: np.ndarray) -> np.ndarray:
        """dh/ds, shape ``(6, 5)``: identity rows, and omega's row (0, 0, 0, tan(delta), v sec^2(delta)) / L."""
        v, delta = s[3], s[4]
        H = np.zeros((6, 5))
        H[[0, 1, 2, 3, 5], [0, 1, 2, 3, 4]] = 1.0
        H[4, 3] = math.tan(delta) / self.bicycle.wheelbase_m
        H[4, 4] = v / (math.cos(delta) ** 2 * self.bicycle.wheelbase_m)
        return H

    def _process(self, s0: np.ndarray, v_target: float, delta_cmd: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The bicycle map over ``dt`` from ``s0`` (saturated inputs, v_ss(tau) given) and its Jacobian.

        Returns:
            (s1 shape ``(5,)``, F = ds1/ds0 shape ``(5, 5)``).
        """
        _, _, _, v0, d0 = s0
        lag, inv_l = self.bicycle.speed_lag_s, 1.0 / self.bicycle.wheelbase_m
        slew = vehicle.STEER_SLEW_RADPS
        rate = math.copysign(slew, delta_cmd - d0)
        reach = abs(delta_cmd - d0) / slew

        def steer(t: float) -> tuple[float, float]:
            """delta(t) and d delta(t) / d delta0: 1 on the ramp (and at t = 0), 0 once it reached the command."""
            if t >= reach:
                return delta_cmd, float(t == 0)
            return d0 + rate * t, 1.0

        def rates(t: float, aug: np.ndarray) -> np.ndarray:
            """d/dt of [pose | d pose / d s0], shape ``(3, 6)``."""
            decay = math.exp(-t / lag)
            v = v_target + (v0 - v_target) * decay
            delta, d_delta = steer(t)
            c, s, tan = math.cos(aug[2, 0]), math.sin(aug[2, 0]), math.tan(delta)
            pose_rate = np.array([v * c, v * s, v * tan * inv_l])
            direct = np.zeros((3, 5))  # d pose_rate / d s0 at fixed pose
            direct[:, 3] = decay * np.array([c, s, tan * inv_l])
            direct[2, 4] = v * (1.0 + tan * tan) * inv_l * d_delta
            sensitivity = np.outer([-v * s, v * c, 0.0], aug[2, 1:]) + direct  # (d rate / d pose) J + direct
            return np.column_stack([pose_rate, sensitivity])

        aug = np.column_stack([s0[:3], np.eye(3, 5)])
        h = dt / self.settings.substeps
        for k in range(self.settings.substeps):
            aug = rk4_step(rates, k * h, aug, h)
        decay = math.exp(-dt / lag)
        delta1, d_delta1 = steer(dt)
        s1 = np.array([*aug[:, 0], v_target + (v0 - v_target) * decay, delta1])
        F = np.zeros((5, 5))
        F[:3] = aug[:, 1:]
        F[3, 3], F[4, 4] = decay, d_delta1
        return s1, F


def _array(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """A float copy of ``value``, checked against ``shape`` (-1: any length)."""
    array = np.array(value, dtype=float)
    if array.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, array.shape, strict=True)):
        expected = "(" + ", ".join("n" if s == -1 else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise InputError(f"Kalman filter: {name} must have shape {expected}, got {array.shape}")
    return array

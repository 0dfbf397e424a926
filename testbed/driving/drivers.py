"""The drivers that perform the maneuvers: open-loop profiles, a speed-holding throttle foot, a path follower.

A ``Driver``'s ``command(k, state)`` gives the inputs (tau, delta_cmd) for control step k from the state at its
start (the true state: a human watching the car). ``OpenLoop`` plays a profile of time. ``SpeedHold`` is a
throttle foot that holds a speed (a PI loop on the speed error, gains scaled by the target speed, so the same
driver holds 0.2 m/s on Nigel and 2 m/s on the fast car). ``PathDriver`` follows a track: curvature feedforward
plus feedback on the lateral and heading errors to the nearest track point, with a reaction delay and
band-limited steering noise, as a scripted human; with ``preview`` it steers for the pose it will be at when
its hand acts (the present pose moved on by the speed and yaw rate over the reaction time), as drivers at speed
do, which keeps the loop stable when the reaction time is a large share of the time to cross the track's
features.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from testbed.car import vehicle
from testbed.driving.tracks import Track
from testbed.plants.base import State


class Driver(Protocol):
    """Gives the inputs of each control step."""

    def command(self, k: int, state: State) -> tuple[float, float]:
        """(tau, delta_cmd) for control step ``k`` (time k * period), given the state at its start."""
        ...


class OpenLoop:
    """A driver that plays ``profile(t)``, t = k * period, whatever the state; with ``speed`` its throttle is
    replaced by a ``SpeedHold`` of that speed."""

    def __init__(
        self,
        profile: Callable[[float], tuple[float, float]],
        period: float,
        speed: SpeedHold | None = None,
        drive: Callable[[float], float] | None = None,
    ) -> None:
        self._profile = profile
        self._period = period
        self._speed = speed
        self._drive = drive

    def command(self, k: int, state: State) -> tuple[float, float]:
        tau, delta = self._profile(k * self._period)
        if self._speed is not None:
            return self._speed.throttle(state.v), delta
        return (tau if self._drive is None else self._drive(tau)), delta


class LowPassNoise:
    """Band-limited noise: white noise of standard deviation ``std`` through a first-order low-pass of corner
    ``corner_hz``, sampled every ``period`` s from ``rng`` (x+ = a x + sqrt(1 - a^2) std e, a = e^(-2 pi f_c T))."""

    def __init__(self, std: float, corner_hz: float, period: float, rng: np.random.Generator) -> None:
        self.std, self.value, self._rng = std, 0.0, rng
        self._decay = math.exp(-math.tau * corner_hz * period)

    def draw(self) -> float:
        """The next sample."""
        a = self._decay
        self.value = a * self.value + math.sqrt(1 - a * a) * self.std * self._rng.standard_normal()
        return self.value


class SpeedHold:
    """A throttle foot holding ``target_mps``: tau = kp e + ki integral(e), e = target(t) - v, clipped to the
    throttle range with the integral held while clipped (no wind-up); kp = ``gain`` / target,
    ki = ``gain`` / (target ``time_s``) in throttle per m/s: a step of the target's size asks for ``gain``.
    The target rises from 0 at ``accel_mps2`` (a driver who floors it on ice spins the wheels and the car). With
    ``noise`` > 0 the foot wavers: band-limited noise (first-order low-pass of white noise, corner ``noise_hz``,
    standard deviation ``noise``) is added to the throttle, drawn from ``rng``."""

    def __init__(
        self,
        target_mps: float,
        period: float,
        *,
        gain: float = 0.5,
        time_s: float = 0.25,
        accel_mps2: float = 1.0,
        noise: float = 0.0,
        noise_hz: float = 1.0,
        rng: np.random.Generator | None = None,
        command_speed: bool = False,
        limit: float = vehicle.THROTTLE_MAX,
    ) -> None:
        self.target = float(target_mps)
        self._command_speed = command_speed
        self._limit = limit
        self._period = period
        self._kp = gain / self.target
        self._ki = gain / (self.target * time_s)
        self._ramp = accel_mps2 * period
        self._now = 0.0
        self._integral = 0.0
        self._wobble = LowPassNoise(noise, noise_hz, period, rng or np.random.default_rng(0)) if noise else None

    def throttle(self, v: float) -> float:
        """The drive input for measured speed ``v`` (m/s): a throttle, or the speed command."""
        self._now = min(self.target, self._now + self._ramp)
        if self._command_speed:
            wobble = 0.0 if self._wobble is None else self._wobble.draw()
            return min(max(self._now + wobble, -self._limit), self._limit)
        error = self._now - v
        integral = self._integral + self._ki * error * self._period
        tau = self._kp * error + integral
        if self._wobble is not None:
            tau += self._wobble.draw()
        limit = self._limit
        if -limit < tau < limit:
            self._integral = integral
        return min(max(tau, -limit), limit)


class PathDriver:
    """Follows ``track`` (closed: laps; open: on, then straight ahead past its end) at throttle ``tau`` or, with
    ``speed``, holding a speed (module docstring).

    Args:
        track: the path.
        tau: the throttle, held unless ``speed`` holds a speed.
        rng: the driver's noise.
        period: the control period, s.
        gain_per_m: spatial natural frequency of the lateral feedback, 1/m (damping 0.8), the same at every
            speed.
        reaction_s: the driver's delay, s. noise_rad, noise_hz: the steering noise's std and corner frequency.
        speed: a ``SpeedHold`` for the throttle, or None.
        preview: steer for the pose one reaction time ahead (module docstring).
        wheelbase, steer_max: the car's wheelbase (m) and steering range (rad).
    """

    def __init__(
        self,
        track: Track,
        *,
        tau: float,
        rng: np.random.Generator,
        period: float,
        gain_per_m: float,
        reaction_s: float,
        noise_rad: float,
        noise_hz: float,
        speed: SpeedHold | None = None,
        preview: bool = False,
        wheelbase: float = vehicle.WHEELBASE_M,
        steer_max: float = vehicle.STEER_MAX_RAD,
    ) -> None:
        self._track = track
        self._wheelbase, self._steer_max = wheelbase, steer_max
        self._preview = reaction_s if preview else 0.0
        self._tau = tau
        self._index = 0
        self._k_y = wheelbase * gain_per_m**2
        self._k_theta = 2 * 0.8 * math.sqrt(self._k_y * wheelbase)
        self._noise = LowPassNoise(noise_rad, noise_hz, period, rng)
        self._queue: collections.deque[float] = collections.deque([0.0] * round(reaction_s / period))
        self._speed = speed

    def _nearest(self, x: float, y: float) -> int:
        """Nearest track point, searched in a window ahead of the last one (the eight crosses itself)."""
        n = len(self._track.xy)
        window = self._index + np.arange(-20, 400)
        window = window % n if self._track.closed else np.clip(window, 0, n - 1)
        d = ((self._track.xy[window] - (x, y)) ** 2).sum(axis=1)
        self._index = int(window[np.argmin(d)])
        return self._index

    def command(self, k: int, state: State) -> tuple[float, float]:
        track = self._track
        x, y, theta = state.x, state.y, state.theta
        if self._preview:
            ahead = state.v * self._preview
            theta_mid = theta + 0.5 * state.omega * self._preview
            x, y = x + ahead * math.cos(theta_mid), y + ahead * math.sin(theta_mid)
            theta = theta + state.omega * self._preview
        i = self._nearest(x, y)
        heading = track.heading[i]
        dx, dy = x - track.xy[i, 0], y - track.xy[i, 1]
        lateral = -math.sin(heading) * dx + math.cos(heading) * dy  # > 0: left of the track
        heading_error = math.remainder(theta - heading, math.tau)
        wanted = math.atan(self._wheelbase * track.curvature[i]) - self._k_y * lateral - self._k_theta * heading_error
        limit = self._steer_max
        self._queue.append(min(max(wanted + self._noise.draw(), -limit), limit))  # a hand stops at full lock
        tau = self._tau if self._speed is None else self._speed.throttle(state.v)
        return tau, self._queue.popleft()

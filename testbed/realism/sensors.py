"""The car's sensors: per channel sampling rate, noise, bias, bias drift and outliers, with a sample history
that sensing latency reads back from.

A channel is sampled at control instants: at every one, or, with a rate, at the first instant at or after each
of its ticks (ticks every 1/rate s from the run's start; ticks that fall between two instants yield one sample).
A sample is the true value plus the channel's bias (constant, plus a random walk advanced by the time since the
channel's last sample), white Gaussian noise and, with probability ``outlier_rate``, an outlier's extra
Gaussian error. Between samples a channel holds its last one. Every sample is stamped with its instant, so a
reader can ask for the latest sample taken at or before any time (``latest``), or for the samples taken in a
time window (``taken_in``).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping

import numpy as np

from testbed.realism.profile import CHANNELS, SensorSettings

OUTLIER_FACTOR = 10.0
"""An outlier's standard deviation in units of the channel's noise std, where ``outlier_std`` does not set it."""


class Sensors:
    """The sensors of one run (module docstring).

    Args:
        settings: the profile's sensors.
        rng: where the noise comes from (the run's generator; the draws follow a fixed order).
    """

    def __init__(self, settings: SensorSettings, rng: np.random.Generator):
        self._rng = rng
        self._outlier_rate = settings.outlier_rate
        self._period = np.array([1.0 / settings.rate_hz[c] if c in settings.rate_hz else 0.0 for c in CHANNELS])
        self._noise = np.array([settings.noise_std.get(c, 0.0) for c in CHANNELS])
        self._bias0 = np.array([settings.bias.get(c, 0.0) for c in CHANNELS])
        self._walk = np.array([settings.bias_walk_std.get(c, 0.0) for c in CHANNELS])
        self._outlier = np.array(
            [settings.outlier_std.get(c, OUTLIER_FACTOR * settings.noise_std.get(c, 0.0)) for c in CHANNELS]
        )
        self._stamps: list[list[float]] = [[] for _ in CHANNELS]
        self._values: list[list[float]] = [[] for _ in CHANNELS]
        self._due = np.zeros(len(CHANNELS))
        self._last = np.zeros(len(CHANNELS))
        self._bias = self._bias0.copy()
        self._all = np.arange(len(CHANNELS))
        self._drifts = bool(self._walk.any())

    def reset(self, t: float, truth: np.ndarray) -> None:
        """Forget every sample; take the first sample of every channel at ``t`` of the true state ``truth`` (6,)."""
        for stamps, values in zip(self._stamps, self._values, strict=True):
            stamps.clear()
            values.clear()
        self._bias = self._bias0.copy()
        self._due = np.full(len(CHANNELS), float(t))
        self._last = np.full(len(CHANNELS), float(t))
        self.sample(t, truth)

    def sample(self, t: float, truth: np.ndarray) -> np.ndarray:
        """Take the samples due at instant ``t`` of the true state ``truth`` (x, y, theta, v, omega, delta);
        returns which channels were sampled, a boolean mask (6,)."""
        due = self._due <= t + 1e-12
        if not due.any():
            return due
        everything = due.all()
        index = self._all if everything else np.flatnonzero(due)
        rng = self._rng
        count = len(index)
        if self._drifts:
            elapsed = t - self._last[index]
            self._bias[index] += self._walk[index] * np.sqrt(np.maximum(elapsed, 0.0)) * rng.standard_normal(count)
        error = self._bias[index] + self._noise[index] * rng.standard_normal(count)
        if self._outlier_rate > 0:
            hit = rng.random(count) < self._outlier_rate
            error += np.where(hit, self._outlier[index] * rng.standard_normal(count), 0.0)
        values = np.asarray(truth, dtype=float)[index] + error
        for i, value in zip(index.tolist(), values.tolist(), strict=True):
            self._stamps[i].append(t)
            self._values[i].append(value)
            period = self._period[i]
            # the next tick after t (a sensor slower than the loop skips the ticks between two instants)
            self._due[i] = (
                t if period == 0 else self._due[i] + period * max(1, math.floor((t - self._due[i]) / period) + 1)
            )
        self._last[index] = t
        return due

    def latest(self, t: float) -> np.ndarray:
        """Each channel's latest sample taken at or before ``t`` (its first sample if none), shape (6,)."""
        out = np.empty(len(CHANNELS))
        for i, (stamps, values) in enumerate(zip(self._stamps, self._values, strict=True)):
            k = bisect.bisect_right(stamps, t + 1e-12) - 1
            out[i] = values[max(k, 0)]
        return out

    def taken_in(self, start: float, end: float) -> list[tuple[float, dict[str, float]]]:
        """The samples taken in (start, end], grouped by instant: (stamp, {channel: value}), in time order."""
        found: dict[float, dict[str, float]] = {}
        for name, stamps, values in zip(CHANNELS, self._stamps, self._values, strict=True):
            first = bisect.bisect_right(stamps, start + 1e-12)
            last = bisect.bisect_right(stamps, end + 1e-12)
            for stamp, value in zip(stamps[first:last], values[first:last], strict=True):
                found.setdefault(stamp, {})[name] = value
        return sorted(found.items())

    def forget_before(self, t: float) -> None:
        """Drop samples older than ``t`` (each channel keeps at least its latest one before ``t``)."""
        for stamps, values in zip(self._stamps, self._values, strict=True):
            k = bisect.bisect_right(stamps, t) - 1
            if k > 0:
                del stamps[:k]
                del values[:k]


def noise_std(settings: SensorSettings) -> Mapping[str, float]:
    """Each channel's noise standard deviation (0 where exact), SI."""
    return {c: settings.noise_std.get(c, 0.0) for c in CHANNELS}

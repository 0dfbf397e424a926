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
        self._every_step = not settings.rate_hz
        self._all = np.ones(len(CHANNELS), dtype=bool)
        self._all.flags.writeable = False
        self._drifts = bool(self._walk.any())
        self._history: list[tuple[float, np.ndarray, np.ndarray]] = []  # (stamp, values (6,), sampled mask (6,))
        self._held = np.zeros(len(CHANNELS))
        self._due = np.zeros(len(CHANNELS))
        self._last = np.zeros(len(CHANNELS))
        self._bias = self._bias0.copy()

    def reset(self, t: float, truth: np.ndarray) -> None:
        """Forget every sample; take the first sample of every channel at ``t`` of the true state ``truth`` (6,)."""
        self._history.clear()
        self._bias = self._bias0.copy()
        self._due = np.full(len(CHANNELS), float(t))
        self._last = np.full(len(CHANNELS), float(t))
        self.sample(t, truth)

    def sample(self, t: float, truth: np.ndarray) -> np.ndarray:
        """Take the samples due at instant ``t`` of the true state ``truth`` (x, y, theta, v, omega, delta);
        returns which channels were sampled, a boolean mask (6,)."""
        if self._every_step:
            due, sel, count = self._all, slice(None), len(CHANNELS)  # a slice indexes without copying
        else:
            due = self._due <= t + 1e-12
            sel, count = due, int(due.sum())
            if not count:
                return due
        rng = self._rng
        if self._drifts:
            elapsed = np.maximum(t - self._last[sel], 0.0)
            self._bias[sel] += self._walk[sel] * np.sqrt(elapsed) * rng.standard_normal(count)
        error = self._bias[sel] + self._noise[sel] * rng.standard_normal(count)
        if self._outlier_rate > 0:
            hit = rng.random(count) < self._outlier_rate
            error += np.where(hit, self._outlier[sel] * rng.standard_normal(count), 0.0)
        if self._every_step:
            values = np.asarray(truth, dtype=float) + error
        else:
            values = self._held.copy()
            values[sel] = np.asarray(truth, dtype=float)[sel] + error
        self._held = values
        self._history.append((float(t), values, due))
        self._last[sel] = t
        if not self._every_step:  # each sampled channel's next tick after t (ticks between instants are skipped)
            period = self._period[due]
            steps = np.where(period > 0, np.floor((t - self._due[due]) / np.where(period > 0, period, 1.0)) + 1, 0)
            self._due[due] = np.where(period > 0, self._due[due] + period * steps, t)
        return due

    def latest(self, t: float) -> np.ndarray:
        """Each channel's latest sample taken at or before ``t`` (its first sample if none), shape (6,)."""
        history = self._history
        for k in range(len(history) - 1, -1, -1):
            if history[k][0] <= t + 1e-12:
                return history[k][1]
        return history[0][1]

    def taken_in(self, start: float, end: float) -> list[tuple[float, dict[str, float]]]:
        """The samples taken in (start, end], grouped by instant: (stamp, {channel: value}), in time order."""
        found = []
        for stamp, values, due in reversed(self._history):
            if stamp <= start + 1e-12:
                break
            if stamp <= end + 1e-12:
                found.append((stamp, {c: float(v) for c, v, d in zip(CHANNELS, values, due, strict=True) if d}))
        return found[::-1]

    def forget_before(self, t: float) -> None:
        """Drop samples older than ``t`` (the latest one before ``t`` is kept)."""
        history = self._history
        k = bisect.bisect_right([h[0] for h in history], t) - 1
        if k > 0:
            del history[:k]


def noise_std(settings: SensorSettings) -> Mapping[str, float]:
    """Each channel's noise standard deviation (0 where exact), SI."""
    return {c: settings.noise_std.get(c, 0.0) for c in CHANNELS}

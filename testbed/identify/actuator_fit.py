"""Fits of a car's actuators to logged runs: the runs as arrays, the commands' delay, and the steering servo fitted
to the heading.

``LogArrays`` holds runs padded to one length, time-major and batch-first: shape ``(n_runs, n_samples)``.
Sample k is logged at t_k = k dt and its inputs act over [t_k, t_k+1) (``testbed.data.trajectory``).

The actuators are modelled as every plant applies them (``testbed.plants.base.Plant._actuate``): a command
issued at t takes effect at t + latency, each input with its own latency (the steering's and the drive's), so over
each interval [t_k, t_k+1) the command issued one interval earlier acts for r = latency - m dt s and command
k - m for the rest (m = floor(latency / dt)); before the first command arrives the car holds no drive and its
initial steering angle.

- **Heading**: theta_k+1 - theta_k = int v(t) tan(delta(t)) / L dt over each interval (the kinematic bicycle),
  v linear between the samples, delta the servo's angle: it steers toward
  clip(gain delta_cmd(t - latency) + offset, +-steer_max) at the slew rate, exact in closed form on each of
  the two pieces of an interval and integrated by Simpson's rule on sub-steps (``heading_increments``).
  ``fit_steering``: (gain, offset) by nonlinear least squares for a steering latency on the heading changes over
  windows of ``HEADING_WINDOW_S`` (sums of the increments: a per-sample noise on theta weighs a window's change as
  much as one increment, the signal grows with the window); the latency on a grid of sample resolution, then
  refined between the best point's neighbours.

The drive's fits, on the same arrays, are ``testbed.identify.drive_fit``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy.optimize import least_squares, minimize_scalar

from testbed.car.spec import VehicleSpec
from testbed.data.trajectory import Trajectory

MIN_SPEED_MPS = 0.02
"""Heading samples slower than this (at either end of the interval) say nothing about the steering, m/s."""
SKIP_S = 0.3
"""The first seconds of each run are left out of the heading fit (the car starts, the servo settles), s."""
SUBSTEPS = 16
"""Simpson sub-steps per sample interval (half on each piece)."""
MAX_LATENCY_S = 0.5
"""The latency search range is [0, MAX_LATENCY_S], s."""
HEADING_WINDOW_S = 0.5
"""The heading fit compares the heading's change over windows of this length (or one sample interval where no
run has a window of heading samples that long), s."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class LogArrays:
    """Runs padded to one length (the last sample repeated); ``length`` says how many samples are real.

    Attributes:
        run_ids: the runs' ids, shape ``(n_runs,)``.
        dt: the sample period, s.
        length: real samples per run, shape ``(n_runs,)``.
        theta, v, omega: heading (unwrapped), speed, yaw rate, shape ``(n_runs, n)``, ``[rad, m/s, rad/s]``.
        drive, delta_cmd: the inputs, shape ``(n_runs, n)``, ``[-  or m/s, rad]``.
        delta0: the steering angle at t_0 (NaN: unknown, taken as the first command's target), ``(n_runs,)``.
        at_rest: whether each run starts slower than ``MIN_SPEED_MPS``, shape ``(n_runs,)``.
    """

    run_ids: tuple[str, ...]
    dt: float
    length: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    drive: np.ndarray
    delta_cmd: np.ndarray
    delta0: np.ndarray
    at_rest: np.ndarray

    @classmethod
    def from_runs(cls, runs: Sequence[Trajectory], dt: float) -> LogArrays:
        """The runs' arrays (copied). The initial steering angle is the logged one where the log measured it
        (its import metadata has no ``delta`` choice), 0 for a run from rest, else unknown (NaN)."""
        n = max(len(run.t) for run in runs)

        def padded(column: Callable[[Trajectory], np.ndarray]) -> np.ndarray:
            return np.array([np.pad(column(run), (0, n - len(run.t)), mode="edge") for run in runs])

        v = padded(lambda run: run.states[:, 3])
        at_rest = np.abs(v[:, 0]) < MIN_SPEED_MPS
        measured = np.array([not run.meta.get("import", {}).get("delta") for run in runs])
        delta0 = np.array([run.states[0, 5] for run in runs])
        delta0 = np.where(measured, delta0, np.where(at_rest, 0.0, np.nan))
        return cls(
            run_ids=tuple(run.run_id for run in runs),
            dt=float(dt),
            length=np.array([len(run.t) for run in runs]),
            theta=padded(lambda run: run.states[:, 2]),
            v=v,
            omega=padded(lambda run: run.states[:, 4]),
            drive=padded(lambda run: run.inputs[:, 0]),
            delta_cmd=padded(lambda run: run.inputs[:, 1]),
            delta0=delta0,
            at_rest=at_rest,
        )

    def select(self, run_ids: Sequence[str]) -> LogArrays:
        """The runs ``run_ids``, in that order."""
        rows = [self.run_ids.index(r) for r in run_ids]
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out = {k: (a[rows] if isinstance(a, np.ndarray) else a) for k, a in arrays.items()}
        return LogArrays(**{**out, "run_ids": tuple(run_ids)})

    def interval_mask(self) -> np.ndarray:
        """Intervals [t_k, t_k+1) with both ends logged, shape ``(n_runs, n - 1)``."""
        return np.arange(self.v.shape[1] - 1)[None, :] + 1 < self.length[:, None]

    def heading_mask(self) -> np.ndarray:
        """The intervals the heading fit uses, shape ``(n_runs, n - 1)``: logged, from ``SKIP_S`` on, and at
        least ``MIN_SPEED_MPS`` fast at both ends."""
        late = np.arange(self.v.shape[1] - 1)[None, :] * self.dt >= SKIP_S - 1e-9
        fast = np.abs(self.v) >= MIN_SPEED_MPS
        return self.interval_mask() & late & fast[:, :-1] & fast[:, 1:]


def delayed(values: np.ndarray, held: np.ndarray, latency_s: float, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(the command acting over [t_k, t_k + r), the one over [t_k + r, t_k+1), r) for each interval k.

    Args:
        values: the commands as issued, shape ``(n_runs, n)``.
        held: what acts before the first command arrives, shape ``(n_runs,)``.
        latency_s: the latency, s (>= 0).
        dt: the sample period, s.

    Returns:
        two arrays of shape ``(n_runs, n - 1)`` and r in [0, dt], s.
    """
    steps = math.floor(latency_s / dt + 1e-9)
    r = min(max(latency_s - steps * dt, 0.0), dt)
    n = values.shape[1]
    pad = np.concatenate([np.repeat(held[:, None], steps + 1, axis=1), values], axis=1)
    return pad[:, : n - 1], pad[:, 1:n], r


def _simpson(half: int) -> tuple[np.ndarray, np.ndarray]:
    """(nodes on [0, 1], Simpson weights) for ``half`` (even) sub-intervals."""
    weights = np.ones(half + 1)
    weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
    return np.linspace(0.0, 1.0, half + 1), weights / (3 * half)


def heading_increments(
    logs: LogArrays, car: VehicleSpec, *, gain: float, offset_rad: float, latency_s: float
) -> np.ndarray:
    """The kinematic bicycle's theta_k+1 - theta_k for servo ``gain``, ``offset_rad`` and steering latency
    ``latency_s`` (module docstring), with car ``car``'s wheelbase, steering range and slew rate; shape
    ``(n_runs, n - 1)``, rad."""
    dt, slew, limit = logs.dt, car.steer_slew_radps, car.steer_max_rad
    target = np.clip(gain * logs.delta_cmd + offset_rad, -limit, limit)
    start = np.where(np.isnan(logs.delta0), target[:, 0], logs.delta0)
    before, after, r = delayed(target, start, latency_s, dt)
    n = before.shape[1]
    angle = np.empty((n + 1, len(start)))  # time-major for the sequential servo
    middle = np.empty((n, len(start)))
    angle[0] = start
    first, second = slew * r, slew * (dt - r)
    before_t, after_t = before.T, after.T
    for k in range(n):
        mid = angle[k] + np.clip(before_t[k] - angle[k], -first, first)
        middle[k] = mid
        angle[k + 1] = mid + np.clip(after_t[k] - mid, -second, second)
    nodes, weights = _simpson(SUBSTEPS // 2)
    v0, dv = logs.v[:, :-1, None], np.diff(logs.v, axis=1)[:, :, None]
    total = np.zeros(before.shape)
    for begin, length, from_, to in ((0.0, r, angle[:-1].T, before), (r, dt - r, middle.T, after)):
        if length <= 0:
            continue
        s = length * nodes  # time into the piece, s
        delta = from_[:, :, None] + np.clip((to - from_)[:, :, None], -slew * s, slew * s)
        speed = v0 + dv * (begin + s) / dt
        total += length * (speed * np.tan(delta)) @ weights
    return total / car.wheelbase_m


def latency_grid(dt: float) -> list[float]:
    """The latencies tried before the refinement: every sample period over [0, ``MAX_LATENCY_S``], s."""
    return [k * dt for k in range(math.floor(MAX_LATENCY_S / dt + 1e-9) + 1)]


def window_sums(increments: np.ndarray, steps: int) -> np.ndarray:
    """Sums of ``steps`` consecutive increments, shape ``(n_runs, m - steps + 1)`` for ``(n_runs, m)``."""
    total = np.concatenate([np.zeros((len(increments), 1)), np.cumsum(increments, axis=1)], axis=1)
    return total[:, steps:] - total[:, :-steps]


def window_mask(mask: np.ndarray, steps: int) -> np.ndarray:
    """The windows of ``steps`` consecutive intervals all in ``mask``, indexed by their first interval."""
    return window_sums(mask.astype(float), steps) > steps - 0.5


def grid_then_refine(cost: Callable[[float], float], grid: Sequence[float], *, xatol: float) -> tuple[float, float]:
    """(x, cost(x)): the best of ``grid``, refined by a bounded scalar search between its neighbours."""
    values = [cost(x) for x in grid]
    best = int(np.argmin(values))
    low, high = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    if high <= low:
        return float(grid[best]), float(values[best])
    found = minimize_scalar(cost, bounds=(low, high), method="bounded", options={"xatol": xatol})
    if found.fun < values[best]:
        return float(found.x), float(found.fun)
    return float(grid[best]), float(values[best])


@dataclasses.dataclass(frozen=True, kw_only=True)
class SteeringFit:
    """The servo's fitted (gain, offset, steering latency) and the heading residual's RMSE on the fit samples."""

    gain: float
    offset_rad: float
    latency_s: float
    rmse_rad: float


def fit_steering(
    logs: LogArrays, car: VehicleSpec, mask: np.ndarray, *, fit_gain: bool = True, fit_latency: bool = True
) -> SteeringFit:
    """The servo's gain, offset and steering latency that best predict the heading's changes over the windows of
    ``HEADING_WINDOW_S`` whose increments are all in ``mask`` (module docstring); the RMSE is per window.

    For a latency, (gain, offset) by ``scipy.optimize.least_squares`` (gain in [0.05, 5], offset within half the
    steering range); the latency on a grid of sample resolution over [0, ``MAX_LATENCY_S``], then by a bounded
    scalar search between the best point's neighbours. Without ``fit_gain`` the gain stays the car's, without
    ``fit_latency`` the steering latency.

    Args:
        logs: the runs.
        car: the vehicle (wheelbase, steering range, slew rate; the values kept).
        mask: the intervals to fit, shape ``(n_runs, n - 1)``.
    """
    steps = max(1, round(HEADING_WINDOW_S / logs.dt))
    windows = window_mask(mask, steps)
    if not windows.any():
        steps, windows = 1, mask
    measured = window_sums(np.diff(logs.theta, axis=1), steps)[windows]
    bound = 0.5 * car.steer_max_rad
    best: dict[float, tuple[float, np.ndarray]] = {}
    start = [np.array([car.steer_gain, car.steer_offset_rad])]

    def solve(latency: float) -> float:
        def residual(p: np.ndarray) -> np.ndarray:
            gain, offset = (p[0], p[1]) if fit_gain else (car.steer_gain, p[0])
            turn = heading_increments(logs, car, gain=gain, offset_rad=offset, latency_s=latency)
            return window_sums(turn, steps)[windows] - measured

        x0 = start[0] if fit_gain else start[0][1:]
        lower, upper = ([0.05, -bound], [5.0, bound]) if fit_gain else ([-bound], [bound])
        found = least_squares(residual, np.clip(x0, lower, upper), bounds=(lower, upper))
        params = found.x if fit_gain else np.array([car.steer_gain, found.x[0]])
        cost = float(np.mean(found.fun**2))
        best[latency] = (cost, params)
        start[0] = params
        return cost

    if fit_latency:
        latency, cost = grid_then_refine(solve, latency_grid(logs.dt), xatol=1e-4)
    else:
        latency = car.steer_latency_s
        cost = solve(latency)
    gain, offset = best[latency][1]
    return SteeringFit(gain=float(gain), offset_rad=float(offset), latency_s=float(latency), rmse_rad=math.sqrt(cost))

"""The drive fitted to logged runs (``LogArrays``, ``testbed.identify.actuator_fit``): its latency, lag and a throttle
car's speed table, from the speed.

The first-order lag v' = (v_ss(u(t - latency)) - v) / T over both pieces of an interval (the commands delayed as
``actuator_fit`` says): v_k+1 = e1 e2 v_k + e2 (1 - e1) v_ss(u_before) + (1 - e2) v_ss(u_after), e1 = exp(-r / T),
e2 = exp(-(dt - r) / T) (``predicted_speed``: one step from the logged v_k). The fits compare the speed simulated
by that law over the whole run from its first sample (``simulated_speed``: 0 for a run from rest) with the logged
one: an output error, which a noisy logged speed does not bias (a one-step fit regresses on the noisy v_k and
finds the lag too short). A speed car's v_ss is its command (``fit_speed_lag``: T by least squares); a throttle
car's is its speed table, and the simulated speed is linear in the table's values for a given T
(``fit_speed_table``: linear least squares on a grid of T, refined between neighbours). ``fit_drive``: the drive
latency on a grid of sample resolution (each point the best lag and table for it), refined between the best
point's neighbours.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from scipy.signal import lfilter

from testbed.car.spec import VehicleSpec
from testbed.car.speed_map import SpeedMap
from testbed.identify.actuator_fit import LogArrays, delayed, grid_then_refine, latency_grid

MIN_KNOT_SUPPORT = 5.0
"""A speed-table knot is fitted only where the logs' throttles put at least this many samples' weight on it."""
LAG_GRID_S = tuple(float(x) for x in np.geomspace(0.01, 2.0, 61))
"""The drive lags tried before the refinement, s."""


def predicted_speed(
    logs: LogArrays, car: VehicleSpec, *, latency_s: float, lag_s: float, table_mps: Sequence[float] = ()
) -> np.ndarray:
    """v_k+1 by the drive's lag ``lag_s`` (module docstring) with drive latency ``latency_s``, the speed table
    ``table_mps`` at ``car``'s knots for a throttle car, a speed car's acceleration clipped to its limit;
    shape ``(n_runs, n - 1)``, m/s."""
    before, after, r = delayed(logs.drive, np.where(logs.at_rest, 0.0, logs.drive[:, 0]), latency_s, logs.dt)
    if car.actuation == "throttle":
        speed_map = SpeedMap(np.array(car.speed_table_tau), np.array(table_mps, dtype=float))
        before, after = speed_map.speed(before), speed_map.speed(after)
    first, second = math.exp(-r / lag_s), math.exp(-(logs.dt - r) / lag_s)
    v = logs.v[:, :-1]
    step = first * second * v + second * (1 - first) * before + (1 - second) * after - v
    if math.isfinite(car.accel_max_mps2):
        step = np.clip(step, -car.accel_max_mps2 * logs.dt, car.accel_max_mps2 * logs.dt)
    return v + step


def _lag_law(logs: LogArrays, r: float, lag_s: float) -> tuple[float, float, float]:
    """(a, b_before, b_after) of v_k+1 = a v_k + b_before v_ss(u_before) + b_after v_ss(u_after)."""
    first, second = math.exp(-r / lag_s), math.exp(-(logs.dt - r) / lag_s)
    return first * second, second * (1 - first), 1 - second


def _start_speed(logs: LogArrays) -> np.ndarray:
    """Each run's simulated speed at t_0: 0 from rest, else the logged one, shape ``(n_runs,)``."""
    return np.where(logs.at_rest, 0.0, logs.v[:, 0])


def _first_order(a: float, forcing: np.ndarray, start: np.ndarray) -> np.ndarray:
    """y_k = a y_k-1 + forcing_k along axis 1 with y_-1 = ``start`` (broadcast over any trailing axes)."""
    initial = np.broadcast_to(a * start.reshape(start.shape + (1,) * (forcing.ndim - 1)), forcing[:, :1].shape)
    return lfilter([1.0], [1.0, -a], forcing, axis=1, zi=initial)[0]


def simulated_speed(
    logs: LogArrays, car: VehicleSpec, *, latency_s: float, lag_s: float, table_mps: Sequence[float] = ()
) -> np.ndarray:
    """v_1 .. v_n-1 simulated by the drive's lag law (module docstring) over each whole run from its first sample
    (0 for a run from rest), the commands delayed by ``latency_s``, the speed table ``table_mps`` at ``car``'s knots
    for a throttle car, a speed car's acceleration clipped to its limit; shape ``(n_runs, n - 1)``, m/s."""
    before, after, r = delayed(logs.drive, np.where(logs.at_rest, 0.0, logs.drive[:, 0]), latency_s, logs.dt)
    if car.actuation == "throttle":
        speed_map = SpeedMap(np.array(car.speed_table_tau), np.array(table_mps, dtype=float))
        before, after = speed_map.speed(before), speed_map.speed(after)
    a, b_before, b_after = _lag_law(logs, r, lag_s)
    forcing = b_before * before + b_after * after
    start = _start_speed(logs)
    v = _first_order(a, forcing, start)
    if not math.isfinite(car.accel_max_mps2):
        return v
    limit = car.accel_max_mps2 * logs.dt
    previous = np.concatenate([start[:, None], v[:, :-1]], axis=1)
    if np.all(np.abs(v - previous) <= limit):  # the limit never binds: the linear recursion is exact
        return v
    out, speed = np.empty_like(forcing), start
    for k in range(forcing.shape[1]):
        speed = speed + np.clip((a - 1) * speed + forcing[:, k], -limit, limit)
        out[:, k] = speed
    return out


def fit_speed_lag(logs: LogArrays, car: VehicleSpec, mask: np.ndarray, *, latency_s: float) -> tuple[float, float]:
    """A speed car's lag T whose ``simulated_speed`` best matches v_k+1 at ``mask``, and the residual's RMSE: least
    squares over a grid of lags, refined between neighbours (s, m/s)."""
    measured = logs.v[:, 1:][mask]

    def cost(t: float) -> float:
        return float(np.mean((simulated_speed(logs, car, latency_s=latency_s, lag_s=t)[mask] - measured) ** 2))

    lag, mse = grid_then_refine(cost, LAG_GRID_S, xatol=1e-4)
    return lag, math.sqrt(mse)


def knot_weights(drive: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """W with ``SpeedMap(knots, m).speed(drive) == W @ m`` for every table m, shape ``(*drive.shape, len(knots))``:
    linear interpolation through the origin, odd in the throttle, extrapolated along the last segment."""
    grid = np.concatenate([[0.0], knots])
    a = np.abs(drive)
    segment = np.clip(np.searchsorted(grid, a, side="right") - 1, 0, len(knots) - 1)
    frac = (a - grid[segment]) / (grid[segment + 1] - grid[segment])
    weights = np.zeros((*a.shape, len(grid)))
    np.put_along_axis(weights, segment[..., None], (1 - frac)[..., None], axis=-1)
    np.put_along_axis(weights, segment[..., None] + 1, frac[..., None], axis=-1)
    return np.sign(drive)[..., None] * weights[..., 1:]


def spread_matrix(knots: np.ndarray, table: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """P with the full table = P @ (the values at the ``fitted`` knots), shape ``(len(knots), fitted.sum())``: a
    knot without data gets the car's value ``table`` scaled by the fitted/car ratio, interpolated linearly between
    the nearest fitted knots (constant beyond them)."""
    index = np.flatnonzero(fitted)
    spread = np.zeros((len(knots), len(index)))
    for column, i in enumerate(index):
        basis = np.zeros(len(index))
        basis[column] = 1.0
        spread[:, column] = table * np.interp(knots, knots[index], basis) / table[i]
    return spread


@dataclasses.dataclass(frozen=True, kw_only=True)
class TableFit:
    """A throttle car's fitted drive: lag (s), table at the car's knots (m/s), which knots the logs reached, and
    the simulated speed's RMSE on the fit samples (m/s)."""

    lag_s: float
    table_mps: tuple[float, ...]
    fitted_knots: tuple[bool, ...]
    rmse_mps: float


def fit_speed_table(logs: LogArrays, car: VehicleSpec, mask: np.ndarray, *, latency_s: float) -> TableFit | None:
    """A throttle car's speed table (at its knots) and lag whose ``simulated_speed`` best matches v_k+1 at ``mask``:
    for each lag of a grid (refined between neighbours) the table by linear least squares (the simulated speed is
    linear in it), over the knots that carry at least ``MIN_KNOT_SUPPORT`` samples' weight (the others scaled from
    the car's table, ``spread_matrix``); then made positive and increasing. None when the logs reach no knot."""
    knots, table = np.array(car.speed_table_tau), np.array(car.speed_table_mps)
    before, after, r = delayed(logs.drive, np.where(logs.at_rest, 0.0, logs.drive[:, 0]), latency_s, logs.dt)
    w_before, w_after = knot_weights(before, knots), knot_weights(after, knots)
    fitted = 0.5 * (np.abs(w_before[mask]) + np.abs(w_after[mask])).sum(axis=0) >= MIN_KNOT_SUPPORT
    if not fitted.any():
        return None
    spread = spread_matrix(knots, table, fitted)
    w_before, w_after = w_before @ spread, w_after @ spread
    start, measured = _start_speed(logs), logs.v[:, 1:][mask]
    solved: dict[float, np.ndarray] = {}

    def cost(lag: float) -> float:
        a, b_before, b_after = _lag_law(logs, r, lag)
        design = _first_order(a, b_before * w_before + b_after * w_after, np.zeros(len(start)))[mask]
        target = measured - _first_order(a, np.zeros(logs.v[:, 1:].shape), start)[mask]
        values, *_ = np.linalg.lstsq(design, target, rcond=None)
        solved[lag] = spread @ values
        return float(np.mean((design @ values - target) ** 2))

    lag, mse = grid_then_refine(cost, LAG_GRID_S, xatol=1e-4)
    values = np.maximum.accumulate(np.maximum(solved[lag], 1e-6)) + np.arange(len(knots)) * 1e-9
    return TableFit(
        lag_s=lag,
        table_mps=tuple(float(x) for x in values),
        fitted_knots=tuple(bool(f) for f in fitted),
        rmse_mps=math.sqrt(mse),
    )


@dataclasses.dataclass(frozen=True, kw_only=True)
class DriveFit:
    """The drive's fitted latency (s) and lag (s), a throttle car's table at its knots (m/s; ``()`` for a speed car)
    and which knots the logs reached, and the simulated speed's RMSE on the fit samples (m/s)."""

    latency_s: float
    lag_s: float
    table_mps: tuple[float, ...] = ()
    fitted_knots: tuple[bool, ...] = ()
    rmse_mps: float


def fit_drive(logs: LogArrays, car: VehicleSpec, mask: np.ndarray, *, fit_latency: bool = True) -> DriveFit | None:
    """The drive latency, lag and (a throttle car's) speed table whose simulated speed best matches the log at
    ``mask``: for each
    drive latency of ``latency_grid`` the lag by ``fit_speed_lag`` or the lag and table by ``fit_speed_table``,
    the latency refined between the best grid point's neighbours. Without ``fit_latency`` the latency stays the
    car's. None when a throttle car's logs reach no knot of its table."""
    found: dict[float, DriveFit] = {}

    def cost(latency: float) -> float:
        latency = float(latency)
        if car.actuation == "speed":
            lag, rmse = fit_speed_lag(logs, car, mask, latency_s=latency)
            found[latency] = DriveFit(latency_s=latency, lag_s=lag, rmse_mps=rmse)
        else:
            table = fit_speed_table(logs, car, mask, latency_s=latency)
            if table is None:
                return math.inf
            found[latency] = DriveFit(
                latency_s=latency,
                lag_s=table.lag_s,
                table_mps=table.table_mps,
                fitted_knots=table.fitted_knots,
                rmse_mps=table.rmse_mps,
            )
        return found[latency].rmse_mps ** 2

    if fit_latency:
        latency, best = grid_then_refine(cost, latency_grid(logs.dt), xatol=1e-4)
        latency = float(latency)
    else:
        latency, best = car.drive_latency_s, cost(car.drive_latency_s)
    return found[latency] if math.isfinite(best) else None

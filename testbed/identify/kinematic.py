"""The kinematic bicycle identified from logged runs: the tau -> v map and the speed lag from straight runs (or,
for a speed-commanded car, the lag from every sample).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any, Protocol

import numpy as np

from testbed.car.spec import VehicleSpec
from testbed.plants.kinematic import RISE_FRACTION, BicycleSettings, KinematicBicyclePlant, crossing_time


class Run(Protocol):
    """What ``identify_bicycle`` reads of a logged run (``testbed.data.trajectory.Trajectory`` has it)."""

    t: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    meta: dict[str, Any]

    @property
    def dt(self) -> float: ...


def speed_lag_from_runs(runs: Iterable[Run], low_s: float = 0.01, high_s: float = 5.0) -> float:
    """A speed car's lag T from its logs: v_k+1 - v_k = (1 - e^(-dt / T)) (speed_cmd_k - v_k) by least squares
    over every sample (one row per step), clipped to [``low_s``, ``high_s``], s."""
    num = den = 0.0
    dt = math.nan
    for run in runs:
        dt = run.dt
        v, command = run.states[:, 3], run.inputs[:, 0]
        error = command[:-1] - v[:-1]
        num += float(np.dot(np.diff(v), error))
        den += float(np.dot(error, error))
    share = num / den if den > 0 else math.nan
    if not (0 < share < 1):
        return high_s if not share > 0 else low_s
    return float(min(max(-dt / math.log(1 - share), low_s), high_s))


def identify_bicycle(runs: Iterable[Run], *, control_rate_hz: float | None = None) -> BicycleSettings:
    """Kinematic-bicycle settings with the tau -> v map and speed lag identified from straight runs.

    For each straight run (maneuver "straight", constant positive throttle, from rest): v_ss is the mean
    speed over its last 20 %; the lag is the time to ``RISE_FRACTION`` of v_ss (the median over the runs).
    With no straight runs, the published table and a 0.1 s lag are used. Runs of a speed-commanded vehicle (their
    metadata's ``vehicle``; ``speed_lag_from_runs``) need no straights: the map is the identity and the lag is
    fitted to every sample; the wheelbase is the vehicle's.

    Args:
        runs: logged runs (a ``Dataset`` or trajectories); only the straight ones are used.
        control_rate_hz: the settings' control rate; default the runs' sample rate.

    Returns:
        the settings; their ``speed_map_*`` hold the identified points.
    """
    runs = list(runs)
    raw = runs[0].meta.get("vehicle") if runs else None
    if isinstance(raw, dict) and raw.get("actuation") == "speed":
        car = VehicleSpec.from_dict(raw)
        rate = control_rate_hz or 1.0 / runs[0].dt
        return BicycleSettings(
            **{**KinematicBicyclePlant.vehicle_settings(car), "speed_lag_s": speed_lag_from_runs(runs)},
            control_rate_hz=rate,
        )
    points: dict[float, float] = {}
    lags = []
    dt = None
    for run in runs:
        dt = run.dt
        if run.meta.get("maneuver") != "straight":
            continue
        tau = float(np.median(run.inputs[:, 0]))
        if tau <= 0:
            continue
        v = run.states[:, 3]
        v_ss = float(v[int(0.8 * len(v)) :].mean())
        points[round(tau, 6)] = v_ss
        lag = crossing_time(run.t, v, RISE_FRACTION * v_ss)
        if math.isfinite(lag) and lag > run.t[0]:
            lags.append(lag)
    rate = control_rate_hz or (1.0 / dt if dt else 30.0)
    if not points:
        return BicycleSettings(control_rate_hz=rate)
    taus = sorted(points)
    speeds = np.maximum.accumulate([points[t] for t in taus])  # a map must increase
    speeds = speeds + np.arange(len(speeds)) * 1e-9
    return BicycleSettings(
        control_rate_hz=rate,
        speed_lag_s=float(np.median(lags)) if lags else 0.1,
        speed_map_tau=tuple(taus),
        speed_map_mps=tuple(float(s) for s in speeds),
    )

"""Open-loop prediction evaluation of identified models on held-out runs (issue 4, DESIGN.md §6).

From windows sliding over each held-out run (a start every ``stride`` steps), a model predicts the
state ``h`` seconds ahead from the window's true initial state under the run's recorded inputs. The
error at the horizon is scored: RMSE over windows of the position error (m), the wrapped heading error
(rad) and the speed error (m/s). The kinematic bicycle with the tau -> v map and speed lag identified
from the training runs' straight runs is the reference a user would pick instead.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from testbed.analytic import BicycleSettings, bicycle_rollout
from testbed.dataset import Dataset
from testbed.edmd import prediction_windows
from testbed.errors import ConfigError
from testbed.trajectory import Trajectory

DEFAULT_HORIZONS_S = (0.5, 1.0, 3.0)


class Predictor(Protocol):
    """Anything that predicts many windows at once."""

    def predict_batch(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (x, y, theta, v, delta), shape ``(w, h + 1, 5)``, from ``x0`` ``(w, 5)`` under ``u`` ``(w, h, 2)``."""
        ...


@dataclasses.dataclass(frozen=True)
class BicyclePredictor:
    """The kinematic bicycle as a batch predictor."""

    settings: BicycleSettings

    def predict_batch(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        return bicycle_rollout(x0, u, self.settings)


def identify_bicycle(runs: Dataset | Sequence[Trajectory], *, control_rate_hz: float | None = None) -> BicycleSettings:
    """Kinematic-bicycle settings with the tau -> v map and speed lag identified from straight runs.

    For each straight run (maneuver "straight", constant positive throttle): v_ss is the mean speed over
    its last 20 %; the lag is the time to 63 % of v_ss from rest. With no straight runs, the published
    table and a 0.1 s lag are used (and ``identified_from`` is empty).

    Returns:
        the settings; their ``speed_map_*`` hold the identified points.
    """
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
        above = np.nonzero(v >= 0.632 * v_ss)[0]
        if len(above) and above[0] > 0:
            k = above[0]
            lags.append(run.t[k - 1] + (0.632 * v_ss - v[k - 1]) / (v[k] - v[k - 1]) * (run.t[k] - run.t[k - 1]))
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


@dataclasses.dataclass(frozen=True)
class HorizonScore:
    """Prediction errors at one horizon, over all windows."""

    horizon_s: float
    windows: int
    pos_rmse_m: float
    theta_rmse_rad: float
    v_rmse_mps: float

    def to_dict(self) -> dict[str, float]:
        return {
            "pos_rmse_m": self.pos_rmse_m,
            "theta_rmse_rad": self.theta_rmse_rad,
            "v_rmse_mps": self.v_rmse_mps,
            "windows": self.windows,
        }


def score(
    predictor: Predictor,
    runs: Dataset | Sequence[Trajectory],
    *,
    horizons_s: Sequence[float] = DEFAULT_HORIZONS_S,
    stride: int = 15,
) -> dict[float, HorizonScore]:
    """Open-loop prediction RMSE of ``predictor`` at each horizon over the windows of ``runs``.

    Raises:
        ConfigError: a non-positive horizon, or one longer than every run.
    """
    runs = list(runs)
    if not runs:
        raise ConfigError("evaluation needs at least one run")
    dt = runs[0].dt
    out = {}
    for horizon in horizons_s:
        if not (math.isfinite(horizon) and horizon > 0):
            raise ConfigError(f"--horizon must be a positive number of seconds, got {horizon}")
        steps = max(1, round(horizon / dt))
        batch = prediction_windows(runs, horizon=steps, stride=stride)
        if len(batch.x0) == 0:
            raise ConfigError(f"horizon {horizon} s is longer than every evaluation run")
        errors = [predictor.predict_batch(batch.x0, batch.u)[:, -1] - batch.truth[:, -1]]
        e = np.concatenate(errors)
        heading = np.remainder(e[:, 2] + math.pi, 2 * math.pi) - math.pi
        out[float(horizon)] = HorizonScore(
            horizon_s=float(horizon),
            windows=len(e),
            pos_rmse_m=float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))),
            theta_rmse_rad=float(np.sqrt(np.mean(heading**2))),
            v_rmse_mps=float(np.sqrt(np.mean(e[:, 3] ** 2))),
        )
    return out


def score_by_maneuver(
    predictor: Predictor, dataset: Dataset, *, horizons_s: Sequence[float] = DEFAULT_HORIZONS_S, stride: int = 15
) -> dict[str, dict[float, HorizonScore]]:
    """``score`` per maneuver of ``dataset`` (maneuvers whose runs are all shorter than a horizon are skipped)."""
    out = {}
    for maneuver in sorted(set(dataset.maneuvers)):
        subset = dataset.select(maneuvers=maneuver)
        longest = max(len(r.t) for r in subset) * dataset.dt
        usable = [h for h in horizons_s if h < longest]
        if usable:
            out[maneuver] = score(predictor, subset, horizons_s=usable, stride=stride)
    return out


def horizon_key(horizon: float) -> str:
    """JSON key of a horizon: ``"0.5"``, ``"1.0"``, ``"3.0"``."""
    return f"{float(horizon)}"


def scores_to_dict(scores: dict[float, HorizonScore]) -> dict[str, Any]:
    return {horizon_key(h): s.to_dict() for h, s in scores.items()}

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
        e = predictor.predict_batch(batch.x0, batch.u)[:, -1] - batch.truth[:, -1]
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


@dataclasses.dataclass(frozen=True)
class ModelScores:
    """One model's prediction errors on the held-out runs, overall and per maneuver."""

    name: str
    source: str
    overall: dict[float, HorizonScore]
    by_maneuver: dict[str, dict[float, HorizonScore]]

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "model": self.source,
            "horizons": scores_to_dict(self.overall),
            "by_maneuver": {m: scores_to_dict(s) for m, s in self.by_maneuver.items()},
        }


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Models and the kinematic-bicycle reference scored on the same held-out runs."""

    models: list[ModelScores]
    bicycle: ModelScores
    test_runs: list[str]
    horizons_s: tuple[float, ...]
    bicycle_predictor: BicyclePredictor
    """The reference bicycle, its tau -> v map identified from the training runs."""

    def to_dict(self) -> dict[str, Any]:
        """DESIGN.md §8's keys for the first model (``model``, ``horizons``, ``bicycle``), then ``models``."""
        first = self.models[0]
        return {
            "model": first.source,
            "horizons": scores_to_dict(first.overall),
            "bicycle": scores_to_dict(self.bicycle.overall),
            "models": [m.to_dict() for m in self.models],
            "bicycle_by_maneuver": {m: scores_to_dict(s) for m, s in self.bicycle.by_maneuver.items()},
            "test_runs": self.test_runs,
        }

    def rows(self) -> list[dict[str, Any]]:
        """One row per model (bicycle last) and horizon: overall RMSE, JSON/CSV-ready."""
        out = []
        for m in [*self.models, self.bicycle]:
            for h, s in m.overall.items():
                out.append({"model": m.name, "horizon_s": h, **s.to_dict()})
        return out

    def to_csv(self) -> str:
        header = "model,horizon_s,pos_rmse_m,theta_rmse_rad,v_rmse_mps,windows"
        lines = [header] + [
            f"{r['model']},{r['horizon_s']:g},{r['pos_rmse_m']:.6g},{r['theta_rmse_rad']:.6g},{r['v_rmse_mps']:.6g},"
            f"{r['windows']}"
            for r in self.rows()
        ]
        return "\n".join(lines) + "\n"

    def to_markdown(self) -> str:
        """Position RMSE (mm), heading RMSE (mrad) and speed RMSE (mm/s) per horizon, best position bold."""
        hs = self.horizons_s
        head = (
            "| model | "
            + " | ".join(f"pos {h:g} s [mm]" for h in hs)
            + " | "
            + " | ".join(f"θ {h:g} s [mrad]" for h in hs)
            + " | "
            + " | ".join(f"v {h:g} s [mm/s]" for h in hs)
            + " |"
        )
        rule = "|---" * (1 + 3 * len(hs)) + "|"
        entries = [*self.models, self.bicycle]
        best = {h: min(m.overall[h].pos_rmse_m for m in entries) for h in hs}
        lines = [head, rule]
        for m in entries:
            pos = [
                f"**{m.overall[h].pos_rmse_m * 1e3:.2f}**"
                if m.overall[h].pos_rmse_m == best[h]
                else f"{m.overall[h].pos_rmse_m * 1e3:.2f}"
                for h in hs
            ]
            theta = [f"{m.overall[h].theta_rmse_rad * 1e3:.1f}" for h in hs]
            speed = [f"{m.overall[h].v_rmse_mps * 1e3:.2f}" for h in hs]
            lines.append(f"| {m.name} | " + " | ".join(pos + theta + speed) + " |")
        windows = {h: self.bicycle.overall[h].windows for h in hs}
        lines.append("")
        lines.append(
            f"{len(self.test_runs)} held-out runs; windows per horizon: "
            + ", ".join(f"{h:g} s: {n}" for h, n in windows.items())
            + "."
        )
        return "\n".join(lines) + "\n"


def evaluate_models(
    models: Sequence[tuple[str, str, Predictor]],
    dataset: Dataset,
    train_runs: Sequence[str],
    *,
    horizons_s: Sequence[float] = DEFAULT_HORIZONS_S,
    stride: int = 15,
) -> Evaluation:
    """Score ``models`` ((name, source, predictor)) and the identified bicycle on the runs of ``dataset``
    not in ``train_runs``; the bicycle's tau -> v map comes from the training runs' straight runs.

    Raises:
        ConfigError: no held-out runs.
    """
    train = set(train_runs)
    test = dataset.select(run_ids=[r for r in dataset.run_ids if r not in train])
    if len(test) == 0:
        raise ConfigError("no held-out runs: every run of DATA was used to fit the model")
    training = dataset.select(run_ids=[r for r in dataset.run_ids if r in train])
    bicycle = BicyclePredictor(identify_bicycle(training if len(training) else dataset))
    horizons = tuple(float(h) for h in horizons_s)

    def scored(name: str, source: str, predictor: Predictor) -> ModelScores:
        return ModelScores(
            name,
            source,
            score(predictor, test, horizons_s=horizons, stride=stride),
            score_by_maneuver(predictor, test, horizons_s=horizons, stride=stride),
        )

    return Evaluation(
        models=[scored(*m) for m in models],
        bicycle=scored("kinematic bicycle", "identified tau->v map", bicycle),
        test_runs=list(test.run_ids),
        horizons_s=horizons,
        bicycle_predictor=bicycle,
    )


def example_predictions(
    predictors: dict[str, Predictor], runs: Sequence[Trajectory], *, horizon_s: float, windows_per_run: int = 4
) -> dict[str, list[np.ndarray]]:
    """Predicted (x, y) paths of a few evenly spaced windows per run, for ``figures.prediction_figure``."""
    out: dict[str, list[np.ndarray]] = {name: [] for name in predictors}
    for run in runs:
        steps = max(1, round(horizon_s / run.dt))
        stride = max(1, (len(run.t) - steps - 1) // windows_per_run)
        batch = prediction_windows([run], horizon=steps, stride=stride)
        for name, predictor in predictors.items():
            out[name].append(predictor.predict_batch(batch.x0, batch.u)[:, :, :2])
    return out

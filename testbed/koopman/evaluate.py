"""Open-loop prediction evaluation of identified models on held-out runs (docs/design.md §6).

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
import pandas as pd

from testbed.angles import wrap_angle
from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.koopman.snapshots import prediction_windows
from testbed.plants.kinematic import BicycleSettings, bicycle_rollout

DEFAULT_HORIZONS_S = (0.5, 1.0, 3.0)
BOOTSTRAP = 1000
"""Resamples of the runs behind each position RMSE's 95 % interval."""


class Predictor(Protocol):
    """Anything that predicts many windows at once."""

    def predict_batch(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (x, y, theta, v, delta), shape ``(w, h + 1, 5)``, from ``x0`` ``(w, 5)`` under ``u`` ``(w, h, 2)``."""
        ...


@dataclasses.dataclass(frozen=True)
class BicyclePredictor:
    """The kinematic bicycle of vehicle ``car`` as a batch predictor."""

    settings: BicycleSettings
    car: VehicleSpec = NIGEL

    def predict_batch(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        return bicycle_rollout(x0, u, self.settings, self.car)


@dataclasses.dataclass(frozen=True)
class HorizonScore:
    """Prediction errors at one horizon, over all windows."""

    horizon_s: float
    windows: int
    pos_rmse_m: float
    theta_rmse_rad: float
    v_rmse_mps: float
    pos_rmse_ci95_m: tuple[float, float]
    """The 2.5 and 97.5 percentiles of the position RMSE over ``BOOTSTRAP`` resamples of the runs (with
    replacement; a run's windows go together); both equal the RMSE for one run."""
    runs: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "pos_rmse_m": self.pos_rmse_m,
            "pos_rmse_ci95_m": list(self.pos_rmse_ci95_m),
            "theta_rmse_rad": self.theta_rmse_rad,
            "v_rmse_mps": self.v_rmse_mps,
            "windows": self.windows,
            "runs": self.runs,
        }


def score(
    predictor: Predictor,
    runs: Dataset | Sequence[Trajectory],
    *,
    horizons_s: Sequence[float] = DEFAULT_HORIZONS_S,
    stride: int = 15,
    seed: int = 0,
) -> dict[float, HorizonScore]:
    """Open-loop prediction RMSE of ``predictor`` at each horizon over the windows of ``runs``, the position's
    with its bootstrap interval over runs (drawn with ``seed``).

    Raises:
        ConfigError: a non-positive horizon, or one longer than every run.
    """
    runs = list(runs)
    if not runs:
        raise ConfigError("evaluation needs at least one run")
    dt = runs[0].dt
    out = {}
    check_horizons(horizons_s, runs)
    for horizon in horizons_s:
        steps = max(1, round(horizon / dt))
        batch = prediction_windows(runs, horizon=steps, stride=stride)
        e = predictor.predict_batch(batch.x0, batch.u)[:, -1] - batch.truth[:, -1]
        heading = wrap_angle(e[:, 2])
        squared = e[:, 0] ** 2 + e[:, 1] ** 2
        out[float(horizon)] = HorizonScore(
            horizon_s=float(horizon),
            windows=len(e),
            pos_rmse_m=float(np.sqrt(np.mean(squared))),
            theta_rmse_rad=float(np.sqrt(np.mean(heading**2))),
            v_rmse_mps=float(np.sqrt(np.mean(e[:, 3] ** 2))),
            pos_rmse_ci95_m=bootstrap_rmse(squared, batch.run_index, seed=seed),
            runs=len(np.unique(batch.run_index)),
        )
    return out


def check_horizons(horizons_s: Sequence[float], runs: Dataset | Sequence[Trajectory]) -> None:
    """Raise ``ConfigError`` on a horizon that is not a positive number of seconds, or that no run of ``runs`` is
    long enough to give a window of."""
    longest = max(len(run.t) for run in runs)
    for horizon in horizons_s:
        if not (math.isfinite(horizon) and horizon > 0):
            raise ConfigError(f"--horizon must be a positive number of seconds, got {horizon}")
        if max(1, round(horizon / next(iter(runs)).dt)) + 1 > longest:
            raise ConfigError(f"horizon {horizon} s is longer than every evaluation run")


def bootstrap_rmse(squared: np.ndarray, groups: np.ndarray, *, seed: int = 0) -> tuple[float, float]:
    """The 95 % percentile interval of sqrt(mean(``squared``)) over ``BOOTSTRAP`` resamples of the groups (runs),
    each resample drawing as many groups as there are, with replacement, and keeping each group's windows."""
    names, index = np.unique(groups, return_inverse=True)
    sums = np.bincount(index, weights=squared, minlength=len(names))
    counts = np.bincount(index, minlength=len(names)).astype(np.float64)
    draws = np.random.default_rng(seed).integers(0, len(names), size=(BOOTSTRAP, len(names)))
    rmse = np.sqrt(sums[draws].sum(axis=1) / counts[draws].sum(axis=1))
    low, high = np.percentile(rmse, [2.5, 97.5])
    return float(low), float(high)


def score_by_maneuver(
    predictor: Predictor,
    dataset: Dataset,
    *,
    horizons_s: Sequence[float] = DEFAULT_HORIZONS_S,
    stride: int = 15,
    seed: int = 0,
) -> dict[str, dict[float, HorizonScore]]:
    """``score`` per maneuver of ``dataset`` (maneuvers whose runs are all shorter than a horizon are skipped)."""
    out = {}
    for maneuver in sorted(set(dataset.maneuvers)):
        subset = dataset.select(maneuvers=maneuver)
        longest = max(len(r.t) for r in subset) * dataset.dt
        usable = [h for h in horizons_s if h < longest]
        if usable:
            out[maneuver] = score(predictor, subset, horizons_s=usable, stride=stride, seed=seed)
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
    selection: str = ""
    """How the test runs were chosen, and where the bicycle's map came from (one line each, ``; `` joined)."""

    def to_dict(self) -> dict[str, Any]:
        """docs/design.md §8's keys for the first model (``model``, ``horizons``, ``bicycle``), then ``models``."""
        first = self.models[0]
        return {
            "model": first.source,
            "horizons": scores_to_dict(first.overall),
            "bicycle": scores_to_dict(self.bicycle.overall),
            "models": [m.to_dict() for m in self.models],
            "bicycle_by_maneuver": {m: scores_to_dict(s) for m, s in self.bicycle.by_maneuver.items()},
            "test_runs": self.test_runs,
            "selection": self.selection,
        }

    def rows(self) -> list[dict[str, Any]]:
        """One row per model (bicycle last) and horizon: overall RMSE, JSON/CSV-ready."""
        out = []
        for m in [*self.models, self.bicycle]:
            for h, s in m.overall.items():
                low, high = s.pos_rmse_ci95_m
                scores = {k: v for k, v in s.to_dict().items() if k != "pos_rmse_ci95_m"}
                out.append({"model": m.name, "horizon_s": h, **scores, "pos_ci95_low_m": low, "pos_ci95_high_m": high})
        return out

    def to_pandas(self) -> pd.DataFrame:
        """``rows()`` as a frame: columns ``model, horizon_s, pos_rmse_m, pos_ci95_low_m, pos_ci95_high_m,
        theta_rmse_rad, v_rmse_mps, windows, runs``."""
        columns = ["model", "horizon_s", "pos_rmse_m", "pos_ci95_low_m", "pos_ci95_high_m", "theta_rmse_rad"]
        columns += ["v_rmse_mps", "windows", "runs"]
        return pd.DataFrame(self.rows(), columns=columns)

    def to_csv(self) -> str:
        """``to_pandas()`` as CSV, numbers to 6 significant digits."""
        return self.to_pandas().to_csv(index=False, float_format="%.6g", lineterminator="\n")

    def figure_models(self) -> set[str]:
        """The models worth drawing: the paper's (``lie-paper``), the best with linear inputs and the best
        overall (by position RMSE at the middle horizon); all of them if there are at most three."""
        if len(self.models) <= 3:
            return {m.name for m in self.models}
        horizon = sorted(self.horizons_s)[len(self.horizons_s) // 2]

        def error(m: ModelScores) -> float:
            return m.overall[horizon].pos_rmse_m

        chosen = {min(self.models, key=error).name}
        linear = [m for m in self.models if not m.name.endswith("+bilinear")]
        if linear:
            chosen.add(min(linear, key=error).name)
        chosen |= {m.name for m in self.models if m.name == "lie-paper"}
        return chosen

    def to_markdown(self) -> str:
        """Position RMSE (mm), heading RMSE (mrad) and speed RMSE (mm/s) per horizon, best position bold."""
        hs = self.horizons_s
        head = (
            "| model | "
            + " | ".join(f"pos {h:g} s [mm] (95 % CI)" for h in hs)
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
                (
                    f"**{m.overall[h].pos_rmse_m * 1e3:.2f}**"
                    if m.overall[h].pos_rmse_m == best[h]
                    else f"{m.overall[h].pos_rmse_m * 1e3:.2f}"
                )
                + f" ({_mm(m.overall[h].pos_rmse_ci95_m)})"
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
            + f". The 95 % intervals are a bootstrap over the runs ({BOOTSTRAP} resamples; a run's windows go "
            "together)."
        )
        if self.selection:
            lines += ["", self.selection + "."]
        return "\n".join(lines) + "\n"


def evaluate_models(
    models: Sequence[tuple[str, str, Predictor]],
    test: Dataset,
    bicycle: BicycleSettings,
    *,
    horizons_s: Sequence[float] = DEFAULT_HORIZONS_S,
    stride: int = 15,
    seed: int = 0,
    selection: str = "",
) -> Evaluation:
    """Score ``models`` ((name, source, predictor)) and the kinematic ``bicycle`` on every run of ``test`` (the
    caller chose them, and checked that no model was fitted on them); ``selection`` says how, for the report.

    Raises:
        ConfigError: no runs in ``test``; a horizon as ``score`` refuses.
    """
    if len(test) == 0:
        raise ConfigError("no runs to evaluate on")
    reference = BicyclePredictor(bicycle, test.vehicle())
    horizons = tuple(float(h) for h in horizons_s)

    def scored(name: str, source: str, predictor: Predictor) -> ModelScores:
        return ModelScores(
            name,
            source,
            score(predictor, test, horizons_s=horizons, stride=stride, seed=seed),
            score_by_maneuver(predictor, test, horizons_s=horizons, stride=stride, seed=seed),
        )

    return Evaluation(
        models=[scored(*m) for m in models],
        bicycle=scored("kinematic bicycle", "identified tau->v map", reference),
        test_runs=list(test.run_ids),
        horizons_s=horizons,
        bicycle_predictor=reference,
        selection=selection,
    )


def _mm(interval: tuple[float, float]) -> str:
    return f"{interval[0] * 1e3:.2f}–{interval[1] * 1e3:.2f}"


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

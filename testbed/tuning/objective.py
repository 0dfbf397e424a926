"""How a trial is scored: the study's position error plus a declared steering-effort term; a failed run scores as
failed, never by its errors.

A run that finished scores ``pos_mse + effort_weight * steer_step_rms**2``: ``pos_mse`` the x and y MSEs of the
true state summed (m^2, the tracking stage's metrics, as the regime map's), ``steer_step_rms`` the RMS of the
steering command's change from one control step to the next (rad, ``delta_cmd`` of the run's Parquet file). A run
that failed (``ClosedLoopResult.failure``: it lost the car, mostly fell back, or the plant diverged; or it ended
before its first step) scores ``FAILED_SCORE``. A trial's objective is the mean score over its references and
seeds, so one failed run of n adds at least ``FAILED_SCORE / n``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from testbed.control.closed_loop import LOST_M

EFFORT_WEIGHT = 1e-3
"""The default weight of the steering-effort term, m^2/rad^2: a controller whose command jumps 0.29 rad RMS per step
pays 8.4e-5 m^2, about the position MSE of a good run under the ``paper`` profile."""
FAILED_SCORE = 1.0
"""What a failed run scores, m^2: more than 10 times ``LOST_M ** 2`` (0.09 m^2), the largest position MSE of a run
that did not fail."""


def steer_step_rms(path: str | Path) -> float:
    """RMS of the step-to-step change of a tracking run's steering command ``delta_cmd``, rad (0 for a run of fewer
    than two steps)."""
    steer = pq.read_table(path, columns=["delta_cmd"]).column("delta_cmd").to_numpy()
    steps = np.diff(np.asarray(steer, dtype=float))
    return float(np.sqrt(np.mean(steps**2))) if len(steps) else 0.0


def run_score(metrics: Mapping[str, Any], path: str | Path, effort_weight: float) -> dict[str, Any]:
    """One run's part of the objective (module docstring): ``{"score", "failed", "pos_mse", "steer_step_rms"}``
    (the last two None for a failed run)."""
    if metrics.get("failed") or not metrics.get("steps"):
        return {"score": FAILED_SCORE, "failed": True, "pos_mse": None, "steer_step_rms": None}
    pos_mse = float(metrics["x_mse"]) + float(metrics["y_mse"])
    rms = steer_step_rms(path)
    return {"score": pos_mse + effort_weight * rms**2, "failed": False, "pos_mse": pos_mse, "steer_step_rms": rms}


def trial_value(scores: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A trial's objective from its runs' scores: the mean score, and the mean position MSE and steering-step RMS of
    the runs that did not fail (None if every run failed), and how many failed."""
    kept = [s for s in scores if not s["failed"]]
    return {
        "objective": float(np.mean([s["score"] for s in scores])),
        "pos_mse": float(np.mean([s["pos_mse"] for s in kept])) if kept else None,
        "steer_step_rms": float(math.sqrt(np.mean([s["steer_step_rms"] ** 2 for s in kept]))) if kept else None,
        "failed_runs": len(scores) - len(kept),
        "runs": len(scores),
    }


def describe(effort_weight: float) -> dict[str, Any]:
    """The objective in words and numbers, for a study's record and ``tune``'s output."""
    return {
        "formula": "mean over references x seeds of (pos_mse + effort_weight * steer_step_rms^2); a failed run "
        "scores failed_score",
        "pos_mse": "x_mse + y_mse of the true state, m^2",
        "steer_step_rms": "RMS of delta_cmd[k+1] - delta_cmd[k], rad",
        "effort_weight": effort_weight,
        "failed_score": FAILED_SCORE,
        "failed_run": f"lost the car (more than {LOST_M} m from the reference), mostly fell back, or diverged",
    }

"""How a trial is scored: the study's position error plus a declared actuator-effort term; a failed run scores as
failed, never by its errors.

A run that finished scores

    pos_mse + effort_weight * (steer_step_rms**2 + drive_step_rms**2)
            + min(LIMIT_PENALTY * (over(steer_step_rms, STEER_STEP_LIMIT)**2
                                   + over(drive_step_rms, DRIVE_STEP_LIMIT)**2), PENALTY_CAP),

``pos_mse`` the x and y MSEs of the true state summed (m^2, the tracking stage's metrics, as the regime map's),
``steer_step_rms`` the RMS of the steering command's change from one control step to the next (rad) and
``drive_step_rms`` the drive command's (tau, normalized; or m/s for a speed-commanded car), both the run's metrics
(``testbed.control.effort``), and ``over(x, limit) = max(0, x / limit - 1)``. The weighted term prefers the calmer
of two equally accurate controllers; the limits are what a car owner accepts of a servo and a motor (steering steps
of at most 0.05 rad, throttle steps of at most 0.1), taken 20 % tighter so that settings tuned on a few training
references stay inside them on others: a run 10 % over a limit pays 1e-4 m^2, more than a good run's position MSE,
so the search keeps inside them wherever it can (an exterior penalty, not a hard constraint: a controller that cannot
track within them still gets a score). The penalty stops at ``PENALTY_CAP``, half a failed run's score, so a run that
kept the car always scores better than one that lost it, however hard it worked the servo. A run that failed
(``ClosedLoopResult.failure``: it lost the car, mostly fell back, or the plant diverged; or it ended before its first
step) scores ``FAILED_SCORE``. A trial's objective is the mean score over its references and seeds, so one failed run of
n adds at least ``FAILED_SCORE / n``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from testbed.control.closed_loop import LOST_M

OBJECTIVE_VERSION = 4
"""Bumped when the objective's formula changes (1: the steering term alone; 2: steering and drive; 3: and the
effort limits; 4: their penalty capped), so that a study scored otherwise is another study."""
EFFORT_WEIGHT = 1e-3
"""The default weight of the effort terms, m^2 per (rad or unit of throttle)^2: a controller whose commands jump
0.29 per step pays 8.4e-5 m^2 for each, about the position MSE of a good run under the ``paper`` profile."""
STEER_STEP_LIMIT = 0.04
"""The steering command's step RMS a run may reach before it pays ``LIMIT_PENALTY``, rad (0.05 less 20 %)."""
DRIVE_STEP_LIMIT = 0.08
"""The drive command's step RMS a run may reach before it pays ``LIMIT_PENALTY`` (0.1 less 20 %)."""
LIMIT_PENALTY = 1e-2
"""m^2 per (relative excess over a limit)^2 (module docstring)."""
PENALTY_CAP = 0.5
"""The most the limit penalty adds to a run's score, m^2: half of ``FAILED_SCORE``, so that with the position MSE
of a run that kept the car (below ``LOST_M ** 2``, 0.09 m^2) and its weighted effort it stays below a failed run's."""
FAILED_SCORE = 1.0
"""What a failed run scores, m^2: more than 10 times ``LOST_M ** 2`` (0.09 m^2), the largest position MSE of a run
that did not fail."""


def run_score(metrics: Mapping[str, Any], effort_weight: float) -> dict[str, Any]:
    """One run's part of the objective (module docstring): ``{"score", "failed", "pos_mse", "steer_step_rms",
    "drive_step_rms"}`` (the last three None for a failed run)."""
    if metrics.get("failed") or not metrics.get("steps") or metrics.get("steer_step_rms_rad") is None:
        return {"score": FAILED_SCORE, "failed": True, "pos_mse": None, "steer_step_rms": None, "drive_step_rms": None}
    pos_mse = float(metrics["x_mse"]) + float(metrics["y_mse"])
    steer, drive = float(metrics["steer_step_rms_rad"]), float(metrics["drive_step_rms"])
    excess = over(steer, STEER_STEP_LIMIT) ** 2 + over(drive, DRIVE_STEP_LIMIT) ** 2
    return {
        "score": pos_mse + effort_weight * (steer**2 + drive**2) + min(LIMIT_PENALTY * excess, PENALTY_CAP),
        "failed": False,
        "pos_mse": pos_mse,
        "steer_step_rms": steer,
        "drive_step_rms": drive,
    }


def over(value: float, limit: float) -> float:
    """How far ``value`` is over ``limit``, relative to it: ``max(0, value / limit - 1)``."""
    return max(0.0, value / limit - 1.0)


def trial_value(scores: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A trial's objective from its runs' scores: the mean score, and the mean position MSE and steering-step RMS of
    the runs that did not fail (None if every run failed), and how many failed."""
    kept = [s for s in scores if not s["failed"]]
    return {
        "objective": float(np.mean([s["score"] for s in scores])),
        "pos_mse": float(np.mean([s["pos_mse"] for s in kept])) if kept else None,
        "steer_step_rms": float(math.sqrt(np.mean([s["steer_step_rms"] ** 2 for s in kept]))) if kept else None,
        "drive_step_rms": float(math.sqrt(np.mean([s["drive_step_rms"] ** 2 for s in kept]))) if kept else None,
        "failed_runs": len(scores) - len(kept),
        "runs": len(scores),
    }


def describe(effort_weight: float) -> dict[str, Any]:
    """The objective in words and numbers, for a study's record and ``tune``'s output."""
    return {
        "formula": "mean over references x seeds of (pos_mse + effort_weight * (steer_step_rms^2 + drive_step_rms^2) "
        "+ min(limit_penalty * (over(steer_step_rms, steer_step_limit)^2 + over(drive_step_rms, drive_step_limit)^2), "
        "penalty_cap)), over(x, limit) = max(0, x / limit - 1); a failed run scores failed_score",
        "version": OBJECTIVE_VERSION,
        "pos_mse": "x_mse + y_mse of the true state, m^2",
        "steer_step_rms": "RMS of delta_cmd[k+1] - delta_cmd[k], rad",
        "drive_step_rms": "RMS of the drive command's step (tau, or speed_cmd in m/s)",
        "effort_weight": effort_weight,
        "steer_step_limit": STEER_STEP_LIMIT,
        "drive_step_limit": DRIVE_STEP_LIMIT,
        "limit_penalty": LIMIT_PENALTY,
        "penalty_cap": PENALTY_CAP,
        "failed_score": FAILED_SCORE,
        "failed_run": f"lost the car (more than {LOST_M} m from the reference), mostly fell back, or diverged",
    }

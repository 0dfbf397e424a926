"""The cells of the closed-loop fidelity matrix: one tracking run each, and the matrix they make.

A cell is one controller tracking one reference on one plant (``Cell``, stored as JSON beside the run's
Parquet file). ``matrix_rows`` averages the cells into the matrix (rows: controllers, columns: driven
plants, per maneuver and over all of them); ``matrix_arrays`` lays one metric out as arrays for the heatmap.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from testbed.control.closed_loop import LOST_M
from testbed.control.effort import EFFORT_KEYS
from testbed.files import json_ready
from testbed.studies.common import TRACKED

ALL = "all"
"""The maneuver key of the mean over every reference."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Cell:
    """One tracking run of the matrix: ``controller`` follows ``reference`` on ``plant``.

    Attributes:
        status: ``ok``, or ``failed`` (``error`` says why: the plant diverged or rejected the controller's input,
            or the run failed as ``ClosedLoopResult.failure`` says: it lost the car or mostly fell back).
        x_mse, y_mse: position MSEs, m² (NaN if the plant diverged; a failed run's numbers are kept but never
            averaged). theta_mse: wrapped-heading MSE, rad². v_mse: m²/s².
        max_pos_error_m: the largest distance from the reference, m.
        steer_step_rms_rad, steer_rate_rms_radps, slew_limited_fraction, drive_step_rms: the run's actuator
            effort (``testbed.control.effort``; NaN if it ran no step).
        steps: control steps run. fallbacks: steps whose solve failed and fell back to the previous plan.
        solve_ms_median: the controller's median time per step, ms (not part of the results' identity).
        fingerprint: the key of its tracking run (``testbed.tracking.job.TrackingJob.key``).
    """

    controller: str
    plant: str
    reference: str
    maneuver: str
    status: str
    error: str | None
    x_mse: float
    y_mse: float
    theta_mse: float
    v_mse: float
    max_pos_error_m: float
    steer_step_rms_rad: float
    steer_rate_rms_radps: float
    slew_limited_fraction: float
    drive_step_rms: float
    steps: int
    fallbacks: int
    solve_ms_median: float
    fingerprint: str

    @property
    def pos_mse(self) -> float:
        """x-MSE + y-MSE: the mean squared distance from the reference, m²."""
        return self.x_mse + self.y_mse

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN as None)."""
        return json_ready(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Cell:
        floats = ("x_mse", "y_mse", "theta_mse", "v_mse", "max_pos_error_m", *EFFORT_KEYS, "solve_ms_median")
        return cls(**{k: (math.nan if k in floats and v is None else v) for k, v in values.items()})

    @classmethod
    def from_metrics(cls, metrics: Mapping[str, Any]) -> Cell:
        """The cell of a tracking run's metrics (``testbed.tracking.run.run_job``; its ``method`` label is the
        matrix's controller)."""
        ran = bool(metrics["steps"])
        return cls.from_dict(
            {
                "controller": metrics["method"],
                "plant": metrics["plant"],
                "reference": metrics["reference"],
                "maneuver": metrics["maneuver"],
                "status": "failed" if metrics["failed"] else "ok",
                "error": metrics["failure"],
                **{k: metrics[k] for k in ("x_mse", "y_mse", "theta_mse", "v_mse", "max_pos_error_m", "steps")},
                **{k: metrics.get(k) for k in EFFORT_KEYS},
                "fallbacks": metrics["failures"],
                "solve_ms_median": metrics["solve_ms"]["median"] if ran else None,
                "fingerprint": metrics["key"],
            }
        )


def matrix_rows(cells: Sequence[Cell], *, fit_plants: Mapping[str, str], plants: Sequence[str]) -> list[dict[str, Any]]:
    """The matrix as flat rows, one per (controller, driven plant, maneuver), the maneuvers of ``TRACKED`` that
    the cells have and ``ALL`` (every reference).

    Args:
        cells: tracking runs.
        fit_plants: controller name -> the plant it was identified on (controllers in row order).
        plants: driven plants, in column order.

    Returns:
        dicts with ``controller, fit_plant, plant, maneuver, diagonal`` (identified on the plant it drives),
        ``pos_mse`` [m²], ``x_mse``, ``y_mse``, ``theta_mse`` [rad²] (means over the references that did not
        fail; None if all failed), ``max_pos_error_m`` (of those), the effort (``EFFORT_KEYS``: means over the same
        references), ``n_references``, ``failed`` (diverged, lost the car or mostly fell back), ``lost`` (of the
        failed: ever more than ``LOST_M`` from the reference), ``fallbacks`` (solver fallback steps of the runs that
        did not fail, summed).
    """
    by_key: dict[tuple[str, str, str], list[Cell]] = {}
    for cell in cells:
        for maneuver in (cell.maneuver, ALL):
            by_key.setdefault((cell.controller, cell.plant, maneuver), []).append(cell)
    maneuvers = [m for m in TRACKED if any(c.maneuver == m for c in cells)] + [ALL]
    rows = []
    for controller, fit_plant in fit_plants.items():
        for plant in plants:
            for maneuver in maneuvers:
                group = by_key.get((controller, plant, maneuver), [])
                ok = [c for c in group if c.status == "ok"]

                def mean(values: list[float], ok: list[Cell] = ok) -> float | None:
                    return float(np.mean(values)) if ok else None

                rows.append(
                    {
                        "controller": controller,
                        "fit_plant": fit_plant,
                        "plant": plant,
                        "maneuver": maneuver,
                        "diagonal": fit_plant == plant,
                        "pos_mse": mean([c.pos_mse for c in ok]),
                        "x_mse": mean([c.x_mse for c in ok]),
                        "y_mse": mean([c.y_mse for c in ok]),
                        "theta_mse": mean([c.theta_mse for c in ok]),
                        "max_pos_error_m": float(max(c.max_pos_error_m for c in ok)) if ok else None,
                        **{key: _finite_mean([getattr(c, key) for c in ok]) for key in EFFORT_KEYS},
                        "n_references": len(group),
                        "failed": len(group) - len(ok),
                        "lost": sum(c.max_pos_error_m > LOST_M for c in group),
                        "fallbacks": int(sum(c.fallbacks for c in ok)),
                    }
                )
    return rows


def _finite_mean(values: list[float]) -> float | None:
    """The mean of the finite ``values``, None if there is none."""
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def matrix_arrays(
    rows: Sequence[Mapping[str, Any]], key: str, controllers: Sequence[str], plants: Sequence[str]
) -> dict[str, np.ndarray]:
    """maneuver -> the matrix of ``key`` (controllers x plants; NaN where every reference failed or none ran)."""
    out: dict[str, np.ndarray] = {}
    for row in rows:
        matrix = out.setdefault(row["maneuver"], np.full((len(controllers), len(plants)), math.nan))
        value = row[key]
        matrix[controllers.index(row["controller"]), plants.index(row["plant"])] = math.nan if value is None else value
    return out


def cell_path(folder: Path, cell: Cell) -> Path:
    """The ``.parquet`` of a finished cell under the cells ``folder``."""
    return folder / cell.controller / cell.plant / f"{cell.reference}.parquet"

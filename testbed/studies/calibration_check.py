"""The multi-step check of a calibration to logs, and whether ``testbed calibrate --to-logs`` writes the spec.

The one-step residuals a fit minimizes (``testbed.identify.calibrate_logs``) can fall while the spec's plants drift
further from the logs over a second. So the given and the fitted vehicle are each replayed on the validation runs
as ``testbed fidelity --logs`` replays logs (``testbed.studies.sim_to_real.log_fidelity``: each run's commands,
open loop, from its first state, at its rate, on each plant of ``CHECK_PLANTS``) and scored by ``METRICS``: the
position error at 0.5 s and at 1 s and the heading RMSE over the run (``testbed.studies.fidelity.open_loop
.divergence``), each the mean over the runs both vehicles' replays finished. The fitted spec is accepted when, on
every plant, the metrics' relative changes (fitted over given, less 1; a change within the metric's ``RESOLUTION``
counts as none) average at most ``TOLERANCE``, none exceeds ``MAX_GROWTH``, and the plant fails on no more runs;
otherwise ``CalibrationCheck.worse`` says what grew, by how much. (Per plant and on average, because a right
parameter can lengthen one horizon's error a little where the given spec's errors had cancelled, as the planted
example's steering gain does at 0.5 s in docs/sim-to-real.md.)

The latencies are the fragile part of a fit: the kinematic servo and lag models read any unmodelled lag of the car
as latency (the MuJoCo car's PD steering link and torque-driven drive among them, which its plant then has twice).
So ``calibrate_and_check`` first replays the fit runs (never the validation runs) under the given vehicle and
under fits that hold the latencies at the given values in the order of ``LATENCY_CHOICES``, keeps the first that
makes no metric worse there (the full fit if none does), and checks that one on the validation runs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from testbed.car.spec import VehicleSpec
from testbed.data.dataset import Dataset
from testbed.files import json_ready
from testbed.identify.calibrate_logs import LogCalibration, calibrate_to_logs
from testbed.studies.fidelity.open_loop import divergence
from testbed.studies.sim_to_real import LOG_PLANTS, log_fidelity

CHECK_PLANTS = LOG_PLANTS
"""The plants the check replays the validation runs on: those ``fidelity --logs`` replays logs on by default."""
METRICS = {
    "pos_error_0.5s_m": ("position error at 0.5 s", 1e3, "mm"),
    "pos_error_1s_m": ("position error at 1 s", 1e3, "mm"),
    "theta_rmse_rad": ("heading RMSE", 1e3, "mrad"),
}
"""Metric -> (what it is, scale to the unit shown, unit shown)."""
TOLERANCE = 0.01
"""A plant's replays are worse when its metrics' relative changes average more than this."""
MAX_GROWTH = 0.10
"""... or when one of them grows by more than this share of its value under the given vehicle."""
LATENCY_CHOICES = ((), ("drive_latency_s",), ("steer_latency_s",), ("steer_latency_s", "drive_latency_s"))
"""The latencies held at the given values, in the order tried: none (both fitted), the drive's, the steering's,
both."""
RESOLUTION = {"pos_error_0.5s_m": 1e-4, "pos_error_1s_m": 1e-4, "theta_rmse_rad": 1e-4}
"""A change smaller than this is none (m, m, rad): logs that a plant replays exactly score 0 under the given
vehicle, and a tenth of a millimetre or milliradian is below what a pose log resolves."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class CalibrationCheck:
    """The given and the fitted vehicle replayed on the validation runs (module docstring).

    Attributes:
        runs: the validation runs' ids. plants: the plants replayed. tolerance: the mean relative change a plant's
            metrics may have (``TOLERANCE``; one metric may grow by ``MAX_GROWTH``).
        before, after: plant -> metric (``METRICS``) -> mean over the runs both replays finished; and ``runs`` (how
            many those are) and ``failed`` (runs the plant failed on under that vehicle).
        worse: one phrase per plant whose replays got worse (module docstring): the metrics that grew, and their
            mean change; or that it failed on more runs.
    """

    runs: tuple[str, ...]
    plants: tuple[str, ...]
    tolerance: float
    before: dict[str, dict[str, float]]
    after: dict[str, dict[str, float]]
    worse: tuple[str, ...]

    @property
    def accepted(self) -> bool:
        """Whether nothing got worse."""
        return not self.worse

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every field, and ``accepted``."""
        return json_ready({**dataclasses.asdict(self), "accepted": self.accepted})

    def to_text(self) -> str:
        """The errors before -> after per plant and metric, then the verdict."""
        lines = [
            f"multi-step errors on the {len(self.runs)} validation runs (replayed as fidelity --logs does, mean over "
            "runs), given vehicle -> fitted:"
        ]
        for plant in self.plants:
            before, after = self.before[plant], self.after[plant]
            shown = [
                f"{what} {before[m] * scale:.4g} -> {after[m] * scale:.4g} {unit}"
                for m, (what, scale, unit) in METRICS.items()
            ]
            failed = (
                f"; failed on {before['failed']} -> {after['failed']} runs"
                if before["failed"] or after["failed"]
                else ""
            )
            lines.append(f"  {plant:18s} " + ", ".join(shown) + failed)
        verdict = "none worse" if self.accepted else "worse: " + "; ".join(self.worse)
        lines.append(
            f"  (a plant is worse where its metrics' changes average over {self.tolerance:.0%} or one grows over "
            f"{MAX_GROWTH:.0%}): {verdict}"
        )
        return "\n".join(lines)


def multistep_errors(dataset: Dataset, vehicle: VehicleSpec, plants: Sequence[str]) -> dict[str, list[dict]]:
    """Plant -> per run of ``dataset`` (in order) the ``METRICS`` of ``vehicle``'s replay, or ``{"failed": message}``
    (``log_fidelity``'s replays and scores; the 0.5 s error is ``divergence``'s end error of the first 0.5 s, NaN for
    a shorter run)."""
    result = log_fidelity(dataset, vehicle, plants=plants)
    out: dict[str, list[dict]] = {plant: [] for plant in plants}
    for run in dataset:
        k = round(0.5 / run.dt)
        for plant in plants:
            scores = result.per_log[run.run_id][plant]
            if "failed" in scores:
                out[plant].append(scores)
                continue
            path = result.paths[run.run_id][plant]
            early = divergence(run.states[: k + 1], path[: k + 1], run.dt)["pos_error_end_m"]
            row = {"pos_error_0.5s_m": early if k < len(run.t) else math.nan}
            out[plant].append(row | {m: scores[m] for m in ("pos_error_1s_m", "theta_rmse_rad")})
    return out


def _summary(rows: list[dict], both: list[bool]) -> dict[str, float]:
    """Each metric's mean over the runs ``both`` marks (NaN where no run has it), ``runs``, ``failed``."""
    kept = [row for row, keep in zip(rows, both, strict=True) if keep]
    means = {}
    for metric in METRICS:
        finite = [row[metric] for row in kept if math.isfinite(row[metric])]
        means[metric] = float(np.mean(finite)) if finite else math.nan
    return {**means, "runs": len(kept), "failed": sum("failed" in row for row in rows)}


def _compare(
    given: dict[str, list[dict]], fitted: dict[str, list[dict]], plants: Sequence[str], tolerance: float
) -> tuple[dict, dict, list[str]]:
    """(before, after, worse) from the per-run errors of the given and the fitted vehicle (module docstring)."""
    before, after, worse = {}, {}, []
    for plant in plants:
        rows = given[plant], fitted[plant]
        both = [not ("failed" in a or "failed" in b) for a, b in zip(*rows, strict=True)]
        before[plant], after[plant] = _summary(rows[0], both), _summary(rows[1], both)
        if after[plant]["failed"] > before[plant]["failed"]:
            worse.append(f"{plant} fails on {after[plant]['failed']} runs (was {before[plant]['failed']})")
        changes, grown = [], []
        for metric, (what, scale, unit) in METRICS.items():
            was, now = before[plant][metric], after[plant][metric]
            if not (math.isfinite(was) and math.isfinite(now)):
                continue
            change = 0.0 if abs(now - was) <= RESOLUTION[metric] else (now / was - 1 if was > 0 else math.inf)
            changes.append(change)
            if change > 0:
                growth = f" ({change:+.0%})" if math.isfinite(change) else ""
                grown.append((change, f"{what} {was * scale:.4g} -> {now * scale:.4g} {unit}{growth}"))
        mean = float(np.mean(changes)) if changes else 0.0
        if mean > tolerance or any(change > MAX_GROWTH for change, _ in grown):
            overall = f" (its metrics' mean change {mean:+.0%})" if math.isfinite(mean) else ""
            worse.append(f"{plant} {', '.join(text for _, text in grown)}{overall}")
    return before, after, worse


def _runs(dataset: Dataset, ids: Sequence[str]) -> Dataset:
    return Dataset(tuple(dataset[r] for r in ids))


def check_calibration(
    dataset: Dataset,
    calibration: LogCalibration,
    *,
    plants: Sequence[str] = CHECK_PLANTS,
    tolerance: float = TOLERANCE,
) -> CalibrationCheck:
    """Replay ``calibration``'s validation runs of ``dataset`` under its given and its fitted vehicle on ``plants``
    and compare (module docstring).

    Raises:
        ConfigError: an unknown plant (``log_fidelity``).
    """
    ids = tuple(calibration.report["split"]["validation_runs"])
    runs = _runs(dataset, ids)
    given, fitted = (multistep_errors(runs, car, plants) for car in (calibration.given, calibration.spec))
    before, after, worse = _compare(given, fitted, plants, tolerance)
    return CalibrationCheck(
        runs=ids, plants=tuple(plants), tolerance=tolerance, before=before, after=after, worse=tuple(worse)
    )


@dataclasses.dataclass(frozen=True, kw_only=True)
class CheckedCalibration:
    """A calibration whose latencies were chosen on the fit runs' replays, and its check on the validation runs.

    Attributes:
        calibration: the fit chosen (``calibrate_and_check``). check: its check on the validation runs.
        selection: each fit tried on the fit runs, in order: ``held`` (the latencies held at the given values) and
            ``worse`` (what grew; empty for the one chosen, unless none passed).
    """

    calibration: LogCalibration
    check: CalibrationCheck
    selection: tuple[dict[str, list[str]], ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the calibration's ``to_dict``, with ``multistep`` (the check) and ``latency_selection``."""
        return json_ready(
            {**self.calibration.to_dict(), "multistep": self.check.to_dict(), "latency_selection": self.selection}
        )

    def to_text(self) -> str:
        """The calibration's text, the latency selection, the check."""
        tried = []
        for row in self.selection:
            held = ", ".join(row["held"]) or "none"
            tried.append(f"holding {held}: " + ("; ".join(row["worse"]) if row["worse"] else "none worse"))
        lines = [self.calibration.to_text(), "latencies chosen on the fit runs' replays (the first with none worse):"]
        lines += [f"  {line}" for line in tried]
        return "\n".join([*lines, self.check.to_text()])


def calibrate_and_check(
    dataset: Dataset,
    vehicle: VehicleSpec,
    *,
    seed: int = 0,
    validation_fraction: float = 0.3,
    plants: Sequence[str] = CHECK_PLANTS,
    tolerance: float = TOLERANCE,
) -> CheckedCalibration:
    """``calibrate_to_logs``, its latencies chosen on the fit runs and the choice checked on the validation runs
    (module docstring).

    Raises:
        DataError, ConfigError: from ``calibrate_to_logs`` and ``check_calibration``.
    """
    options = {"seed": seed, "validation_fraction": validation_fraction}
    full = calibrate_to_logs(dataset, vehicle, **options)
    fit_runs = _runs(dataset, full.report["split"]["fit_runs"])
    given = multistep_errors(fit_runs, full.given, plants)
    chosen, selection = full, []
    for hold in LATENCY_CHOICES:
        if any(field not in full.fitted for field in hold):
            continue  # a latency the logs could not time is the given one already
        candidate = calibrate_to_logs(dataset, vehicle, **options, hold=hold) if hold else full
        *_, worse = _compare(given, multistep_errors(fit_runs, candidate.spec, plants), plants, tolerance)
        selection.append({"held": list(hold), "worse": worse})
        if not worse:
            chosen = candidate
            break
    check = check_calibration(dataset, chosen, plants=plants, tolerance=tolerance)
    return CheckedCalibration(calibration=chosen, check=check, selection=tuple(selection))

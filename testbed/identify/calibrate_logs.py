"""Vehicle parameters fitted to logged runs: ``testbed calibrate --to-logs DIR`` (docs/calibrate-to-logs.md).

``calibrate_to_logs`` splits the runs by run into fit and validation runs (seeded), fits on the fit runs what
the logged signals identify (``testbed.identify.actuator_fit``, ``drive_fit``):

- the steering servo's gain, offset and the steering latency, from the heading (x, y are not used);
- the drive, from the speed: its latency, and a speed car's lag or a throttle car's lag and speed table (at the
  vehicle's knots; those the logs' throttles do not reach are scaled from the vehicle's table);
- a lower bound on the friction mu, where the logs' lateral acceleration |v omega| comes near mu g;

and reports, per parameter group (``GROUPS``), the given and the fitted values, and the one-step residuals of the
heading and speed on the validation runs under the given vehicle (before) and the fitted one (after). Geometry,
mass, inertia, the steering range and slew rate and the tires' cornering stiffness are the given vehicle's. (The
multi-step check on the validation runs, and whether the spec is written, is ``testbed.studies.calibration_check``.)
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from testbed.car.spec import LATENCY_FIELDS, VehicleSpec, load_vehicle
from testbed.data.dataset import Dataset
from testbed.errors import ConfigError, DataError
from testbed.files import json_ready
from testbed.identify.actuator_fit import (
    MIN_SPEED_MPS,
    SKIP_S,
    LogArrays,
    fit_steering,
    heading_increments,
)
from testbed.identify.drive_fit import MIN_KNOT_SUPPORT, fit_drive, predicted_speed
from testbed.plants.base import GRAVITY_MPS2

MIN_SAMPLES = 10
"""A run takes part when it has at least this many heading samples (moving, after ``SKIP_S``)."""
MIN_STEER_SPREAD_RAD = 0.05
"""The steering commands must spread this much to separate the gain from the offset (across the fit runs) and,
within a run, to time the latency, rad."""
MIN_DRIVE_STEP = 0.05
"""The drive command must step this much (as a share of its largest magnitude) to time the drive latency: a start
from rest under a command, or a change within a run."""
HELD = "held at the given value (hold)"
"""Why a latency ``calibrate_to_logs`` was told to hold was not fitted."""
MU_SHARE = 0.8
"""The logs bound mu from below only where their peak lateral acceleration exceeds this share of mu g."""
NOT_FROM_LOGS = "geometry, mass, inertia, steering range and slew rate, cornering stiffness"
"""What the logs' signals do not identify (the given vehicle's values stay)."""
GROUPS = {
    "steering gain and offset": ("steer_gain", "steer_offset_rad"),
    "latencies": ("steer_latency_s", "drive_latency_s"),
    "drive lag and speed table": ("speed_lag_s", "speed_table_mps"),
    "mu bound": ("mu",),
}
"""The parameter groups the report lists, each with its spec fields (a speed car has no speed table)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class LogCalibration:
    """What ``calibrate_to_logs`` found.

    Attributes:
        given: the vehicle given (the starting point).
        spec: the given vehicle with the fitted fields replaced (name ``<name>-fit``).
        fitted: the fitted spec fields and their values (only those the logs identified).
        report: the split, the residuals before/after on the validation runs, what was identified and how,
            what was not and why (``calibrate_to_logs``).
    """

    given: VehicleSpec
    spec: VehicleSpec
    fitted: dict[str, Any]
    report: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``fitted``, ``report`` and the fitted ``vehicle`` (``VehicleSpec.to_dict``)."""
        return json_ready({"fitted": self.fitted, "report": self.report, "vehicle": self.spec.to_dict()})

    def to_text(self) -> str:
        """A few lines: the split, each parameter group's fields (given -> fitted, or kept and why), what the logs
        cannot identify, the one-step residuals."""
        r = self.report
        split = r["split"]
        lines = [
            f"vehicle {r['vehicle']} -> {self.spec.name}: {len(split['fit_runs'])} fit runs, "
            f"{len(split['validation_runs'])} validation runs" + (f" ({split['note']})" if split.get("note") else "")
        ]
        for group, fields in r["groups"].items():
            lines.append(f"{group}:")
            for field, row in fields.items():
                before, after = _shown(row["before"]), _shown(row["after"])
                if "identified" in row:
                    lines.append(f"  {field:18s} {before} -> {after}  ({row['identified']})")
                else:
                    lines.append(f"  {field:18s} {before} kept: {row['kept']}")
        for field, why in r["not_identified"].items():
            if not any(field in fields for fields in r["groups"].values()):
                lines.append(f"kept {field}: {why}")
        lines.append("one-step residuals on the validation runs (RMS), given vehicle -> fitted:")
        for name, row in r["residuals"].items():
            lines.append(f"  {name:12s} {row['before']:.4g} -> {row['after']:.4g}  ({row['samples']} samples)")
        return "\n".join(lines)


def _shown(value: Any) -> str:
    if isinstance(value, tuple | list):
        return "[" + ", ".join(f"{v:.4g}" for v in value) + "]"
    return f"{value:.5g}"


def split_runs(run_ids: list[str], *, seed: int, validation_fraction: float) -> tuple[list[str], list[str], str]:
    """(fit ids, validation ids, a note): round(fraction * n) runs (at least 1, at most n - 1) drawn for
    validation by a generator seeded by ``seed`` from the ids sorted; one run is both (the note says so).
    Each list keeps the order of ``run_ids``."""
    if len(run_ids) == 1:
        return list(run_ids), list(run_ids), "one run: fitted and validated on the same run"
    count = min(len(run_ids) - 1, max(1, round(validation_fraction * len(run_ids))))
    drawn = np.random.default_rng(seed).permutation(sorted(run_ids))[:count]
    held = set(drawn.tolist())
    return [r for r in run_ids if r not in held], [r for r in run_ids if r in held], ""


def _usable(logs: LogArrays, dataset: Dataset) -> list[str]:
    """The runs with ``MIN_SAMPLES`` heading samples; ``DataError`` when there are none (too short, or not moving)."""
    counts = logs.heading_mask().sum(axis=1)
    usable = [r for r, n in zip(logs.run_ids, counts, strict=True) if n >= MIN_SAMPLES]
    if usable:
        return usable
    need = SKIP_S + MIN_SAMPLES * logs.dt
    longest = int(np.argmax(logs.length))
    if logs.length[longest] * logs.dt < need:
        raise DataError(
            f"runs too short: the longest, {logs.run_ids[longest]!r}, has "
            f"{logs.length[longest]} samples ({logs.length[longest] * logs.dt:.2f} s); the fit needs runs longer than "
            f"{need:.2f} s ({SKIP_S} s skipped, then {MIN_SAMPLES} samples)"
        )
    fastest = max(float(np.max(np.abs(run.states[:, 3]))) for run in dataset)
    raise DataError(
        f"nothing to fit: no run moves faster than {MIN_SPEED_MPS} m/s for {MIN_SAMPLES} "
        f"samples after its first {SKIP_S} s (fastest |v| {fastest:.4g} m/s)"
    )


def _logs_name(dataset: Dataset) -> str:
    """Where the runs came from: the common folder of their files (a dataset directory, not its ``data``)."""
    files = [s for s in dataset.sources if s != "<memory>"]
    if not files:
        return "runs in memory"
    common = Path(os.path.commonpath(files))
    if common.suffix == ".parquet":
        common = common.parent
    return str(common.parent if common.name == "data" and (common.parent / "manifest.json").is_file() else common)


def _steering(
    logs: LogArrays, car: VehicleSpec, mask: np.ndarray, *, hold_latency: bool
) -> tuple[dict[str, float], dict[str, str], dict[str, str]]:
    """(fitted fields, how each was identified, why the others were not) for the servo and its latency (held at the
    car's with ``hold_latency``)."""
    commands = logs.delta_cmd[:, :-1]
    spread = float(np.ptp(commands[mask]))
    within = max(float(np.ptp(commands[k][mask[k]])) if mask[k].any() else 0.0 for k in range(len(mask)))
    fit_gain, fit_latency = spread >= MIN_STEER_SPREAD_RAD, within >= MIN_STEER_SPREAD_RAD and not hold_latency
    found = fit_steering(logs, car, mask, fit_gain=fit_gain, fit_latency=fit_latency)
    how = "heading increments, nonlinear least squares"
    fitted = {"steer_offset_rad": found.offset_rad}
    identified = {"steer_offset_rad": how}
    missing = {}
    if fit_gain:
        fitted["steer_gain"], identified["steer_gain"] = found.gain, how
    else:
        missing["steer_gain"] = (
            f"the steering commands spread only {spread:.3g} rad (< {MIN_STEER_SPREAD_RAD}): gain and offset "
            "cannot be told apart"
        )
    if fit_latency:
        fitted["steer_latency_s"] = found.latency_s
        identified["steer_latency_s"] = f"heading changes over 0.5 s, grid of {logs.dt:.4g} s over [0, 0.5] s, refined"
    elif hold_latency:
        missing["steer_latency_s"] = HELD
    else:
        missing["steer_latency_s"] = (
            f"no run's steering command changes by {MIN_STEER_SPREAD_RAD} rad while it moves (largest "
            f"{within:.3g} rad): nothing to time"
        )
    order = ("steer_gain", "steer_offset_rad", "steer_latency_s")
    return {k: fitted[k] for k in order if k in fitted}, {k: identified[k] for k in order if k in identified}, missing


def _largest_drive_step(logs: LogArrays) -> float:
    """The largest step of the drive command over the logged samples, a start from rest under a command
    included (what acts before it is no drive), in the drive's unit."""
    held = np.where(logs.at_rest, 0.0, logs.drive[:, 0])
    steps = np.abs(np.diff(np.concatenate([held[:, None], logs.drive], axis=1), axis=1))
    logged = np.arange(logs.drive.shape[1])[None, :] < logs.length[:, None]
    return float(np.max(steps[logged], initial=0.0))


def _drive(
    logs: LogArrays, car: VehicleSpec, *, hold_latency: bool
) -> tuple[dict[str, Any], dict[str, str], dict[str, str], dict[str, Any]]:
    """(fitted fields, how, why not, details) for the drive: its latency (held at the car's with ``hold_latency``),
    lag and (a throttle car's) table."""
    mask = logs.interval_mask()
    step, scale = _largest_drive_step(logs), max(abs(x) for x in car.drive_range)
    fit_latency = step >= MIN_DRIVE_STEP * scale and not hold_latency
    found = fit_drive(logs, car, mask, fit_latency=fit_latency)
    missing = {}
    if hold_latency:
        missing["drive_latency_s"] = HELD
    elif not fit_latency:
        missing["drive_latency_s"] = (
            f"the drive command never steps by {MIN_DRIVE_STEP:.0%} of its range ({MIN_DRIVE_STEP * scale:.3g}; "
            f"largest {step:.3g}), nor starts a run from rest: nothing to time"
        )
    if found is None:
        why = f"the logs' throttles put less than {MIN_KNOT_SUPPORT:g} samples' weight on any knot of the speed table"
        return {}, {}, {**missing, "speed_table_mps": why, "speed_lag_s": why}, {}
    fitted: dict[str, Any] = {"drive_latency_s": found.latency_s} if fit_latency else {}
    identified = (
        {"drive_latency_s": f"speed increments, grid of {logs.dt:.4g} s over [0, 0.5] s (best lag for each), refined"}
        if fit_latency
        else {}
    )
    fitted["speed_lag_s"] = found.lag_s
    if car.actuation == "speed":
        identified["speed_lag_s"] = "speed increments against speed_cmd, least squares"
        return fitted, identified, missing, {}
    knots = [t for t, f in zip(car.speed_table_tau, found.fitted_knots, strict=True) if f]
    others = [t for t, f in zip(car.speed_table_tau, found.fitted_knots, strict=True) if not f]
    how = "speed increments against tau, linear least squares per lag"
    fitted_at = ", ".join(f"{t:g}" for t in knots)
    identified |= {"speed_lag_s": f"{how}, best lag", "speed_table_mps": f"{how}, at knots tau = {fitted_at}"}
    fitted["speed_table_mps"] = found.table_mps
    if others:
        missing["speed_table_mps (unreached knots)"] = (
            f"knots {', '.join(f'{t:g}' for t in others)} not reached by the logs' throttles: the vehicle's values "
            "scaled by the fitted/vehicle ratio of the nearest fitted knots"
        )
    return fitted, identified, missing, {"fitted_knots_tau": knots, "scaled_knots_tau": others}


def _friction(logs: LogArrays, car: VehicleSpec) -> tuple[dict[str, float], dict[str, str], dict[str, str], dict]:
    """(fitted, how, why not, details) for mu: the 99th percentile of |v omega| over moving samples."""
    moving = logs.interval_mask() & (np.abs(logs.v[:, :-1]) >= MIN_SPEED_MPS)
    lateral = np.abs(logs.v[:, :-1] * logs.omega[:, :-1])[moving]
    peak = float(np.percentile(lateral, 99)) if lateral.size else 0.0
    share = peak / (car.mu * GRAVITY_MPS2)
    details = {"peak_lateral_mps2": peak, "share_of_mu_g": share, "statistic": "99th percentile of |v omega|"}
    if share > MU_SHARE:
        mu = max(car.mu, peak / GRAVITY_MPS2)
        how = f"a lower bound: peak |v omega| {peak:.3g} m/s^2 reaches {share:.0%} of mu g"
        return {"mu": mu}, {"mu": how}, {}, details
    why = (
        f"the logs' peak lateral acceleration {peak:.3g} m/s^2 is {share:.0%} of mu g (<= {MU_SHARE:.0%}): "
        "they do not reach the friction limit"
    )
    return {}, {}, {"mu": why}, details


def _groups(
    car: VehicleSpec, spec: VehicleSpec, identified: dict[str, str], missing: dict[str, str]
) -> dict[str, dict[str, dict[str, Any]]]:
    """Per parameter group (``GROUPS``): each field's ``before`` (given) and ``after`` (fitted spec) value, and how it
    was ``identified`` or why it was ``kept``."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for group, fields in GROUPS.items():
        rows = {}
        for field in fields:
            if field == "speed_table_mps" and car.actuation == "speed":
                continue
            row: dict[str, Any] = {"before": getattr(car, field), "after": getattr(spec, field)}
            if field in identified:
                row["identified"] = identified[field]
            else:
                row["kept"] = missing.get(field, "not identified")
            rows[field] = row
        out[group] = rows
    return out


def _residuals(logs: LogArrays, before: VehicleSpec, after: VehicleSpec) -> dict[str, dict[str, Any]]:
    """One-step RMS residuals of the heading increment and the speed on ``logs`` under both vehicles."""
    heading, drive = logs.heading_mask(), logs.interval_mask()
    measured = np.diff(logs.theta, axis=1)
    out: dict[str, dict[str, Any]] = {
        "heading_rad": {"samples": int(heading.sum())},
        "speed_mps": {"samples": int(drive.sum())},
    }
    for label, car in (("before", before), ("after", after)):
        turn = heading_increments(
            logs, car, gain=car.steer_gain, offset_rad=car.steer_offset_rad, latency_s=car.steer_latency_s
        )
        speed = predicted_speed(
            logs, car, latency_s=car.drive_latency_s, lag_s=car.speed_lag_s, table_mps=car.speed_table_mps
        )
        out["heading_rad"][label] = math.sqrt(float(np.mean((turn - measured)[heading] ** 2)))
        out["speed_mps"][label] = math.sqrt(float(np.mean((speed - logs.v[:, 1:])[drive] ** 2)))
    return out


def calibrate_to_logs(
    dataset: Dataset,
    vehicle: str | Path | VehicleSpec | None,
    *,
    seed: int = 0,
    validation_fraction: float = 0.3,
    hold: Collection[str] = (),
) -> LogCalibration:
    """Fit the vehicle parameters the logs identify (module docstring) and report them.

    Args:
        dataset: the logged runs (``testbed import``; a campaign works too), one sample period.
        vehicle: the vehicle the logs are of (a built-in name, a spec file or a spec); its values are the starting
            point and stay where the logs say nothing.
        seed: seed of the fit/validation split.
        validation_fraction: share of the runs held out for validation, in (0, 1).
        hold: latencies (``steer_latency_s``, ``drive_latency_s``) kept at the vehicle's values; what depends on
            them (the servo, the drive's lag and table) is fitted for the values kept.

    Returns:
        the fitted spec, the fitted values and the report (keys ``vehicle``, ``logs``, ``split``, ``given``,
        ``identified``, ``not_identified``, ``groups``, ``residuals``, ``drive``, ``friction``).

    Raises:
        DataError: no runs; runs too short; no run moving (nothing to fit).
        ConfigError: a vehicle of another actuation kind than the logs'; a fraction outside (0, 1); ``hold`` naming
            another field.
    """
    car = load_vehicle(vehicle)
    if set(hold) - set(LATENCY_FIELDS):
        raise ConfigError(f"hold: only {', '.join(LATENCY_FIELDS)} can be held, got {sorted(set(hold))}")
    if len(dataset) == 0:
        raise DataError("the dataset has no runs; import logs with `testbed import` first")
    logs_car = dataset.vehicle()
    if logs_car.actuation != car.actuation:
        raise ConfigError(
            f"vehicle {car.name} is {car.actuation}-commanded but the logs are of "
            f"{logs_car.name}, {logs_car.actuation}-commanded; pass a --vehicle of the logs' kind"
        )
    if not (isinstance(validation_fraction, int | float) and 0 < validation_fraction < 1):
        raise ConfigError(f"validation_fraction must be in (0, 1), got {validation_fraction!r}")
    logs = LogArrays.from_runs(dataset.runs, dataset.dt)
    usable = _usable(logs, dataset)
    fit_ids, validation_ids, note = split_runs(usable, seed=seed, validation_fraction=validation_fraction)
    fit = logs.select(fit_ids)
    fitted, identified, missing = _steering(fit, car, fit.heading_mask(), hold_latency="steer_latency_s" in hold)
    drive_fitted, drive_how, drive_missing, drive = _drive(fit, car, hold_latency="drive_latency_s" in hold)
    mu_fitted, mu_how, mu_missing, friction = _friction(fit, car)
    fitted |= drive_fitted | mu_fitted
    order = [f for fields in GROUPS.values() for f in fields]
    fitted = {f: fitted[f] for f in order if f in fitted}
    identified |= drive_how | mu_how
    missing |= drive_missing | mu_missing
    missing[NOT_FROM_LOGS] = "not identified by x, y, theta, v and the commands: the vehicle's values"
    where = _logs_name(dataset)
    runs = ", ".join(fit_ids[:8]) + (f" and {len(fit_ids) - 8} more" if len(fit_ids) > 8 else "")
    spec = car.replace(
        name=f"{car.name}-fit",
        description=f"{car.name} with {', '.join(fitted)} fitted to {len(fit_ids)} runs of {where} ({runs}) by "
        "testbed calibrate --to-logs",
        source="",
        **fitted,
    )
    skipped = [r for r in logs.run_ids if r not in usable]
    report = {
        "vehicle": car.name,
        "logs": where,
        "split": {
            "seed": seed,
            "validation_fraction": validation_fraction,
            "fit_runs": fit_ids,
            "validation_runs": validation_ids,
            "note": note,
            "skipped_runs": skipped,
        },
        "given": {field: getattr(car, field) for field in fitted},
        "identified": identified,
        "not_identified": missing,
        "groups": _groups(car, spec, identified, missing),
        "residuals": _residuals(logs.select(validation_ids), car, spec),
        "drive": drive,
        "friction": friction,
    }
    return LogCalibration(given=car, spec=spec, fitted=fitted, report=report)

"""``testbed track``: one tracking run, its files named by what made it, and its verdict.

The run's files in ``--out`` are ``NAME.parquet`` (``ClosedLoopResult.to_pandas()``), ``NAME.json`` (the metrics
and what made them) and, with ``--rrd``, ``NAME.rrd``. ``NAME`` is ``--name``, else
``<controller>-<reference run id>-<key>``: ``key`` is the first ``KEY_CHARS`` hex digits of the SHA-256 of the
run (``testbed.tracking.job.TrackingJob.key``: the controller, its full settings, the SHA-256 of its model file,
the identified bicycle it reads, the vehicle, the plant and its full settings, the reference's samples, the
realism profile and seed, the start offset and the fallback threshold), so that runs that differ in any of them
never overwrite each other, and the same run repeated writes the same files. A model or reference at another
period than the plant's is refused (exit 2) before anything is written. A run whose fallback share exceeds
``--max-fallback-share``, that lost the car, or whose plant diverged failed (``testbed.tracking.run``): the
files are written, the reason goes to stderr, and the exit status is 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from testbed.car.spec import load_vehicle
from testbed.cli.arguments import controller_pairs, parse_assignments, parse_offset
from testbed.control.closed_loop import check_reference, check_share
from testbed.control.registry import controller_settings, entry_of
from testbed.data.dataset import load_dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.identify.dynamic import identify_dynamic_bicycle
from testbed.identify.kinematic import identify_bicycle
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings, KinematicBicyclePlant
from testbed.plants.registry import parse_settings
from testbed.realism.profile import load_profile
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import ModelCache, run_job

KEY_CHARS = 10
"""Hex digits of the run's key in its default name."""


def check_name(name: str) -> None:
    """Raise ``ConfigError`` unless ``--name`` is a plain file name (no folder, not empty, not ``.``/``..``)."""
    if not name.strip() or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise ConfigError(f"--name must be a plain file name (no folder separators), got {name!r}")


def run(args: argparse.Namespace) -> int:
    """``testbed track`` (module docstring): exit 0, or 1 for a failed run."""
    entry = entry_of(args.controller)
    check_share(args.max_fallback_share, "--max-fallback-share")
    if args.name is not None:
        check_name(args.name)
    realism = load_profile(args.realism)
    pairs = controller_pairs(args, [args.controller])
    car_spec = load_vehicle(args.vehicle)
    settings = controller_settings(pairs, [args.controller], realism=realism, vehicle=car_spec)[args.controller]
    offset = parse_offset(args.start_offset)
    plant_pairs = parse_assignments(args.set)
    parsed = parse_settings(args.plant, plant_pairs, car_spec)
    period = 1.0 / parsed.control_rate_hz
    if entry.model_inputs is not None and args.model is None:
        raise ConfigError(f"--controller {args.controller} needs --model MODEL.npz")
    models = ModelCache()
    if args.model is not None and entry.model_inputs is not None:
        model = models.load(args.model)
        if abs(model.dt_ - period) > 1e-6 * period:
            raise ConfigError(
                f"{args.model}: the model's sample period is {model.dt_:.6g} s ({1 / model.dt_:.4g} Hz), the plant "
                f"{args.plant} runs at {period:.6g} s ({1 / period:.4g} Hz): fit the model on runs at the plant's rate"
            )
    reference = Trajectory.from_parquet(args.reference)
    check_reference(reference, period, f"reference {args.reference}")
    data = load_dataset(*args.bicycle_data) if args.bicycle_data else None
    bicycle = (
        identify_bicycle(data)
        if data is not None
        else BicycleSettings(**KinematicBicyclePlant.vehicle_settings(car_spec))
    )
    car = None
    if "car" in entry.uses:
        car = identify_dynamic_bicycle(data)[0] if data is not None else DynamicBicycleSettings()
    job = TrackingJob(
        controller=args.controller,
        reference=reference,
        settings=settings,
        model_path=str(args.model) if entry.model_inputs is not None else None,
        bicycle=bicycle,
        car=car,
        plant=args.plant,
        plant_settings=plant_pairs,
        vehicle=car_spec,
        realism=realism,
        seed=args.seed,
        start_offset=offset,
        max_fallback_share=args.max_fallback_share,
        label={"reference_path": str(args.reference)},
    )
    run_id = reference.run_id or Path(args.reference).stem
    key = job.key()
    name = args.name if args.name is not None else f"{args.controller}-{run_id}-{key[:KEY_CHARS]}"
    job = dataclasses.replace(job, path=str(Path(args.out) / f"{name}.parquet"), record=args.rrd)
    metrics = run_job(job, key=key, models=models).metrics
    out = Path(args.out)
    if args.json:
        print(json.dumps(metrics))
    elif metrics["steps"]:
        ms = metrics["solve_ms"]
        print(
            f"{args.controller} tracking {run_id}: x-MSE {metrics['x_mse']:.3e} m^2, y-MSE {metrics['y_mse']:.3e} "
            f"m^2, theta-MSE {metrics['theta_mse']:.3e} rad^2 (true state), {metrics['failures']} fallbacks of "
            f"{metrics['steps']} steps; step time median {ms['median']:.2f} ms, p99 {ms['p99']:.2f} ms; wrote "
            f"{out / name}.parquet, .json" + (", .rrd" if args.rrd else "")
        )
    else:
        print(f"{args.controller} tracking {run_id}: no step was scored; wrote {out / name}.json")
    if metrics["failed"]:
        print(f"testbed track: failed: {metrics['failure']}", file=sys.stderr)
        return 1
    return 0

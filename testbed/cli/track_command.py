"""``testbed track``: one tracking run, its files named by what made it, and its verdict.

The run's files in ``--out`` are ``NAME.parquet`` (``ClosedLoopResult.to_pandas()``), ``NAME.json`` (the metrics
and what made them) and, with ``--rrd``, ``NAME.rrd``. ``NAME`` is ``--name``, else
``<controller>-<reference run id>-<key>``: ``key`` is the first ``KEY_CHARS`` hex digits of the SHA-256 of the
controller (its name, full settings, the SHA-256 of its model file, the bicycle it was given), the vehicle, the
plant (name and full settings), the reference's samples, the realism profile and seed, the start offset and the
fallback threshold, so that runs that differ in any of them never overwrite each other, and the same run
repeated writes the same files. A model or reference at another period than the plant's is refused (exit 2)
before anything is written. A run whose fallback share exceeds ``--max-fallback-share`` or that lost the car
failed (``ClosedLoopResult.failure``): the files are written, the reason goes to stderr, and the exit status is 1.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
from pathlib import Path

from testbed.car.spec import load_vehicle
from testbed.cli.arguments import parse_assignments, parse_offset
from testbed.control.closed_loop import check_reference, check_share
from testbed.control.registry import MODEL_INPUTS, check_controller, controller_settings, track
from testbed.data.dataset import load_dataset
from testbed.data.trajectory import Trajectory, write_parquet
from testbed.driving.campaign import file_sha256
from testbed.errors import ConfigError
from testbed.files import digest, json_ready, write_text_atomic
from testbed.identify.dynamic import identify_dynamic_bicycle
from testbed.identify.kinematic import identify_bicycle
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rerun.recording import recording
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings, KinematicBicyclePlant
from testbed.plants.registry import parse_settings
from testbed.realism.profile import load_profile
from testbed.studies.common import run_key

KEY_CHARS = 10
"""Hex digits of the run's key in its default name."""


def check_name(name: str) -> None:
    """Raise ``ConfigError`` unless ``--name`` is a plain file name (no folder, not empty, not ``.``/``..``)."""
    if not name.strip() or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise ConfigError(f"--name must be a plain file name (no folder separators), got {name!r}")


def track_run(args: argparse.Namespace) -> int:
    """``testbed track`` (module docstring): exit 0, or 1 for a failed run."""
    check_controller(args.controller)
    check_share(args.max_fallback_share, "--max-fallback-share")
    if args.name is not None:
        check_name(args.name)
    realism = load_profile(args.realism)
    pairs = parse_assignments(args.controller_set, "--controller-set")
    car_spec = load_vehicle(args.vehicle)
    settings = controller_settings(pairs, [args.controller], realism=realism, vehicle=car_spec)[args.controller]
    offset = parse_offset(args.start_offset)
    plant_pairs = parse_assignments(args.set)
    parsed = parse_settings(args.plant, plant_pairs, car_spec)
    plant_settings, period = json_ready(dataclasses.asdict(parsed)), 1.0 / parsed.control_rate_hz
    if args.controller in MODEL_INPUTS and args.model is None:
        raise ConfigError(f"--controller {args.controller} needs --model MODEL.npz")
    model = KoopmanEDMDc.load(args.model) if args.model else None
    model_sha256 = file_sha256(Path(args.model)) if args.model else None
    if model is not None and abs(model.dt_ - period) > 1e-6 * period:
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
    if args.controller == "dynamic-bicycle":
        car = identify_dynamic_bicycle(data)[0] if data is not None else DynamicBicycleSettings()
    controller = {
        "controller": args.controller,
        "controller_settings": json_ready(dataclasses.asdict(settings)),
        "model_sha256": model_sha256,
        "bicycle": json_ready(dataclasses.asdict(bicycle)) if model is None else None,
        "car": json_ready(dataclasses.asdict(car)) if car is not None else None,
        "vehicle": car_spec.to_dict(),
        "max_fallback_share": float(args.max_fallback_share),
    }
    fingerprint = digest(controller)
    key = run_key(
        fingerprint,
        reference,
        args.plant,
        realism=realism,
        seed=args.seed,
        start_offset=offset,
        plant_settings=plant_settings,
    )
    run_id = reference.run_id or Path(args.reference).stem
    name = args.name if args.name is not None else f"{args.controller}-{run_id}-{key[:KEY_CHARS]}"
    out = Path(args.out)
    with (
        recording(out / f"{name}.rrd", run_id=name, reference_xy=reference.states[:, :2])
        if args.rrd
        else contextlib.nullcontext()
    ) as recorder:
        closed = track(
            args.controller,
            model,
            bicycle,
            reference,
            settings=settings,
            plant_name=args.plant,
            plant_settings=plant_pairs,
            vehicle=car_spec,
            realism=realism,
            seed=args.seed,
            start_offset=offset,
            recorder=recorder,
            car=car,
            max_fallback_share=args.max_fallback_share,
        )
    identity = {
        "name": name,
        "key": key,
        "controller": args.controller,
        "reference": run_id,
        "reference_path": str(args.reference),
        "plant": args.plant,
        "plant_set": plant_pairs,
        "plant_settings": plant_settings,
        "vehicle": car_spec.name,
        "model_path": str(args.model) if args.model else None,
        "model_sha256": model_sha256,
    }
    meta = {**closed.trajectory.meta, "run_id": name, "track": identity}
    write_parquet(out / f"{name}.parquet", closed.to_pandas(), meta)
    metrics = {**closed.metrics(), **identity}
    write_text_atomic(out / f"{name}.json", json.dumps(json_ready(metrics)))
    if args.json:
        print(json.dumps(json_ready(metrics)))
    else:
        ms = metrics["solve_ms"]
        print(
            f"{args.controller} tracking {run_id}: x-MSE {metrics['x_mse']:.3e} m^2, y-MSE {metrics['y_mse']:.3e} "
            f"m^2, theta-MSE {metrics['theta_mse']:.3e} rad^2 (true state), {metrics['failures']} fallbacks of "
            f"{metrics['steps']} steps; step time median {ms['median']:.2f} ms, p99 {ms['p99']:.2f} ms; wrote "
            f"{out / name}.parquet, .json" + (", .rrd" if args.rrd else "")
        )
    if metrics["failed"]:
        print(f"testbed track: failed: {metrics['failure']}", file=sys.stderr)
        return 1
    return 0

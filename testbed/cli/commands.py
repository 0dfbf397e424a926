"""The ``testbed`` subcommands: each reads its parsed arguments, calls the stage that does the work, and prints.

Every handler returns the exit status; bad input raises ``ConfigError``, ``InputError`` or ``DataError``,
which ``testbed.cli.main`` turns into one line and exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from testbed.car.spec import load_vehicle
from testbed.car.vehicle import NIGEL
from testbed.cli import track_command
from testbed.cli.arguments import parse_assignments, parse_offset
from testbed.cli.fidelity_logs import fidelity_logs
from testbed.cli.logs import calibrate_to_logs_command, uses_logs
from testbed.cli.progress import ProgressBar
from testbed.data.dataset import load_dataset
from testbed.data.importer import import_logs as import_recorded_logs
from testbed.driving.campaign import run_campaign
from testbed.driving.executors import dask_executor
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import check_run, simulate
from testbed.driving.spec import load_spec
from testbed.errors import ConfigError
from testbed.files import json_ready, write_text_atomic
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.evaluate import evaluate_models, example_predictions
from testbed.koopman.fit import fit_model
from testbed.koopman.lie.derive import derivation_report, derive
from testbed.koopman.lie.systems import SYSTEMS
from testbed.koopman.lifting.registry import describe_dictionaries, describe_wrappers
from testbed.koopman.settings import EDMDSettings
from testbed.outputs.figures import campaign_overview, prediction_figure
from testbed.outputs.rerun.recording import recording
from testbed.plants.calibration import calibrate_plant
from testbed.plants.registry import make_plant
from testbed.realism.profile import load_profile
from testbed.studies.fidelity.study import FidelitySettings, run_fidelity
from testbed.studies.regime import RegimeConfig, run_regime
from testbed.studies.reproduce import ReproduceSettings, reproduce


def _say(args: argparse.Namespace) -> Any:
    """Progress lines on stderr, or None under ``--json``."""
    return None if args.json else (lambda message: print(message, file=sys.stderr, flush=True))


def calibrate(args: argparse.Namespace) -> int:
    if uses_logs(args):
        return calibrate_to_logs_command(args)
    if args.vehicle is not None and load_vehicle(args.vehicle) != NIGEL:
        raise ConfigError(
            f"--vehicle {args.vehicle}: the calibration experiments measure a plant against Nigel's published figures; "
            "calibrate another vehicle to its logs with --to-logs DIR"
        )
    report = calibrate_plant(args.plant, parse_assignments(args.set))
    print(json.dumps(report.to_dict()) if args.json else report.to_text())
    return 0 if all(report.checks().values()) else 1


def simulate_run(args: argparse.Namespace) -> int:
    if args.inputs is not None:
        if args.param:
            raise ConfigError("--param applies to --maneuver, not to --inputs")
        maneuver = make_maneuver("replay", {"path": args.inputs})
    else:
        maneuver = make_maneuver(args.maneuver, parse_assignments(args.param, "--param"))
    plant = make_plant(args.plant, parse_assignments(args.set), args.vehicle)
    out = Path(args.out)
    if out.suffix != ".parquet":
        raise ConfigError(f"--out must name a .parquet file, got {args.out!r}")
    if args.rrd is not None and Path(args.rrd).suffix != ".rrd":
        raise ConfigError(f"--rrd must name a .rrd file, got {args.rrd!r}")
    run_id = out.stem
    realism = load_profile(args.realism)
    options = {"duration_s": args.duration, "seed": args.seed, "run_id": run_id, "realism": realism}
    check_run(plant, maneuver, duration_s=args.duration, seed=args.seed, realism=realism)  # before the recording
    if args.rrd is not None:
        track_xy = maneuver.track().xy if hasattr(maneuver, "track") else None
        with recording(Path(args.rrd), run_id=run_id, track_xy=track_xy) as recorder:
            trajectory = simulate(plant, maneuver, sink=recorder, **options)
    else:
        trajectory = simulate(plant, maneuver, **options)
    trajectory.to_parquet(out)
    result = {"out": str(out), "steps": len(trajectory.t), "duration_s": trajectory.meta["duration_s"]}
    if args.rrd is not None:
        result["rrd"] = args.rrd
    if args.json:
        print(json.dumps(result))
    else:
        also = f" and {args.rrd}" if args.rrd else ""
        print(f"wrote {out} ({result['steps']} steps, {result['duration_s']:.2f} s){also}")
    return 0


def import_logs(args: argparse.Namespace) -> int:
    runs = import_recorded_logs(args.mapping, args.out)
    rows = sum(len(r.t) for r in runs)
    if args.json:
        print(json.dumps({"runs": len(runs), "rows": rows, "out": str(args.out)}))
    else:
        print(f"imported {len(runs)} runs, {rows} rows into {args.out} (each run's choices: metadata 'import')")
    return 0


def dataset(args: argparse.Namespace) -> int:
    data = load_dataset(*args.sources)
    summary = data.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['runs']} runs, {summary['rows']} rows, dt {data.dt * 1e3:.3f} ms; all files valid")
        for m, row in summary["maneuvers"].items():
            print(f"  {m:12s} {row['runs']:4d} runs  {row['simulated_s']:8.1f} s")
        for key, what in (("measured_rmse", "measured"), ("estimate_rmse", "estimated")):
            if key in summary:
                e = summary[key]
                print(
                    f"  {what} against the truth: position {e['position_m'] * 1e3:.1f} mm, heading "
                    f"{e['theta_rad'] * 1e3:.1f} mrad, speed {e['v_mps'] * 1e3:.1f} mm/s RMS"
                )
    return 0


def fit(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out must name a .npz file, got {args.out!r}")
    ridge: float | str = args.ridge
    if ridge != "cv":
        try:
            ridge = float(ridge)
        except ValueError:
            raise ConfigError(f"--ridge must be a number >= 0 or 'cv', got {args.ridge!r}") from None
    lifting = args.lifting + ("+no-raw-theta" if args.no_raw_theta else "") + ("+lateral" if args.lateral else "")
    data = load_dataset(*args.data)
    train, test = data.split(test_fraction=args.test_fraction, seed=args.seed, by=args.split)
    settings = EDMDSettings(ridge=ridge, seed=args.seed, inputs=args.inputs)
    model = fit_model(train, lifting, settings, params=parse_assignments(args.param, "--param"))
    model.save(out)
    result = {
        "out": str(out),
        "lifting": model.lifting,
        "inputs": args.inputs,
        "n_observables": int(model.A_.shape[0]),
        "ridge": model.ridge_,
        "train_runs": len(train),
        "test_runs": len(test),
        "spectral_radius": model.spectral_radius(),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"fitted {model.lifting} ({result['n_observables']} observables, ridge {model.ridge_:g}) on "
            f"{len(train)} runs, {len(test)} held out; spectral radius {result['spectral_radius']:.5f}; wrote {out}"
        )
    return 0


def evaluate(args: argparse.Namespace) -> int:
    *model_paths, data = args.paths
    if not model_paths:
        raise ConfigError("evaluate needs MODEL [MODEL...] DATA")
    models = [(KoopmanEDMDc.load(p), p) for p in model_paths]
    runs = load_dataset(data)
    train_runs = sorted({r for model, _ in models for r in model.train_runs_})
    _, test = runs.split(test_fraction=args.test_fraction, seed=args.seed, by=args.split)
    for model, path in models:
        seen = sorted(set(model.train_runs_) & set(test.run_ids))
        if seen:
            raise ConfigError(
                f"model {path} was fit on {len(seen)} runs that the {args.split} split holds out (e.g. {seen[0]}); "
                f"fit it with --split {args.split} --seed {args.seed}, or evaluate with the split it was fit with"
            )
    horizons = args.horizon or [0.5, 1.0, 3.0]
    named = [
        (model.meta()["dictionary"]["name"] + ("" if model.inputs == "linear" else f"+{model.inputs}"), path, model)
        for model, path in models
    ]
    evaluation = evaluate_models(
        named, runs, train_runs, horizons_s=horizons, stride=args.stride, test_runs=test.run_ids
    )
    out = Path(args.out) if args.out else Path(model_paths[0]).parent
    write_text_atomic(out / "evaluation.md", evaluation.to_markdown())
    write_text_atomic(out / "evaluation.csv", evaluation.to_csv())
    write_text_atomic(out / "evaluation.json", json.dumps(evaluation.to_dict()))
    test = runs.select(run_ids=evaluation.test_runs)
    examples = []
    for maneuver in sorted(set(test.maneuvers)):
        examples += list(test.select(maneuvers=maneuver))[:2]
    figure = None
    if examples:
        shown = evaluation.figure_models()
        predictors: dict[str, Any] = {name: model for name, _, model in named if name in shown}
        predictors["kinematic bicycle"] = evaluation.bicycle_predictor
        horizon = max(horizons)
        predictions = example_predictions(predictors, examples, horizon_s=horizon)
        figure = prediction_figure(examples, predictions, out / "prediction.png", horizon_s=horizon)
    if args.json:
        print(json.dumps(evaluation.to_dict()))
    else:
        print(evaluation.to_markdown(), end="")
        written = [out / "evaluation.md", out / "evaluation.csv", out / "evaluation.json"]
        print("wrote " + ", ".join(map(str, [*written, *([figure] if figure else [])])))
    return 0


def track_run(args: argparse.Namespace) -> int:
    return track_command.track_run(args)


def reproduce_paper(args: argparse.Namespace) -> int:
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods is not None else None
    settings = ReproduceSettings(
        out=Path(args.out),
        quick=args.quick,
        seeds=args.seeds,
        split=args.split,
        methods=methods,
        workers=args.workers,
        rrd=not args.no_rrd,
        controller_set=parse_assignments(args.controller_set, "--controller-set"),
        realism=load_profile(args.realism),
        start_offset=parse_offset(args.start_offset),
    )
    result = reproduce(settings, progress=_say(args))
    if args.json:
        print(json.dumps(result))
    else:
        print((Path(args.out) / "table2.md").read_text(), end="")
        for name, path in result["outputs"].items():
            print(f"  {name:9s} {path}")
        if settings.rrd:
            print(f"  open a recording with: rerun {Path(args.out) / 'tracking' / 'koopman'}/<run_id>.seed0.rrd")
    return 0


def regime(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.workers < 1:
        raise ConfigError(f"--seeds and --workers must be >= 1, got {args.seeds} and {args.workers}")
    config = RegimeConfig(
        out=Path(args.out),
        quick=args.quick,
        realism=load_profile(args.realism),
        seeds=args.seeds,
        workers=args.workers,
        record=not args.no_rrd,
        steer_rad=args.steer,
    )
    report = run_regime(config, say=_say(args) or (lambda message: None))
    if args.json:
        print(json.dumps(json_ready(report["cells"])))
    else:
        print((Path(args.out) / "regime.md").read_text(), end="")
    return 0


def fidelity(args: argparse.Namespace) -> int:
    if args.logs is not None:
        return fidelity_logs(args)
    plants = tuple(p.strip() for p in args.plants.split(",")) if args.plants is not None else None
    settings = FidelitySettings(
        out=Path(args.out),
        quick=args.quick,
        plants=plants,
        split=args.split,
        workers=args.workers,
        controller_set=parse_assignments(args.controller_set, "--controller-set"),
        realism=load_profile(args.realism),
    )
    result = run_fidelity(settings, progress=_say(args))
    outputs = result.pop("outputs")
    if args.json:
        print(json.dumps({"out": str(args.out), **result}))
    else:
        print(Path(outputs["markdown"]).read_text(), end="")
        for name, path in outputs.items():
            print(f"  {name:22s} {path}")
        print(f"  open a recording with: rerun {outputs['closed_loop_recordings']}/<run_id>.rrd")
    return 0


def lifting(args: argparse.Namespace) -> int:
    if args.derive:
        if args.system not in SYSTEMS:
            raise ConfigError(f"unknown system {args.system!r}; valid systems: {', '.join(SYSTEMS)}")
        derivation = derive(SYSTEMS[args.system]())
        print(json.dumps(derivation.to_dict(n_samples=200, seed=0)) if args.json else derivation_report(derivation))
        return 0
    dictionaries, wrappers = describe_dictionaries(), describe_wrappers()
    if args.json:
        print(json.dumps({"dictionaries": dictionaries, "wrappers": wrappers}))
        return 0
    for d in dictionaries:
        params = ", ".join(f"{k}={v['default']}" for k, v in d["parameters"].items()) or "no parameters"
        size = d["n_features"] if d["n_features"] is not None else "depends"
        print(f"{d['name']:10s} N={size!s:3s} ({params}) {d['summary']}")
    print(f"wrappers, written NAME+WRAPPER+... (each at most once; e.g. lie+{'+'.join(w['name'] for w in wrappers)}):")
    for w in wrappers:
        print(f"  +{w['name']:13s} ({w['example']}: N={w['n_features']}) {w['summary']}")
    return 0


def campaign(args: argparse.Namespace) -> int:
    spec = load_spec(args.config).with_realism(None if args.realism is None else load_profile(args.realism))
    spec = spec.with_vehicle(args.vehicle)
    out = Path(args.out) if args.out else Path("runs") / spec.name
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    progress = None if args.json else ProgressBar(sys.stderr)
    with dask_executor(args.scheduler, args.workers) if args.scheduler else contextlib.nullcontext() as executor:
        result = run_campaign(
            spec,
            out,
            executor=executor,
            workers=args.workers,
            recorder=recording if args.rrd else None,
            progress=progress,
            overwrite=args.overwrite,
        )
    if progress:
        progress.finish()
    overview = campaign_overview(load_dataset(out), out / "overview.png") if result.succeeded else None
    if args.json:
        print(json.dumps({**result.to_dict(), "overview": str(overview) if overview else None}))
    else:
        print(
            f"campaign {spec.name}: {result.succeeded}/{result.runs} runs succeeded, {result.failed} failed, "
            f"{result.simulated_s:.0f} simulated s in {result.wall_s:.1f} s"
        )
        print(f"  manifest  {out / 'manifest.json'}")
        print(f"  data      {out / 'data'}/")
        if args.rrd:
            print(f"  rrd       {out / 'rrd'}/   (open one with: rerun {out / 'rrd'}/<run_id>.rrd)")
        if overview:
            print(f"  overview  {overview}")
    return 0 if result.failed == 0 else 1

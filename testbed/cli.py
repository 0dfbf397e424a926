"""The ``testbed`` command line: a thin layer over the Python API (DESIGN.md §8).

Exit status: 0 ok, 2 bad usage, configuration or input (a one-line message naming what is wrong),
1 runtime failure (divergence, solver failure). ``--json`` prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from testbed.errors import ConfigError, DataError, InputError


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"testbed: error: {message} (see `{self.prog} --help`)\n")


def parse_assignments(pairs: Sequence[str], option: str = "--set") -> dict[str, str]:
    """``["K=V", ...]`` to ``{K: V}``.

    Raises:
        ConfigError: if an item has no ``=`` or an empty key.
    """
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option} expects KEY=VALUE, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from testbed.calibration import calibrate_plant

    report = calibrate_plant(args.plant, parse_assignments(args.set))
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(report.to_text())
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from testbed.maneuvers import make_maneuver
    from testbed.plant import make_plant
    from testbed.simulate import simulate

    if args.inputs is not None:
        if args.param:
            raise ConfigError("--param applies to --maneuver, not to --inputs")
        maneuver = make_maneuver("replay", {"path": args.inputs})
    else:
        maneuver = make_maneuver(args.maneuver, parse_assignments(args.param, "--param"))
    plant = make_plant(args.plant, parse_assignments(args.set))
    out = Path(args.out)
    if out.suffix != ".parquet":
        raise ConfigError(f"--out must name a .parquet file, got {args.out!r}")
    if args.rrd is not None and Path(args.rrd).suffix != ".rrd":
        raise ConfigError(f"--rrd must name a .rrd file, got {args.rrd!r}")
    run_id = out.stem
    if args.rrd is not None:
        from testbed.recording import RunRecorder

        track = maneuver.track().xy if hasattr(maneuver, "track") else None
        with RunRecorder(Path(args.rrd), run_id=run_id, track_xy=track) as recorder:
            trajectory = simulate(
                plant, maneuver, duration_s=args.duration, seed=args.seed, run_id=run_id, sink=recorder
            )
    else:
        trajectory = simulate(plant, maneuver, duration_s=args.duration, seed=args.seed, run_id=run_id)
    trajectory.to_parquet(out)
    result = {"out": str(out), "steps": len(trajectory.t), "duration_s": trajectory.meta["duration_s"]}
    if args.rrd is not None:
        result["rrd"] = args.rrd
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"wrote {out} ({result['steps']} steps, {result['duration_s']:.2f} s)"
            + (f" and {args.rrd}" if args.rrd else "")
        )
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from testbed.dataset import load_dataset

    dataset = load_dataset(*args.sources)
    counts = dataset.maneuver_counts()
    seconds = {m: 0.0 for m in counts}
    for run, maneuver in zip(dataset, dataset.maneuvers, strict=True):
        seconds[maneuver] += len(run.t) * run.dt
    summary = {
        "runs": len(dataset),
        "rows": int(sum(len(run.t) for run in dataset)),
        "dt_s": dataset.dt,
        "maneuvers": {m: {"runs": counts[m], "simulated_s": seconds[m]} for m in sorted(counts)},
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['runs']} runs, {summary['rows']} rows, dt {dataset.dt * 1e3:.3f} ms; all files valid")
        for m, row in summary["maneuvers"].items():
            print(f"  {m:12s} {row['runs']:4d} runs  {row['simulated_s']:8.1f} s")
    return 0


def _cmd_fit(args: argparse.Namespace) -> int:
    from testbed.dataset import load_dataset
    from testbed.edmd import KoopmanEDMDc
    from testbed.lifting import make_dictionary

    dictionary = make_dictionary(args.lifting, **parse_assignments(args.param, "--param"))
    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out must name a .npz file, got {args.out!r}")
    ridge: float | str = args.ridge
    if ridge != "cv":
        try:
            ridge = float(ridge)
        except ValueError:
            raise ConfigError(f"--ridge must be a number >= 0 or 'cv', got {args.ridge!r}") from None
    dataset = load_dataset(*args.data)
    train, test = dataset.split(test_fraction=args.test_fraction, seed=args.seed)
    model = KoopmanEDMDc(dictionary, ridge=ridge, seed=args.seed, inputs=args.inputs).fit(train)
    model.save(out)
    result = {
        "out": str(out),
        "lifting": args.lifting,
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
            f"fitted {args.lifting} ({result['n_observables']} observables, ridge {model.ridge_:g}) on "
            f"{len(train)} runs, {len(test)} held out; spectral radius {result['spectral_radius']:.5f}; wrote {out}"
        )
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from testbed.dataset import load_dataset
    from testbed.edmd import KoopmanEDMDc
    from testbed.evaluate import evaluate_models, example_predictions
    from testbed.figures import prediction_figure
    from testbed.trajectory import write_atomic

    *model_paths, data = args.paths
    if not model_paths:
        raise ConfigError("evaluate needs MODEL [MODEL...] DATA")
    models = [(KoopmanEDMDc.load(p), p) for p in model_paths]
    dataset = load_dataset(data)
    train_runs = sorted({r for model, _ in models for r in model.train_runs_})
    horizons = args.horizon or [0.5, 1.0, 3.0]
    named = [
        (model.meta()["dictionary"]["name"] + ("+bilinear" if model.inputs == "bilinear" else ""), path, model)
        for model, path in models
    ]
    evaluation = evaluate_models(named, dataset, train_runs, horizons_s=horizons, stride=args.stride)
    out = Path(args.out) if args.out else Path(model_paths[0]).parent
    write_atomic(out / "evaluation.md", lambda tmp: Path(tmp).write_text(evaluation.to_markdown()))
    write_atomic(out / "evaluation.csv", lambda tmp: Path(tmp).write_text(evaluation.to_csv()))
    write_atomic(out / "evaluation.json", lambda tmp: Path(tmp).write_text(json.dumps(evaluation.to_dict())))
    test = dataset.select(run_ids=evaluation.test_runs)
    examples = []
    for maneuver in sorted(set(test.maneuvers)):
        examples += list(test.select(maneuvers=maneuver))[:2]
    figure = None
    if examples:
        predictors = {name: model for name, _, model in named if name in _figure_models(evaluation)}
        predictors["kinematic bicycle"] = evaluation.bicycle_predictor
        horizon = max(horizons)
        figure = prediction_figure(
            examples,
            example_predictions(predictors, examples, horizon_s=horizon),
            out / "prediction.png",
            horizon_s=horizon,
        )
    if args.json:
        print(json.dumps(evaluation.to_dict()))
    else:
        print(evaluation.to_markdown(), end="")
        print(
            f"wrote {out / 'evaluation.md'}, {out / 'evaluation.csv'}, {out / 'evaluation.json'}"
            + (f", {figure}" if figure else "")
        )
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    from testbed.analytic import BicycleSettings
    from testbed.edmd import KoopmanEDMDc
    from testbed.reproduce import CONTROLLERS, track
    from testbed.trajectory import Trajectory, write_atomic

    if args.controller not in CONTROLLERS:
        raise ConfigError(f"unknown controller {args.controller!r}; valid controllers: {', '.join(CONTROLLERS)}")
    model = KoopmanEDMDc.load(args.model) if args.model else None
    if args.controller == "koopman" and model is None:
        raise ConfigError("--controller koopman needs --model MODEL.npz")
    reference = Trajectory.from_parquet(args.reference)
    bicycle = _bicycle_from(args.bicycle_data) if args.bicycle_data else BicycleSettings()
    out = Path(args.out)
    run_id = reference.run_id or Path(args.reference).stem
    closed = track(
        args.controller,
        model,
        bicycle,
        reference,
        plant_name=args.plant,
        plant_settings=parse_assignments(args.set),
        rrd_path=out / f"{args.controller}-{run_id}.rrd" if args.rrd else None,
    )
    closed.to_parquet(out / f"{args.controller}-{run_id}.parquet")
    metrics = closed.metrics()
    write_atomic(out / f"{args.controller}-{run_id}.json", lambda tmp: Path(tmp).write_text(json.dumps(metrics)))
    if args.json:
        print(json.dumps(metrics))
    else:
        ms = metrics["solve_ms"]
        print(
            f"{args.controller} tracking {run_id}: x-MSE {metrics['x_mse']:.3e} m^2, y-MSE {metrics['y_mse']:.3e} "
            f"m^2, theta-MSE {metrics['theta_mse']:.3e} rad^2, {metrics['failures']} fallbacks of "
            f"{metrics['steps']} steps; step time median {ms['median']:.2f} ms, p99 {ms['p99']:.2f} ms; wrote {out}"
        )
    return 0


def _bicycle_from(sources: list[str]) -> Any:
    from testbed.dataset import load_dataset
    from testbed.evaluate import identify_bicycle

    return identify_bicycle(load_dataset(*sources))


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from testbed.reproduce import ReproduceSettings, reproduce

    settings = ReproduceSettings(out=Path(args.out), quick=args.quick, workers=args.workers, rrd=not args.no_rrd)
    say = None if args.json else (lambda message: print(message, file=sys.stderr, flush=True))
    result = reproduce(settings, progress=say)
    if args.json:
        print(json.dumps(result))
    else:
        print((Path(args.out) / "table2.md").read_text(), end="")
        for name, path in result["outputs"].items():
            print(f"  {name:9s} {path}")
        if settings.rrd:
            print(f"  open a recording with: rerun {Path(args.out) / 'tracking' / 'koopman'}/<run_id>.rrd")
    return 0


def _cmd_fidelity(args: argparse.Namespace) -> int:
    from testbed.fidelity import FidelitySettings, run_fidelity

    plants = tuple(p.strip() for p in args.plants.split(",")) if args.plants is not None else None
    settings = FidelitySettings(out=Path(args.out), quick=args.quick, plants=plants, workers=args.workers)
    say = None if args.json else (lambda message: print(message, file=sys.stderr, flush=True))
    result = run_fidelity(settings, progress=say)
    outputs = result.pop("outputs")
    if args.json:
        print(json.dumps({"out": str(args.out), **result}))
    else:
        print(Path(outputs["markdown"]).read_text(), end="")
        for name, path in outputs.items():
            print(f"  {name:22s} {path}")
        print(f"  open a recording with: rerun {outputs['closed_loop_recordings']}/<run_id>.rrd")
    return 0


def _figure_models(evaluation: Any) -> set[str]:
    """The models worth drawing: the paper's (lie-paper), the best with linear inputs, the best overall
    (by position RMSE at the middle horizon); all of them if there are at most three."""
    if len(evaluation.models) <= 3:
        return {m.name for m in evaluation.models}
    horizon = sorted(evaluation.horizons_s)[len(evaluation.horizons_s) // 2]

    def error(m: Any) -> float:
        return m.overall[horizon].pos_rmse_m

    chosen = {min(evaluation.models, key=error).name}
    linear = [m for m in evaluation.models if not m.name.endswith("+bilinear")]
    if linear:
        chosen.add(min(linear, key=error).name)
    chosen |= {m.name for m in evaluation.models if m.name == "lie-paper"}
    return chosen


def _cmd_lifting(args: argparse.Namespace) -> int:
    from testbed import lie
    from testbed.lifting import describe_dictionaries

    if args.derive:
        if args.system not in lie.SYSTEMS:
            raise ConfigError(f"unknown system {args.system!r}; valid systems: {', '.join(lie.SYSTEMS)}")
        derivation = lie.derive(lie.SYSTEMS[args.system]())
        if args.json:
            print(json.dumps(derivation.to_dict(n_samples=200, seed=0)))
        else:
            print(lie.derivation_report(derivation))
        return 0
    dictionaries = describe_dictionaries()
    if args.json:
        print(json.dumps({"dictionaries": dictionaries}))
        return 0
    for d in dictionaries:
        params = ", ".join(f"{k}={v['default']}" for k, v in d["parameters"].items()) or "no parameters"
        size = d["n_features"] if d["n_features"] is not None else "depends"
        print(f"{d['name']:10s} N={size!s:3s} ({params}) {d['summary']}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from testbed.campaign import load_spec, run_campaign

    spec = load_spec(args.config)
    out = Path(args.out) if args.out else Path("runs") / spec.name
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    progress = None if args.json else _ProgressBar(sys.stderr)
    with _executor(args.scheduler, args.workers) as executor:
        result = run_campaign(spec, out, executor=executor, workers=args.workers, rrd=args.rrd, progress=progress)
    if progress:
        progress.finish()
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(
            f"campaign {spec.name}: {result.succeeded}/{result.runs} runs succeeded, {result.failed} failed, "
            f"{result.simulated_s:.0f} simulated s in {result.wall_s:.1f} s"
        )
        print(f"  manifest  {out / 'manifest.json'}")
        print(f"  data      {out / 'data'}/")
        if args.rrd:
            print(f"  rrd       {out / 'rrd'}/   (open one with: rerun {out / 'rrd'}/<run_id>.rrd)")
        if result.overview:
            print(f"  overview  {result.overview}")
    return 0 if result.failed == 0 else 1


class _ProgressBar:
    """Runs done, failures and ETA on one line (redrawn on a terminal, a line per 10 % otherwise)."""

    def __init__(self, stream: Any):
        self._stream = stream
        self._tty = stream.isatty()
        self._last_decile = -1

    def __call__(self, done: int, total: int, failed: int, elapsed: float) -> None:
        fraction = done / total if total else 1.0
        started = getattr(self, "_start_done", None)
        if started is None:
            self._start_done = started = done
        rate = (done - started) / elapsed if elapsed > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("nan")
        bar = "#" * int(30 * fraction) + "." * (30 - int(30 * fraction))
        eta_text = "--:--" if eta != eta else f"{int(eta) // 60}:{int(eta) % 60:02d}"
        line = f"[{bar}] {done}/{total} runs, {failed} failed, ETA {eta_text}"
        if self._tty:
            self._stream.write("\r" + line)
            self._stream.flush()
        elif int(10 * fraction) > self._last_decile:
            self._last_decile = int(10 * fraction)
            self._stream.write(line + "\n")

    def finish(self) -> None:
        if self._tty:
            self._stream.write("\n")


@contextlib.contextmanager
def _executor(scheduler: str | None, workers: int) -> Iterator[Any]:
    """None (the runner's own process pool), or a Dask cluster's executor for ``--scheduler``."""
    if scheduler is None:
        yield None
        return
    from distributed import Client, LocalCluster

    if scheduler == "local":
        with (
            LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client.get_executor()
    else:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as error:
            raise ConfigError(f"--scheduler {scheduler!r}: cannot connect ({error})") from None
        with client:
            yield client.get_executor()


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = _Parser(prog="testbed", description=__doc__.splitlines()[0])
    from testbed import __version__

    parser.add_argument("--version", action="version", version=f"testbed {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    calibrate = commands.add_parser(
        "calibrate", help="drive a plant through the calibration experiments; print measured against target"
    )
    calibrate.add_argument("--plant", default="nigel", help="registered plant name (default: nigel)")
    calibrate.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="K=V",
        help="plant setting, e.g. mu=0.2, mass_kg=3.0, tire=sphere (repeatable)",
    )
    calibrate.add_argument("--json", action="store_true", help="print one JSON object")
    calibrate.set_defaults(handler=_cmd_calibrate)

    from testbed.maneuvers import MANEUVERS

    simulate = commands.add_parser("simulate", help="drive one maneuver on a plant into a Parquet file")
    source = simulate.add_mutually_exclusive_group(required=True)
    source.add_argument("--maneuver", choices=[m for m in MANEUVERS if m != "replay"], help="maneuver name")
    source.add_argument("--inputs", metavar="FILE.csv", help="replay a CSV of t, tau, delta_cmd")
    simulate.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="K=V",
        help="maneuver parameter, e.g. tau=0.6, delta=0.3142, direction=cw (repeatable)",
    )
    simulate.add_argument("--plant", default="nigel", help="registered plant name (default: nigel)")
    simulate.add_argument("--set", action="append", default=[], metavar="K=V", help="plant setting (repeatable)")
    simulate.add_argument(
        "--duration", type=float, default=None, metavar="S", help="run length in s (default: the maneuver's own)"
    )
    simulate.add_argument("--seed", type=int, default=0, help="seed of the driver (default 0)")
    simulate.add_argument("--out", required=True, metavar="RUN.parquet", help="output Parquet file")
    simulate.add_argument("--rrd", default=None, metavar="RUN.rrd", help="also stream a Rerun recording here")
    simulate.add_argument("--json", action="store_true", help="print one JSON object")
    simulate.set_defaults(handler=_cmd_simulate)

    dataset = commands.add_parser("dataset", help="check a campaign directory or Parquet files and summarize them")
    dataset.add_argument("sources", nargs="+", metavar="DATA", help="campaign directory, folder or .parquet file")
    dataset.add_argument("--json", action="store_true", help="print one JSON object")
    dataset.set_defaults(handler=_cmd_dataset)

    fit = commands.add_parser("fit", help="fit a Koopman EDMDc model on a dataset, split by run")
    fit.add_argument("data", nargs="+", metavar="DATA", help="campaign directory, folder or .parquet files")
    fit.add_argument("--lifting", required=True, metavar="NAME", help="lifting dictionary (see `testbed lifting`)")
    fit.add_argument("--param", action="append", default=[], metavar="K=V", help="dictionary parameter (repeatable)")
    fit.add_argument("--out", required=True, metavar="MODEL.npz", help="output model file")
    fit.add_argument(
        "--inputs",
        default="linear",
        choices=["linear", "bilinear"],
        help="how inputs enter: linear, z+ = Az + Bu (the paper's EDMDc, default), or bilinear, "
        "z+ = Az + B phi(x, u) with the state-input products of the car's kinematics",
    )
    fit.add_argument("--ridge", default="cv", help="ridge (Tikhonov) weight, or 'cv' to pick it by run (default)")
    fit.add_argument("--test-fraction", type=float, default=0.2, help="share of runs held out per maneuver")
    fit.add_argument("--seed", type=int, default=0, help="seed of the split and the cross-validation folds")
    fit.add_argument("--json", action="store_true", help="print one JSON object")
    fit.set_defaults(handler=_cmd_fit)

    evaluate = commands.add_parser("evaluate", help="open-loop prediction errors of models on held-out runs")
    evaluate.add_argument("paths", nargs="+", metavar="MODEL... DATA", help="one or more model files, then DATA")
    evaluate.add_argument(
        "--horizon",
        type=float,
        action="append",
        default=None,
        metavar="S",
        help="prediction horizon in s (repeatable; default 0.5, 1, 3)",
    )
    evaluate.add_argument("--stride", type=int, default=15, help="control steps between window starts")
    evaluate.add_argument(
        "--out", default=None, metavar="DIR", help="where the table and figure go (default: the first model's folder)"
    )
    evaluate.add_argument("--json", action="store_true", help="print one JSON object")
    evaluate.set_defaults(handler=_cmd_evaluate)

    track = commands.add_parser("track", help="track a reference run with a controller on a plant")
    track.add_argument("--controller", required=True, help="koopman (LMPC on --model) or bicycle (NMPC)")
    track.add_argument("--model", default=None, metavar="MODEL.npz", help="Koopman model (for --controller koopman)")
    track.add_argument("--reference", required=True, metavar="RUN.parquet", help="the run to follow")
    track.add_argument("--out", required=True, metavar="DIR", help="output folder")
    track.add_argument("--plant", default="nigel", help="registered plant name (default: nigel)")
    track.add_argument("--set", action="append", default=[], metavar="K=V", help="plant setting (repeatable)")
    track.add_argument(
        "--bicycle-data",
        nargs="+",
        default=None,
        metavar="DATA",
        help="identify the bicycle's tau -> v map from these runs' straight runs (default: the table)",
    )
    track.add_argument("--rrd", action="store_true", help="also write a Rerun recording")
    track.add_argument("--json", action="store_true", help="print one JSON object")
    track.set_defaults(handler=_cmd_track)

    repro = commands.add_parser("reproduce", help="the paper end to end: campaign, fit, tracking, Table 2, figures")
    repro.add_argument("--out", default="runs/reproduce", metavar="DIR", help="output folder (default runs/reproduce)")
    repro.add_argument("--quick", action="store_true", help="a small version (the tests run it)")
    repro.add_argument("--workers", type=int, default=2, help="campaign worker processes (default 2)")
    repro.add_argument("--no-rrd", action="store_true", help="skip the Rerun recordings of the tracking runs")
    repro.add_argument("--json", action="store_true", help="print one JSON object; no progress")
    repro.set_defaults(handler=_cmd_reproduce)

    fidelity = commands.add_parser(
        "fidelity", help="the same inputs and the same controllers on plants of different fidelity"
    )
    fidelity.add_argument("--out", default="runs/fidelity", metavar="DIR", help="output folder (default runs/fidelity)")
    fidelity.add_argument("--quick", action="store_true", help="a small version (the tests run it)")
    fidelity.add_argument(
        "--plants",
        default=None,
        metavar="A,B,...",
        help="plants of the closed-loop matrix, comma-separated (default: nigel, nigel-mu0.2, nigel-cylinder, "
        "kinematic-bicycle; --quick: nigel and the two bicycles)",
    )
    fidelity.add_argument(
        "--workers", type=int, default=2, help="worker processes for campaigns, replays and tracking (default 2)"
    )
    fidelity.add_argument("--json", action="store_true", help="print one JSON object; no progress")
    fidelity.set_defaults(handler=_cmd_fidelity)

    lifting = commands.add_parser("lifting", help="list the lifting dictionaries, or derive the Lie-bracket one")
    lifting.add_argument("--derive", action="store_true", help="derive fields, brackets, rank and dictionary")
    lifting.add_argument("--system", default="ackermann", help="system to derive (ackermann, unicycle)")
    lifting.add_argument("--json", action="store_true", help="print one JSON object")
    lifting.set_defaults(handler=_cmd_lifting)

    campaign = commands.add_parser("campaign", help="run a campaign of maneuvers (TOML file or built-in name)")
    campaign.add_argument("config", metavar="CONFIG", help="campaign TOML file, or a built-in name such as table1")
    campaign.add_argument("--out", default=None, metavar="DIR", help="campaign directory (default runs/<name>)")
    campaign.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    campaign.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS|local",
        help="run on a Dask cluster at ADDRESS; 'local' starts a LocalCluster on loopback",
    )
    campaign.add_argument("--rrd", action="store_true", help="stream a Rerun recording of every run")
    campaign.add_argument("--json", action="store_true", help="print one JSON object; no progress bar")
    campaign.set_defaults(handler=_cmd_campaign)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``testbed`` command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Any = args.handler
    try:
        return handler(args)
    except (ConfigError, InputError, DataError) as error:
        print(f"testbed {args.command}: error: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:
        print(f"testbed {args.command}: failed: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

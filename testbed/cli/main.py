"""The ``testbed`` command line: a thin layer over the Python API (docs/design.md §8).

Exit status: 0 ok, 2 bad usage, configuration or input, or a file-system fault (a one-line message naming what
is wrong: the option, field or path), 1 runtime failure (divergence, solver failure). ``--json`` prints one JSON
object on stdout.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from testbed._version import __version__
from testbed.cli.checks import check_arguments, describe_os_error
from testbed.cli.data_parsers import add_data_commands
from testbed.cli.guard import add_wait_options, run_guarded
from testbed.cli.names import CONTROLLER_SUMMARIES, MANEUVER_NAMES, METHOD_KEYS, MOSTLY
from testbed.cli.options import (
    CONTROLLER_SET,
    JSON,
    OFFSET,
    PLANT,
    REALISM,
    SPLIT,
    VEHICLE,
    out_option,
)
from testbed.errors import ConfigError, DataError, InputError


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"testbed: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = _Parser(
        prog="testbed",
        description="testbed: MuJoCo campaigns, Koopman models and MPC for small Ackermann-steered cars. "
        "Every subcommand has --help; exit status 0 ok, 2 bad input (one line naming it), 1 a failed run.",
    )
    parser.add_argument("--version", action="version", version=f"testbed {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def command(name: str, handler: str, help: str, *parents: argparse.ArgumentParser) -> argparse.ArgumentParser:
        """A subcommand whose ``handler`` names its module of ``testbed.cli.commands``, imported when it runs."""
        chosen = sub.add_parser(name, help=help, parents=list(parents))
        chosen.set_defaults(handler=handler)
        return chosen

    calibrate = command(
        "calibrate",
        "calibrate",
        "drive a plant through the calibration experiments; print measured against target (--to-logs: fit a "
        "vehicle spec to logged runs)",
        PLANT,
        JSON,
    )
    calibrate.add_argument(
        "--to-logs",
        default=None,
        metavar="DIR",
        help="fit the vehicle (--vehicle, default the logs' own) to the logged runs in DIR (a `testbed import` "
        "dataset): steering gain, offset, steering and drive latencies, drive lag and speed table, a bound on mu; "
        "written to --out only if its replays of the validation runs do not get worse",
    )
    calibrate.add_argument(
        "--out", default=None, metavar="FILE.toml", help="with --to-logs: the fitted vehicle spec to write"
    )
    calibrate.add_argument(
        "--force",
        action="store_true",
        help="with --to-logs: write the fitted spec even when its replays of the validation runs got worse (a "
        "warning; exit 1)",
    )
    calibrate.add_argument(
        "--seed", type=int, default=None, help="with --to-logs: seed of the fit/validation split of the runs (0)"
    )
    calibrate.add_argument(
        "--validation-fraction",
        type=float,
        default=None,
        metavar="F",
        help="with --to-logs: share of the runs held out to validate the fit (default 0.3)",
    )

    simulate = command(
        "simulate",
        "simulate",
        "drive one maneuver on a plant into a Parquet file",
        PLANT,
        REALISM,
        out_option("RUN.parquet", "output Parquet file", required=True),
        JSON,
    )
    source = simulate.add_mutually_exclusive_group(required=True)
    source.add_argument("--maneuver", choices=[m for m in MANEUVER_NAMES if m != "replay"], help="maneuver name")
    source.add_argument(
        "--inputs",
        metavar="FILE.csv",
        help="replay a CSV of t, tau (or speed_cmd for a speed-commanded vehicle), delta_cmd",
    )
    simulate.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="K=V",
        help="maneuver parameter, e.g. tau=0.6, delta=0.3142, direction=cw (repeatable)",
    )
    simulate.add_argument(
        "--duration", type=float, default=None, metavar="S", help="run length in s (default: the maneuver's own)"
    )
    simulate.add_argument("--seed", type=int, default=0, help="seed of the driver (default 0)")
    simulate.add_argument("--rrd", default=None, metavar="RUN.rrd", help="also stream a Rerun recording here")

    add_data_commands(command)

    track = command(
        "track",
        "track",
        "track a reference run with a controller on a plant",
        PLANT,
        CONTROLLER_SET,
        REALISM,
        OFFSET,
        out_option("DIR", "output folder", required=True),
        JSON,
    )
    track.add_argument(
        "--controller",
        required=True,
        help="; ".join(f"{name}: {summary}" for name, summary in CONTROLLER_SUMMARIES.items()),
    )
    track.add_argument("--model", default=None, metavar="MODEL.npz", help="Koopman model (for the Koopman LMPCs)")
    track.add_argument("--reference", required=True, metavar="RUN.parquet", help="the run to follow")
    track.add_argument(
        "--bicycle-data",
        nargs="+",
        default=None,
        metavar="DATA",
        help="identify the bicycle's tau -> v map from these runs' straight runs, and for dynamic-bicycle its tires "
        "from their turning runs (default: the table; Nigel's figures with linear tires)",
    )
    track.add_argument("--rrd", action="store_true", help="also write a Rerun recording")
    track.add_argument("--seed", type=int, default=0, help="seed of the realism profile's draws (default 0)")
    track.add_argument(
        "--max-fallback-share",
        type=float,
        default=MOSTLY,
        metavar="SHARE",
        help=f"the run failed (exit 1) if more than this share of its steps fell back to the previous plan "
        f"(default {MOSTLY})",
    )
    track.add_argument(
        "--name",
        default=None,
        help="name of the run's files in --out (default: <controller>-<reference>-<key of the controller, model, "
        "plant, settings and loop>)",
    )

    repro = command(
        "reproduce",
        "reproduce",
        "the paper end to end: campaign, fit, tracking, Table 2, figures",
        SPLIT,
        CONTROLLER_SET,
        REALISM,
        OFFSET,
        out_option("DIR", "output folder (default runs/reproduce)", default="runs/reproduce"),
        JSON,
    )
    repro.add_argument("--quick", action="store_true", help="a small version (the tests run it)")
    repro.add_argument(
        "--workers", type=int, default=2, help="worker processes of the campaign and tracking (default 2)"
    )
    repro.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="track every reference under seeds 0 .. N-1 of the realism draws (default 1)",
    )
    repro.add_argument(
        "--methods",
        default=None,
        metavar="A,B,...",
        help="the rows to track (default all): " + ", ".join(METHOD_KEYS),
    )
    repro.add_argument("--no-rrd", action="store_true", help="skip the Rerun recordings of the tracking runs")
    repro.add_argument(
        "--no-tune",
        action="store_true",
        help="track with the controllers' settings as given (--controller-set, --controller-settings), untuned",
    )
    repro.add_argument(
        "--tune-budget",
        type=int,
        default=None,
        metavar="N",
        help="tuning trials per controller, on training references under the study's profile (default 24; --quick 6)",
    )

    regime = command(
        "regime",
        "regime",
        "the regime map: the fast car over speed x mu with the Koopman, kinematic and dynamic controllers, each "
        "tuned on training runs first",
        CONTROLLER_SET,
        REALISM,
        out_option("DIR", "output folder (default runs/regime)", default="runs/regime"),
        JSON,
    )
    regime.add_argument("--quick", action="store_true", help="one cell per maneuver (the tests run it)")
    regime.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    regime.add_argument(
        "--seeds", type=int, default=1, help="seeds 0 .. N-1 of the realism draws per reference (default 1)"
    )
    regime.add_argument("--no-rrd", action="store_true", help="skip the recordings of the tracking runs")
    regime.add_argument(
        "--steer",
        type=float,
        default=0.15,
        choices=(0.15, 0.3),
        help="the references' steering amplitude, rad (default 0.15; 0.3 doubles the lateral demand)",
    )
    regime.add_argument(
        "--no-tune",
        action="store_true",
        help="map the controllers with their settings as given (--controller-set, --controller-settings), untuned",
    )
    regime.add_argument(
        "--tune-budget",
        type=int,
        default=None,
        metavar="N",
        help="tuning trials per controller, on training runs (skidpads and slaloms at 1.25 and 1.75 m/s on mu 1 and "
        "0.4) under the map's profile (default 14; --quick 3)",
    )

    fidelity = command(
        "fidelity",
        "fidelity",
        "the same inputs and the same controllers on plants of different fidelity",
        SPLIT,
        CONTROLLER_SET,
        REALISM,
        out_option("DIR", "output folder (default runs/fidelity)", default="runs/fidelity"),
        JSON,
    )
    fidelity.add_argument("--quick", action="store_true", help="a small version (the tests run it)")
    fidelity.add_argument(
        "--logs",
        default=None,
        metavar="DIR",
        help="sim-to-real instead: replay the logs of dataset DIR (testbed import) on the vehicle's plants and "
        "score them against the logs (plants default: nigel, kinematic-bicycle, dynamic-bicycle)",
    )
    fidelity.add_argument(
        "--vehicle",
        default=None,
        metavar="NAME|FILE.toml",
        help="with --logs: the vehicle whose plants replay the logs, a built-in (nigel, f1tenth) or a vehicle spec "
        "file (default: the logs' own vehicle, from their metadata)",
    )
    fidelity.add_argument("--no-rrd", action="store_true", help="with --logs: no recordings")
    fidelity.add_argument(
        "--plants",
        default=None,
        metavar="A,B,...",
        help="plants of the closed-loop matrix, comma-separated (default: nigel, nigel-contact, nigel-mu0.2, "
        "kinematic-bicycle; --quick: nigel and the two bicycles)",
    )
    fidelity.add_argument(
        "--workers",
        type=int,
        default=2,
        help="worker processes for campaigns, replays and tracking; threads of the MuJoCo replays (default 2)",
    )

    tune = command(
        "tune",
        "tune",
        "search a controller's weights, horizon (and estimator) on the training references of a dataset (Optuna TPE); "
        "objective: mean over references x seeds of pos_mse + W * steer_step_rms^2, a failed run scoring 1 m^2 "
        "(docs/tuning.md)",
        PLANT,
        SPLIT,
        CONTROLLER_SET,
        REALISM,
        out_option(
            "SETTINGS.toml",
            "the chosen settings (a --controller-settings file); SETTINGS.json beside it "
            "holds every trial, the search space and the references",
            required=True,
        ),
        JSON,
    )
    tune.add_argument(
        "--controller",
        required=True,
        help="the controller to tune: " + ", ".join(name for name in CONTROLLER_SUMMARIES if name != "replay"),
    )
    tune.add_argument(
        "--data",
        required=True,
        metavar="DIR",
        help="the dataset (a campaign) whose training split "
        "(by --split, test fraction 0.2, seed 0: the studies' split) holds the references; the "
        "bicycles are identified on it too",
    )
    tune.add_argument("--model", default=None, metavar="MODEL.npz", help="Koopman model (for the Koopman LMPCs)")
    tune.add_argument("--budget", type=int, required=True, metavar="N", help="complete trials the study is to hold")
    tune.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="K",
        help="score every reference under realism seeds 0 .. K-1 (default 1; one under ideal)",
    )
    tune.add_argument(
        "--per-maneuver",
        type=int,
        default=2,
        metavar="N",
        help="training skidpad, slalom and eight references per maneuver (default 2)",
    )
    tune.add_argument(
        "--storage",
        default=None,
        metavar="URL",
        help="the Optuna storage: an RDB URL (sqlite:///FILE.db) or journal:FILE (default: "
        "sqlite:///SETTINGS.optuna.db beside --out); the same study resumes, several workers may share it",
    )
    tune.add_argument("--sampler-seed", type=int, default=0, metavar="S", help="the TPE sampler's seed (default 0)")
    tune.add_argument(
        "--effort-weight",
        type=float,
        default=1e-3,
        metavar="W",
        help="weight W of the effort term, the steering and the drive command's step RMS squared, m^2 per unit^2 "
        "(default 1e-3)",
    )
    tune.add_argument("--workers", type=int, default=1, help="worker processes of each trial's runs (default 1)")

    campaign = command(
        "campaign",
        "campaign",
        "run a campaign of maneuvers (TOML file or built-in name)",
        VEHICLE,
        REALISM,
        out_option("DIR", "campaign directory (default runs/<name>)"),
        JSON,
    )
    campaign.add_argument("config", metavar="CONFIG", help="campaign TOML file, or a built-in name such as table1")
    campaign.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    campaign.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS|local",
        help="run on a Dask cluster at ADDRESS; 'local' starts a LocalCluster on loopback",
    )
    campaign.add_argument("--rrd", action="store_true", help="stream a Rerun recording of every run")
    campaign.add_argument(
        "--overwrite",
        action="store_true",
        help="replace run files in --out that another spec (or an older testbed) made, instead of exiting 2",
    )
    add_wait_options(sub.choices)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``testbed`` command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_arguments(args)
        return run_guarded(args, argv)
    except (ConfigError, InputError, DataError) as error:
        print(f"testbed {args.command}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # a file-system fault: unwritable, wrong kind, disk full
        print(f"testbed {args.command}: error: {describe_os_error(error, args)}", file=sys.stderr)
        return 2
    except RuntimeError as error:
        print(f"testbed {args.command}: failed: {error}", file=sys.stderr)
        return 1

"""The parsers of the data and model subcommands: ``dataset``, ``import``, ``split``, ``fit``, ``evaluate``,
``predict`` and ``lifting`` (``testbed.cli.main.build_parser`` adds them)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from testbed.cli.options import JSON, RUN_SELECTION, out_option

Command = Callable[..., argparse.ArgumentParser]
"""``build_parser``'s ``command(name, handler, help, *parents)``."""


def add_data_commands(command: Command) -> None:
    """Add the data and model subcommands through ``command``."""
    dataset = command("dataset", "dataset", "check a campaign directory or Parquet files and summarize them", JSON)
    dataset.add_argument("sources", nargs="+", metavar="DATA", help="campaign directory, folder or .parquet file")

    imported = command(
        "import",
        "import_logs",
        "turn recorded logs (CSV, Parquet, ROS bags) into a dataset directory, as a mapping file says",
        out_option("DIR", "dataset directory to write", required=True),
        JSON,
    )
    imported.add_argument("mapping", metavar="MAPPING.toml", help="which column of which file is which signal")

    split = command(
        "split",
        "split",
        "choose a dataset's training and held-out runs and write them to a split file (for fit and evaluate)",
        RUN_SELECTION,
        out_option("FILE.json", "the split file to write (JSON; .txt: a line 'train ID' or 'test ID' per run)"),
        JSON,
    )
    split.add_argument("data", nargs="+", metavar="DATA", help="campaign directory, folder or .parquet files")

    fit = command(
        "fit",
        "fit",
        "fit a Koopman EDMDc model on a dataset's training runs",
        RUN_SELECTION,
        out_option("MODEL.npz", "output model file", required=True),
        JSON,
    )
    fit.add_argument("data", nargs="+", metavar="DATA", help="campaign directory, folder or .parquet files")
    fit.add_argument(
        "--lifting",
        required=True,
        metavar="NAME",
        help="lifting dictionary, optionally wrapped: NAME[+no-raw-theta][+lateral], e.g. lie+lateral (see `testbed "
        "lifting`)",
    )
    fit.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="K=V",
        help="dictionary parameter (repeatable); the wheelbase is the data's vehicle's unless set",
    )
    fit.add_argument(
        "--inputs",
        default="linear",
        choices=["linear", "bilinear", "generic"],
        help="how inputs enter: linear, z+ = Az + Bu (the paper's EDMDc, default); bilinear, "
        "z+ = Az + B phi(x, u) with the state-input products of the car's kinematics (with the data's vehicle's "
        "wheelbase); or generic, z+ = Az + Bu + sum_i u_i N_i z",
    )
    fit.add_argument(
        "--no-raw-theta",
        action="store_true",
        help="alias of --lifting NAME+no-raw-theta: drop the raw heading from the lift (cos and sin only; not with "
        "bilinear inputs)",
    )
    fit.add_argument(
        "--lateral",
        action="store_true",
        help="alias of --lifting NAME+lateral: also lift the yaw rate and the lateral velocity (omega, vy, "
        "vy cos theta, vy sin theta): for the fast car; needs runs with a vy column",
    )
    fit.add_argument("--ridge", default="cv", help="ridge (Tikhonov) weight, or 'cv' to pick it by run (default)")

    evaluate = command(
        "evaluate",
        "evaluate",
        "open-loop prediction errors of models on runs they were not fitted on, against the kinematic bicycle",
        out_option("DIR", "where the table and figure go (default: the first model's folder)"),
        JSON,
    )
    evaluate.add_argument("paths", nargs="+", metavar="MODEL... DATA", help="one or more model files, then DATA")
    evaluate.add_argument(
        "--test-runs",
        default=None,
        metavar="ID,GLOB,...",
        help="score exactly these runs of DATA (default: every run of DATA that no model was fitted on, by run id "
        "and samples)",
    )
    evaluate.add_argument(
        "--split-file", default=None, metavar="FILE", help="score exactly the test runs of this split file"
    )
    evaluate.add_argument(
        "--bicycle-data",
        nargs="+",
        default=None,
        metavar="DATA",
        help="identify the bicycle baseline's tau -> v map from these runs (default: the map identified on the first "
        "model's training runs, recorded in its file)",
    )
    evaluate.add_argument(
        "--horizon",
        type=float,
        action="append",
        default=None,
        metavar="S",
        help="prediction horizon in s (repeatable; default 0.5, 1, 3)",
    )
    evaluate.add_argument("--stride", type=int, default=15, help="control steps between window starts")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of the bootstrap over runs (default 0)")

    predict = command(
        "predict",
        "predict",
        "a model's open-loop predictions beside logged runs: Parquet, figure and recording per run",
        out_option("DIR", "output folder", required=True),
        JSON,
    )
    predict.add_argument("model", metavar="MODEL.npz", help="the model file")
    predict.add_argument("runs", nargs="+", metavar="RUN", help="run files (.parquet) or dataset folders")
    predict.add_argument("--horizon", type=float, default=1.0, metavar="S", help="prediction horizon, s (default 1)")
    predict.add_argument(
        "--every", type=float, default=None, metavar="S", help="seconds between window starts (default: the horizon)"
    )
    predict.add_argument("--no-rrd", action="store_true", help="no recordings")

    lifting = command(
        "lifting",
        "lifting",
        "list the lifting dictionaries (for a vehicle's parameters), or derive the Lie-bracket one",
        JSON,
    )
    lifting.add_argument("--derive", action="store_true", help="derive fields, brackets, rank and dictionary")
    lifting.add_argument("--system", default="ackermann", help="system to derive (ackermann, unicycle)")
    lifting.add_argument(
        "--vehicle",
        default=None,
        metavar="NAME|FILE.toml",
        help="show the parameters as fitted for this vehicle (its wheelbase; default: nigel)",
    )

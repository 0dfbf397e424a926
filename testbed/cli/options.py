"""The options several ``testbed`` subcommands share, as argparse parent parsers (no help of their own)."""

from __future__ import annotations

import argparse
from typing import Any


def parent(*options: tuple[tuple[str, ...], dict[str, Any]]) -> argparse.ArgumentParser:
    """A parent parser (no help of its own) holding ``options``: (flags, ``add_argument`` keywords) pairs."""
    parent = argparse.ArgumentParser(add_help=False)
    for flags, keywords in options:
        parent.add_argument(*flags, **keywords)
    return parent


JSON = parent((("--json",), {"action": "store_true", "help": "print one JSON object; no progress"}))
VEHICLE_HELP = "vehicle: a built-in (nigel, f1tenth) or a vehicle spec file (default: nigel)"
VEHICLE = parent((("--vehicle",), {"default": None, "metavar": "NAME|FILE.toml", "help": VEHICLE_HELP}))
PLANT = parent(
    (("--plant",), {"default": "nigel", "help": "registered plant name (default: nigel)"}),
    (("--vehicle",), {"default": None, "metavar": "NAME|FILE.toml", "help": VEHICLE_HELP}),
    (
        ("--set",),
        {
            "action": "append",
            "default": [],
            "metavar": "K=V",
            "help": "plant setting, e.g. mu=0.2, mass_kg=3.0, tire=sphere (repeatable)",
        },
    ),
)
CONTROLLER_SET = parent(
    (
        ("--controller-set",),
        {
            "action": "append",
            "default": [],
            "metavar": "[NAME.]K=V",
            "help": "controller setting, e.g. horizon=12 or bicycle.r=0.01,0.001 (tuples as comma lists; "
            "NAME. picks one controller; repeatable; applied over --controller-settings)",
        },
    ),
    (
        ("--controller-settings",),
        {
            "default": None,
            "metavar": "FILE.toml",
            "help": "controller settings from a TOML file, a table [NAME] per controller with its keys (testbed tune "
            "writes one); a table of a controller the command does not run is checked, not used",
        },
    ),
)


REALISM = parent(
    (
        ("--realism",),
        {
            "default": None,
            "metavar": "NAME|FILE.toml",
            "help": "realism profile: sensors, latency, timing jitter, disturbances, estimator "
            "(built-in: ideal, paper, harsh; default ideal)",
        },
    ),
)
OFFSET = parent(
    (
        ("--start-offset",),
        {
            "default": None,
            "metavar": "DX,DY,DTHETA",
            "help": "start the car off the reference's first pose: forward and leftward [m], heading [rad]",
        },
    ),
)
SPLIT = parent(
    (
        ("--split",),
        {
            "default": "condition",
            "choices": ["condition", "run"],
            "help": "hold out whole conditions (throttle levels: no test run has its mirror image or a repeat in "
            "training; default) or runs",
        },
    ),
)


def out_option(
    metavar: str, help: str, *, default: str | None = None, required: bool = False
) -> argparse.ArgumentParser:
    """A parent parser with the command's ``--out``."""
    return parent((("--out",), {"default": default, "required": required, "metavar": metavar, "help": help}))


RUN_SELECTION = parent(
    (
        ("--split",),
        {
            "default": "condition",
            "choices": ["condition", "run", "none"],
            "help": "hold out whole conditions (throttle levels: no test run has its mirror image or a repeat in "
            "training; default), runs, or none (every run trains)",
        },
    ),
    (
        ("--test-fraction",),
        {"type": float, "default": 0.2, "help": "share of runs (of throttle levels, by condition) held out"},
    ),
    (("--seed",), {"type": int, "default": 0, "help": "seed of the split (and of fit's cross-validation folds)"}),
    (
        ("--train-runs",),
        {
            "default": None,
            "metavar": "ID,GLOB,...",
            "help": "the runs to train on, by run id or glob (e.g. 'skidpad_*'); with --test-runs each list its set",
        },
    ),
    (
        ("--test-runs",),
        {"default": None, "metavar": "ID,GLOB,...", "help": "the runs to hold out (score), by run id or glob"},
    ),
    (
        ("--split-file",),
        {
            "default": None,
            "metavar": "FILE",
            "help": "the split in FILE (JSON with train and test lists, or text lines 'train ID' / 'test ID'; "
            "`testbed split` writes one)",
        },
    ),
)
"""How ``fit``, ``evaluate`` and ``split`` choose a dataset's training and held-out runs
(``testbed.cli.selection``)."""

"""``testbed regime``: the regime map, each controller's tracking error over speed and friction
(``testbed.studies.regime``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from testbed.cli.arguments import controller_pairs
from testbed.cli.progress import say_unless_json
from testbed.errors import ConfigError
from testbed.files import json_ready
from testbed.realism.profile import load_profile
from testbed.studies.regime import RegimeConfig, run_regime
from testbed.studies.regime_report import CONTROLLERS
from testbed.studies.regime_tuning import planner


def run(args: argparse.Namespace) -> int:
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
        controller_set=controller_pairs(args, sorted({planner(c) for c in CONTROLLERS})),
        tune=not args.no_tune,
        tune_budget=args.tune_budget,
    )
    report = run_regime(config, say=say_unless_json(args) or (lambda message: None))
    if args.json:
        print(json.dumps(json_ready(report["cells"])))
    else:
        print((Path(args.out) / "regime.md").read_text(), end="")
    return 0

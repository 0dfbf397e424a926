"""``testbed reproduce``: the paper's Table 2 and Figure 2 (``testbed.studies.reproduce``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from testbed.cli.arguments import controller_pairs, parse_offset
from testbed.cli.progress import say_unless_json
from testbed.control.registry import CONTROLLERS
from testbed.realism.profile import load_profile
from testbed.studies.reproduce import ReproduceSettings, reproduce


def run(args: argparse.Namespace) -> int:
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods is not None else None
    settings = ReproduceSettings(
        out=Path(args.out),
        quick=args.quick,
        seeds=args.seeds,
        split=args.split,
        methods=methods,
        workers=args.workers,
        rrd=not args.no_rrd,
        controller_set=controller_pairs(args, CONTROLLERS),
        realism=load_profile(args.realism),
        start_offset=parse_offset(args.start_offset),
        tune=not args.no_tune,
        tune_budget=args.tune_budget,
    )
    result = reproduce(settings, progress=say_unless_json(args))
    if args.json:
        print(json.dumps(result))
    else:
        print((Path(args.out) / "table2.md").read_text(), end="")
        for name, path in result["outputs"].items():
            print(f"  {name:9s} {path}")
        if settings.rrd:
            print(f"  open a recording with: rerun {Path(args.out) / 'tracking' / 'koopman'}/<run_id>.seed0.rrd")
    return 0

"""``testbed import``: recorded logs (CSV, ROS 2 bags) into a dataset folder of the run format."""

from __future__ import annotations

import argparse
import json

from testbed.data.importer import import_logs as import_recorded_logs


def run(args: argparse.Namespace) -> int:
    runs = import_recorded_logs(args.mapping, args.out)
    rows = sum(len(r.t) for r in runs)
    if args.json:
        print(json.dumps({"runs": len(runs), "rows": rows, "out": str(args.out)}))
    else:
        print(f"imported {len(runs)} runs, {rows} rows into {args.out} (each run's choices: metadata 'import')")
    return 0

"""``testbed dataset``: check a campaign directory or Parquet files and summarize them."""

from __future__ import annotations

import argparse
import json

from testbed.data.dataset import load_dataset


def run(args: argparse.Namespace) -> int:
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

"""``testbed simulate``: one maneuver (or an input file) on one plant, to a run file and optionally a recording."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from testbed.cli.arguments import parse_assignments
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import check_run, simulate
from testbed.errors import ConfigError
from testbed.plants.registry import make_plant
from testbed.realism.profile import load_profile


def run(args: argparse.Namespace) -> int:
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
        from testbed.outputs.rerun.recording import recording  # rerun, only for a recording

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

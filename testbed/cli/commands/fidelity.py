"""``testbed fidelity``: the plant-fidelity study (``testbed.studies.fidelity``), or with ``--logs DIR`` the
sim-to-real study's replay of logged runs on the plants (``testbed.studies.sim_to_real``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from testbed.car.spec import load_vehicle
from testbed.cli.arguments import controller_pairs
from testbed.cli.progress import say_unless_json
from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError
from testbed.realism.profile import load_profile
from testbed.studies.fidelity.study import FidelitySettings, run_fidelity
from testbed.studies.sim_to_real import LOG_PLANTS, log_fidelity, write_log_fidelity


def run(args: argparse.Namespace) -> int:
    if args.logs is not None:
        return fidelity_logs(args)
    plants = tuple(p.strip() for p in args.plants.split(",")) if args.plants is not None else None
    settings = FidelitySettings(
        out=Path(args.out),
        quick=args.quick,
        plants=plants,
        split=args.split,
        workers=args.workers,
        controller_set=controller_pairs(args, ("koopman", "bicycle")),
        realism=load_profile(args.realism),
    )
    result = run_fidelity(settings, progress=say_unless_json(args))
    outputs = result.pop("outputs")
    if args.json:
        print(json.dumps({"out": str(args.out), **result}))
    else:
        print(Path(outputs["markdown"]).read_text(), end="")
        for name, path in outputs.items():
            print(f"  {name:22s} {path}")
        print(f"  open a recording with: rerun {outputs['closed_loop_recordings']}/<run_id>.rrd")
    return 0


def fidelity_logs(args: argparse.Namespace) -> int:
    """Replay the logs of ``args.logs`` on the plants of ``args.vehicle`` (default: the logs' own vehicle)."""
    if args.quick:
        raise ConfigError("--quick applies to the plant-fidelity study, not to --logs")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    dataset = load_dataset(args.logs)
    vehicle = load_vehicle(args.vehicle) if args.vehicle else dataset.vehicle()
    plants = tuple(p.strip() for p in args.plants.split(",")) if args.plants is not None else LOG_PLANTS
    say = None if args.json else (lambda line: print(line, file=sys.stderr))
    result = log_fidelity(dataset, vehicle, plants=plants, logs=str(args.logs), progress=say)
    outputs = write_log_fidelity(result, dataset, out, recordings=not args.no_rrd)
    if args.json:
        print(json.dumps({"out": str(out), "summary": result.summary, "outputs": outputs}))
    else:
        print(Path(outputs["markdown"]).read_text(), end="")
        for name, path in outputs.items():
            print(f"  {name:10s} {path}")
    return 0

"""``testbed calibrate``: drive a plant through the calibration experiments and print measured against target
(exit 1 when a target is missed); with ``--to-logs DIR``, fit a vehicle spec to logged runs
(``testbed.identify.calibrate_logs``), check it on the validation runs over several steps
(``testbed.studies.calibration_check``) and write it only when that error did not grow, or with ``--force``
(docs/calibrate-to-logs.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from testbed.car.spec import load_vehicle
from testbed.car.vehicle import NIGEL
from testbed.cli.arguments import parse_assignments
from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError
from testbed.files import write_text_atomic
from testbed.plants.calibration import calibrate_plant

LOG_OPTIONS = ("to_logs", "out", "seed", "validation_fraction")
"""The ``calibrate`` options that belong to ``--to-logs`` (None when not given)."""


def uses_logs(args: argparse.Namespace) -> bool:
    """Whether ``calibrate`` was given any of the ``--to-logs`` options (then ``calibrate_to_logs_command`` runs)."""
    return any(getattr(args, name, None) is not None for name in LOG_OPTIONS)


def calibrate_to_logs_command(args: argparse.Namespace) -> int:
    """Fit the vehicle (``--vehicle``, default the logs' own) to the runs in ``--to-logs``, its latencies chosen and
    the fit checked on replays of the logs (``calibrate_and_check``), write the fitted spec to ``--out``
    (atomically) when no multi-step error grew, and print each parameter group given -> fitted and the validation
    errors before -> after (``--json``: one object). When an error grew: the spec is not written, a line on stderr
    says what grew, exit 1; with ``--force`` it is written anyway, under a warning, exit 1.

    Raises:
        ConfigError: options without ``--to-logs``, no ``--out``, an ``--out`` that is a directory or not a
            ``.toml`` file, ``--set``, a seed below 0 or a fraction outside (0, 1) (all before any work); a vehicle
            of another actuation kind than the logs'.
        DataError: no dataset in ``--to-logs``; runs too short or not moving.
    """
    if args.to_logs is None:
        raise ConfigError("--out, --seed and --validation-fraction belong to --to-logs DIR (fitting a vehicle to logs)")
    if args.out is None:
        raise ConfigError("--to-logs needs --out FILE.toml: where the fitted vehicle spec goes")
    out = Path(args.out)
    if out.is_dir():
        raise ConfigError(f"--out {args.out!r} is a directory; name the .toml file to write")
    if out.suffix != ".toml":
        raise ConfigError(f"--out must name a .toml file (a vehicle spec), got {args.out!r}")
    if args.set:
        raise ConfigError("--set configures a plant; --to-logs fits the vehicle to logs and drives no plant")
    seed = 0 if args.seed is None else args.seed
    if seed < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {seed}")
    fraction = 0.3 if args.validation_fraction is None else args.validation_fraction
    if not 0 < fraction < 1:
        raise ConfigError(f"--validation-fraction must be in (0, 1), got {fraction}")
    force = bool(getattr(args, "force", False))
    # the check replays logs as fidelity --logs does; its module (sim_to_real) also holds the study's writers, which
    # load Rerun and matplotlib: imported here, so that the plant calibration (no --to-logs) loads neither
    from testbed.studies.calibration_check import calibrate_and_check

    data = load_dataset(args.to_logs)
    vehicle = data.vehicle() if args.vehicle is None else load_vehicle(args.vehicle)
    checked = calibrate_and_check(data, vehicle, seed=seed, validation_fraction=fraction)
    result, check = checked.calibration, checked.check
    written = check.accepted or force
    if written:
        write_text_atomic(out, result.spec.to_toml())
    if args.json:
        print(json.dumps({**checked.to_dict(), "written": written, "out": str(out)}))
    else:
        print(checked.to_text())
        if written:
            print(f"wrote {out} (vehicle {result.spec.name})")
    worse = "; ".join(check.worse)
    if check.accepted:
        return 0
    if force:
        print(
            f"WARNING: --force: wrote {out} although the fitted spec is worse than {result.given.name} on the "
            f"validation runs: {worse}",
            file=sys.stderr,
        )
    else:
        print(
            f"calibrate: did not write {out}: the fitted spec is worse than {result.given.name} on the validation "
            f"runs: {worse} (--force writes it anyway)",
            file=sys.stderr,
        )
    return 1


def run(args: argparse.Namespace) -> int:
    if uses_logs(args):
        return calibrate_to_logs_command(args)
    if args.vehicle is not None and load_vehicle(args.vehicle) != NIGEL:
        raise ConfigError(
            f"--vehicle {args.vehicle}: the calibration experiments measure a plant against Nigel's published figures; "
            "calibrate another vehicle to its logs with --to-logs DIR"
        )
    report = calibrate_plant(args.plant, parse_assignments(args.set))
    print(json.dumps(report.to_dict()) if args.json else report.to_text())
    return 0 if all(report.checks().values()) else 1

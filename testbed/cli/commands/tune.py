"""``testbed tune``: search a controller's settings on the training references of a dataset
(``testbed.tuning.search.tune``) and write them as a ``--controller-settings`` file with the study's record beside it
(``testbed.tuning.output``).

The references are the training split's skidpad, slalom and eight runs (``--split``, test fraction 0.2, seed 0, as
the studies split), ``--per-maneuver`` of each, none a held-out run's mirror image or repeat; the kinematic bicycle
(and, for ``dynamic-bicycle``, its tires) are identified on the training runs, as the studies do. The study is kept
in ``--storage`` (default ``sqlite:///<SETTINGS>.optuna.db`` beside ``--out``) and the trials' runs in
``<SETTINGS>.runs/``: the same command again resumes it, and with the same budget computes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from testbed.car.spec import load_vehicle
from testbed.cli.arguments import controller_pairs, parse_assignments
from testbed.cli.progress import say_unless_json
from testbed.control.registry import controller_settings, entry_of
from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError
from testbed.identify.dynamic import identify_dynamic_bicycle
from testbed.identify.kinematic import identify_bicycle
from testbed.realism.profile import load_profile
from testbed.studies.common import TRACKED
from testbed.tuning.output import write_tuning
from testbed.tuning.references import training_references
from testbed.tuning.search import TuningSettings, tune

TEST_FRACTION = 0.2
"""The studies' held-out share (``testbed.studies.reproduce``)."""
SPLIT_SEED = 0
"""The studies' split seed."""


def run(args: argparse.Namespace) -> int:
    """``testbed tune`` (module docstring): exit 0."""
    entry = entry_of(args.controller)
    if entry.settings_type is None:
        raise ConfigError(f"--controller {args.controller}: it takes no settings, there is nothing to tune")
    if entry.model_inputs is not None and args.model is None:
        raise ConfigError(f"--controller {args.controller} needs --model MODEL.npz")
    settings = TuningSettings(
        budget=args.budget,
        seeds=args.seeds,
        sampler_seed=args.sampler_seed,
        effort_weight=args.effort_weight,
        workers=args.workers,
    )
    realism = load_profile(args.realism)
    vehicle = load_vehicle(args.vehicle)
    base = controller_pairs(args, [args.controller])
    controller_settings(base, [args.controller], realism=realism, vehicle=vehicle)  # a bad pair: exit 2 now
    out = Path(args.out)
    storage = args.storage or f"sqlite:///{out.parent.resolve() / (out.stem + '.optuna.db')}"
    chosen = load_dataset(args.data).split(test_fraction=TEST_FRACTION, seed=SPLIT_SEED, by=args.split)
    train, test = chosen
    references = training_references(train, test, TRACKED, per_maneuver=args.per_maneuver)
    say = say_unless_json(args) or (lambda message: None)
    say(
        f"{chosen.description}; tuning on {len(references)} training references: "
        + ", ".join(r.run_id for r in references)
    )
    import optuna  # loaded only when tune runs

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # its per-trial lines: the progress says them
    out.parent.mkdir(parents=True, exist_ok=True)
    result = tune(
        references,
        args.controller,
        realism=realism,
        settings=settings,
        storage=storage,
        folder=out.with_name(f"{out.stem}.runs"),
        held_out=list(test),
        model_path=str(args.model) if entry.model_inputs is not None else None,
        bicycle=identify_bicycle(train),
        car=identify_dynamic_bicycle(train)[0] if "car" in entry.uses else None,
        plant=args.plant,
        plant_settings=parse_assignments(args.set),
        vehicle=vehicle,
        base=base,
        say=say,
    )
    written = write_tuning(result, out, realism)
    record = result.record
    best = record["best"]
    if args.json:
        print(json.dumps({**record, "outputs": written}))
    else:
        stated = record["objective"]
        print(
            f"{args.controller}: trial {best['trial']} of {record['trials_complete']} is best: objective "
            f"{best['objective']:.4g}: pos_mse {_number(best['pos_mse'])} m^2, steer_step_rms "
            f"{_number(best['steer_step_rms'])} rad (limit {stated['steer_step_limit']:g}), drive_step_rms "
            f"{_number(best['drive_step_rms'])} (limit {stated['drive_step_limit']:g}), effort weight "
            f"{stated['effort_weight']:g}; {best['failed_runs']} of {best['runs']} runs failed, each scoring "
            f"{stated['failed_score']:g}; {record['new_trials']} new trials in {record['wall_s']:.1f} s"
        )
        print("  " + ", ".join(f"{k}={_number(v)}" for k, v in best["params"].items()))
        for name, path in written.items():
            print(f"  {name:9s} {path}")
    if best["failed_runs"]:
        print(f"testbed tune: warning: the best trial has {best['failed_runs']} failed runs", file=sys.stderr)
    return 0


def _number(value: object) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)

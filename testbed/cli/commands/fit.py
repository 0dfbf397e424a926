"""``testbed fit``: a Koopman EDMD model fitted to a dataset's training runs, written to a ``.npz`` file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from testbed.cli.arguments import parse_assignments
from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError
from testbed.koopman.fit import fit_model
from testbed.koopman.settings import EDMDSettings


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out must name a .npz file, got {args.out!r}")
    ridge: float | str = args.ridge
    if ridge != "cv":
        try:
            ridge = float(ridge)
        except ValueError:
            raise ConfigError(f"--ridge must be a number >= 0 or 'cv', got {args.ridge!r}") from None
    lifting = args.lifting + ("+no-raw-theta" if args.no_raw_theta else "") + ("+lateral" if args.lateral else "")
    data = load_dataset(*args.data)
    train, test = data.split(test_fraction=args.test_fraction, seed=args.seed, by=args.split)
    settings = EDMDSettings(ridge=ridge, seed=args.seed, inputs=args.inputs)
    model = fit_model(train, lifting, settings, params=parse_assignments(args.param, "--param"))
    model.save(out)
    result = {
        "out": str(out),
        "lifting": model.lifting,
        "inputs": args.inputs,
        "n_observables": int(model.A_.shape[0]),
        "ridge": model.ridge_,
        "train_runs": len(train),
        "test_runs": len(test),
        "spectral_radius": model.spectral_radius(),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"fitted {model.lifting} ({result['n_observables']} observables, ridge {model.ridge_:g}) on "
            f"{len(train)} runs, {len(test)} held out; spectral radius {result['spectral_radius']:.5f}; wrote {out}"
        )
    return 0

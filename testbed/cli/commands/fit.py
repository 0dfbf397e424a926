"""``testbed fit``: a Koopman EDMD model fitted to a dataset's training runs, written to a ``.npz`` file.

It says what it does as it goes (on stderr; ``--json``: nothing but the result): the runs read, the split (what
was held out and why), the fit, and the model's spectral radius with what it means for long predictions.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from testbed.cli.arguments import parse_assignments
from testbed.cli.progress import say_unless_json
from testbed.cli.selection import choose_split, split_record
from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError
from testbed.koopman.fit import fit_model
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings

GROWTH_HORIZON_S = 10.0
"""The prediction length over which ``stability`` states the growth of the model's slowest-decaying mode, s."""


def stability(spectral_radius: float, dt: float) -> str:
    """What a spectral radius rho means for open-loop prediction: rho ** (``GROWTH_HORIZON_S`` / dt) is how much
    the model's largest free mode grows (or shrinks) over that long a prediction. The car's x and y integrate its
    speed, so a good model of it sits near 1."""
    growth = spectral_radius ** (GROWTH_HORIZON_S / dt)
    over = f"x{growth:.3g} over {GROWTH_HORIZON_S:g} s of prediction"
    if growth < 0.95:
        return f"stable: its slowest free mode decays {over}"
    if growth <= 1.05:
        return f"marginally stable, as a model of integrating x and y should be: its largest free mode holds ({over})"
    if growth <= 2.0:
        return f"slightly unstable: its largest free mode grows {over}; long open-loop predictions drift"
    return f"unstable: its largest free mode grows {over}; open-loop predictions over seconds diverge"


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
    say = say_unless_json(args) or (lambda message: None)
    lifting = args.lifting + ("+no-raw-theta" if args.no_raw_theta else "") + ("+lateral" if args.lateral else "")
    params = parse_assignments(args.param, "--param")
    make_dictionary(lifting, **params)  # an unknown name or parameter is refused before any work
    settings = EDMDSettings(ridge=ridge, seed=args.seed, inputs=args.inputs)
    data = load_dataset(*args.data)
    chosen = choose_split(data, args)
    train, test = chosen
    if len(train) == 0:
        raise ConfigError("the split leaves no run to train on")
    samples = sum(len(r.t) for r in data)
    say(f"fit: {len(data)} runs, {samples:,} samples at {data.dt * 1e3:.3f} ms in {' '.join(map(str, args.data))}")
    say(f"fit: {chosen.description}")
    how = "the ridge by cross-validation over the runs" if ridge == "cv" else f"ridge {ridge:g}"
    say(f"fit: lifting {len(train)} runs with {lifting} and solving the least squares ({how})")
    model = fit_model(train, lifting, settings, params=params, split=split_record(chosen))
    model.save(out)
    rho = model.spectral_radius()
    result = {
        "out": str(out),
        "lifting": model.lifting,
        "inputs": args.inputs,
        "n_observables": int(model.A_.shape[0]),
        "ridge": model.ridge_,
        "train_runs": len(train),
        "test_runs": len(test),
        "split": chosen.description,
        "spectral_radius": rho,
        "stability": stability(rho, model.dt_),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"fitted {model.lifting} ({result['n_observables']} observables, ridge {model.ridge_:g}) on "
            f"{len(train)} runs, {len(test)} held out; wrote {out}"
        )
        print(f"spectral radius {rho:.5f}: {result['stability']}")
    return 0

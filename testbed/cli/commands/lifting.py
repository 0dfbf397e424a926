"""``testbed lifting``: list the lifting dictionaries and wrappers, or derive the Lie-bracket dictionary of a
system symbolically (``testbed.koopman.lie``)."""

from __future__ import annotations

import argparse
import json

from testbed.car.spec import load_vehicle
from testbed.errors import ConfigError
from testbed.koopman.lifting.registry import describe_dictionaries, describe_wrappers


def run(args: argparse.Namespace) -> int:
    if args.derive:
        from testbed.koopman.lie.derive import derivation_report, derive  # sympy, only to derive
        from testbed.koopman.lie.systems import SYSTEMS

        if args.system not in SYSTEMS:
            raise ConfigError(f"unknown system {args.system!r}; valid systems: {', '.join(SYSTEMS)}")
        derivation = derive(SYSTEMS[args.system]())
        print(json.dumps(derivation.to_dict(n_samples=200, seed=0)) if args.json else derivation_report(derivation))
        return 0
    car = load_vehicle(args.vehicle)
    dictionaries, wrappers = describe_dictionaries(), describe_wrappers()
    for d in dictionaries:  # the parameters as `fit` sets them for the vehicle's data
        if "wheelbase" in d["parameters"]:
            d["parameters"]["wheelbase"]["default"] = car.wheelbase_m
    if args.json:
        print(json.dumps({"vehicle": car.name, "dictionaries": dictionaries, "wrappers": wrappers}))
        return 0
    print(
        f"the parameters as `fit` sets them on {car.name}'s data (wheelbase {car.wheelbase_m:g} m; `fit` takes the "
        "data's vehicle's, --vehicle shows another's):"
    )
    for d in dictionaries:
        params = ", ".join(f"{k}={v['default']}" for k, v in d["parameters"].items()) or "no parameters"
        size = d["n_features"] if d["n_features"] is not None else "depends"
        print(f"{d['name']:10s} N={size!s:3s} ({params}) {d['summary']}")
    print(f"wrappers, written NAME+WRAPPER+... (each at most once; e.g. lie+{'+'.join(w['name'] for w in wrappers)}):")
    for w in wrappers:
        print(f"  +{w['name']:13s} ({w['example']}: N={w['n_features']}) {w['summary']}")
    return 0

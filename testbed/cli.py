"""The ``testbed`` command line: a thin layer over the Python API (DESIGN.md §8).

Exit status: 0 ok, 2 bad usage, configuration or input (a one-line message naming what is wrong),
1 runtime failure (divergence, solver failure). ``--json`` prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from testbed.errors import ConfigError, DataError, InputError


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"testbed: error: {message} (see `{self.prog} --help`)\n")


def parse_assignments(pairs: Sequence[str], option: str = "--set") -> dict[str, str]:
    """``["K=V", ...]`` to ``{K: V}``.

    Raises:
        ConfigError: if an item has no ``=`` or an empty key.
    """
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option} expects KEY=VALUE, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from testbed.calibration import calibrate_plant

    report = calibrate_plant(args.plant, parse_assignments(args.set))
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(report.to_text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = _Parser(prog="testbed", description=__doc__.splitlines()[0])
    from testbed import __version__

    parser.add_argument("--version", action="version", version=f"testbed {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    calibrate = commands.add_parser(
        "calibrate", help="drive a plant through the calibration experiments; print measured against target"
    )
    calibrate.add_argument("--plant", default="nigel", help="registered plant name (default: nigel)")
    calibrate.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="K=V",
        help="plant setting, e.g. mu=0.2, mass_kg=3.0, tire=sphere (repeatable)",
    )
    calibrate.add_argument("--json", action="store_true", help="print one JSON object")
    calibrate.set_defaults(handler=_cmd_calibrate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``testbed`` command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Any = args.handler
    try:
        return handler(args)
    except (ConfigError, InputError, DataError) as error:
        print(f"testbed {args.command}: error: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:
        print(f"testbed {args.command}: failed: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

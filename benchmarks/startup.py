"""Start-up time of the command line against the interpreter's own: ``testbed --help`` and ``testbed simulate
--help`` (which import none of the stages) and ``testbed lifting --json`` (a subcommand that imports its stage),
each against ``python -c pass``, in fresh processes, alternating so that a busy spell of the machine slows both.

Prints the median wall time of each over ``--repeats`` rounds and its excess over ``python -c pass``. Target: each
``--help`` <= 0.6 s on an idle 2-core machine.

    python benchmarks/startup.py [--repeats 7] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

COMMANDS = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "testbed --help": [sys.executable, "-m", "testbed", "--help"],
    "testbed simulate --help": [sys.executable, "-m", "testbed", "simulate", "--help"],
    "testbed lifting --json": [sys.executable, "-m", "testbed", "lifting", "--json"],
}
TARGET_S = 0.6
"""The target wall time of a ``--help``, s."""


def wall(argv: list[str]) -> float:
    """Seconds one run of ``argv`` takes, to its exit."""
    start = time.perf_counter()
    subprocess.run(argv, stdout=subprocess.DEVNULL, check=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(args.repeats):
        for name, argv in COMMANDS.items():
            times[name].append(wall(argv))
    medians = {name: statistics.median(values) for name, values in times.items()}
    base = medians["python -c pass"]
    if args.json:
        print(json.dumps({"median_s": medians, "target_s": TARGET_S}))
        return
    for name, seconds in medians.items():
        verdict = f" (target <= {TARGET_S} s: {'met' if seconds <= TARGET_S else 'missed'})" if "help" in name else ""
        print(f"{name:26s} {seconds:6.3f} s  ({seconds - base:+.3f} s over python -c pass){verdict}")


if __name__ == "__main__":
    main()

"""Two campaigns started together on one output folder, N times: one must exit 2 naming the other, the other
finish with the data of an undisturbed run (SHA-256 of every run file). Prints each try and the tally.

Usage: .venv/bin/python scripts/lock_race.py [--tries 20] [--out runs/lock-race]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from testbed.locks import LOCK_NAME

SPEC = """name = "race"
root_seed = 5
[[maneuvers]]
maneuver = "skidpad"
grid = { tau = [0.4, 0.8], delta = [0.2, 0.4] }
duration_s = 3
"""


def hashes(out: Path) -> dict[str, str]:
    return {r["run_id"]: r["sha256"] for r in json.loads((out / "manifest.json").read_text())["runs"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("runs/lock-race"))
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    spec = args.out / "race.toml"
    spec.write_text(SPEC)
    command = [sys.executable, "-m", "testbed", "campaign", str(spec), "--workers", "1", "--out"]
    subprocess.run([*command, str(args.out / "undisturbed")], check=True, capture_output=True)
    reference = hashes(args.out / "undisturbed")
    good = 0
    for attempt in range(args.tries):
        out = args.out / f"try{attempt:02d}"
        procs = [
            subprocess.Popen([*command, str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            for _ in range(2)
        ]
        results = [(p.wait(timeout=120), p.communicate()[1]) for p in procs]
        statuses = [status for status, _ in results]
        ok = sorted(statuses) == [0, 2]
        if ok:  # the loser names the winner in one line, the winner's data is an undisturbed run's, no lock left
            winner, refused = procs[statuses.index(0)].pid, results[statuses.index(2)][1].strip()
            ok = f"PID {winner}" in refused and len(refused.splitlines()) == 1 and "Traceback" not in refused
            ok = ok and hashes(out) == reference and not (out / LOCK_NAME).exists()
        good += ok
        print(f"try {attempt + 1:2d}: exit {statuses}, {'ok' if ok else 'FAILED'}")
    print(f"{good} of {args.tries} tries: one refused naming the other, the other's data equal to an undisturbed run")
    sys.exit(0 if good == args.tries else 1)


if __name__ == "__main__":
    main()

"""Wall time of the studies users run most, from scratch and then with everything in place, against the physics
they need: ``testbed fidelity`` (targets: <= 4 min from scratch, with the contact car driven beside the slip-tire
car, issue 25; issue 16 had asked 3 min of the smaller study; <= 20 s re-run) and ``testbed reproduce
--realism paper --seeds 5``. Each runs as a user runs it, in a fresh interpreter (imports included), into a new
folder.

For each study it prints the wall time from scratch with its stages (from the progress lines' "(at N s)"), then each
re-run's. Then the anchor, from the study's own campaign manifests: per campaign, its plant, runs and simulated
seconds, the runs' own compute (the manifest's ``wall_s``, summed: the plant, its driver and the Parquet file) and,
on a MuJoCo plant, what bare ``mj_step`` takes for those simulated seconds (one ``mj_step(nstep=N)`` call a 30 Hz
period of the default Nigel, N its substeps, on a steady skidpad, measured in this run; variants with other
timesteps or tires differ); and the campaigns' compute over the workers: the least the campaign stages can take
at the plants' speed.

    python benchmarks/study_time.py [--study fidelity,reproduce] [--reruns 3] [--workers 2] [--out DIR] [--keep]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mujoco

from testbed import MujocoPlant
from testbed.plants.registry import PRESETS

COMMANDS = {
    "fidelity": ["fidelity"],
    "reproduce": ["reproduce", "--realism", "paper", "--seeds", "5"],
}
TARGETS = {"fidelity": (240.0, 20.0)}
"""(from scratch, re-run) wall-time targets in s (issues 25 and 16)."""
_STAGE = re.compile(r"^\[(\d+)/(\d+)\] (.*) \(at (\d+) s\)$")


def run_study(study: str, out: Path, workers: int) -> tuple[float, list[tuple[str, int]]]:
    """(wall s, [(stage, s at its start)]) of one ``testbed <study>`` into ``out``.

    Raises:
        SystemExit: the command failed (its stderr's last lines are printed).
    """
    command = [sys.executable, "-m", "testbed", *COMMANDS[study], "--out", str(out), "--workers", str(workers)]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        sys.exit(
            f"study_time: {' '.join(command)} exited {done.returncode}:\n" + "\n".join(done.stderr.splitlines()[-5:])
        )
    stages = [(m[3], int(m[4])) for line in done.stderr.splitlines() if (m := _STAGE.match(line.strip()))]
    return elapsed, stages


def bare_mj_step_rate(seconds: float = 20.0) -> float:
    """Simulated s per wall s of one ``mj_step(nstep=substeps)`` call a control period on the default Nigel driving a
    steady skidpad (best of 3)."""
    plant = MujocoPlant()
    for _ in range(60):  # onto the circle
        plant.step(0.6, 0.3)
    model, data, periods = plant.model, plant.data, round(seconds / plant.control_period)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(periods):
            mujoco.mj_step(model, data, nstep=plant.substeps)
        best = min(best, time.perf_counter() - start)
    return periods * plant.control_period / best


def campaigns(out: Path) -> list[dict[str, object]]:
    """Each campaign manifest under ``out``: its folder, plant, done runs, simulated s and the runs' compute s."""
    found = []
    for manifest in sorted(out.rglob("manifest.json")):
        data = json.loads(manifest.read_text())
        runs = [run for run in data.get("runs", []) if run.get("status") == "done"]
        found.append(
            {
                "folder": str(manifest.parent.relative_to(out)),
                "plant": data.get("spec", {}).get("plant", "nigel"),
                "runs": len(runs),
                "simulated_s": sum(float(run["duration_s"]) for run in runs),
                "compute_s": sum(float(run.get("wall_s") or 0.0) for run in runs),
            }
        )
    return found


def _is_mujoco(plant: object) -> bool:
    """Whether the registered plant ``plant`` is a MuJoCo variant (``PRESETS``' type)."""
    return plant in PRESETS and PRESETS[str(plant)][0] == MujocoPlant.name


def report(study: str, out: Path, workers: int, reruns: int, rate: float) -> None:
    scratch, stages = run_study(study, out, workers)
    print(f"testbed {' '.join(COMMANDS[study])}, {workers} workers")
    target = TARGETS.get(study)
    print(f"  from scratch             {scratch:7.1f} s" + (f"   (target <= {target[0]:.0f} s)" if target else ""))
    for (name, at), following in zip(stages, [*(s for _, s in stages[1:]), round(scratch)], strict=True):
        print(f"    {name[:60]:60s} {following - at:5d} s")
    for k in range(reruns):
        again, _ = run_study(study, out, workers)
        print(
            f"  re-run {k + 1}, all in place   {again:7.1f} s" + (f"   (target <= {target[1]:.0f} s)" if target else "")
        )
    found = campaigns(out)
    mujoco_s = sum(c["simulated_s"] for c in found if _is_mujoco(c["plant"]))
    compute = sum(c["compute_s"] for c in found)
    print(f"  its campaigns (anchor: bare mj_step {rate:.1f} simulated s / wall s, measured in this run)")
    for c in found:
        bare = f"{c['simulated_s'] / rate:7.1f} s bare mj_step" if _is_mujoco(c["plant"]) else ""
        print(
            f"    {c['folder'][:44]:44s} {c['plant']:18s} {c['runs']:4d} runs {c['simulated_s']:8.0f} sim s "
            f"{c['compute_s']:7.1f} s compute {bare}"
        )
    print(
        f"  campaigns' compute over {workers} workers: {compute / workers:.1f} s "
        f"({mujoco_s / rate / workers:.1f} s of it bare mj_step on the MuJoCo plants)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="fidelity,reproduce", help="comma-separated: fidelity, reproduce")
    parser.add_argument("--reruns", type=int, default=3, help="re-runs with everything in place (3)")
    parser.add_argument("--workers", type=int, default=2, help="the studies' --workers (2)")
    parser.add_argument("--out", type=Path, help="where the studies write (default: a temporary folder)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = parser.parse_args()
    studies = args.study.split(",")
    unknown = [s for s in studies if s not in COMMANDS]
    if unknown or args.reruns < 0 or args.workers < 1:
        parser.error(f"--study must be among {', '.join(COMMANDS)}, --reruns >= 0, --workers >= 1 (got {args})")
    root = args.out or Path(tempfile.mkdtemp(prefix="study-time-"))
    for study in studies:
        if (root / study).exists():
            parser.error(f"{root / study} exists: the study must start from scratch; give another --out")
    rate = bare_mj_step_rate()
    try:
        for study in studies:
            report(study, root / study, args.workers, args.reruns, rate)
    finally:
        if args.out is None and not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()

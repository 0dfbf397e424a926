"""Campaign throughput: simulated seconds per wall second, against bare mj_step on the same runs.

Measured in one process, one after the other:
  1. the reference: a bare Python loop of ``mujoco.mj_step`` (one call per physics step) replaying every
     run's inputs on the same compiled model, one process: the physics alone, no plant, no driver,
     no files;
  2. the campaign with 1 worker process (the runner, drivers, Parquet writes, manifest, all of it);
  3. the campaign with 2 worker processes.
Prints sim-s/wall-s of each, the ratio of (2) to (1) and the speed-up of (3) over (2). Targets:
ratio >= 0.8 with recording off, speed-up >= 1.7 on 2 cores. ``--rrd`` also times (2) with recordings on;
``--realism NAME`` also times (2) under that realism profile (target for ``paper``: >= 0.85 of ideal's rate),
alternating ideal and realism rounds so that a busy spell of the machine slows both.

    python benchmarks/campaign_speed.py [--campaign table1] [--fraction 0.3] [--rrd] [--realism paper] [--json]

``--fraction`` runs that share of the campaign's runs (every k-th run, so all maneuvers are in it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

from testbed.driving.campaign import run_campaign
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.driving.spec import CampaignSpec, load_spec
from testbed.outputs.rerun.recording import recording
from testbed.plants.registry import make_plant
from testbed.realism.profile import load_profile


def subset(spec: CampaignSpec, fraction: float) -> CampaignSpec:
    step = max(1, round(1 / fraction))
    return dataclasses.replace(spec, runs=spec.runs[::step])


def bare_mj_step_rate(spec: CampaignSpec) -> float:
    """Replay each run's logged inputs through a bare mj_step loop; simulated s per wall s."""
    plant = make_plant(spec.plant, spec.variant)
    model, data = plant.model, plant.data
    rig = plant.rig  # replays the servo-rate ctrl exactly as the plant does
    total_sim = total_wall = 0.0
    for run in spec.runs:
        trajectory = simulate(plant, make_maneuver(run.maneuver, run.params), duration_s=run.duration_s, seed=run.seed)
        x, y, theta = trajectory.states[0, :3]
        plant.reset(x=x, y=y, theta=theta)
        period, substeps = plant.control_period, plant.substeps
        inputs = trajectory.inputs.tolist()
        step = mujoco.mj_step
        start = time.perf_counter()
        for tau, delta_cmd in inputs:
            rig.apply(data, tau, delta_cmd, period)
            for _ in range(substeps):
                step(model, data)
        total_wall += time.perf_counter() - start
        total_sim += len(inputs) * period
    return total_sim / total_wall


def realism_ratio(spec: CampaignSpec, profile: str, rounds: int) -> tuple[float, float, list[float]]:
    """(ideal rate, realism rate, per-round ratios) of 1-worker campaigns, ideal and realism alternating."""
    ideal, real = [], []
    for _ in range(rounds):
        ideal.append(campaign_rate(spec, 1, rrd=False))
        real.append(campaign_rate(spec.with_realism(load_profile(profile)), 1, rrd=False))
    ratios = [r / i for r, i in zip(real, ideal, strict=True)]
    return float(np.median(ideal)), float(np.median(real)), ratios


def campaign_rate(spec: CampaignSpec, workers: int, rrd: bool) -> float:
    with tempfile.TemporaryDirectory() as folder:
        result = run_campaign(spec, Path(folder) / "out", workers=workers, recorder=recording if rrd else None)
        if result.failed:
            raise RuntimeError(f"{result.failed} runs failed")
        return result.simulated_s / result.wall_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campaign", default="table1", help="campaign TOML or built-in name")
    parser.add_argument("--fraction", type=float, default=1.0, help="share of the runs to time (0, 1]")
    parser.add_argument("--rrd", action="store_true", help="also time 1 worker with recordings on")
    parser.add_argument("--realism", default=None, metavar="NAME", help="also time 1 worker under this profile")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of the --realism comparison")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    spec = subset(load_spec(args.campaign), args.fraction)
    simulated = sum(r.duration_s for r in spec.runs)
    reference = bare_mj_step_rate(spec)
    one = campaign_rate(spec, 1, rrd=False)
    two = campaign_rate(spec, 2, rrd=False)
    result = {
        "runs": len(spec.runs),
        "simulated_s": simulated,
        "bare_mj_step_sim_s_per_wall_s": reference,
        "campaign_1_worker_sim_s_per_wall_s": one,
        "campaign_2_workers_sim_s_per_wall_s": two,
        "ratio_1_worker_to_bare": one / reference,
        "speedup_2_over_1": two / one,
    }
    if args.rrd:
        with_rrd = campaign_rate(spec, 1, rrd=True)
        result["campaign_1_worker_rrd_sim_s_per_wall_s"] = with_rrd
        result["recording_slowdown"] = 1 - with_rrd / one
    if args.realism:
        ideal, real, ratios = realism_ratio(spec, args.realism, args.rounds)
        result |= {"realism": args.realism, "ideal_rate": ideal, "realism_rate": real, "realism_ratios": ratios}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{len(spec.runs)} runs, {simulated:.0f} simulated s")
    print(f"  bare mj_step loop (reference)  {reference:7.1f} sim s / wall s")
    print(f"  campaign, 1 worker             {one:7.1f} sim s / wall s   ratio to bare {one / reference:.3f} (>= 0.8)")
    print(f"  campaign, 2 workers            {two:7.1f} sim s / wall s   speed-up {two / one:.2f} (>= 1.7)")
    if args.rrd:
        print(
            f"  campaign, 1 worker, recording  {result['campaign_1_worker_rrd_sim_s_per_wall_s']:7.1f} sim s / wall s"
            f"   slowdown {result['recording_slowdown']:.1%} (<= 15 %)"
        )
    if args.realism:
        ratio = result["realism_rate"] / result["ideal_rate"]
        rounds = ", ".join(f"{r:.2f}" for r in result["realism_ratios"])
        print(
            f"  campaign, 1 worker, {args.realism:7s}  {result['realism_rate']:7.1f} sim s / wall s   ratio to ideal "
            f"{ratio:.2f} (>= 0.85; rounds {rounds})"
        )


if __name__ == "__main__":
    main()

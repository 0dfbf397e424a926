"""Batched open-loop replays (``mujoco.rollout`` on threads) against the plant loop and bare ``mj_step``.

The same open-loop runs (the recorded inputs of a few ``table1``-like maneuvers on nigel, from their recorded
starts) are replayed, in one process, round after round in this order:
  1. the plant loop (the reference): ``MujocoPlant.step`` per control period, one thread
     (``testbed.plants.rollout.step_open_loop``);
  2. bare ``mj_step``: per control period the precomputed ``ctrl`` written and one ``mj_step(nstep=substeps)``
     call, no sensor refresh, no readout, no checks, one thread: the physics floor of one core;
  3. batched, 1 thread and 4. batched, ``--threads`` threads: ``rollout_open_loop`` (one ``mujoco.rollout``
     call per run, the readouts and the checks included).
Prints each one's simulated seconds per wall second (median over the rounds) and the ratios; the batched
replays must equal the plant loop's bit for bit (checked every round). Target: batched on 2 threads >= 1.8x
the plant loop. On a shared machine a busy core slows the threaded run the most: the load average is printed.

    python benchmarks/rollout_speed.py [--seconds 20] [--runs 8] [--rounds 3] [--threads 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import mujoco
import numpy as np

from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.plants.mujoco import MujocoPlant
from testbed.plants.rollout import OpenLoopRun, rollout_open_loop, step_open_loop

MANEUVERS = (
    ("fishhook", {"tau": 0.8}),
    ("slalom", {"tau": 0.6}),
    ("skidpad", {"tau": 0.4, "delta": 0.3142}),
    ("ramp-steer", {"tau": 1.0}),
    ("slalom", {"tau": 1.0, "direction": "cw"}),
    ("skidpad", {"tau": 0.8, "delta": 0.5236, "direction": "cw"}),
    ("fishhook", {"tau": 0.4, "direction": "cw"}),
    ("straight", {"tau": 0.6}),
)


def open_loop_runs(plant: MujocoPlant, count: int, seconds: float) -> list[OpenLoopRun]:
    """The recorded inputs of ``count`` maneuvers of ``seconds`` s on ``plant``, from their starts."""
    runs = []
    for k in range(count):
        name, params = MANEUVERS[k % len(MANEUVERS)]
        run = simulate(plant, make_maneuver(name, params), duration_s=seconds)
        x, y, theta, v, _, delta = run.states[0].tolist()
        runs.append(OpenLoopRun(inputs=run.inputs, x=x, y=y, theta=theta, v=v, delta=delta))
    return runs


def bare_mj_step(plant: MujocoPlant, runs: list[OpenLoopRun]) -> float:
    """Wall seconds of the runs' physics alone: per period its ctrl written and ``mj_step(nstep=substeps)``."""
    model, data, rig = plant.model, plant.data, plant.rig
    wall = 0.0
    for run in runs:
        start_state = run.reset(plant)
        commands = [plant.saturate(tau, d) for tau, d in run.inputs.tolist()]
        target = float(data.act[rig.steer_act])
        rates, _ = rig.steering_schedule(
            [d for _, d in commands], target, plant.control_period, plant.substeps, plant.timestep
        )
        controls = [(tau, rate) for (tau, _), rate in zip(commands, rates, strict=True)]
        assert start_state.t == 0.0
        step, ctrl, n = mujoco.mj_step, data.ctrl, plant.substeps
        throttle, steer = rig.throttle_ctrl, rig.steer_ctrl
        begin = time.perf_counter()
        for tau, rate in controls:
            ctrl[throttle] = tau
            ctrl[steer] = rate
            step(model, data, nstep=n)
        wall += time.perf_counter() - begin
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    parser.add_argument("--runs", type=int, default=8, help="runs replayed per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the four measurements")
    parser.add_argument("--threads", type=int, default=2, help="threads of the batched replay")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    plant = MujocoPlant()
    runs = open_loop_runs(plant, args.runs, args.seconds)
    simulated = sum(len(r.inputs) for r in runs) * plant.control_period
    jobs = [(plant, run) for run in runs]
    load = os.getloadavg()[0]
    walls: dict[str, list[float]] = {"plant_loop": [], "bare_mj_step": [], "batched_1": [], "batched_n": []}
    for _ in range(args.rounds):
        begin = time.perf_counter()
        reference = [step_open_loop(plant, run) for run in runs]
        walls["plant_loop"].append(time.perf_counter() - begin)
        walls["bare_mj_step"].append(bare_mj_step(plant, runs))
        for key, threads in (("batched_1", 1), ("batched_n", args.threads)):
            begin = time.perf_counter()
            paths = rollout_open_loop(jobs, threads=threads)
            walls[key].append(time.perf_counter() - begin)
            for got, want in zip(paths, reference, strict=True):
                if not (got.batched and np.array_equal(got.states, want.states) and np.array_equal(got.vy, want.vy)):
                    raise SystemExit(f"{key}: the batched replay differs from the plant loop")
    rate = {k: simulated / statistics.median(v) for k, v in walls.items()}
    rounds = [p / b for p, b in zip(walls["plant_loop"], walls["batched_n"], strict=True)]
    result = {
        "simulated_s": simulated,
        "runs": len(runs),
        "threads": args.threads,
        "load_average_1min": load,
        "simulated_s_per_wall_s": rate,
        "batched_over_plant_loop": rate["batched_n"] / rate["plant_loop"],
        "batched_over_plant_loop_rounds": rounds,
        "batched_over_bare_mj_step": rate["batched_n"] / rate["bare_mj_step"],
        "batched_1_over_plant_loop": rate["batched_1"] / rate["plant_loop"],
        "bare_mj_step_over_plant_loop": rate["bare_mj_step"] / rate["plant_loop"],
        "bit_identical": True,
        "target_batched_over_plant_loop": 1.8,
    }
    if args.json:
        print(json.dumps(result))
        return
    print(
        f"{len(runs)} runs, {simulated:.0f} simulated s, {plant.substeps} substeps of {plant.timestep * 1e3:.4f} ms "
        f"per period; load average {load:.2f} at the start; median of {args.rounds} rounds"
    )
    print(f"  plant loop, 1 thread (reference)   {rate['plant_loop']:7.1f} sim s / wall s")
    print(f"  bare mj_step, 1 thread             {rate['bare_mj_step']:7.1f} sim s / wall s")
    print(f"  batched rollout, 1 thread          {rate['batched_1']:7.1f} sim s / wall s")
    print(f"  batched rollout, {args.threads} threads         {rate['batched_n']:7.1f} sim s / wall s")
    each = ", ".join(f"{r:.2f}" for r in rounds)
    ratio = result["batched_over_plant_loop"]
    print(f"ratio batched ({args.threads} threads) / plant loop: {ratio:.2f}  (>= 1.8; rounds {each})")
    print(f"ratio batched ({args.threads} threads) / bare mj_step: {result['batched_over_bare_mj_step']:.2f}")
    print(f"ratio batched (1 thread) / plant loop: {result['batched_1_over_plant_loop']:.2f}")
    print(f"ratio bare mj_step / plant loop: {result['bare_mj_step_over_plant_loop']:.2f}")
    print("batched replays bit-identical to the plant loop: yes (every round)")


if __name__ == "__main__":
    main()

"""Throughput of the MuJoCo plant against bare MuJoCo stepping of the same compiled model.

Prints simulated seconds per wall second for
  - the default car (slip tires): the plant, ``MujocoPlant.step`` at 30 Hz (input checks, saturation, the
    physics substeps, sensor refresh, state object); its substep loop alone (``SlipTires.step(nstep=N)``:
    ``mj_step1``, the tire forces, ``mj_step2`` per physics step, compiled); and one ``mj_step(nstep=N)`` call
    of the same model (no tire forces): the tire model's overhead is the last over the loop (target <= 1.3),
    the plant's own per-step cost the plant over the loop;
  - the contact car (``nigel-contact``): the plant, a bare ``mj_step`` loop (one Python call of
    ``mujoco.mj_step`` per physics step, inputs set once) and one ``mj_step(nstep=N)`` call, and the plant's
    ratio to each (the earlier target: plant / bare loop >= 0.9, set at 20 substeps a control step).
They are measured interleaved in the same process, best of ``--repeats``, so machine noise hits them alike.
Target: the plant >= 100x real time.

    python benchmarks/plant_speed.py [--seconds 60] [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import mujoco

from testbed import MujocoPlant
from testbed.plants.registry import make_plant

TAU, DELTA = 0.6, 0.3  # a steady skidpad: four rolling contacts, steering held


def plant_rate(plant: MujocoPlant, seconds: float) -> float:
    plant.reset()
    steps = round(seconds / plant.control_period)
    start = time.perf_counter()
    for _ in range(steps):
        plant.step(TAU, DELTA)
    return steps * plant.control_period / (time.perf_counter() - start)


def _bare_data(plant: MujocoPlant) -> mujoco.MjData:
    """A copy of the plant's data on the skidpad it drives (steering held: servo rate 0), so both
    references integrate the same motion as the plant."""
    plant.reset()
    for _ in range(30):
        plant.step(TAU, DELTA)
    data = mujoco.MjData(plant.model)
    mujoco.mj_copyData(data, plant.model, plant.data)
    data.ctrl[:] = (TAU, 0.0)
    return data


def bare_loop_rate(plant: MujocoPlant, seconds: float) -> float:
    model, data = plant.model, _bare_data(plant)
    steps = round(seconds / model.opt.timestep)
    step = mujoco.mj_step
    start = time.perf_counter()
    for _ in range(steps):
        step(model, data)
    return steps * model.opt.timestep / (time.perf_counter() - start)


def batch_rate(plant: MujocoPlant, seconds: float) -> float:
    model, data = plant.model, _bare_data(plant)
    steps = round(seconds / model.opt.timestep)
    start = time.perf_counter()
    mujoco.mj_step(model, data, nstep=steps)
    return steps * model.opt.timestep / (time.perf_counter() - start)


def tires_rate(plant: MujocoPlant, seconds: float) -> float:
    data = _bare_data(plant)
    mujoco.mj_copyData(plant.data, plant.model, data)
    steps = round(seconds / plant.model.opt.timestep)
    start = time.perf_counter()
    plant.tires.step(plant.model, steps)
    return steps * plant.model.opt.timestep / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per measurement")
    parser.add_argument("--repeats", type=int, default=5, help="measurements of each, best kept")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    slip = MujocoPlant()
    contact = make_plant("nigel-contact")
    names = ("plant", "tires", "batch", "contact_plant", "contact_bare_loop", "contact_batch")
    rates: dict[str, list[float]] = {k: [] for k in names}
    plant_rate(slip, 1.0)  # compile the tire loop before timing
    for _ in range(args.repeats):
        rates["plant"].append(plant_rate(slip, args.seconds))
        rates["tires"].append(tires_rate(slip, args.seconds))
        rates["batch"].append(batch_rate(slip, args.seconds))
        rates["contact_plant"].append(plant_rate(contact, args.seconds))
        rates["contact_bare_loop"].append(bare_loop_rate(contact, args.seconds))
        rates["contact_batch"].append(batch_rate(contact, args.seconds))
    best = {k: max(v) for k, v in rates.items()}
    result = {
        "simulated_s_per_wall_s": best,
        "tire_overhead": best["batch"] / best["tires"],
        "plant_over_tire_loop": best["plant"] / best["tires"],
        "contact_ratio_to_bare_loop": best["contact_plant"] / best["contact_bare_loop"],
        "contact_ratio_to_batch": best["contact_plant"] / best["contact_batch"],
        "target_tire_overhead": 1.3,
        "target_real_time_factor": 100.0,
        "target_contact_ratio_to_bare_loop": 0.9,
        "physics_timestep_s": slip.timestep,
        "substeps": slip.substeps,
        "control_rate_hz": slip.settings.control_rate_hz,
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"physics timestep {slip.timestep * 1e3:.4f} ms, {slip.substeps} substeps per 30 Hz control step")
    print("default car (slip tires):")
    print(f"  plant (MujocoPlant.step)      {best['plant']:8.1f} simulated s / wall s")
    print(f"  tire substep loop alone       {best['tires']:8.1f} simulated s / wall s")
    print(f"  one mj_step(nstep=N) call     {best['batch']:8.1f} simulated s / wall s (no tire forces)")
    print(f"tire model overhead (one mj_step call / tire loop): {result['tire_overhead']:.3f}  (target <= 1.3)")
    print(f"plant / tire loop: {result['plant_over_tire_loop']:.3f}")
    print("contact car (nigel-contact):")
    print(f"  plant (MujocoPlant.step)      {best['contact_plant']:8.1f} simulated s / wall s")
    print(f"  bare mj_step loop             {best['contact_bare_loop']:8.1f} simulated s / wall s")
    print(f"  one mj_step(nstep=N) call     {best['contact_batch']:8.1f} simulated s / wall s")
    print(f"ratio plant / bare loop: {result['contact_ratio_to_bare_loop']:.3f}  (earlier target >= 0.9)")
    print(f"plant real-time factor: {best['plant']:.0f}x, contact car {best['contact_plant']:.0f}x  (target >= 100x)")


if __name__ == "__main__":
    main()

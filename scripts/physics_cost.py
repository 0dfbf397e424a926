"""The physics-cost study: drift against a 4x finer reference, and cost, per physics setting of the slip-tire car.

    python scripts/physics_cost.py [--seconds 30] [--out docs/physics-cost.md]

For each setting (timestep 1/1200 ... 1/150 s, solver tolerance, wheel geom) it runs four open-loop maneuvers
on ``nigel-slip-fast`` (the 11x motor, so that the sweep reaches 2 m/s) in two speed bands: 0.3 m/s (throttle
0.1: Nigel's own range, its top speed is 0.27 m/s) and 2 m/s (throttle 0.67: the fast variants and the F1TENTH
car's low end):

- skidpad: delta = a held;
- slalom: delta = a sin(t) (the paper's profile shape);
- eight: delta = +-a, switching sign every 2 pi / omega_kin (a lobe at the kinematic yaw rate);
- lane change: delta = a/2 sin(2 pi t / 2) over 2 s from t = 2 s, else straight;

with a = 0.2 rad, or less at 2 m/s so that the kinematic lateral acceleration stays at half of mu g (``amplitude``);

and reports, per setting and speed band, the largest position and heading drift over the runs against the same
setting at a timestep 4x finer, the plant's real-time factor (simulated seconds per wall second,
``MujocoPlant.step``) and its cost against bare ``mj_step`` of the same compiled model over the same number of
steps (one C call). Per band, the chosen setting is the cheapest whose drift stays within the budget (module
constant ``BUDGET``, justified in the report), or none.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import mujoco
import numpy as np

from testbed.car import vehicle
from testbed.plants.registry import make_plant

TIMESTEPS = (1 / 1200, 1 / 600, 1 / 300, 1 / 150)
TOLERANCES = (1e-10, 1e-6)
GEOMS = ("ellipsoid", "sphere", "cylinder")
SPEEDS = ((0.3, 0.1), (2.0, 0.67))  # (m/s, throttle of nigel-fast)
MU = vehicle.FRICTION_MU
WHEELBASE_M = vehicle.WHEELBASE_M
BUDGET = {"position_m": 0.005, "heading_rad": 0.005}
"""The drift allowed over a run: the ``paper`` profile's position noise (5 mm, one sample's standard deviation),
and as many mrad of heading. A drift below one measurement's noise is invisible to anything fitted to or
controlled on measured data."""


def amplitude(speed: float) -> float:
    """The steering amplitude: 0.2 rad, or less where its kinematic lateral acceleration would pass half of mu g
    (the car stays below the limit: a sliding car's path is chaotic, and its drift measures that, not the
    integrator)."""
    return min(0.2, math.atan(0.5 * MU * 9.81 * WHEELBASE_M / speed**2))


def steering(maneuver: str, t: float, speed: float) -> float:
    a = amplitude(speed)
    if maneuver == "skidpad":
        return a
    if maneuver == "slalom":
        return a * math.sin(t)
    if maneuver == "eight":
        lobe = 2 * math.pi / (speed * math.tan(a) / WHEELBASE_M)
        return a if int(t // lobe) % 2 == 0 else -a
    return 0.5 * a * math.sin(math.pi * (t - 2.0)) if 2.0 <= t < 4.0 else 0.0  # lane change


def run(timestep: float, tolerance: float, geom: str, maneuver: str, speed: tuple[float, float], seconds: float):
    """The trajectory (x, y, theta) per control step, and the wall time of stepping it."""
    plant = make_plant("nigel-slip-fast", {"timestep": timestep, "tire": geom})
    plant.model.opt.tolerance = tolerance
    plant.reset()
    steps = round(seconds / plant.control_period)
    rows = np.empty((steps, 3))
    start = time.perf_counter()
    for k in range(steps):
        s = plant.step(speed[1], steering(maneuver, k * plant.control_period, speed[0]))
        rows[k] = s.x, s.y, s.theta
    return rows, time.perf_counter() - start, plant


def bare_cost(plant, steps: int) -> float:
    data = mujoco.MjData(plant.model)
    mujoco.mj_copyData(data, plant.model, plant.data)
    start = time.perf_counter()
    mujoco.mj_step(plant.model, data, nstep=steps)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--out", default=None, help="write the report (Markdown) here as well")
    args = parser.parse_args()
    make_plant("nigel-slip-fast").step(0.1, 0.0)  # compile the tire loop before timing
    maneuvers = ("skidpad", "slalom", "eight", "lane change")
    rows = []
    for geom in GEOMS:
        for tolerance in TOLERANCES:
            for dt in TIMESTEPS:
                for speed in SPEEDS:
                    position = heading = 0.0
                    wall = bare = 0.0
                    for maneuver in maneuvers:
                        fine, *_ = run(dt / 4, tolerance, geom, maneuver, speed, args.seconds)
                        coarse, seconds, plant = run(dt, tolerance, geom, maneuver, speed, args.seconds)
                        position = max(position, float(np.hypot(*(fine[:, :2] - coarse[:, :2]).T).max()))
                        heading = max(heading, float(np.abs(fine[:, 2] - coarse[:, 2]).max()))
                        wall += seconds
                        bare += bare_cost(plant, round(args.seconds / plant.timestep))
                    simulated = args.seconds * len(maneuvers)
                    ok = position <= BUDGET["position_m"] and heading <= BUDGET["heading_rad"]
                    rows.append((speed[0], geom, tolerance, dt, position, heading, simulated / wall, wall / bare, ok))
                    print(
                        f"{speed[0]:.1f} m/s {geom:9s} tol {tolerance:.0e} dt 1/{1 / dt:.0f} s: drift "
                        f"{position * 1e3:7.3f} mm {heading * 1e3:7.3f} mrad, {simulated / wall:6.1f}x real time, "
                        f"{wall / bare:.2f}x bare {'within budget' if ok else 'OVER'}",
                        flush=True,
                    )
    report = [
        "| speed [m/s] | wheel geom | solver tolerance | timestep [s] | position drift [mm] | heading drift [mrad] | "
        "real-time factor | plant / bare mj_step | within budget |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for speed, geom, tolerance, dt, position, heading, rtf, ratio, ok in sorted(rows, key=lambda r: r[0]):
        report.append(
            f"| {speed:.1f} | {geom} | {tolerance:.0e} | 1/{1 / dt:.0f} | {position * 1e3:.3f} | "
            f"{heading * 1e3:.3f} | {rtf:.1f} | {ratio:.2f} | {'yes' if ok else 'no'} |"
        )
    report.append("")
    for speed, _ in SPEEDS:
        # cheapest: the largest timestep within the budget (the cost is the number of steps; the geoms and
        # tolerances at one timestep cost the same within a loaded machine's noise, so all are named)
        within = [r for r in rows if r[0] == speed and r[8]]
        budget = f"{BUDGET['position_m'] * 1e3:g} mm, {BUDGET['heading_rad'] * 1e3:g} mrad"
        if within:
            dt = max(r[3] for r in within)
            settings = ", ".join(f"{r[1]} {r[2]:.0e} ({r[6]:.0f}x)" for r in within if r[3] == dt)
            report.append(
                f"At {speed:.1f} m/s the cheapest timestep within the budget ({budget}) is 1/{1 / dt:.0f} s, "
                f"for {settings} (wheel geom, solver tolerance, real-time factor in this run)."
            )
        else:
            best = min((r for r in rows if r[0] == speed), key=lambda r: r[4])
            report.append(
                f"At {speed:.1f} m/s no setting is within the budget ({budget}); the smallest drift is "
                f"{best[4] * 1e3:.1f} mm ({best[1]}, timestep 1/{1 / best[3]:.0f} s)."
            )
    text = "\n".join(report)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()

"""Calibration experiments: drive a plant and measure it against the Nigel figures (docs/design.md §2).

Each experiment starts from a fresh reset and uses only the ``Plant`` interface, so any registered
plant can be calibrated. The figures and their tolerances:

- steady-state speed v_ss(tau), tau = 0.1 ... 1.0: within 3 % of the table;
- speed rise time, 0 -> 63 % of v_ss(1.0): 0.05 ... 0.25 s;
- steering slew rate: within 2 % of 5.51 rad/s;
- knuckle angles against exact Ackermann over the steering range: within 1e-3 rad (MuJoCo only);
- steady skidpad radius at tau = 0.2, delta = 0.1047, 0.3142, 0.5236: within 3 % of L / tan(delta);
- each axle's cornering stiffness from a slow ramp-steer at full throttle (``testbed.plants.tires``): within
  10 % of AutoDRIVE's 22.48 N/rad;
- on a MuJoCo car, the same at 0.3, 1.0 and 2.0 m/s held by a PI foot, on the car with the ``nigel-fast`` motor
  (11x the stall torque: Nigel's own tops out at 0.27 m/s): each within 10 %, and the 2.0 to 0.3 m/s ratio
  within 0.85-1.15 (a tire's stiffness does not grow with speed). The slip-tire car meets them; the contact car
  (``nigel-contact``) does not: its contact's lateral force grows with the slip velocity, not the slip angle, so
  its stiffness grows with speed (``models/README.md``).

``testbed calibrate`` exits 1 when any check fails.

Beyond the targets it reports how the car behaves like a car: the speed at full lock and full
throttle (it slows down as the tires scrub), the coast-down and the braking distance.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.car import vehicle
from testbed.plants.base import GRAVITY_MPS2, Plant
from testbed.plants.kinematic import RISE_FRACTION, crossing_time
from testbed.plants.mujoco import MujocoPlant
from testbed.plants.registry import FAST_MOTOR, FAST_MOTOR_GAIN, make_plant
from testbed.plants.tires import CorneringStiffness, cornering_stiffness

SPEED_TOLERANCE = 0.03
RISE_TIME_RANGE_S = (0.05, 0.25)
SLEW_TOLERANCE = 0.02
ACKERMANN_TOLERANCE_RAD = 1e-3
RADIUS_TOLERANCE = 0.03
CORNERING_TOLERANCE = 0.10
CORNERING_TAU = 1.0
CORNERING_STEER_RAD = 0.3
SKIDPAD_TAU = 0.2
SKIDPAD_DELTAS = (0.1047, 0.3142, 0.5236)
CORNERING_SPEEDS_MPS = (0.3, 1.0, 2.0)
CORNERING_SPEED_RATIO = (0.85, 1.15)
CORNERING_ACCEL_SHARE = 0.6
"""The speed sweep's ramp ends where the kinematic lateral acceleration is this share of mu g (or at 0.3 rad)."""
FINE_RATE_HZ = 600.0
"""Control rate of the timing experiments (rise time, slew rate), so their resolution is 1.7 ms."""


def _drive(plant: Plant, tau: float, delta_cmd: float, seconds: float) -> np.ndarray:
    """Step ``plant`` with constant inputs; rows (t, x, y, theta, v, omega, delta), shape ``(n, 7)``."""
    n = round(seconds / plant.control_period)
    out = np.empty((n, 7))
    for k in range(n):
        s = plant.step(tau, delta_cmd)
        out[k] = (s.t, s.x, s.y, s.theta, s.v, s.omega, s.delta)
    return out


def fit_circle(xy: np.ndarray) -> float:
    """Radius of the least-squares (Kasa) circle through points ``xy``, shape ``(n, 2)``, m."""
    a = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy**2).sum(axis=1)
    cx, cy, c = np.linalg.lstsq(a, b, rcond=None)[0]
    return float(np.sqrt(c + cx**2 + cy**2))


def _fine(plant: Plant) -> Plant:
    """A plant of the same kind and settings at ``FINE_RATE_HZ`` (MuJoCo: one physics step per control step)."""
    changes: dict[str, Any] = {"control_rate_hz": FINE_RATE_HZ}
    if isinstance(plant, MujocoPlant):
        changes["timestep"] = min(plant.timestep, 1.0 / FINE_RATE_HZ)
    return type(plant)(dataclasses.replace(plant.settings, **changes))


@dataclasses.dataclass(frozen=True)
class CalibrationReport:
    """Measured figures of one plant against the targets; ``to_dict`` has docs/design.md §8's keys."""

    plant: dict[str, Any]
    v_ss: list[dict[str, float]]
    rise_time_s: float
    slew_rate_radps: float
    ackermann_max_error_rad: float | None
    skidpad: list[dict[str, float]]
    behaviour: dict[str, float]
    cornering: CorneringStiffness
    cornering_speeds: list[CorneringStiffness] = dataclasses.field(default_factory=list)

    def speed_ratio(self) -> dict[str, float] | None:
        """Each axle's stiffness at the sweep's top speed over its lowest (None without a sweep)."""
        if len(self.cornering_speeds) < 2:
            return None
        low, high = self.cornering_speeds[0], self.cornering_speeds[-1]
        return {"front": high.front_npr / low.front_npr, "rear": high.rear_npr / low.rear_npr}

    def checks(self) -> dict[str, bool]:
        """Each target's pass/fail."""
        ok = {
            "v_ss": all(abs(r["measured_mps"] / r["target_mps"] - 1) <= SPEED_TOLERANCE for r in self.v_ss),
            "rise_time": RISE_TIME_RANGE_S[0] <= self.rise_time_s <= RISE_TIME_RANGE_S[1],
            "slew_rate": abs(self.slew_rate_radps / vehicle.STEER_SLEW_RADPS - 1) <= SLEW_TOLERANCE,
            "skidpad": all(abs(r["radius_m"] / r["kinematic_radius_m"] - 1) <= RADIUS_TOLERANCE for r in self.skidpad),
            "cornering": all(
                abs(c / vehicle.CORNERING_STIFFNESS_NPRAD - 1) <= CORNERING_TOLERANCE
                for c in (self.cornering.front_npr, self.cornering.rear_npr)
            ),
        }
        if self.ackermann_max_error_rad is not None:
            ok["ackermann"] = self.ackermann_max_error_rad <= ACKERMANN_TOLERANCE_RAD
        if self.cornering_speeds:
            ok["cornering_speeds"] = all(
                abs(c / vehicle.CORNERING_STIFFNESS_NPRAD - 1) <= CORNERING_TOLERANCE
                for sweep in self.cornering_speeds
                for c in (sweep.front_npr, sweep.rear_npr)
            )
            low, high = CORNERING_SPEED_RATIO
            ok["cornering_speed_ratio"] = all(low <= r <= high for r in self.speed_ratio().values())
        return ok

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready figures; keys of docs/design.md §8 plus ``plant``, ``behaviour``, ``checks``."""
        return {
            "plant": self.plant,
            "v_ss": self.v_ss,
            "rise_time_s": self.rise_time_s,
            "slew_rate_radps": self.slew_rate_radps,
            "ackermann_max_error_rad": self.ackermann_max_error_rad,
            "skidpad": self.skidpad,
            "behaviour": self.behaviour,
            "cornering_stiffness_npr": {"front": self.cornering.front_npr, "rear": self.cornering.rear_npr},
            "cornering_target_npr": vehicle.CORNERING_STIFFNESS_NPRAD,
            "cornering": self.cornering.to_dict(),
            "cornering_speeds": [
                {"target_speed_mps": v, **c.to_dict()}
                for v, c in zip(CORNERING_SPEEDS_MPS, self.cornering_speeds, strict=False)
            ],
            "cornering_speed_ratio": self.speed_ratio(),
            "checks": self.checks(),
        }

    def to_text(self) -> str:
        """A human-readable table of measured against target."""
        checks = self.checks()

        def mark(ok: bool) -> str:
            return "ok " if ok else "OUT"

        lines = [
            f"calibration of plant {self.plant['plant']}",
            "",
            "steady-state speed (straight, 5 s):",
            "   tau  measured m/s  target m/s  error",
        ]
        for r in self.v_ss:
            err = r["measured_mps"] / r["target_mps"] - 1
            lines.append(
                f"  {r['tau']:4.1f}  {r['measured_mps']:12.5f}  {r['target_mps']:10.5f}  "
                f"{err:+6.2%} {mark(abs(err) <= SPEED_TOLERANCE)}"
            )
        lo, hi = RISE_TIME_RANGE_S
        lines += [
            "",
            f"speed rise time 0 -> 63 % v_ss(1.0): {self.rise_time_s:.3f} s   "
            f"(target {lo}-{hi} s) {mark(checks['rise_time'])}",
            f"steering slew rate: {self.slew_rate_radps:.3f} rad/s   (target {vehicle.STEER_SLEW_RADPS} "
            f"+- 2 %) {mark(checks['slew_rate'])}",
        ]
        if self.ackermann_max_error_rad is None:
            lines.append("knuckle angles vs exact Ackermann: n/a (this plant has no knuckles)")
        else:
            lines.append(
                f"knuckle angles vs exact Ackermann: max error {self.ackermann_max_error_rad:.2e} rad   "
                f"(target <= 1e-3) {mark(checks['ackermann'])}"
            )
        lines += ["", f"skidpad at tau = {SKIDPAD_TAU}:", "  delta rad  radius m  L/tan(delta) m  error"]
        for r in self.skidpad:
            err = r["radius_m"] / r["kinematic_radius_m"] - 1
            lines.append(
                f"  {r['delta']:9.4f}  {r['radius_m']:8.4f}  {r['kinematic_radius_m']:14.4f}  "
                f"{err:+6.2%} {mark(abs(err) <= RADIUS_TOLERANCE)}"
            )
        c, target = self.cornering, vehicle.CORNERING_STIFFNESS_NPRAD
        lines += [
            "",
            f"cornering stiffness (ramp-steer at tau = {c.tau}, {c.speed_mps:.3f} m/s, {c.samples} samples of small "
            f"slip up to {c.max_slip_rad:.4f} rad):",
            f"  front {c.front_npr:7.2f} N/rad, rear {c.rear_npr:7.2f} N/rad   (target {target} +- 10 %) "
            f"{mark(checks['cornering'])}",
        ]
        if self.cornering_speeds:
            lines += [
                "",
                f"cornering stiffness at speed (PI foot, {FAST_MOTOR:g}x motor):",
                "  v m/s  front N/rad  rear N/rad",
            ]
            for c in self.cornering_speeds:
                lines.append(f"  {c.speed_mps:5.2f}  {c.front_npr:11.2f}  {c.rear_npr:10.2f}")
            ratio = self.speed_ratio()
            low, high = CORNERING_SPEED_RATIO
            lines.append(
                f"  each within {target} +- 10 % {mark(checks['cornering_speeds'])}; "
                f"{self.cornering_speeds[-1].speed_mps:.1f} / {self.cornering_speeds[0].speed_mps:.1f} m/s: "
                f"front {ratio['front']:.3f}, rear {ratio['rear']:.3f} (target {low}-{high}) "
                f"{mark(checks['cornering_speed_ratio'])}"
            )
        b = self.behaviour
        lines += [
            "",
            "behaviour:",
            f"  full lock, full throttle: v {b['full_lock_speed_mps']:.4f} m/s "
            f"({b['full_lock_speed_mps'] / b['straight_speed_mps'] - 1:+.1%} vs straight), "
            f"yaw rate {b['full_lock_yaw_rate_radps']:.3f} rad/s",
            f"  full lock, tau = {SKIDPAD_TAU}: v {b['full_lock_slow_speed_mps']:.4f} m/s "
            f"({b['full_lock_slow_speed_mps'] / self.v_ss[1]['measured_mps'] - 1:+.1%} vs straight)",
            f"  coast-down from v_ss(1.0), tau = 0: to 10 % in {b['coast_to_10pct_s']:.3f} s, "
            f"{b['coast_distance_m']:.4f} m",
            f"  braking from v_ss(1.0), tau = -1: stops in {b['brake_stop_s']:.3f} s, {b['brake_distance_m']:.4f} m",
            "",
            "all targets met"
            if all(checks.values())
            else "targets not met: " + ", ".join(k for k, v in checks.items() if not v),
        ]
        return "\n".join(lines)


def calibrate(plant: Plant, fast: Plant | None = None) -> CalibrationReport:
    """Run every calibration experiment on ``plant`` (reset before each) and report the figures; the cornering
    stiffness at ``CORNERING_SPEEDS_MPS`` on ``fast`` (the same car with a motor that reaches them) if given."""
    v_ss = []
    for tau, target in zip(vehicle.SPEED_TABLE_TAU, vehicle.SPEED_TABLE_MPS, strict=True):
        plant.reset()
        run = _drive(plant, float(tau), 0.0, 5.0)
        measured = float(run[run[:, 0] > 4.0, 4].mean())
        v_ss.append({"tau": float(tau), "measured_mps": measured, "target_mps": float(target)})
    v_top = v_ss[-1]["measured_mps"]

    fine = _fine(plant)
    fine.reset()
    run = _drive(fine, 1.0, 0.0, 1.0)
    times = np.concatenate([[0.0], run[:, 0]])
    rise_time = crossing_time(times, np.concatenate([[0.0], run[:, 4]]), RISE_FRACTION * v_top)

    fine.reset(v=v_ss[2]["measured_mps"])
    run = _drive(fine, 0.3, vehicle.STEER_MAX_RAD, 0.3)
    delta = run[:, 6]
    window = (delta > 0.2 * vehicle.STEER_MAX_RAD) & (delta < 0.8 * vehicle.STEER_MAX_RAD)
    slew_rate = float(np.polyfit(run[window, 0], delta[window], 1)[0])

    ackermann_error = _ackermann_error(plant) if isinstance(plant, MujocoPlant) else None

    skidpad = []
    for delta_cmd in SKIDPAD_DELTAS:
        plant.reset()
        run = _drive(plant, SKIDPAD_TAU, delta_cmd, 40.0)
        steady = run[run[:, 0] > 20.0]
        skidpad.append(
            {
                "tau": SKIDPAD_TAU,
                "delta": delta_cmd,
                "radius_m": fit_circle(steady[:, 1:3]),
                "kinematic_radius_m": vehicle.kinematic_radius(delta_cmd),
                "speed_mps": float(steady[:, 4].mean()),
                "yaw_rate_radps": float(steady[:, 5].mean()),
            }
        )

    return CalibrationReport(
        plant=plant.describe(),
        v_ss=v_ss,
        rise_time_s=rise_time,
        slew_rate_radps=slew_rate,
        ackermann_max_error_rad=ackermann_error,
        skidpad=skidpad,
        behaviour=_behaviour(plant, v_top, skidpad[-1]["speed_mps"]),
        cornering=cornering_stiffness(plant, tau=CORNERING_TAU, steer_to_rad=CORNERING_STEER_RAD),
        cornering_speeds=[] if fast is None else cornering_at_speeds(fast),
    )


def cornering_at_speeds(plant: Plant, speeds: tuple[float, ...] = CORNERING_SPEEDS_MPS) -> list[CorneringStiffness]:
    """Each axle's cornering stiffness at each of ``speeds`` [m/s] held by a PI foot; the ramp ends at 0.3 rad or
    where the kinematic lateral acceleration v^2 tan(delta) / L reaches ``CORNERING_ACCEL_SHARE`` mu g."""
    mu = float(getattr(plant.settings, "mu", plant.vehicle.mu))
    length = plant.vehicle.wheelbase_m
    results = []
    for v in speeds:
        steer = min(CORNERING_STEER_RAD, math.atan(CORNERING_ACCEL_SHARE * mu * GRAVITY_MPS2 * length / v**2))
        results.append(cornering_stiffness(plant, steer_to_rad=steer, speed_mps=v))
    return results


def _ackermann_error(plant: MujocoPlant) -> float:
    """Max |knuckle - exact Ackermann(delta)| over a quasi-static sweep of the steering range, rolling slowly."""
    plant.reset()
    worst = 0.0
    for delta_cmd in np.linspace(-vehicle.STEER_MAX_RAD, vehicle.STEER_MAX_RAD, 21):
        _drive(plant, 0.2, float(delta_cmd), 1.0)
        left, right = plant.knuckle_angles()
        exact_left, exact_right = vehicle.ackermann_angles(plant.delta)
        worst = max(worst, abs(left - float(exact_left)), abs(right - float(exact_right)))
    return worst


def _behaviour(plant: Plant, v_top: float, v_slow_lock: float) -> dict[str, float]:
    plant.reset()
    lock = _drive(plant, 1.0, vehicle.STEER_MAX_RAD, 10.0)[-30:]
    plant.reset(v=v_top)
    coast = _drive(plant, 0.0, 0.0, 3.0)
    plant.reset(v=v_top)
    brake = _drive(plant, -1.0, 0.0, 1.0)
    stop = np.nonzero(brake[:, 4] <= 0.0)[0]
    stop_k = int(stop[0]) if len(stop) else len(brake) - 1
    return {
        "straight_speed_mps": v_top,
        "full_lock_speed_mps": float(lock[:, 4].mean()),
        "full_lock_yaw_rate_radps": float(lock[:, 5].mean()),
        "full_lock_slow_speed_mps": v_slow_lock,
        "coast_to_10pct_s": crossing_time(coast[:, 0], -coast[:, 4], -0.1 * v_top),
        "coast_distance_m": float(coast[-1, 1]),
        "brake_stop_s": float(brake[stop_k, 0]),
        "brake_distance_m": float(brake[stop_k, 1]),
    }


def calibrate_plant(name: str = "nigel", settings: dict[str, Any] | None = None) -> CalibrationReport:
    """Build plant ``name`` with ``settings`` and calibrate it; a MuJoCo car's cornering stiffness at speed is
    measured on it with the ``nigel-fast`` motor (``FAST_MOTOR`` times its stall torque)."""
    plant = make_plant(name, settings)
    fast = None
    if isinstance(plant, MujocoPlant) and plant.vehicle.actuation == "throttle":
        fast = make_plant(name, {**(settings or {}), "motor_gain": FAST_MOTOR_GAIN})
    return calibrate(plant, fast)

"""The sim-to-real walk-through behind docs/sim-to-real.md: logs of a "real car", calibration, fidelity before/after.

No real log ships with the repository, so the "real car" is one we plant: Nigel in MuJoCo, 10 % heavier than
its spec, with a servo that steers only 85 % of the command plus 0.015 rad of offset, and steering commands that
reach the servo 0.07 s late (the drive's on time); its logger measures the pose and speed with mocap-class noise
at a jittered 28-32 Hz and writes what a car's logger writes: stamped state and command files, no yaw rate, no steering
angle. Training logs: skidpads, slaloms and straights; held-out logs: figure-eights and lane changes (other
maneuvers, never seen by the calibration).

Then, as a user with real logs would: ``testbed import`` each set, ``testbed calibrate --to-logs`` on the
training logs (its own split holds out a share of them to check the fit on: one-step residuals and multi-step
replays, and it writes the spec only if those replays did not get worse), and
``testbed fidelity --logs`` on the held-out logs with the spec (``nigel``) and with the fitted spec.

Usage: .venv/bin/python scripts/sim_to_real_demo.py [--out runs/sim-to-real] [--docs docs/sim-to-real.md]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from testbed.car.vehicle import NIGEL
from testbed.cli import main as cli
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.identify.calibrate_logs import GROUPS
from testbed.plants.registry import make_plant
from testbed.realism.profile import load_profile

PLANTED = {"steer_gain": 0.85, "steer_offset_rad": 0.015, "steer_latency_s": 0.07, "drive_latency_s": 0.0}
"""The real car's actuators, unknown to the spec."""
HEAVIER = 1.1
"""The real car's mass over the spec's (not something the logs' calibration fits)."""
LOGGER = {
    "name": "mocap-logger",
    "sensors": {"noise_std": {"x": 0.001, "y": 0.001, "theta": 0.005, "v": 0.005, "omega": 0.0, "delta": 0.0}},
    "timing": {"rate_hz_range": [28.0, 32.0]},
}
"""What the real car's logger measures and how often (a realism profile)."""
TRAINING = [
    *[
        ("skidpad", {"tau": tau, "delta": d, "direction": s})
        for tau in (0.4, 0.8)
        for d in (0.2, 0.4)
        for s in ("ccw", "cw")
    ],
    *[("slalom", {"tau": tau, "delta": d}) for tau in (0.5, 1.0) for d in (0.2, 0.4)],
    *[("straight", {"tau": tau}) for tau in (0.3, 0.6, 1.0)],
]
HELD_OUT = [
    *[("eight", {"tau": tau, "direction": s}) for tau in (0.6, 1.0) for s in ("ccw", "cw")],
    *[("lane-change", {"tau": tau}) for tau in (0.7, 1.0)],
]


def write_logs(root: Path, maneuvers: list[tuple[str, dict]], seed: int, *, planted: bool = True) -> Path:
    """The real car (with ``planted`` False: the spec's own car) driven through ``maneuvers``, each run logged to
    ``root/<run>/{state,command}.csv``; returns the mapping file that imports them."""
    car = NIGEL.replace(**PLANTED) if planted else NIGEL
    profile = load_profile(LOGGER)
    for k, (name, params) in enumerate(maneuvers):
        plant = make_plant("nigel", {"mass_kg": HEAVIER * NIGEL.mass_kg} if planted else {}, car)
        run = simulate(plant, make_maneuver(name, params), duration_s=10.0, seed=seed + k, realism=profile)
        folder = root / f"{name}_{k:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        s = run.states
        yaw = np.remainder(s[:, 2] + math.pi, math.tau) - math.pi  # a logger writes the wrapped yaw
        state = {"stamp": run.t, "x": s[:, 0], "y": s[:, 1], "yaw": yaw, "speed": s[:, 3]}
        pd.DataFrame(state).to_csv(folder / "state.csv", index=False)
        command = {"stamp": run.t, "throttle": run.inputs[:, 0], "steer": run.inputs[:, 1]}
        pd.DataFrame(command).to_csv(folder / "command.csv", index=False)
    mapping = root / "mapping.toml"
    mapping.write_text(
        'vehicle = "nigel"\nrate_hz = 30.0\n[[files]]\nglob = "*/state.csv"\n'
        'columns = { t = "stamp", x = "x", y = "y", theta = "yaw", v = "speed" }\n'
        '[[files]]\nglob = "*/command.csv"\ncolumns = { t = "stamp", tau = "throttle", delta_cmd = "steer" }\n'
    )
    return mapping


def run(args: list[str], *, refusal: bool = False) -> dict:
    """A ``testbed`` command with ``--json``; its JSON (the command must succeed; with ``refusal``, a calibration
    may also refuse to write its spec, exit 1)."""
    import contextlib
    import io

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        status = cli.main([*args, "--json"])
    if status not in ((0, 1) if refusal else (0,)):
        raise SystemExit(f"testbed {' '.join(args)} exited {status}")
    return json.loads(buffer.getvalue().strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/sim-to-real"))
    parser.add_argument("--docs", type=Path, default=None, help="also write the walk-through's page here")
    args = parser.parse_args()
    out = args.out
    sets = {
        "train": write_logs(out / "logs-train", TRAINING, 0),
        "held-out": write_logs(out / "logs-held-out", HELD_OUT, 100),
        "spec-car": write_logs(out / "logs-spec-car", TRAINING, 0, planted=False),
    }
    for name, mapping in sets.items():
        run(["import", str(mapping), "--out", str(out / f"data-{name}")])
    fitted = out / "nigel-fit.toml"
    calibration = run(["calibrate", "--to-logs", str(out / "data-train"), "--vehicle", "nigel", "--out", str(fitted)])
    control = run(
        [
            "calibrate",
            "--to-logs",
            str(out / "data-spec-car"),
            "--vehicle",
            "nigel",
            "--out",
            str(out / "spec-fit.toml"),
        ],
        refusal=True,
    )
    (out / "calibration.json").write_text(json.dumps(calibration, indent=1))
    before = run(["fidelity", "--logs", str(out / "data-held-out"), "--vehicle", "nigel", "--out", str(out / "before")])
    after = run(
        ["fidelity", "--logs", str(out / "data-held-out"), "--vehicle", str(fitted), "--out", str(out / "after")]
    )
    page = report(calibration, control, before["summary"], after["summary"], fitted)
    (out / "sim-to-real.md").write_text(page)
    if args.docs:
        args.docs.write_text(page)
    print(page)


def _shown(value: object) -> str:
    if isinstance(value, int | float):
        return f"{value:.4g}"
    if isinstance(value, list | tuple):
        return ", ".join(f"{v:.4g}" for v in value)
    return str(value)


def _table_gap(a: dict, b: dict) -> float:
    """The largest relative difference between two fitted speed tables."""
    x, y = (np.asarray(d.get("speed_table_mps", ()), dtype=float) for d in (a, b))
    return float(np.max(np.abs(x / y - 1))) if x.shape == y.shape and x.size else math.nan


def _check_rows(label: str, check: dict) -> list[str]:
    """The calibration's multi-step check as table rows: per plant, the 1 s position error and the heading RMSE on
    its validation runs, given spec -> fitted."""
    rows = []
    for plant, before in check["before"].items():
        after = check["after"][plant]
        rows.append(
            f"| {label} | {plant} | {before['pos_error_0.5s_m'] * 1e3:.2f} -> {after['pos_error_0.5s_m'] * 1e3:.2f} | "
            f"{before['pos_error_1s_m'] * 1e3:.2f} -> {after['pos_error_1s_m'] * 1e3:.2f} | "
            f"{before['theta_rmse_rad'] * 1e3:.1f} -> {after['theta_rmse_rad'] * 1e3:.1f} |"
        )
    return rows


def _selection(calibration: dict) -> str:
    """Which latencies the calibration held at the spec's values, and why."""
    chosen = calibration["latency_selection"][-1]
    if chosen["worse"]:
        return "no choice replayed the fit runs no worse, and the full fit went on to the check"
    if not chosen["held"]:
        return "both fitted latencies kept"
    rejected = "; ".join(w for row in calibration["latency_selection"][:-1] for w in row["worse"])
    return f"{' and '.join(chosen['held'])} held (with both fitted: {rejected})"


def _verdict(calibration: dict) -> str:
    check = calibration["multistep"]
    if check["accepted"]:
        return "written: none of its replays got worse"
    return "refused (exit 1, not written): " + "; ".join(check["worse"])


def report(calibration: dict, control: dict, before: dict, after: dict, fitted: Path) -> str:
    """The walk-through's page, every number from this run."""
    values, own = calibration.get("fitted", {}), control.get("fitted", {})
    lines = [
        "# Sim-to-real: calibrating a vehicle spec to logs (a planted example)",
        "",
        "Made by `.venv/bin/python scripts/sim_to_real_demo.py --docs docs/sim-to-real.md` (`make sim2real`).",
        "",
        'No real log ships with the repository, so the "real car" is planted: Nigel in MuJoCo, '
        f"{HEAVIER - 1:.0%} heavier than its spec, whose servo steers {PLANTED['steer_gain']} of the command plus "
        f"{PLANTED['steer_offset_rad']} rad, with steering commands reaching the servo {PLANTED['steer_latency_s']} s "
        f"late and drive commands {PLANTED['drive_latency_s']} s late; its "
        "logger writes stamped state (mocap-class noise: 1 mm, 5 mrad, 5 mm/s) and command files at a jittered "
        "28-32 Hz, without yaw rate or steering angle. "
        f"Training logs: {len(TRAINING)} skidpads, slaloms and straights (10 s each); held-out logs: "
        f"{len(HELD_OUT)} figure-eights and lane changes, which the calibration never sees.",
        "",
        "## What the calibration found (`testbed calibrate --to-logs`)",
        "",
        "| parameter | planted | spec | fitted to the real car's logs | fitted to the spec's own car's logs |",
        "|---|---|---|---|---|",
    ]
    for key in (k for fields in GROUPS.values() for k in fields):
        planted = PLANTED.get(key, "(not planted)")
        found, control_found = _shown(values.get(key, "(kept)")), _shown(own.get(key, "(kept)"))
        lines.append(f"| {key} | {planted} | {_shown(getattr(NIGEL, key, ''))} | {found} | {control_found} |")
    lines += [
        "",
        "(kept): the spec's value stays; the report says why. The calibration fits both latencies, then replays "
        "its fit runs under fits that hold one or both at the spec's values and keeps the first whose replays are "
        f"no worse than the spec's: {_selection(calibration)} for the real car, {_selection(control)} for the "
        "spec's own car.",
    ]
    lines += [
        "",
        "The last column calibrates logs of the spec's own MuJoCo car (ideal actuators, the same logger and "
        "maneuvers): what it finds there is MuJoCo's, not the planted car's. Its steering link follows the servo "
        "target through a PD loop, which the calibration's kinematic servo model reads as "
        f"{own.get('steer_latency_s', math.nan):.3g} s of steering latency, and its torque-driven drive as "
        f"{own.get('drive_latency_s', math.nan):.3g} s of drive latency; so the real car's fitted latencies are the "
        "planted ones plus those, and a MuJoCo plant of the fitted spec has both (its own lags and the fitted "
        f"latencies). The two fitted speed tables differ by at most {_table_gap(values, own):.1%} (the "
        "steady speed barely depends on the mass) and from the published one by at most "
        f"{_table_gap(values, {'speed_table_mps': NIGEL.speed_table_mps}):.1%} (the MuJoCo car's calibration "
        "tolerance, models/README.md).",
        "",
        "## The calibration's own check (its validation runs, replayed)",
        "",
        "`calibrate --to-logs` holds out a share of the logs it is given (here "
        f"{len(calibration['report']['split']['validation_runs'])} of the training logs), replays them open loop "
        "under the spec and under the fitted spec as `fidelity --logs` does, and writes the fitted spec only if no "
        "plant's replays got worse: on each plant the relative changes of the position error at 0.5 s and 1 s and "
        "of the heading RMSE may average at most +1 %, and none may exceed +10 % (changes within 0.1 mm or mrad "
        "count as none). Mean over the validation runs, spec -> fitted:",
        "",
        "| logs | plant | pos error 0.5 s [mm] | pos error 1 s [mm] | θ RMSE [mrad] |",
        "|---|---|---|---|---|",
        *_check_rows("real car", calibration["multistep"]),
        *_check_rows("spec's own car", control["multistep"]),
        "",
        f"- real car: {_verdict(calibration)}.",
        f"- spec's own car: {_verdict(control)}.",
        "",
        f"The fitted spec is `{fitted}`; `{fitted.parent / 'calibration.json'}` holds `calibrate`'s report: each "
        "parameter group before and after, the one-step residuals and the replays on its validation runs, and what "
        "it could not identify, and why.",
        "",
        "## Fidelity on the held-out logs, before and after (`testbed fidelity --logs`)",
        "",
        "Each held-out log's commands replayed open loop on each plant from the log's first state; errors against "
        "the log (mean over logs; `hold-still`: a car that never leaves the first pose).",
        "",
        "| plant | spec | pos error 1 s [mm] | pos error 5 s [mm] | pos error end [mm] | θ RMSE [mrad] "
        "| v RMSE [mm/s] | failed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for plant in before:
        for label, summary in (("nigel", before), ("nigel-fit", after)):
            s = summary[plant]
            if plant == "hold-still" and label == "nigel-fit":
                continue
            lines.append(
                f"| {plant} | {label if plant != 'hold-still' else '-'} | {s['pos_error_1s_m'] * 1e3:.1f} | "
                f"{s['pos_error_5s_m'] * 1e3:.1f} | {s['pos_error_end_m'] * 1e3:.1f} | "
                f"{s['theta_rmse_rad'] * 1e3:.1f} | {s['v_rmse_mps'] * 1e3:.1f} | {s['failed']} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()

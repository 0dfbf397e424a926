"""Sim-to-real fidelity: every log's commands replayed on the vehicle's plants and scored against the log.

``testbed fidelity --logs DIR [--vehicle V] [--plants A,B,...] --out OUT``: for each run of the dataset ``DIR``
(recorded logs brought in by ``testbed import``, or any campaign), each plant of vehicle ``V`` (default: the
logs' own) starts from the log's first state (pose, speed, steering angle) and is driven open loop by the log's
commands at the log's rate; its path is compared with the log's own: position error at 1 s, 5 s and the end,
heading and speed RMSE (``testbed.studies.fidelity.open_loop.divergence``). A trivial baseline, ``hold-still``
(a car that stays at the first pose), gives the scale. A plant that diverges on a log is counted as failed on
it, not scored. Writes ``OUT/sim_to_real.json``, ``OUT/sim_to_real.md``, ``OUT/sim_to_real.png`` (up to six logs)
and ``OUT/rrd/<run>.rrd`` (the log in black, every plant's path).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from testbed.car.spec import VehicleSpec
from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import SIMULATION_FAILURES, ConfigError, first_line
from testbed.files import json_ready, write_text_atomic
from testbed.outputs.figures import fidelity_figure
from testbed.outputs.rerun.overlay import Compared, record_overlay
from testbed.plants.registry import PRESETS, make_plant
from testbed.studies.fidelity.open_loop import divergence

LOG_PLANTS = ("nigel", "kinematic-bicycle", "dynamic-bicycle")
"""The plants a log is replayed on by default: the vehicle's MuJoCo car and its two analytic bicycles."""
HOLD_STILL = "hold-still"
_METRICS = ("pos_error_1s_m", "pos_error_5s_m", "pos_error_end_m", "theta_rmse_rad", "v_rmse_mps")


def replay_log(plant_name: str, run: Trajectory, vehicle: VehicleSpec) -> np.ndarray:
    """States (x, y, theta, v, omega, delta), shape ``(n, 6)``, of plant ``plant_name`` of ``vehicle`` driven by
    ``run``'s commands at ``run``'s rate from its first state (row k: the state at t_k, as in the log).

    Raises:
        PhysicsDivergenceError, InputError: from the plant.
    """
    rate = 1.0 / run.dt
    plant = make_plant(plant_name, {} if abs(rate - 30.0) < 1e-9 else {"control_rate_hz": rate}, vehicle)
    x, y, theta, v, _, _ = run.states[0]
    state = plant.reset(x=x, y=y, theta=theta, v=v, delta=initial_steering(run, vehicle))
    out = np.empty((len(run.t), 6))
    for k, (drive, delta_cmd) in enumerate(run.inputs):
        out[k] = state.as_array()
        if k + 1 < len(run.t):
            state = plant.step(drive, delta_cmd)
    return out


def initial_steering(run: Trajectory, vehicle: VehicleSpec, min_speed_mps: float = 0.02) -> float:
    """The steering angle a replay starts with: the log's where it measured one; else (the importer filled
    ``delta`` with the held command, ``meta["import"]["delta"]``) the kinematic angle atan(L omega / v) of its first
    sample when the car moves, and 0 for a car at rest (a run that starts from rest starts straight); rad,
    within the steering range."""
    measured = "delta" not in (run.meta.get("import") or {})
    _, _, _, v, omega, delta = run.states[0]
    if not measured:
        delta = math.atan(vehicle.wheelbase_m * omega / v) if abs(v) > min_speed_mps else 0.0
    return min(max(float(delta), -vehicle.steer_max_rad), vehicle.steer_max_rad)


@dataclasses.dataclass(frozen=True)
class LogFidelity:
    """The sim-to-real study's result.

    Attributes:
        vehicle: the vehicle the plants were made of. logs: where the logs came from.
        plants: the plants replayed (then ``hold-still``).
        per_log: run id -> plant -> the divergence metrics (``_METRICS``), or ``{"failed": message}``.
        summary: plant -> mean of each metric over the logs it did not fail on, plus ``failed`` (count).
        paths: run id -> {"log": states, plant: states}.
    """

    vehicle: VehicleSpec
    logs: str
    plants: tuple[str, ...]
    per_log: dict[str, dict[str, dict[str, Any]]]
    summary: dict[str, dict[str, float]]
    paths: dict[str, dict[str, np.ndarray]] = dataclasses.field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (without the paths)."""
        return {
            "logs": self.logs,
            "vehicle": self.vehicle.to_dict(),
            "plants": list(self.plants),
            "summary": self.summary,
            "per_log": self.per_log,
        }


def log_fidelity(
    dataset: Dataset,
    vehicle: VehicleSpec,
    *,
    plants: Sequence[str] = LOG_PLANTS,
    logs: str = "",
    progress: Callable[[str], None] | None = None,
) -> LogFidelity:
    """Replay every run of ``dataset`` on each of ``plants`` of ``vehicle`` (module docstring).

    Raises:
        ConfigError: an unknown plant, no runs, or a vehicle whose drive input is not the logs'.
    """
    unknown = [p for p in plants if p not in PRESETS]
    if unknown:
        raise ConfigError(f"--plants: unknown plant {unknown[0]!r}; valid plants: {', '.join(PRESETS)}")
    if len(dataset) == 0:
        raise ConfigError(f"{logs or 'logs'}: no runs")
    logged = dataset.vehicle()
    if logged.actuation != vehicle.actuation:
        raise ConfigError(
            f"vehicle {vehicle.name} is {vehicle.actuation}-commanded, but the logs hold {logged.drive_input} "
            f"({logged.name}): give a vehicle of the logs' kind"
        )
    per_log: dict[str, dict[str, dict[str, Any]]] = {}
    paths: dict[str, dict[str, np.ndarray]] = {}
    for i, run in enumerate(dataset):
        if progress:
            progress(f"  {i + 1}/{len(dataset)} {run.run_id}")
        paths[run.run_id] = {"log": run.states}
        scores: dict[str, dict[str, Any]] = {}
        for plant in plants:
            try:
                states = replay_log(plant, run, vehicle)
            except SIMULATION_FAILURES as error:
                scores[plant] = {"failed": first_line(error)}
                continue
            paths[run.run_id][plant] = states
            scores[plant] = divergence(run.states, states, run.dt)
        scores[HOLD_STILL] = divergence(run.states, np.broadcast_to(run.states[:1], run.states.shape), run.dt)
        per_log[run.run_id] = scores
    summary = {}
    for plant in (*plants, HOLD_STILL):
        scored = [s[plant] for s in per_log.values() if "failed" not in s[plant]]
        means = {k: _mean([s[k] for s in scored]) for k in _METRICS}
        summary[plant] = {**means, "logs": len(scored), "failed": len(per_log) - len(scored)}
    return LogFidelity(vehicle, logs, tuple(plants), per_log, summary, paths)


def plant_label(plant: str, vehicle: VehicleSpec) -> str:
    """What a plant of ``vehicle`` is called in the tables, figure and recordings: the MuJoCo presets (named for
    Nigel, ``nigel``, ``nigel-contact``, ...) as ``mujoco`` ..., each with the vehicle's name, so that a row says
    which car it simulated (``mujoco (f1tenth)``, ``kinematic-bicycle (f1tenth)``)."""
    shown = "mujoco" + plant[len("nigel") :] if plant.startswith("nigel") else plant
    return f"{shown} ({vehicle.name})"


def _mm(value: float, digits: int) -> str:
    """A length in mm, or "—" where there is none (every log shorter than the horizon)."""
    return f"{value * 1e3:.{digits}f}" if math.isfinite(value) else "—"


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def log_fidelity_markdown(result: LogFidelity) -> str:
    """The table of each plant's mean error against the logs, with the task stated above it."""
    n = len(result.per_log)
    lines = [
        f"Sim-to-real, open loop: {n} logs from `{result.logs}`; each log's commands replayed on each plant of "
        f"vehicle `{result.vehicle.name}` from the log's first state, at the log's rate; errors against the log "
        f"(mean over the logs a plant did not fail on; — where every log is shorter than the horizon). "
        f"`{HOLD_STILL}`: a car that never leaves the first pose.",
        "",
        "| plant | logs | failed | pos error 1 s [mm] | pos error 5 s [mm] | pos error end [mm] | θ RMSE [mrad] "
        "| v RMSE [mm/s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for plant, s in result.summary.items():
        label = plant if plant == HOLD_STILL else plant_label(plant, result.vehicle)
        lines.append(
            f"| {label} | {s['logs']} | {s['failed']} | {_mm(s['pos_error_1s_m'], 2)} | "
            f"{_mm(s['pos_error_5s_m'], 2)} | {_mm(s['pos_error_end_m'], 1)} | {_mm(s['theta_rmse_rad'], 1)} | "
            f"{_mm(s['v_rmse_mps'], 2)} |"
        )
    return "\n".join(lines) + "\n"


def write_log_fidelity(result: LogFidelity, dataset: Dataset, out: Path, *, recordings: bool = True) -> dict[str, str]:
    """``out/sim_to_real.{json,md,png}`` and, with ``recordings``, ``out/rrd/<run>.rrd``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "sim_to_real.json", json.dumps(json_ready(result.to_dict()), indent=1))
    write_text_atomic(out / "sim_to_real.md", log_fidelity_markdown(result))
    outputs = {"json": str(out / "sim_to_real.json"), "markdown": str(out / "sim_to_real.md")}
    shown = {f"log {i + 1}": run for i, run in enumerate(list(dataset)[:6])}
    labelled = {
        run_id: {p if p == "log" else plant_label(p, result.vehicle): states for p, states in paths.items()}
        for run_id, paths in result.paths.items()
    }
    outputs["figure"] = str(fidelity_figure(shown, labelled, out / "sim_to_real.png"))
    if recordings:
        (out / "rrd").mkdir(exist_ok=True)
        for run in dataset:
            plants = {
                plant_label(p, result.vehicle): Compared(run.t, s, run.states)
                for p, s in result.paths[run.run_id].items()
                if p != "log"
            }
            if not plants:  # every plant failed on this log: nothing to compare
                continue
            record_overlay(
                out / "rrd" / f"{run.run_id}.rrd",
                run.t,
                run.states,
                plants,
                group="plants",
                reference_label="log",
                title=f"Sim-to-real, log {run.run_id}",
                what=f"The log's commands replayed open loop on each plant of vehicle {result.vehicle.name} from "
                "the log's first state, at the log's rate; each replay is compared with the logged path.",
            )
        outputs["recordings"] = str(out / "rrd")
    return outputs

"""Plant fidelity, open loop: the same inputs replayed on plants of different fidelity (issue 6, part a).

Each run's recorded inputs are replayed on every plant from the run's initial pose and speed; each
plant's path is compared with the reference plant's replay of the same inputs: position error at 1 s,
5 s and at the end, and heading and speed RMSE over the run, averaged over the runs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from testbed.plant import make_plant
from testbed.trajectory import Trajectory

DEFAULT_PLANTS = (
    "nigel",
    "nigel-mu0.2",
    "nigel-mu1.0",
    "nigel-dt1ms",
    "nigel-dt5ms",
    "nigel-cylinder",
    "nigel-light",
    "nigel-heavy",
    "kinematic-bicycle",
    "dynamic-bicycle",
)


def replay(plant_name: str, run: Trajectory) -> np.ndarray:
    """States (x, y, theta, v, omega, delta), shape ``(n, 6)``, of ``plant_name`` under ``run``'s inputs
    from its initial state (row k: the state at t_k, as in the run file)."""
    plant = make_plant(plant_name)
    x, y, theta, v, _, delta = run.states[0]
    state = plant.reset(x=x, y=y, theta=theta, v=v, delta=delta)
    out = np.empty((len(run.t), 6))
    for k, (tau, delta_cmd) in enumerate(run.inputs):
        out[k] = state.as_array()
        state = plant.step(tau, delta_cmd)
    return out


@dataclasses.dataclass(frozen=True)
class Divergence:
    """One plant's departure from the reference plant, averaged over runs."""

    plant: str
    pos_error_1s_m: float
    pos_error_5s_m: float
    pos_error_end_m: float
    theta_rmse_rad: float
    v_rmse_mps: float
    runs: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def divergence(reference: np.ndarray, other: np.ndarray, dt: float) -> dict[str, float]:
    """Position error at 1 s, 5 s (NaN if the run is shorter) and at the end, heading and speed RMSE."""
    position = np.hypot(other[:, 0] - reference[:, 0], other[:, 1] - reference[:, 1])

    def at(seconds: float) -> float:
        k = round(seconds / dt)
        return float(position[k]) if k < len(position) else math.nan

    heading = np.remainder(other[:, 2] - reference[:, 2] + math.pi, 2 * math.pi) - math.pi
    return {
        "pos_error_1s_m": at(1.0),
        "pos_error_5s_m": at(5.0),
        "pos_error_end_m": float(position[-1]),
        "theta_rmse_rad": float(np.sqrt(np.mean(heading**2))),
        "v_rmse_mps": float(np.sqrt(np.mean((other[:, 3] - reference[:, 3]) ** 2))),
    }


def open_loop_study(
    runs: Sequence[Trajectory],
    *,
    plants: Sequence[str] = DEFAULT_PLANTS,
    reference_plant: str = "nigel",
    progress: Callable[[str], None] | None = None,
) -> tuple[list[Divergence], dict[str, dict[str, np.ndarray]]]:
    """Replay every run on every plant; returns each plant's averaged divergence from ``reference_plant``
    and the paths ``{run_id: {plant: states (n, 6)}}``."""
    paths: dict[str, dict[str, np.ndarray]] = {}
    scores: dict[str, list[dict[str, float]]] = {p: [] for p in plants}
    for i, run in enumerate(runs):
        if progress:
            progress(f"  {i + 1}/{len(runs)} {run.run_id}")
        paths[run.run_id] = {p: replay(p, run) for p in dict.fromkeys([reference_plant, *plants])}
        for p in plants:
            scores[p].append(divergence(paths[run.run_id][reference_plant], paths[run.run_id][p], run.dt))
    table = []
    for p in plants:
        mean = {
            k: float(np.nanmean([s[k] for s in scores[p]])) if any(np.isfinite(s[k]) for s in scores[p]) else math.nan
            for k in scores[p][0]
        }
        table.append(Divergence(plant=p, runs=len(scores[p]), **mean))
    return table, paths


def markdown(table: Sequence[Divergence], reference_plant: str) -> str:
    lines = [
        f"Open loop: each plant against `{reference_plant}` under the same inputs (mean over runs).",
        "",
        "| plant | pos error 1 s [mm] | pos error 5 s [mm] | pos error end [mm] | θ RMSE [mrad] | v RMSE [mm/s] |",
        "|---|---|---|---|---|---|",
    ]
    for d in table:
        lines.append(
            f"| {d.plant} | {d.pos_error_1s_m * 1e3:.2f} | {d.pos_error_5s_m * 1e3:.2f} | "
            f"{d.pos_error_end_m * 1e3:.1f} | {d.theta_rmse_rad * 1e3:.1f} | {d.v_rmse_mps * 1e3:.2f} |"
        )
    return "\n".join(lines) + "\n"


def record_overlay(path: Path, run: Trajectory, states: dict[str, np.ndarray]) -> Path:
    """An .rrd with every plant's path for one run, each under ``map/plants/<plant>``."""
    import rerun as rr

    from testbed.recording import PATHS, verify_rrd

    stream = rr.RecordingStream("testbed-fidelity", recording_id=f"fidelity-{run.run_id}")
    stream.save(path)
    stream.log(PATHS.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    colours = np.array(
        [
            [31, 119, 180],
            [255, 127, 14],
            [44, 160, 44],
            [214, 39, 40],
            [148, 103, 189],
            [140, 86, 75],
            [227, 119, 194],
            [127, 127, 127],
            [188, 189, 34],
            [23, 190, 207],
        ]
    )
    for i, (plant, xy) in enumerate(states.items()):
        stream.log(
            f"{PATHS.map}/plants/{plant}",
            rr.LineStrips2D([xy[:, :2]], colors=[colours[i % len(colours)]], radii=0.003),
            static=True,
        )
    stream.flush()
    stream.disconnect()
    verify_rrd(path)
    return path

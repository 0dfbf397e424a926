"""Plant fidelity, open loop: the same inputs on plants of different fidelity.

Each held-out run's recorded inputs are replayed on every plant from the run's initial pose and speed
(``testbed.studies.fidelity.replays``: the MuJoCo plants batched through ``mujoco.rollout``, every replay
cached); each plant's path is compared with the reference plant's replay of the same inputs: position error at
1 s, 5 s and at the end, and heading and speed RMSE over the run, averaged over the runs.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from testbed.angles import wrap_angle
from testbed.data.dataset import Dataset
from testbed.studies.fidelity.replays import replay_all

DEFAULT_PLANTS = (
    "nigel",
    "nigel-contact",
    "nigel-mu0.2",
    "nigel-mu1.0",
    "nigel-dt1ms",
    "nigel-dt5ms",
    "nigel-cylinder",
    "nigel-light",
    "nigel-heavy",
    "nigel-suspended",
    "kinematic-bicycle",
    "dynamic-bicycle",
)
"""The open loop's plants (the reference plant first)."""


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

    heading = wrap_angle(other[:, 2] - reference[:, 2])
    return {
        "pos_error_1s_m": at(1.0),
        "pos_error_5s_m": at(5.0),
        "pos_error_end_m": float(position[-1]),
        "theta_rmse_rad": float(np.sqrt(np.mean(heading**2))),
        "v_rmse_mps": float(np.sqrt(np.mean((other[:, 3] - reference[:, 3]) ** 2))),
    }


def open_loop_study(
    runs: Dataset,
    *,
    plants: Sequence[str] = DEFAULT_PLANTS,
    reference_plant: str = "nigel",
    threads: int = 2,
    executor: concurrent.futures.Executor | None = None,
    cache: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[Divergence], dict[str, dict[str, np.ndarray]]]:
    """Replay every run on every plant (``replay_all``: MuJoCo plants on ``threads`` rollout threads, the others
    on ``executor`` if given; stored in and reused from ``cache`` if given); returns each plant's averaged
    divergence from ``reference_plant`` and the paths ``{run_id: {plant: states (n, 6)}}``."""
    every = list(dict.fromkeys([reference_plant, *plants]))
    paths = replay_all(runs, every, threads=threads, executor=executor, cache=cache, progress=progress)
    scores: dict[str, list[dict[str, float]]] = {p: [] for p in plants}
    for run in runs:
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


def open_loop_markdown(table: Sequence[Divergence], reference_plant: str) -> str:
    """The open-loop table: each plant's mean divergence from ``reference_plant`` (mm, mrad, mm/s)."""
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

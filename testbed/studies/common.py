"""What the studies share: the tracked references, the Koopman fits they reuse, and the keys of tracking runs.

A tracking run's result is reused only when its key still matches: the SHA-256 of the controller (its type,
full settings and model matrices), the plant (name and settings) and the reference's samples.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from testbed.control.plan import Controller
from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.files import digest
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import make_dictionary
from testbed.plants.registry import parse_settings
from testbed.realism.profile import RealismProfile

TRACKED = ("skidpad", "slalom", "eight")
"""The maneuvers whose held-out runs are tracked (Table 2's)."""


def fit_or_reuse(
    path: Path, lifting: str, inputs: str, train: Dataset, seed: int, *, raw_theta: bool = True, lateral: bool = False
) -> KoopmanEDMDc:
    """The model at ``path`` if it has this dictionary, inputs and heading and was fit on exactly ``train``'s runs;
    else a new fit (ridge by cross-validation, ``seed``), saved to ``path``."""
    if path.exists():
        model = KoopmanEDMDc.load(path)
        same = model.meta()["dictionary"]["name"] == lifting and model.inputs == inputs
        same = same and model.raw_theta == raw_theta and model.lateral == lateral
        if same and sorted(model.train_runs_) == sorted(train.run_ids):
            return model
    model = KoopmanEDMDc(
        make_dictionary(lifting), ridge="cv", seed=seed, inputs=inputs, raw_theta=raw_theta, lateral=lateral
    )
    model.fit(train)
    model.save(path)
    return model


def held_out_references(test: Dataset, per_maneuver: int) -> list[Trajectory]:
    """Up to ``per_maneuver`` runs of each tracked maneuver (``TRACKED``), spread evenly over the run ids.

    Raises:
        ConfigError: a tracked maneuver has no run in ``test``.
    """
    chosen = []
    for maneuver in TRACKED:
        runs = sorted(test.select(maneuvers=maneuver), key=lambda r: r.run_id)
        if not runs:
            raise ConfigError(f"no held-out {maneuver} run to track; the campaign needs more {maneuver} runs")
        picks = np.linspace(0, len(runs) - 1, min(per_maneuver, len(runs))).round().astype(int)
        chosen += [runs[i] for i in sorted(set(picks))]
    return chosen


def controller_key(controller: Controller, model: KoopmanEDMDc | None) -> str:
    """SHA-256 of a controller's type and full settings (``describe()``) and its model's matrices (if any)."""
    matrices = () if model is None else (model.A_, model.B_, model.C_)
    return digest([type(controller).__name__, controller.describe()], *matrices)


def run_key(
    controller: str,
    reference: Trajectory,
    plant: str,
    *,
    realism: RealismProfile | None = None,
    seed: int = 0,
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    plant_settings: dict[str, Any] | None = None,
) -> str:
    """SHA-256 of a ``controller_key``, the plant's name and settings (``plant_settings`` over its preset), the
    reference's samples and, where they differ from the plain loop, the realism profile and seed and the start
    offset."""
    settings = dataclasses.asdict(parse_settings(plant, dict(plant_settings or {})))
    how: list[Any] = [controller, plant, settings]
    if realism is not None and not realism.is_ideal:
        how += [realism.to_dict(), int(seed)]
    if any(start_offset):
        how.append([float(v) for v in start_offset])
    return digest(how, reference.t, reference.states, reference.inputs)


def tracking_key(
    controller: Controller, model: KoopmanEDMDc | None, reference: Trajectory, plant: str, **how: Any
) -> str:
    """``run_key(controller_key(controller, model), reference, plant, **how)``: a stored result with another key is
    stale (``how``: ``realism``, ``seed``, ``start_offset``)."""
    return run_key(controller_key(controller, model), reference, plant, **how)

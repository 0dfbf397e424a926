"""What the studies share: the plant they drive, the tracked references, the Koopman fits they reuse, and where
their tracking runs go (each run is a ``testbed.tracking.job.TrackingJob``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.koopman.fit import fit_model
from testbed.koopman.settings import EDMDSettings
from testbed.store import Tally, put, result_key

PLANT = "nigel"
"""The plant Table 2's tracking runs drive."""
TRACKED = ("skidpad", "slalom", "eight")
"""The maneuvers whose held-out runs are tracked (Table 2's)."""


def fit_or_reuse(
    path: Path,
    lifting: str,
    inputs: str,
    train: Dataset,
    seed: int,
    *,
    raw_theta: bool = True,
    lateral: bool = False,
    tally: Tally | None = None,
) -> Path:
    """``path``, holding a model fit with this dictionary, input lifting, structure and seed on exactly ``train``'s
    runs and samples: kept if the store's record beside it (``<stem>.json``, ``testbed.store.result_key("fit",
    ...)``) says so (it is not loaded here: the tracking jobs load it), else fitted anew (ridge by cross-validation,
    ``seed``) and saved with its record. Counted in ``tally``."""
    structure = ("" if raw_theta else "+no-raw-theta") + ("+lateral" if lateral else "")
    settings = EDMDSettings(ridge="cv", seed=seed, inputs=inputs)
    how = {"lifting": lifting + structure, "settings": dataclasses.asdict(settings), "runs": sorted(train.run_ids)}
    runs = sorted(train, key=lambda run: run.run_id)
    key = result_key("fit", how, *(a for run in runs for a in (run.t, run.states, run.inputs)))
    record = path.with_suffix(".json")
    if (tally or Tally()).lookup(record, key, [path]) is None:
        fit_model(train, lifting + structure, settings).save(path)
        put(record, key, {"model": path.name, **how})
    return path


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


def tracking_path(folder: Path, method: str, reference: Trajectory, seed: int) -> Path:
    """Where a study's tracking run of ``method`` on ``reference`` under ``seed`` goes: its ``.parquet`` (the
    ``.json`` and ``.rrd`` beside it)."""
    return folder / method / f"{reference.run_id}.seed{seed}.parquet"

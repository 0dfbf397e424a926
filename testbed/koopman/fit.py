"""``fit_model``: a Koopman model of a dataset's car, as ``testbed fit`` and the studies fit one.

The dataset's vehicle (``Dataset.vehicle()``: its runs' metadata ``vehicle``, Nigel where they have none) gives
the wheelbase L wherever the model takes one: the dictionary's ``wheelbase`` parameter and the bilinear input
map phi's (``EDMDSettings.wheelbase``), so a model of another car is fitted with that car's L without the caller
passing it.

The model file records what it was fitted on (``KoopmanEDMDc.training_``, meta ``training``): ``split`` (how the
runs were chosen and the held-out ids, as the caller describes it), ``runs`` (each training run's id and
``run_digest``, so that ``testbed evaluate`` can tell a training run from a new file reusing its id) and
``bicycle`` (the kinematic bicycle identified on the training runs: the evaluation's baseline).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.identify.kinematic import identify_bicycle
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import dictionary_parameters, make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.store import digest


def fit_model(
    dataset: Dataset,
    lifting: str,
    settings: EDMDSettings | None = None,
    *,
    params: Mapping[str, Any] | None = None,
    split: Mapping[str, Any] | None = None,
) -> KoopmanEDMDc:
    """Fit a ``KoopmanEDMDc`` on ``lifting`` to every run of ``dataset`` (a training split), for the dataset's car.

    Args:
        dataset: the training runs, all of one vehicle.
        lifting: the dictionary's name, wrappers included (``lie``, ``lie+lateral``;
            ``testbed.koopman.lifting.registry``).
        settings: how to fit (``EDMDSettings``; its defaults if None); ``wheelbase`` None means the car's.
        params: the dictionary's parameters (strings are converted, as given on the command line); ``wheelbase``,
            if the dictionary has it and ``params`` does not set it, is the car's.
        split: how the training runs were chosen, recorded in the model file (e.g. ``{"description": ...,
            "test": [ids]}``; default: every run given).

    Returns:
        The fitted model.

    Raises:
        ConfigError: an unknown dictionary, wrapper or parameter; a setting out of range; a wrapper the
            dictionary cannot take.
        DataError: runs of different vehicles, or what ``KoopmanEDMDc.fit`` refuses.
    """
    car = dataset.vehicle()
    settings = EDMDSettings() if settings is None else settings
    params = dict(params or {})
    if "wheelbase" in dictionary_parameters(lifting):
        params = {"wheelbase": car.wheelbase_m, **params}
    if settings.wheelbase is None:
        settings = dataclasses.replace(settings, wheelbase=car.wheelbase_m)
    model = KoopmanEDMDc(make_dictionary(lifting, **params), settings).fit(dataset)
    model.training_ = {
        "split": dict(split) if split is not None else {"description": "every run given", "test": []},
        "runs": {run.run_id: run_digest(run) for run in dataset},
        "bicycle": dataclasses.asdict(identify_bicycle(dataset)),
    }
    return model


def run_digest(run: Trajectory) -> str:
    """SHA-256 of a run's samples (times, states, inputs): equal for the same run however its file was written."""
    return digest("run samples", run.t, run.states, run.inputs)


def training_bicycle(model: KoopmanEDMDc) -> BicycleSettings | None:
    """The kinematic bicycle identified on the model's training runs, as its file records it (None if it does not:
    a model saved before the record)."""
    saved = model.training_.get("bicycle")
    if not isinstance(saved, dict):
        return None
    return BicycleSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})

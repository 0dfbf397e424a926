"""``fit_model``: a Koopman model of a dataset's car, as ``testbed fit`` and the studies fit one.

The dataset's vehicle (``Dataset.vehicle()``: its runs' metadata ``vehicle``, Nigel where they have none) gives
the wheelbase L wherever the model takes one: the dictionary's ``wheelbase`` parameter and the bilinear input
map phi's (``EDMDSettings.wheelbase``), so a model of another car is fitted with that car's L without the caller
passing it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from testbed.data.dataset import Dataset
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import dictionary_parameters, make_dictionary
from testbed.koopman.settings import EDMDSettings


def fit_model(
    dataset: Dataset,
    lifting: str,
    settings: EDMDSettings | None = None,
    *,
    params: Mapping[str, Any] | None = None,
) -> KoopmanEDMDc:
    """Fit a ``KoopmanEDMDc`` on ``lifting`` to every run of ``dataset`` (a training split), for the dataset's car.

    Args:
        dataset: the training runs, all of one vehicle.
        lifting: the dictionary's name, wrappers included (``lie``, ``lie+lateral``;
            ``testbed.koopman.lifting.registry``).
        settings: how to fit (``EDMDSettings``; its defaults if None); ``wheelbase`` None means the car's.
        params: the dictionary's parameters (strings are converted, as given on the command line); ``wheelbase``,
            if the dictionary has it and ``params`` does not set it, is the car's.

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
    return KoopmanEDMDc(make_dictionary(lifting, **params), settings).fit(dataset)

"""A fitted dictionary's lift without the raw heading: theta enters only through cos(theta) and sin(theta).

The raw, unwrapped theta in a lift makes theta and theta + 2 pi lift (and predict) differently; without it they
lift alike. ``KoopmanEDMDc(raw_theta=False)`` lifts through ``WithoutRawTheta``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from testbed.errors import ConfigError

THETA = 2
"""The heading's column in the state (x, y, theta, v, delta)."""


class WithoutRawTheta:
    """A fitted dictionary's lift without its raw heading column (``KoopmanEDMDc(raw_theta=False)``).

    Raises:
        ConfigError: the dictionary has no cos(theta) and sin(theta) features to carry the heading.
    """

    def __init__(self, dictionary: Any) -> None:
        names = [str(n) for n in dictionary.feature_names]
        if not {"cos(theta)", "sin(theta)"} <= set(names) or names[THETA] != "theta":
            name = dictionary.to_dict().get("name", type(dictionary).__name__)
            raise ConfigError(
                f"raw_theta=False: dictionary {name!r} must have the state first and cos(theta), sin(theta) features"
            )
        self.dictionary = dictionary

    @property
    def feature_names(self) -> list[str]:
        return [n for i, n in enumerate(self.dictionary.feature_names) if i != THETA]

    @property
    def n_features(self) -> int:
        return int(self.dictionary.n_features) - 1

    def transform(self, X: np.ndarray) -> np.ndarray:
        return np.delete(np.asarray(self.dictionary.transform(X), dtype=np.float64), THETA, axis=1)

    def transform_one(self, x: np.ndarray) -> np.ndarray:
        one = getattr(self.dictionary, "transform_one", None)
        lifted = one(x) if one is not None else self.dictionary.transform(np.reshape(x, (1, -1)))[0]
        return np.delete(np.asarray(lifted, dtype=np.float64), THETA)

    def to_dict(self) -> dict[str, Any]:
        return self.dictionary.to_dict()

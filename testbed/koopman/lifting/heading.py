"""A dictionary's lift without the raw heading: theta enters only through cos(theta) and sin(theta).

The raw, unwrapped theta in a lift makes theta and theta + 2 pi lift (and predict) differently; without it they
lift alike. ``make_dictionary("lie+no-raw-theta")`` builds ``WithoutRawTheta(lie)``; a model on it regresses C
(eq. 10) and takes linear or generic inputs only (the bilinear map phi needs theta).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from testbed.errors import ConfigError
from testbed.koopman.lifting.wrapper import Wrapper, dictionary_name

THETA = 2
"""The heading's column in the state (x, y, theta, v, delta)."""


@dataclasses.dataclass(frozen=True)
class WithoutRawTheta(Wrapper):
    """The lift without its raw heading column: the heading only through cos(theta) and sin(theta).

    Raises:
        ConfigError: the dictionary has no cos(theta) and sin(theta) features to carry the heading, or does not
            start with the state.
    """

    part = "no-raw-theta"

    def __post_init__(self) -> None:
        names = [str(n) for n in self.base.feature_names]
        if not {"cos(theta)", "sin(theta)"} <= set(names) or names[THETA] != "theta":
            raise ConfigError(
                f"no-raw-theta: dictionary {dictionary_name(self.base)!r} must have the state first and cos(theta), "
                "sin(theta) features"
            )

    @property
    def feature_names(self) -> list[str]:
        """The wrapped dictionary's names without ``theta``."""
        return [n for i, n in enumerate(self.base.feature_names) if i != THETA]

    @property
    def n_features(self) -> int:
        """N, one less than the wrapped dictionary's."""
        return int(self.base.n_features) - 1

    def transform(self, X: Any) -> np.ndarray:
        """The wrapped dictionary's lift of ``X`` without its theta column, shape ``(n, N)``."""
        return np.delete(np.asarray(self.base.transform(X), dtype=np.float64), THETA, axis=1)

    def transform_one(self, x: Any) -> np.ndarray:
        """``transform`` of one state, on the wrapped dictionary's one-state path."""
        return np.delete(self.base_one(x), THETA)

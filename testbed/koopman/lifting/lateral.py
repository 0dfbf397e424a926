"""A dictionary's lift with the lateral motion: the yaw rate and the lateral velocity where a run has them.

At speed the car slides: the world velocity is (v cos theta - v_y sin theta, v sin theta + v_y cos theta) and the
heading moves with the yaw rate omega, not with v tan(delta) / L. ``WithLateral`` lifts the state
X = (x, y, theta, v, delta, omega, v_y) (``LATERAL_STATE_NAMES``) as the wrapped dictionary lifts its first five
columns, then appends omega, v_y, v_y cos(theta) and v_y sin(theta), so that x' and y' are linear in the lift
and the model carries the slip. ``make_dictionary("lie+lateral")`` builds ``WithLateral(lie)``; a model on it
cannot be fitted on runs without a ``vy`` column.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from testbed.koopman.lifting.wrapper import Wrapper

LATERAL_STATE_NAMES = ("x", "y", "theta", "v", "delta", "omega", "vy")
"""The state a lateral model lifts: the dictionary's five, then the yaw rate and the lateral velocity."""
LATERAL_FEATURES = ("omega", "vy", "vy*cos(theta)", "vy*sin(theta)")
"""The features ``WithLateral`` appends."""


def lateral_features(X: np.ndarray) -> np.ndarray:
    """omega, v_y, v_y cos(theta), v_y sin(theta) of states ``X`` ``(..., 7)``, shape ``(..., 4)``."""
    theta, omega, vy = X[..., 2], X[..., 5], X[..., 6]
    return np.stack([omega, vy, vy * np.cos(theta), vy * np.sin(theta)], axis=-1)


@dataclasses.dataclass(frozen=True)
class WithLateral(Wrapper):
    """The lift of (x, y, theta, v, delta, omega, vy): the wrapped lift of the first five, then omega, vy, vy cos(theta)
    and vy sin(theta) (``LATERAL_FEATURES``)."""

    part = "lateral"

    @property
    def feature_names(self) -> list[str]:
        """The wrapped dictionary's names, then ``LATERAL_FEATURES``."""
        return [*self.base.feature_names, *LATERAL_FEATURES]

    @property
    def n_features(self) -> int:
        """N, four more than the wrapped dictionary's."""
        return int(self.base.n_features) + len(LATERAL_FEATURES)

    def fit(self, X: Any, y: Any = None) -> WithLateral:
        """Fit the wrapped dictionary (in place) on states ``X``: shape ``(n, 5)``, or ``(n, 7)`` (its first five
        columns); ``y`` is ignored."""
        X = np.asarray(X, dtype=np.float64)
        self.base.fit(X[:, :5] if X.ndim == 2 and X.shape[1] == len(LATERAL_STATE_NAMES) else X)
        return self

    def transform(self, X: Any) -> np.ndarray:
        """The lift of states ``X``, shape ``(n, 7)`` (``LATERAL_STATE_NAMES``), to shape ``(n, N)``."""
        X = np.asarray(X, dtype=np.float64)
        base = np.asarray(self.base.transform(X[:, :5]), dtype=np.float64)
        return np.concatenate([base, lateral_features(X)], axis=1)

    def transform_one(self, x: Any) -> np.ndarray:
        """``transform`` of one state, shape ``(7,)``, on the wrapped dictionary's one-state path."""
        x = np.asarray(x, dtype=np.float64)
        return np.concatenate([self.base_one(x[:5]), lateral_features(x)])

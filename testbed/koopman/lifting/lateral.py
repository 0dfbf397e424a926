"""A fitted dictionary's lift with the lateral motion: the yaw rate and the lateral velocity where a run has them.

At speed the car slides: the world velocity is (v cos theta - v_y sin theta, v sin theta + v_y cos theta) and the
heading moves with the yaw rate omega, not with v tan(delta) / L. ``WithLateral`` lifts the state
X = (x, y, theta, v, delta, omega, v_y) (``LATERAL_STATE_NAMES``) as the dictionary lifts its first five
columns, then appends omega, v_y, v_y cos(theta) and v_y sin(theta), so that x' and y' are linear in the lift
and the model carries the slip. ``KoopmanEDMDc(lateral=True)`` lifts through it; runs without a ``vy`` column
cannot be fitted on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

LATERAL_STATE_NAMES = ("x", "y", "theta", "v", "delta", "omega", "vy")
"""The state a lateral model lifts: the dictionary's five, then the yaw rate and the lateral velocity."""
LATERAL_FEATURES = ("omega", "vy", "vy*cos(theta)", "vy*sin(theta)")
"""The features ``WithLateral`` appends."""


def lateral_features(X: np.ndarray) -> np.ndarray:
    """omega, v_y, v_y cos(theta), v_y sin(theta) of states ``X`` ``(..., 7)``, shape ``(..., 4)``."""
    theta, omega, vy = X[..., 2], X[..., 5], X[..., 6]
    return np.stack([omega, vy, vy * np.cos(theta), vy * np.sin(theta)], axis=-1)


class WithLateral:
    """A fitted lift (a dictionary, or ``WithoutRawTheta`` of one) with ``LATERAL_FEATURES`` appended."""

    def __init__(self, lift: Any) -> None:
        self.lift = lift

    @property
    def feature_names(self) -> list[str]:
        return [*self.lift.feature_names, *LATERAL_FEATURES]

    @property
    def n_features(self) -> int:
        return int(self.lift.n_features) + len(LATERAL_FEATURES)

    def transform(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        base = np.asarray(self.lift.transform(X[:, :5]), dtype=np.float64)
        return np.concatenate([base, lateral_features(X)], axis=1)

    def transform_one(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        one = getattr(self.lift, "transform_one", None)
        base = one(x[:5]) if one is not None else self.lift.transform(x[None, :5])[0]
        return np.concatenate([np.asarray(base, dtype=np.float64), lateral_features(x)])

    def to_dict(self) -> dict[str, Any]:
        return self.lift.to_dict()

"""How ``KoopmanEDMDc`` fits: ``EDMDSettings``, the estimator's frozen, validated settings.

The model's structure (which features, whether the raw heading is lifted, whether the lateral motion is) is its
dictionary's (``testbed.koopman.lifting.registry``: ``lie+no-raw-theta+lateral``); the settings say how A, B and
C are fitted on it and how the inputs enter.
"""

from __future__ import annotations

import dataclasses
import math

from testbed.errors import ConfigError
from testbed.koopman.inputs import INPUT_LIFTINGS
from testbed.koopman.lifting.base import STATE_NAMES
from testbed.koopman.snapshots import positive_int

DEFAULT_RIDGE_GRID = (0.0, *(10.0**k for k in range(-10, 1)))
"""Ridges tried by ``ridge="cv"``: per sample, on unit-RMS features and inputs."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EDMDSettings:
    """The settings of a ``KoopmanEDMDc`` fit (eq. 9-10 with a Tikhonov ridge).

    Attributes:
        ridge: Tikhonov weight per sample on unit-RMS features and inputs (>= 0), or ``"cv"``; stored as a float.
        ridge_grid: the ridges ``"cv"`` tries; stored sorted, as floats.
        cv_folds: folds of runs for ``"cv"`` (fewer if there are fewer runs).
        cv_horizon: open-loop horizon of the ``"cv"`` score, steps (30 = 1 s at 30 Hz).
        cv_stride: steps between window starts in the held-out runs.
        cv_columns: state columns whose RMSE is the score ((0, 1): position, m).
        seed: seeds the assignment of runs to folds.
        chunk_size: pairs lifted and folded into the R factor at a time (memory ~ chunk_size * 2N * 8 bytes).
        dictionary_samples: at most this many states are passed to the dictionary's ``fit``.
        inputs: how the inputs enter (``testbed.koopman.inputs``): ``"linear"``, ``"bilinear"`` or ``"generic"``.
        wheelbase: the car's L in the bilinear input map phi, m; None: Nigel's (and then not written to the model
            file, which reads as before vehicles were data). ``fit_model`` sets it to the data's car's.

    Raises:
        ConfigError: a setting out of range (naming it).
    """

    ridge: float | str = 0.0
    ridge_grid: tuple[float, ...] = DEFAULT_RIDGE_GRID
    cv_folds: int = 5
    cv_horizon: int = 30
    cv_stride: int = 10
    cv_columns: tuple[int, ...] = (0, 1)
    seed: int = 0
    chunk_size: int = 16384
    dictionary_samples: int = 100_000
    inputs: str = "linear"
    wheelbase: float | None = None

    def __post_init__(self) -> None:
        ridge = self.ridge
        if ridge != "cv" and not (isinstance(ridge, int | float) and math.isfinite(ridge) and ridge >= 0):
            raise ConfigError(f"EDMDSettings: ridge must be a finite number >= 0 or 'cv', got {ridge!r}")
        try:
            grid = tuple(float(r) for r in self.ridge_grid)
        except (TypeError, ValueError):
            grid = ()
        if not grid or not all(math.isfinite(r) and r >= 0 for r in grid):
            raise ConfigError(f"EDMDSettings: ridge_grid must be non-empty, finite and >= 0, got {self.ridge_grid!r}")
        for name, low in (("cv_folds", 2), ("cv_horizon", 1), ("cv_stride", 1), ("chunk_size", 1)):
            positive_int("EDMDSettings", name, getattr(self, name), ConfigError, low)
        positive_int("EDMDSettings", "dictionary_samples", self.dictionary_samples, ConfigError)
        positive_int("EDMDSettings", "seed", self.seed, ConfigError, 0)
        columns = tuple(self.cv_columns)
        if not columns or not all(isinstance(c, int) and 0 <= c < len(STATE_NAMES) for c in columns):
            raise ConfigError(f"EDMDSettings: cv_columns must be state columns in 0..4, got {self.cv_columns!r}")
        if self.inputs not in INPUT_LIFTINGS:
            raise ConfigError(f"EDMDSettings: inputs must be one of {', '.join(INPUT_LIFTINGS)}, got {self.inputs!r}")
        wheelbase = self.wheelbase
        if wheelbase is not None and not (
            isinstance(wheelbase, int | float) and math.isfinite(wheelbase) and wheelbase > 0
        ):
            raise ConfigError(f"EDMDSettings: wheelbase must be a positive length in m or None, got {wheelbase!r}")
        object.__setattr__(self, "ridge", ridge if ridge == "cv" else float(ridge))
        object.__setattr__(self, "ridge_grid", tuple(sorted(grid)))
        object.__setattr__(self, "cv_columns", columns)
        object.__setattr__(self, "wheelbase", None if wheelbase is None else float(wheelbase))

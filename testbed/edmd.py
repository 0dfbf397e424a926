"""Koopman EDMD with control (paper eq. 7-10): snapshot pairs, the chunked fit, prediction, model files.

The lifted model is z_k+1 = A z_k + B u_k, x_k = C z_k with z = psi(x), x = (x, y, theta, v, delta) and
u = (tau, delta_cmd). ``KoopmanEDMDc.fit`` solves eq. 9 (with an optional Tikhonov ridge) from snapshot
pairs taken within runs, never across a run boundary (DESIGN.md §6):

- each run is cut into pieces of at most ``chunk_size`` pairs; pieces are lifted and folded into a running
  R factor of the rows [z_k, u_k, z_k+1] (TSQR), so memory does not grow with the number of samples and
  the normal equations (whose condition number is the square of the data's) are never formed;
- the ridge acts on features and inputs scaled to unit RMS (no centring: a centred model would need an
  affine term), and the solution is mapped back, so ``A_``, ``B_``, ``C_`` act on unscaled features and
  ``C_`` is an exact selection when the dictionary starts with the state (else eq. 10 by least squares);
- ``ridge="cv"`` picks the ridge from a grid by k-fold cross-validation over runs (seeded), scoring the
  RMSE of open-loop predictions over ``cv_horizon`` steps on the held-out runs.

A model file (DESIGN.md §5) is an ``.npz`` read with ``allow_pickle=False``: arrays ``A`` (N, N), ``B``
(N, m), ``C`` (n, N), ``z_scale`` (N,), ``u_scale`` (m,) and ``meta``, a JSON string.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import zipfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import scipy.linalg
from numpy.lib.stride_tricks import sliding_window_view

from testbed.errors import ConfigError, DataError, InputError, NotFittedError
from testbed.trajectory import Trajectory, write_atomic
from testbed.vehicle import WHEELBASE_M

STATE_NAMES = ("x", "y", "theta", "v", "delta")
"""The lifted state x, ``[m, m, rad, m/s, rad]``."""
STATE_COLUMNS = (0, 1, 2, 3, 5)
"""Columns of ``Trajectory.states`` that make the lifted state (omega is left out)."""
INPUT_NAMES = ("tau", "delta_cmd")
INPUT_LIFTINGS = ("linear", "bilinear")
"""How the inputs enter: ``"linear"``, z+ = A z + B u (eq. 7 of the paper); ``"bilinear"``, z+ = A z + B
phi(x, u) with phi(x, u) = (tau, delta_cmd, w, tau cos theta, tau sin theta, w v cos theta, w v sin theta)
and w = v tan(delta_cmd) / L, the yaw rate the steering command asks for: the products of state and
input through which the car's kinematics act, which no linear-in-u model can express."""


def input_names(kind: str) -> tuple[str, ...]:
    """Names of the (lifted) inputs of input lifting ``kind``."""
    if kind == "linear":
        return INPUT_NAMES
    return ("tau", "delta_cmd", "w_cmd", "tau*cos(theta)", "tau*sin(theta)", "w_cmd*v*cos(theta)", "w_cmd*v*sin(theta)")


def lift_inputs(kind: str, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The inputs as the model takes them: ``u`` itself, or phi(x, u) (``INPUT_LIFTINGS``).

    Args:
        kind: ``"linear"`` or ``"bilinear"``.
        x: states (x, y, theta, v, delta), shape ``(..., 5)``.
        u: inputs (tau, delta_cmd), shape ``(..., 2)``.

    Returns:
        shape ``(..., m)`` with m = len(input_names(kind)).
    """
    if kind == "linear":
        return u
    tau, theta, v = u[..., 0], x[..., 2], x[..., 3]
    w = v * np.tan(u[..., 1]) / WHEELBASE_M
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([tau, u[..., 1], w, tau * c, tau * s, w * v * c, w * v * s], axis=-1)


"""The inputs u, ``[-, rad]``."""
MODEL_FORMAT = "testbed-koopman/1"
DEFAULT_RIDGE_GRID = (0.0, *(10.0**k for k in range(-10, 1)))
"""Ridges tried by ``ridge="cv"``: per sample, on unit-RMS features and inputs."""
REQUIRED_ARRAYS = ("A", "B", "C", "meta")
REQUIRED_META = (
    "dictionary",
    "state_names",
    "input_names",
    "dt",
    "normalization",
    "train_runs",
    "fit_metrics",
    "ridge",
)
_DT_RTOL = 1e-6


class SnapshotPairs(NamedTuple):
    """Snapshot pairs of one piece of one run: ``x_next[k]`` follows ``x[k]`` under ``u[k]``.

    Attributes:
        run_id: the run they come from.
        x: states x_k, shape ``(k, 5)``, ``[m, m, rad, m/s, rad]``.
        u: inputs u_k, shape ``(k, 2)``, ``[-, rad]``.
        x_next: states x_k+1, shape ``(k, 5)``.
    """

    run_id: str
    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray


class PredictionWindows(NamedTuple):
    """Open-loop prediction windows cut from runs (``prediction_windows``).

    Attributes:
        x0: initial states, shape ``(W, 5)``.
        u: inputs, shape ``(W, H, 2)``.
        truth: logged states, shape ``(W, H + 1, 5)``; ``truth[:, 0] == x0``.
        run_index: position of each window's run in the input, shape ``(W,)``.
    """

    x0: np.ndarray
    u: np.ndarray
    truth: np.ndarray
    run_index: np.ndarray


def lift_state(states: np.ndarray, *, state_columns: Sequence[int] = STATE_COLUMNS) -> np.ndarray:
    """The lifted state x = (x, y, theta, v, delta) of ``Trajectory.states``.

    Args:
        states: shape ``(n, 6)`` or ``(6,)``: (x, y, theta, v, omega, delta).
        state_columns: the columns to keep, in order.

    Returns:
        A float64 copy, shape ``(n, 5)`` (or ``(5,)``).
    """
    states = np.asarray(states, dtype=np.float64)
    if states.ndim not in (1, 2) or states.shape[-1] != 6:
        raise InputError(f"lift_state: states must have shape (n, 6) or (6,), got {states.shape}")
    return states[..., list(state_columns)]


def snapshot_pairs(
    runs: Iterable[Trajectory], *, state_columns: Sequence[int] = STATE_COLUMNS, chunk_size: int | None = None
) -> Iterator[SnapshotPairs]:
    """The snapshot pairs (x_k, u_k, x_k+1) of each run, run by run, never across a run boundary.

    Args:
        runs: trajectories (a list, a ``Dataset`` or any iterable, consumed once).
        state_columns: columns of ``Trajectory.states`` that make x.
        chunk_size: at most this many pairs per item (None: one item per run).

    Yields:
        ``SnapshotPairs`` per run (or per piece of a run); runs with fewer than 2 samples yield nothing.

    Raises:
        ConfigError: ``chunk_size`` not None or a positive integer.
        DataError: a run that is not a Trajectory, has non-finite values, or a sample period unlike the first run's.
    """
    if chunk_size is not None:
        _positive_int("snapshot_pairs", "chunk_size", chunk_size, ConfigError)
    for piece in _pieces(runs, chunk_size or math.inf, state_columns):
        yield SnapshotPairs(piece.run_id, piece.x[:-1], piece.u, piece.x[1:])


def prediction_windows(
    runs: Iterable[Trajectory], *, horizon: int, stride: int = 1, state_columns: Sequence[int] = STATE_COLUMNS
) -> PredictionWindows:
    """Every window of ``horizon`` steps starting every ``stride`` steps within each run.

    Args:
        runs: trajectories (any iterable); runs shorter than ``horizon + 1`` samples give no window.
        horizon: steps per window, H.
        stride: steps between window starts.
        state_columns: columns of ``Trajectory.states`` that make x.

    Returns:
        The windows of all runs, run by run (``run_index`` says whose).

    Raises:
        ConfigError: ``horizon`` or ``stride`` not a positive integer.
        DataError: an item that is not a Trajectory.
    """
    _positive_int("prediction_windows", "horizon", horizon, ConfigError)
    _positive_int("prediction_windows", "stride", stride, ConfigError)
    parts = []
    for index, run in enumerate(runs):
        _check_run(index, run)
        x, u = lift_state(run.states, state_columns=state_columns), np.asarray(run.inputs, dtype=np.float64)
        x0, uw, truth = _windows(x, u, horizon, stride)
        parts.append((x0, uw, truth, np.full(len(x0), index)))
    if not parts:
        return PredictionWindows(
            np.empty((0, 5)), np.empty((0, horizon, 2)), np.empty((0, horizon + 1, 5)), np.empty(0, int)
        )
    return PredictionWindows(*(np.concatenate(column) for column in zip(*parts, strict=True)))


class KoopmanEDMDc:
    """Koopman EDMD with control, eq. 7-10 of the paper, fitted in chunks (scikit-learn estimator contract).

    Args:
        dictionary: the lifting psi: ``fit(X) -> self``, ``transform(X) -> (n, N)`` for X of shape
            ``(n, 5)``, ``feature_names``, ``n_features``, ``to_dict()``; it is copied, then fitted by ``fit``.
        ridge: Tikhonov weight per sample on unit-RMS features and inputs (>= 0), or ``"cv"``.
        ridge_grid: the ridges ``"cv"`` tries.
        cv_folds: folds of runs for ``"cv"`` (fewer if there are fewer runs).
        cv_horizon: open-loop horizon of the ``"cv"`` score, steps (30 = 1 s at 30 Hz).
        cv_stride: steps between window starts in the held-out runs.
        cv_columns: state columns whose RMSE is the score ((0, 1): position, m).
        seed: seeds the assignment of runs to folds.
        chunk_size: pairs lifted and folded into the R factor at a time (memory ~ chunk_size * 2N * 8 bytes).
        dictionary_samples: at most this many states are passed to ``dictionary.fit``.

    Attributes (after ``fit`` or ``load``):
        A_: shape ``(N, N)``. B_: shape ``(N, 2)``. C_: shape ``(5, N)``.
        z_scale_, u_scale_: the training RMS of each feature and input, shapes ``(N,)``, ``(2,)``.
        ridge_: the ridge used. dt_: sample period, s. train_runs_: run ids fitted on.
        fit_metrics_: JSON-ready dict. cv_: ``CVResult`` or None. dictionary_: the fitted dictionary.

    Raises:
        ConfigError: a setting out of range (naming it).
    """

    def __init__(
        self,
        dictionary: Any,
        *,
        ridge: float | str = 0.0,
        ridge_grid: Sequence[float] = DEFAULT_RIDGE_GRID,
        cv_folds: int = 5,
        cv_horizon: int = 30,
        cv_stride: int = 10,
        cv_columns: Sequence[int] = (0, 1),
        seed: int = 0,
        chunk_size: int = 16384,
        dictionary_samples: int = 100_000,
        inputs: str = "linear",
    ) -> None:
        for method in ("fit", "transform", "to_dict"):
            if not callable(getattr(dictionary, method, None)):
                raise ConfigError(f"KoopmanEDMDc: dictionary {dictionary!r} has no {method}() method")
        if ridge != "cv" and not (isinstance(ridge, int | float) and math.isfinite(ridge) and ridge >= 0):
            raise ConfigError(f"KoopmanEDMDc: ridge must be a finite number >= 0 or 'cv', got {ridge!r}")
        grid = tuple(float(r) for r in ridge_grid)
        if not grid or not all(math.isfinite(r) and r >= 0 for r in grid):
            raise ConfigError(f"KoopmanEDMDc: ridge_grid must be non-empty, finite and >= 0, got {ridge_grid!r}")
        for name, value, low in (("cv_folds", cv_folds, 2), ("cv_horizon", cv_horizon, 1), ("cv_stride", cv_stride, 1)):
            _positive_int("KoopmanEDMDc", name, value, ConfigError, low)
        _positive_int("KoopmanEDMDc", "chunk_size", chunk_size, ConfigError)
        _positive_int("KoopmanEDMDc", "dictionary_samples", dictionary_samples, ConfigError)
        _positive_int("KoopmanEDMDc", "seed", seed, ConfigError, 0)
        columns = tuple(cv_columns)
        if not columns or not all(isinstance(c, int) and 0 <= c < len(STATE_NAMES) for c in columns):
            raise ConfigError(f"KoopmanEDMDc: cv_columns must be state columns in 0..4, got {cv_columns!r}")
        if inputs not in INPUT_LIFTINGS:
            raise ConfigError(f"KoopmanEDMDc: inputs must be one of {', '.join(INPUT_LIFTINGS)}, got {inputs!r}")
        self.dictionary = dictionary
        self.inputs = inputs
        self.ridge = ridge if ridge == "cv" else float(ridge)
        self.ridge_grid = tuple(sorted(grid))
        self.cv_folds, self.cv_horizon, self.cv_stride, self.cv_columns = cv_folds, cv_horizon, cv_stride, columns
        self.seed, self.chunk_size, self.dictionary_samples = seed, chunk_size, dictionary_samples

    def __repr__(self) -> str:
        state = f"N={self.A_.shape[0]}, ridge_={self.ridge_:.3g}" if hasattr(self, "A_") else "not fitted"
        return f"KoopmanEDMDc({self.dictionary!r}, ridge={self.ridge!r}; {state})"

    # ----------------------------------------------------------------------------------------------- fit
    def fit(self, runs: Iterable[Trajectory]) -> KoopmanEDMDc:
        """Fit the dictionary on (up to ``dictionary_samples``) training states, then A, B and C (eq. 9-10).

        Args:
            runs: the training runs: a list, tuple or ``Dataset`` (iterated more than once), or, unless
                ``ridge="cv"``, any iterable (a generator is consumed once; memory stays bounded).

        Returns:
            self.

        With ``ridge="cv"`` the runs are assigned to folds by a permutation seeded by ``seed``; one pass
        builds each fold's R factor, a second scores every ridge's open-loop predictions on each fold's
        runs (fitted on the other folds), and the final model is the chosen ridge on all runs (the R
        factors merged: no third pass). The dictionary is fitted once, on states of all training runs.

        Raises:
            ConfigError: ``ridge="cv"`` with a one-shot iterable or fewer than 2 runs; a dictionary whose
                ``transform`` disagrees with its ``n_features`` / ``feature_names``.
            DataError: no snapshot pairs; a bad run (see ``snapshot_pairs``); non-finite lifted features.
        """
        if self.ridge == "cv":
            if iter(runs) is runs:
                raise ConfigError("KoopmanEDMDc.fit: ridge='cv' reads the runs twice; pass a list or a Dataset")
            runs = tuple(runs)
        sample, runs = self._dictionary_sample(runs)
        dictionary = copy.deepcopy(self.dictionary).fit(sample)
        names = [str(name) for name in dictionary.feature_names]
        lifted = np.asarray(dictionary.transform(sample[:64]), dtype=np.float64)
        n_features = int(dictionary.n_features)
        if lifted.shape != (len(sample[:64]), n_features) or len(names) != n_features:
            raise ConfigError(
                f"KoopmanEDMDc: dictionary {_name(dictionary)!r}: transform gave shape {lifted.shape} for "
                f"{len(sample[:64])} states, n_features is {n_features}, {len(names)} feature_names"
            )
        selects = n_features >= 5 and np.allclose(lifted[:, :5], sample[:64], rtol=1e-12, atol=1e-12)
        layout = _Layout(n_features, len(input_names(self.inputs)), 0 if selects else 5)
        seen, cv = _RunLog(), None
        if self.ridge == "cv":
            total, cv = self._cross_validate(runs, dictionary, layout, seen)
            ridge = cv.ridge
        else:
            total, ridge = _Accumulator(dictionary, layout, self.chunk_size), self.ridge
            for piece in _pieces(runs, self.chunk_size, STATE_COLUMNS, seen, self.inputs):
                total.add(piece)
            total.finish()
        if total.n == 0:
            raise DataError("KoopmanEDMDc.fit: no snapshot pairs (every run has fewer than 2 samples, or no runs)")
        solution = _solve(total, ridge)
        self.dictionary_, self.feature_names_, self.cv_ = dictionary, names, cv
        self.A_, self.B_, self.C_ = solution.A, solution.B, solution.C
        self.z_scale_, self.u_scale_ = solution.z_scale, solution.u_scale
        self.ridge_, self.dt_, self.train_runs_ = float(ridge), seen.dt, list(seen.run_ids)
        self.fit_metrics_ = {
            "n_runs": len(seen.run_ids),
            "n_samples": total.n,
            "n_features": n_features,
            "c_is_selection": bool(selects),
            **solution.metrics,
            "spectral_radius": self.spectral_radius(),
            **({"cv": cv.to_dict()} if cv else {}),
        }
        return self

    def _dictionary_sample(self, runs: Iterable[Trajectory]) -> tuple[np.ndarray, Iterable[Trajectory]]:
        """States for ``dictionary.fit``: every k-th state of all runs (re-iterable input) or the first ones."""
        limit = self.dictionary_samples
        parts, head, count = [], [], 0
        if iter(runs) is not runs:
            for index, run in enumerate(runs):
                _check_run(index, run)
                count += len(run.t)
            stride, offset = max(1, -(-count // limit)), 0
            for run in runs:
                parts.append(lift_state(run.states[(-offset) % stride :: stride]))
                offset += len(run.t)
            rest: Iterable[Trajectory] = runs
        else:
            for index, run in enumerate(runs):
                _check_run(index, run)
                head.append(run)
                parts.append(lift_state(run.states[: limit - count]))
                count += len(parts[-1])
                if count >= limit:
                    break
            rest = itertools.chain(head, runs)
        sample = np.concatenate(parts) if parts else np.empty((0, 5))
        if len(sample) == 0:
            raise DataError("KoopmanEDMDc.fit: no states in the runs (no runs, or all empty)")
        if not np.isfinite(sample).all():  # find the run, for the message
            for index, run in enumerate(head or runs):
                _check_finite(run.run_id or f"#{index}", lift_state(run.states), run.inputs)
        return sample, rest

    def _cross_validate(
        self, runs: tuple[Trajectory, ...], dictionary: Any, layout: _Layout, seen: _RunLog
    ) -> tuple[_Accumulator, CVResult]:
        """k-fold CV over runs: one pass builds each fold's R factor, a second scores the held-out runs."""
        if len(runs) < 2:
            raise ConfigError(f"KoopmanEDMDc.fit: ridge='cv' needs at least 2 runs, got {len(runs)}")
        n_folds = min(self.cv_folds, len(runs))
        fold = np.empty(len(runs), dtype=int)
        fold[np.random.default_rng(self.seed).permutation(len(runs))] = np.arange(len(runs)) % n_folds
        folds = [_Accumulator(dictionary, layout, self.chunk_size) for _ in range(n_folds)]
        for piece in _pieces(runs, self.chunk_size, STATE_COLUMNS, seen, self.inputs):
            folds[fold[piece.index]].add(piece)
        for accumulator in folds:
            accumulator.finish()
        models = []
        for f in range(n_folds):
            train = _Accumulator.merge([a for g, a in enumerate(folds) if g != f])
            models.append([_solve(train, ridge) if train.n else None for ridge in self.ridge_grid])
        sse = np.zeros((n_folds, len(self.ridge_grid)))
        count = np.zeros(n_folds)
        columns = list(self.cv_columns)
        for index, run in enumerate(runs):
            x, u = lift_state(run.states), np.asarray(run.inputs, dtype=np.float64)
            x0, uw, truth = _windows(x, u, self.cv_horizon, self.cv_stride)
            if not len(x0):
                continue
            z0 = np.asarray(dictionary.transform(x0), dtype=np.float64)
            f = fold[index]
            count[f] += len(x0) * self.cv_horizon
            for j, model in enumerate(models[f]):
                if model is None:
                    sse[f, j] = math.inf
                    continue
                with np.errstate(over="ignore", invalid="ignore"):
                    predicted = _rollout(model.A, model.B, model.C, z0, uw, self.inputs)
                    error = predicted[:, 1:, columns] - truth[:, 1:, columns]
                    sse[f, j] += float(np.sum(error**2))
        if not count.any():
            raise ConfigError(
                f"KoopmanEDMDc.fit: ridge='cv': no held-out run is longer than cv_horizon={self.cv_horizon} steps"
            )
        sse[~np.isfinite(sse)] = math.inf
        scores = np.sqrt(sse.sum(axis=0) / count.sum())
        fold_scores = np.sqrt(np.divide(sse, count[:, None], out=np.full_like(sse, math.inf), where=count[:, None] > 0))
        best = len(scores) - 1 - int(np.argmin(scores[::-1]))  # ties go to the larger ridge
        result = CVResult(
            ridge_grid=self.ridge_grid,
            scores=tuple(float(s) for s in scores),
            fold_scores=tuple(tuple(float(s) for s in row) for row in fold_scores),
            ridge=self.ridge_grid[best],
            folds=n_folds,
            horizon=self.cv_horizon,
            stride=self.cv_stride,
            columns=self.cv_columns,
            seed=self.seed,
        )
        return _Accumulator.merge(folds), result

    # ----------------------------------------------------------------------------------------- predict
    def lift(self, x: np.ndarray) -> np.ndarray:
        """psi(x): states of shape ``(n, 5)`` to lifted states of shape ``(n, N)``."""
        self._check_fitted("lift")
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(STATE_NAMES):
            raise InputError(f"KoopmanEDMDc.lift: x must have shape (n, 5), got {x.shape}")
        return np.asarray(self.dictionary_.transform(x), dtype=np.float64)

    def predict(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Open-loop prediction x_k = C A^k psi(x0) + ..., from one state under an input sequence.

        Args:
            x0: initial state, shape ``(5,)``, ``[m, m, rad, m/s, rad]`` (``lift_state`` of a Trajectory row).
            u: inputs, shape ``(H, 2)``, ``[-, rad]``.

        Returns:
            Predicted states, shape ``(H + 1, 5)``; row 0 is C psi(x0).
        """
        x0, u = np.asarray(x0, dtype=np.float64), np.asarray(u, dtype=np.float64)
        if x0.shape != (len(STATE_NAMES),) or u.ndim != 2:
            raise InputError(f"KoopmanEDMDc.predict: x0 must have shape (5,) and u (H, 2), got {x0.shape}, {u.shape}")
        return self.predict_batch(x0[None], u[None])[0]

    def predict_batch(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``predict`` for W windows at once: lifts once, then one matrix product per step for the batch.

        Args:
            x0: initial states, shape ``(W, 5)``.
            u: inputs, shape ``(W, H, 2)``.

        Returns:
            Predicted states, shape ``(W, H + 1, 5)``.

        Raises:
            InputError: wrong shapes or non-finite values.
        """
        self._check_fitted("predict")
        x0, u = np.asarray(x0, dtype=np.float64), np.asarray(u, dtype=np.float64)
        if x0.ndim != 2 or x0.shape[1] != len(STATE_NAMES) or u.ndim != 3 or u.shape[::2] != (len(x0), 2):
            raise InputError(
                f"KoopmanEDMDc.predict: x0 must have shape (W, 5) and u (W, H, 2), got {x0.shape}, {u.shape}"
            )
        if not (np.isfinite(x0).all() and np.isfinite(u).all()):
            raise InputError("KoopmanEDMDc.predict: x0 and u must be finite")
        return _rollout(self.A_, self.B_, self.C_, self.lift(x0), u, self.inputs)

    def spectral_radius(self) -> float:
        """max |eig(A_)|: above 1, the lifted model's free response grows."""
        self._check_fitted("spectral_radius")
        return float(np.max(np.abs(np.linalg.eigvals(self.A_)))) if self.A_.size else 0.0

    def _check_fitted(self, method: str) -> None:
        if not hasattr(self, "A_"):
            raise NotFittedError(f"KoopmanEDMDc.{method}: the model is not fitted; call fit(runs) or load(path) first")

    # --------------------------------------------------------------------------------------------- files
    def meta(self) -> dict[str, Any]:
        """The JSON ``meta`` of the model file (strict JSON: non-finite metrics are null)."""
        self._check_fitted("meta")
        return _json_ready(
            {
                "format": MODEL_FORMAT,
                "dictionary": self.dictionary_.to_dict(),
                "feature_names": self.feature_names_,
                "state_names": list(STATE_NAMES),
                "input_names": list(input_names(self.inputs)),
                "dt": self.dt_,
                "normalization": {
                    "method": "rms",
                    "centered": False,
                    "note": "A, B, C act on unscaled features; z_scale, u_scale are the RMS the ridge was applied at",
                },
                "train_runs": self.train_runs_,
                "fit_metrics": self.fit_metrics_,
                "ridge": self.ridge_,
                "settings": {
                    "ridge": self.ridge,
                    "ridge_grid": list(self.ridge_grid),
                    "cv_folds": self.cv_folds,
                    "cv_horizon": self.cv_horizon,
                    "cv_stride": self.cv_stride,
                    "cv_columns": list(self.cv_columns),
                    "seed": self.seed,
                    "chunk_size": self.chunk_size,
                    "dictionary_samples": self.dictionary_samples,
                    "inputs": self.inputs,
                },
            }
        )

    def save(self, path: str | Path) -> Path:
        """Write the model file atomically (DESIGN.md §5); returns its path (written as given, no suffix added)."""
        self._check_fitted("save")
        path = Path(path)
        arrays = {"A": self.A_, "B": self.B_, "C": self.C_, "z_scale": self.z_scale_, "u_scale": self.u_scale_}
        meta = np.array(json.dumps(self.meta(), sort_keys=True, allow_nan=False))

        def write(tmp: str) -> None:
            with open(tmp, "wb") as f:
                np.savez(f, meta=meta, **arrays)

        write_atomic(path, write)
        return path

    @classmethod
    def load(cls, path: str | Path, *, dictionary_factory: Callable[[dict], Any] | None = None) -> KoopmanEDMDc:
        """Read and check a model file.

        Args:
            path: the ``.npz``.
            dictionary_factory: rebuilds the fitted dictionary from ``meta["dictionary"]`` (default
                ``testbed.lifting.dictionary_from_dict``).

        Raises:
            DataError: ``"<path>: <problem>"`` (one line) for an unreadable file, a missing array, an object
                (pickled) array, a non-numeric or non-finite array, mismatched shapes, ``meta`` that is not a
                JSON object with the required keys, or a dictionary that cannot be rebuilt or disagrees with A.
        """
        path = Path(path)
        arrays, meta = _read_model_file(path)
        if dictionary_factory is None:
            from testbed.lifting import dictionary_from_dict as dictionary_factory
        try:
            dictionary = dictionary_factory(meta["dictionary"])
            n_features = int(dictionary.n_features)
        except (ValueError, TypeError, KeyError, AttributeError) as error:
            raise DataError(f"{path}: meta 'dictionary' cannot be rebuilt ({_first_line(error)})") from None
        if n_features != arrays["A"].shape[0]:
            raise DataError(f"{path}: the dictionary has {n_features} features but A is {arrays['A'].shape}")
        settings = meta.get("settings") if isinstance(meta.get("settings"), dict) else {}
        known = (
            "ridge",
            "ridge_grid",
            "cv_folds",
            "cv_horizon",
            "cv_stride",
            "cv_columns",
            "seed",
            "chunk_size",
            "inputs",
        )
        try:
            model = cls(dictionary, **{"ridge": meta["ridge"], **{k: settings[k] for k in known if k in settings}})
        except ConfigError as error:
            raise DataError(f"{path}: meta 'settings': {_first_line(error)}") from None
        model.dictionary_, model.feature_names_ = dictionary, [str(n) for n in dictionary.feature_names]
        model.A_, model.B_, model.C_ = arrays["A"], arrays["B"], arrays["C"]
        model.z_scale_, model.u_scale_ = arrays["z_scale"], arrays["u_scale"]
        model.ridge_, model.dt_ = float(meta["ridge"]), float(meta["dt"])
        model.train_runs_, model.fit_metrics_ = list(meta["train_runs"]), dict(meta["fit_metrics"])
        try:
            model.cv_ = CVResult.from_dict(meta["fit_metrics"]["cv"]) if "cv" in meta["fit_metrics"] else None
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"{path}: meta 'fit_metrics.cv' is malformed ({_first_line(error)})") from None
        return model


@dataclasses.dataclass(frozen=True, kw_only=True)
class CVResult:
    """The ridge cross-validation of a fit: open-loop RMSE per ridge, in the units of ``columns`` (m).

    Attributes:
        ridge_grid: the ridges tried, ascending.
        scores: RMSE over all held-out windows and steps 1..horizon, per ridge (inf: diverged or no windows).
        fold_scores: the same per fold, ``folds`` rows of ``len(ridge_grid)``.
        ridge: the chosen ridge: smallest score, ties to the larger ridge.
        folds, horizon, stride, columns, seed: as used (horizon and stride in steps).
    """

    ridge_grid: tuple[float, ...]
    scores: tuple[float, ...]
    fold_scores: tuple[tuple[float, ...], ...]
    ridge: float
    folds: int
    horizon: int
    stride: int
    columns: tuple[int, ...]
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: lists for tuples, None for non-finite scores."""
        return _json_ready(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CVResult:
        """Inverse of ``to_dict``."""

        def floats(values: list) -> tuple[float, ...]:
            return tuple(math.inf if v is None else float(v) for v in values)

        d = dict(d)
        d["fold_scores"] = tuple(floats(row) for row in d["fold_scores"])
        d["scores"], d["ridge_grid"], d["columns"] = floats(d["scores"]), floats(d["ridge_grid"]), tuple(d["columns"])
        return cls(**d)

    def to_pandas(self) -> pd.DataFrame:
        """One row per ridge: ``ridge, score`` and ``fold_<k>`` columns."""
        frame = pd.DataFrame({"ridge": self.ridge_grid, "score": self.scores})
        for k, row in enumerate(self.fold_scores):
            frame[f"fold_{k}"] = row
        return frame


# ------------------------------------------------------------------------------------------ internals
class _Piece(NamedTuple):
    index: int  # position of the run in the input
    run_id: str
    x: np.ndarray  # (k + 1, 5)
    u: np.ndarray  # (k, 2)


class _Layout(NamedTuple):
    """Columns of the rows folded into the R factor: [z (N), u (m), z+ (N), x (n_state, eq. 10 only)]."""

    n_features: int
    n_inputs: int
    n_state: int

    @property
    def width(self) -> int:
        return 2 * self.n_features + self.n_inputs + self.n_state


class _RunLog:
    """What ``_pieces`` saw: the ids of the runs that gave pairs (in order) and their sample period, s."""

    def __init__(self) -> None:
        self.run_ids: dict[str, None] = {}
        self.dt = math.nan


def _pieces(
    runs: Iterable[Trajectory],
    chunk_size: float,
    state_columns: Sequence[int],
    seen: _RunLog | None = None,
    inputs: str = "linear",
) -> Iterator[_Piece]:
    """Each run in pieces of at most ``chunk_size`` pairs (consecutive pieces share one state)."""
    seen = seen if seen is not None else _RunLog()
    for index, run in enumerate(runs):
        _check_run(index, run)
        run_id = run.run_id or f"#{index}"
        n = len(run.t)
        if n < 2:
            continue
        if math.isnan(seen.dt):
            seen.dt = run.dt
        elif not abs(run.dt - seen.dt) <= _DT_RTOL * seen.dt:
            raise DataError(f"run {run_id!r}: sample period {run.dt:.6g} s, the first run's is {seen.dt:.6g} s")
        x = lift_state(run.states, state_columns=state_columns)
        u = np.asarray(run.inputs, dtype=np.float64)
        _check_finite(run_id, x, u)
        seen.run_ids[run_id] = None
        step = int(min(chunk_size, n - 1))
        for a in range(0, n - 1, step):
            b = min(a + step, n - 1)
            yield _Piece(index, run_id, x[a : b + 1], lift_inputs(inputs, x[a:b], u[a:b]))


def _check_finite(run_id: str, x: np.ndarray, u: np.ndarray) -> None:
    for name, values in (("states", x), ("inputs", u)):
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            raise DataError(f"run {run_id!r}: non-finite {name} at row {int(np.argmax(bad))}")


def _check_run(index: int, run: Any) -> None:
    if not isinstance(run, Trajectory):
        raise DataError(f"run {index}: a {type(run).__name__}, expected a Trajectory")


def _windows(x: np.ndarray, u: np.ndarray, horizon: int, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Windows of one run: x0 (W, n), u (W, H, m), truth (W, H + 1, n); starts 0, stride, ... <= n - 1 - H."""
    starts = np.arange(0, len(x) - horizon, stride)
    if not len(starts):
        return np.empty((0, x.shape[1])), np.empty((0, horizon, u.shape[1])), np.empty((0, horizon + 1, x.shape[1]))
    uw = sliding_window_view(u, horizon, axis=0)[starts].transpose(0, 2, 1)
    truth = sliding_window_view(x, horizon + 1, axis=0)[starts].transpose(0, 2, 1)
    return x[starts], np.ascontiguousarray(uw), np.ascontiguousarray(truth)


def _rollout(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, z: np.ndarray, u: np.ndarray, inputs: str = "linear"
) -> np.ndarray:
    """x_k = C z_k with z_k+1 = A z_k + B phi(x_k, u_k), for a batch: z (W, N), u (W, H, 2) -> (W, H + 1, n)."""
    out = np.empty((len(z), u.shape[1] + 1, c.shape[0]))
    at, bt, ct = a.T, b.T, c.T
    out[:, 0] = z @ ct
    for k in range(u.shape[1]):
        z = z @ at + lift_inputs(inputs, out[:, k], u[:, k]) @ bt
        out[:, k + 1] = z @ ct
    return out


class _Accumulator:
    """The R factor of all rows [z_k, u_k, z_k+1 (, x_k)] seen so far (TSQR), built a chunk at a time."""

    def __init__(self, dictionary: Any, layout: _Layout, chunk_size: int) -> None:
        self.dictionary, self.layout, self.chunk_size = dictionary, layout, chunk_size
        self.r = np.zeros((0, layout.width))
        self.n = 0
        self._pieces: list[_Piece] = []
        self._rows = 0

    def add(self, piece: _Piece) -> None:
        self._pieces.append(piece)
        self._rows += len(piece.u)
        if self._rows >= self.chunk_size:
            self.flush()

    def flush(self) -> None:
        if not self._pieces:
            return
        pieces, self._pieces, k = self._pieces, [], self._rows
        self._rows = 0
        x = np.concatenate([p.x for p in pieces]) if len(pieces) > 1 else pieces[0].x
        lengths = np.array([len(p.x) for p in pieces])
        ends = np.cumsum(lengths)
        z = np.asarray(self.dictionary.transform(x), dtype=np.float64)
        bad = ~np.isfinite(z).all(axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            piece = pieces[int(np.searchsorted(ends, row, side="right"))]
            raise DataError(
                f"run {piece.run_id!r}: dictionary {_name(self.dictionary)!r} gave non-finite features for state "
                f"{x[row].tolist()}"
            )
        current = np.ones(len(x), dtype=bool)  # rows that are some pair's x_k: all but each piece's last
        current[ends - 1] = False
        following = np.ones(len(x), dtype=bool)  # rows that are some pair's x_k+1: all but each piece's first
        following[ends - lengths] = False
        n, m, _ = self.layout
        r = len(self.r)
        rows = np.empty((r + k, self.layout.width), order="F")
        rows[:r] = self.r
        rows[r:, :n] = z[current]
        rows[r:, n : n + m] = np.concatenate([p.u for p in pieces]) if len(pieces) > 1 else pieces[0].u
        rows[r:, n + m : 2 * n + m] = z[following]
        if self.layout.n_state:
            rows[r:, 2 * n + m :] = x[current]
        self.r = _r_factor(rows)
        self.n += k

    def finish(self) -> None:
        """Flush, and pad R with zero rows to be square."""
        self.flush()
        width = self.layout.width
        if len(self.r) < width:
            self.r = np.vstack([self.r, np.zeros((width - len(self.r), width))])

    @classmethod
    def merge(cls, accumulators: Sequence[_Accumulator]) -> _Accumulator:
        """One accumulator for the union of the (finished) accumulators' rows."""
        first = accumulators[0]
        merged = cls(first.dictionary, first.layout, first.chunk_size)
        merged.r = _r_factor(np.vstack([a.r for a in accumulators]))
        merged.n = sum(a.n for a in accumulators)
        merged.finish()
        return merged


def _r_factor(rows: np.ndarray) -> np.ndarray:
    """The R of a QR factorization of ``rows`` (LAPACK geqrf), shape ``(min(rows), cols)``."""
    (geqrf,) = scipy.linalg.get_lapack_funcs(("geqrf",), (rows,))
    width = rows.shape[1]
    qr, _, _, info = geqrf(rows, lwork=max(1, 64 * width), overwrite_a=True)
    if info != 0:
        raise RuntimeError(f"geqrf failed with info={info}")
    return np.triu(qr[: min(qr.shape)])


class _Solution(NamedTuple):
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    z_scale: np.ndarray
    u_scale: np.ndarray
    metrics: dict[str, Any]


def _solve(acc: _Accumulator, ridge: float) -> _Solution:
    """[A B] from the R factor (eq. 9 plus ridge, on unit-RMS columns), C from eq. 10 or as the selection."""
    n, m, n_state = acc.layout
    p = n + m
    norms = np.linalg.norm(acc.r, axis=0) / math.sqrt(max(acc.n, 1))  # column RMS of the data
    scale = np.where(norms > 0, norms, 1.0)
    z_scale, u_scale = scale[:n], scale[n:p]
    column_scale = np.concatenate([z_scale, u_scale, z_scale, np.ones(n_state)])
    r = acc.r / (column_scale * math.sqrt(max(acc.n, 1)))
    r11, r12 = r[:p, :p], r[:p, p : p + n]
    lhs = np.vstack([r11, math.sqrt(ridge) * np.eye(p)]) if ridge > 0 else r11
    rhs = np.vstack([r12, np.zeros((p, n))]) if ridge > 0 else r12
    w, *_ = scipy.linalg.lstsq(lhs, rhs, check_finite=False)  # (p, N) = [A_s B_s]^T
    a = w[:n].T * z_scale[:, None] / z_scale[None, :]
    b = w[n:].T * z_scale[:, None] / u_scale[None, :]
    if n_state:
        c = scipy.linalg.lstsq(acc.r[:n, :n], acc.r[:n, 2 * n + m :], check_finite=False)[0].T
    else:
        c = np.eye(5, n)
    residual = np.sum((r11 @ w - r12) ** 2, axis=0) + np.sum(r[p:, p : p + n] ** 2, axis=0)  # mean sq., scaled
    singular = scipy.linalg.svdvals(r11)
    metrics = {
        "one_step_rmse_lifted": float(math.sqrt(np.mean(residual))),
        "one_step_rmse_state": (np.sqrt(residual[:5]) * z_scale[:5]).tolist() if not n_state else None,
        "condition_number": float(singular[0] / singular[-1]) if singular[-1] > 0 else math.inf,
        "rank": int(np.sum(singular > singular[0] * p * np.finfo(float).eps)),
    }
    return _Solution(a, b, c, z_scale, u_scale, metrics)


def _read_model_file(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The checked arrays (float64) and meta of a model file."""
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise DataError(f"{path}: not a readable .npz model file ({_first_line(error)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise DataError(f"{path}: not an .npz archive (a single .npy array)")
    with archive:
        missing = [name for name in REQUIRED_ARRAYS if name not in archive.files]
        if missing:
            raise DataError(
                f"{path}: missing array(s) {', '.join(missing)} (a model file has {', '.join(REQUIRED_ARRAYS)})"
            )
        raw = {}
        for name in (*REQUIRED_ARRAYS, "z_scale", "u_scale"):
            if name not in archive.files:
                continue
            try:
                raw[name] = archive[name]
            except ValueError:
                raise DataError(f"{path}: array {name!r} holds pickled Python objects; refusing to load it") from None
            except (OSError, EOFError, zipfile.BadZipFile) as error:
                raise DataError(f"{path}: array {name!r} is unreadable ({_first_line(error)})") from None
    meta_array = raw.pop("meta")
    if meta_array.shape != () or meta_array.dtype.kind not in "US":
        raise DataError(
            f"{path}: 'meta' must be a JSON string, got a {meta_array.dtype} array of shape {meta_array.shape}"
        )
    try:
        meta = json.loads(str(meta_array[()]))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DataError(f"{path}: 'meta' is not valid JSON ({_first_line(error)})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path}: 'meta' must be a JSON object, got {type(meta).__name__}")
    missing = [key for key in REQUIRED_META if key not in meta]
    if missing:
        raise DataError(f"{path}: meta lacks key(s) {', '.join(missing)}")
    if meta.get("format", MODEL_FORMAT) != MODEL_FORMAT:
        raise DataError(f"{path}: meta 'format' is {meta['format']!r}, expected {MODEL_FORMAT!r}")
    arrays = {}
    for name, value in raw.items():
        if value.dtype.kind not in "fiu":
            raise DataError(f"{path}: array {name!r} has dtype {value.dtype}, expected float64")
        value = value.astype(np.float64)
        if not np.isfinite(value).all():
            raise DataError(f"{path}: array {name!r} has non-finite values")
        arrays[name] = value
    a, b, c = arrays["A"], arrays["B"], arrays["C"]
    n_state, n_inputs = _names(path, meta, "state_names"), _names(path, meta, "input_names")
    if list(meta["state_names"]) != list(STATE_NAMES):
        raise DataError(
            f"{path}: state names {meta['state_names']} do not match the plant's ({', '.join(STATE_NAMES)})"
        )
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise DataError(f"{path}: A must be square (N, N), got shape {a.shape}")
    n = a.shape[0]
    for name, expected in (("B", (n, n_inputs)), ("C", (n_state, n)), ("z_scale", (n,)), ("u_scale", (n_inputs,))):
        if name in arrays and arrays[name].shape != expected:
            raise DataError(f"{path}: {name} must have shape {expected} for A {a.shape}, got {arrays[name].shape}")
    arrays.setdefault("z_scale", np.ones(n))
    arrays.setdefault("u_scale", np.ones(n_inputs))
    del b, c
    checks = (
        ("dictionary", isinstance(meta["dictionary"], dict) and "name" in meta["dictionary"], "an object with 'name'"),
        ("dt", _is_number(meta["dt"]) and math.isfinite(meta["dt"]) and meta["dt"] > 0, "a positive number"),
        ("ridge", _is_number(meta["ridge"]) and meta["ridge"] >= 0, "a number >= 0"),
        ("train_runs", isinstance(meta["train_runs"], list), "a list of run ids"),
        ("fit_metrics", isinstance(meta["fit_metrics"], dict), "an object"),
        ("normalization", isinstance(meta["normalization"], dict), "an object"),
    )
    for key, ok, expected in checks:
        if not ok:
            raise DataError(f"{path}: meta {key!r} must be {expected}, got {meta[key]!r:.80}")
    return arrays, meta


def _names(path: Path, meta: dict[str, Any], key: str) -> int:
    names = meta[key]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise DataError(f"{path}: meta {key!r} must be a non-empty list of strings, got {names!r:.80}")
    return len(names)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _positive_int(where: str, name: str, value: Any, error: type[Exception], low: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise error(f"{where}: {name} must be an integer >= {low}, got {value!r}")


def _name(dictionary: Any) -> str:
    return str(dictionary.to_dict().get("name", type(dictionary).__name__))


def _json_ready(value: Any) -> Any:
    """Tuples to lists, numpy scalars to Python, non-finite floats to None (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__

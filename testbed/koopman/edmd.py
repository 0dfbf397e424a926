"""Koopman EDMD with control (paper eq. 7-10): the estimator ``KoopmanEDMDc`` (fit, prediction, model files).

The lifted model is z_k+1 = A z_k + B u_k, x_k = C z_k with z = psi(x), x = (x, y, theta, v, delta) and
u = (tau, delta_cmd). ``KoopmanEDMDc.fit`` solves eq. 9 (with an optional Tikhonov ridge) from snapshot
pairs taken within runs, never across a run boundary (docs/design.md §6):

- each run is cut into pieces of at most ``chunk_size`` pairs; pieces are lifted and folded into a running
  R factor of the rows [z_k, u_k, z_k+1] (TSQR), so memory does not grow with the number of samples and
  the normal equations (whose condition number is the square of the data's) are never formed;
- the ridge acts on features and inputs scaled to unit RMS (no centring: a centred model would need an
  affine term), and the solution is mapped back, so ``A_``, ``B_``, ``C_`` act on unscaled features and
  ``C_`` is an exact selection when the dictionary starts with the state (else eq. 10 by least squares);
- ``ridge="cv"`` picks the ridge from a grid by k-fold cross-validation over runs (seeded), scoring the
  RMSE of open-loop predictions over ``cv_horizon`` steps on the held-out runs.

The model's structure is its dictionary's: a registered dictionary, or one wrapped by name
(``testbed.koopman.lifting.registry``: ``lie+no-raw-theta`` drops the raw heading, ``lie+lateral`` lifts the
lateral motion); how it is fitted is ``EDMDSettings`` (``testbed.koopman.settings``). A model file
(docs/design.md §5) is an ``.npz`` read with ``allow_pickle=False`` (``testbed.koopman.model_file``); it holds
the base dictionary and the wrappers as the flags ``settings.raw_theta`` and ``settings.lateral``, as files did
before wrappers had names. The snapshot pairs and windows are cut by ``testbed.koopman.snapshots``, the least
squares is ``testbed.koopman.lstsq``; ``testbed.koopman.fit.fit_model`` fits a model of a dataset's car.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from testbed.car.vehicle import WHEELBASE_M
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError, DataError, InputError, NotFittedError, first_line
from testbed.files import json_ready, write_atomic
from testbed.koopman.inputs import input_names, n_lifted_inputs
from testbed.koopman.lifting.base import STATE_NAMES
from testbed.koopman.lifting.heading import WithoutRawTheta
from testbed.koopman.lifting.lateral import LATERAL_STATE_NAMES, WithLateral
from testbed.koopman.lifting.registry import WRAPPERS, dictionary_from_dict
from testbed.koopman.lifting.wrapper import dictionary_name, unwrap
from testbed.koopman.lstsq import Accumulator, CVResult, Layout, rollout, solve
from testbed.koopman.model_file import MODEL_FORMAT, read_model_file
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import STATE_COLUMNS, RunLog, dictionary_sample, pieces, run_state, windows

SETTINGS_KEYS = tuple(f.name for f in dataclasses.fields(EDMDSettings))
"""The ``EDMDSettings`` fields a model file's ``meta["settings"]`` may hold."""


class KoopmanEDMDc:
    """Koopman EDMD with control, eq. 7-10 of the paper, fitted in chunks (scikit-learn estimator contract).

    Args:
        dictionary: the lifting psi: ``fit(X) -> self``, ``transform(X) -> (n, N)`` for X of shape
            ``(n, 5)``, ``feature_names``, ``n_features``, ``to_dict()``; it is copied, then fitted by ``fit``.
            A registered one or a composition of one (``make_dictionary("lie+no-raw-theta+lateral")``): with
            ``no-raw-theta`` the lift has no raw heading, so theta and theta + 2 pi lift alike, C is regressed
            (eq. 10) and the inputs cannot be bilinear (phi needs theta); with ``lateral`` the model lifts states
            (x, y, theta, v, delta, omega, vy), shape ``(n, 7)``, and fits only on runs with ``vy``.
        settings: how it is fitted (``EDMDSettings``; its defaults if None).

    Attributes:
        dictionary, settings: as given. lifting: the dictionary's (composed) name. inputs, wheelbase (m): the
        settings', the wheelbase Nigel's if not set. raw_theta, lateral: whether the lift keeps the raw heading
        and lifts the lateral motion (read from the dictionary's wrappers). n_state: the width of the states the
        model lifts (5, or 7 with ``lateral``).

    Attributes (after ``fit`` or ``load``):
        A_: shape ``(N, N)``. B_: shape ``(N, 2)``. C_: shape ``(5, N)``.
        z_scale_, u_scale_: the training RMS of each feature and input, shapes ``(N,)``, ``(2,)``.
        ridge_: the ridge used. dt_: sample period, s. train_runs_: run ids fitted on.
        training_: what ``testbed.koopman.fit.fit_model`` recorded of the training data (the split, each run's
            samples digest, the bicycle identified on them; ``{}`` for a model fitted otherwise or saved before).
        fit_metrics_: JSON-ready dict. cv_: ``CVResult`` or None. dictionary_: the fitted dictionary (the lift).

    Raises:
        ConfigError: a dictionary without the methods above, settings that are not ``EDMDSettings``, or a lift
            without the raw heading with bilinear inputs.
    """

    def __init__(self, dictionary: Any, settings: EDMDSettings | None = None) -> None:
        for method in ("fit", "transform", "to_dict"):
            if not callable(getattr(dictionary, method, None)):
                raise ConfigError(f"KoopmanEDMDc: dictionary {dictionary!r} has no {method}() method")
        settings = EDMDSettings() if settings is None else settings
        if not isinstance(settings, EDMDSettings):
            raise ConfigError(f"KoopmanEDMDc: settings must be an EDMDSettings, got {type(settings).__name__}")
        self.dictionary, self.settings = dictionary, settings
        if not self.raw_theta and settings.inputs == "bilinear":
            raise ConfigError(
                f"KoopmanEDMDc: {self.lifting!r} has no raw theta; it needs inputs 'linear' or 'generic' (phi needs "
                "theta)"
            )

    @property
    def lifting(self) -> str:
        """The dictionary's name, its wrappers included (``lie+no-raw-theta+lateral``)."""
        return dictionary_name(self.dictionary)

    @property
    def inputs(self) -> str:
        """How the inputs enter (``settings.inputs``)."""
        return self.settings.inputs

    @property
    def wheelbase(self) -> float:
        """The car's L in the bilinear input map, m (``settings.wheelbase``, Nigel's if not set)."""
        return WHEELBASE_M if self.settings.wheelbase is None else self.settings.wheelbase

    @property
    def raw_theta(self) -> bool:
        """Whether the lift keeps the raw heading (no ``no-raw-theta`` wrapper)."""
        return WithoutRawTheta.part not in unwrap(self.dictionary)[1]

    @property
    def lateral(self) -> bool:
        """Whether the lift has the lateral motion (a ``lateral`` wrapper)."""
        return WithLateral.part in unwrap(self.dictionary)[1]

    @property
    def n_state(self) -> int:
        """The width of the states the model lifts: 5, or 7 (``LATERAL_STATE_NAMES``) with ``lateral``."""
        return len(LATERAL_STATE_NAMES) if self.lateral else len(STATE_NAMES)

    def __repr__(self) -> str:
        state = f"N={self.A_.shape[0]}, ridge_={self.ridge_:.3g}" if hasattr(self, "A_") else "not fitted"
        return f"KoopmanEDMDc({self.dictionary!r}, ridge={self.settings.ridge!r}; {state})"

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
        settings = self.settings
        if settings.ridge == "cv":
            if iter(runs) is runs:
                raise ConfigError("KoopmanEDMDc.fit: ridge='cv' reads the runs twice; pass a list or a Dataset")
            runs = tuple(runs)
        sample, runs = dictionary_sample(runs, settings.dictionary_samples)
        dictionary = copy.deepcopy(self.dictionary).fit(sample)
        names = [str(name) for name in dictionary.feature_names]
        probe = np.pad(sample[:64], ((0, 0), (0, self.n_state - 5)))
        lifted = np.asarray(dictionary.transform(probe), dtype=np.float64)
        n_features = int(dictionary.n_features)
        if lifted.shape != (len(probe), n_features) or len(names) != n_features:
            raise ConfigError(
                f"KoopmanEDMDc: dictionary {dictionary_name(dictionary)!r}: transform gave shape {lifted.shape} for "
                f"{len(probe)} states, n_features is {n_features}, {len(names)} feature_names"
            )
        selects = n_features >= 5 and np.allclose(lifted[:, :5], sample[:64], rtol=1e-12, atol=1e-12)
        layout = Layout(n_features, n_lifted_inputs(self.inputs, n_features), 0 if selects else 5)
        seen, cv = RunLog(), None
        if settings.ridge == "cv":
            total, cv = self._cross_validate(runs, dictionary, layout, seen)
            ridge = cv.ridge
        else:
            total, ridge = Accumulator(dictionary, layout, settings.chunk_size, self.inputs), settings.ridge
            for piece in pieces(
                runs, settings.chunk_size, STATE_COLUMNS, seen, self.inputs, self.lateral, self.wheelbase
            ):
                total.add(piece)
            total.finish()
        if total.n == 0:
            raise DataError("KoopmanEDMDc.fit: no snapshot pairs (every run has fewer than 2 samples, or no runs)")
        solution = solve(total, ridge)
        self.dictionary_, self.feature_names_, self.cv_ = dictionary, names, cv
        self.A_, self.B_, self.C_ = solution.A, solution.B, solution.C
        self.z_scale_, self.u_scale_ = solution.z_scale, solution.u_scale
        self.ridge_, self.dt_, self.train_runs_ = float(ridge), seen.dt, list(seen.run_ids)
        self.training_: dict[str, Any] = {}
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

    def _cross_validate(
        self, runs: tuple[Trajectory, ...], dictionary: Any, layout: Layout, seen: RunLog
    ) -> tuple[Accumulator, CVResult]:
        """k-fold CV over runs: one pass builds each fold's R factor, a second scores the held-out runs."""
        if len(runs) < 2:
            raise ConfigError(f"KoopmanEDMDc.fit: ridge='cv' needs at least 2 runs, got {len(runs)}")
        settings = self.settings
        n_folds = min(settings.cv_folds, len(runs))
        fold = np.empty(len(runs), dtype=int)
        fold[np.random.default_rng(settings.seed).permutation(len(runs))] = np.arange(len(runs)) % n_folds
        folds = [Accumulator(dictionary, layout, settings.chunk_size, self.inputs) for _ in range(n_folds)]
        for piece in pieces(runs, settings.chunk_size, STATE_COLUMNS, seen, self.inputs, self.lateral, self.wheelbase):
            folds[fold[piece.index]].add(piece)
        for accumulator in folds:
            accumulator.finish()
        models = []
        for f in range(n_folds):
            train = Accumulator.merge([a for g, a in enumerate(folds) if g != f])
            models.append([solve(train, ridge) if train.n else None for ridge in settings.ridge_grid])
        sse = np.zeros((n_folds, len(settings.ridge_grid)))
        count = np.zeros(n_folds)
        columns = list(settings.cv_columns)
        for index, run in enumerate(runs):
            x, u = run_state(run, self.lateral), np.asarray(run.inputs, dtype=np.float64)
            x0, uw, truth = windows(x, u, settings.cv_horizon, settings.cv_stride)
            if not len(x0):
                continue
            z0 = np.asarray(dictionary.transform(x0), dtype=np.float64)
            f = fold[index]
            count[f] += len(x0) * settings.cv_horizon
            for j, model in enumerate(models[f]):
                if model is None:
                    sse[f, j] = math.inf
                    continue
                with np.errstate(over="ignore", invalid="ignore"):
                    predicted = rollout(model.A, model.B, model.C, z0, uw, self.inputs, self.wheelbase)
                    error = predicted[:, 1:, columns] - truth[:, 1:, columns]
                    sse[f, j] += float(np.sum(error**2))
        if not count.any():
            raise ConfigError(
                f"KoopmanEDMDc.fit: ridge='cv': no held-out run is longer than cv_horizon={settings.cv_horizon} steps"
            )
        sse[~np.isfinite(sse)] = math.inf
        scores = np.sqrt(sse.sum(axis=0) / count.sum())
        fold_scores = np.sqrt(np.divide(sse, count[:, None], out=np.full_like(sse, math.inf), where=count[:, None] > 0))
        best = len(scores) - 1 - int(np.argmin(scores[::-1]))  # ties go to the larger ridge
        result = CVResult(
            ridge_grid=settings.ridge_grid,
            scores=tuple(float(s) for s in scores),
            fold_scores=tuple(tuple(float(s) for s in row) for row in fold_scores),
            ridge=settings.ridge_grid[best],
            folds=n_folds,
            horizon=settings.cv_horizon,
            stride=settings.cv_stride,
            columns=settings.cv_columns,
            seed=settings.seed,
        )
        return Accumulator.merge(folds), result

    # ----------------------------------------------------------------------------------------- predict
    def lift(self, x: np.ndarray) -> np.ndarray:
        """psi(x): states of shape ``(n, 5)`` (``(n, 7)`` for a lateral model) to lifted states ``(n, N)``."""
        self._check_fitted("lift")
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_state:
            raise InputError(f"KoopmanEDMDc.lift: x must have shape (n, {self.n_state}), got {x.shape}")
        return np.asarray(self.dictionary_.transform(x), dtype=np.float64)

    def lift_one(self, x: np.ndarray) -> np.ndarray:
        """psi(x) of one state, shape ``(5,)`` -> ``(N,)``: ``lift(x[None])[0]``, on the dictionary's
        one-state path (a controller lifts one measured state per step)."""
        self._check_fitted("lift_one")
        if np.shape(x) != (self.n_state,):
            raise InputError(f"KoopmanEDMDc.lift_one: x must have shape ({self.n_state},), got {np.shape(x)}")
        one = getattr(self.dictionary_, "transform_one", None)  # a dictionary of our own kind has it
        if one is None:
            return self.lift(np.reshape(x, (1, -1)))[0]
        return np.asarray(one(x), dtype=np.float64)

    def predict(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Open-loop prediction x_k = C A^k psi(x0) + ..., from one state under an input sequence.

        Args:
            x0: initial state, shape ``(n_state,)``: ``(x, y, theta, v, delta)`` [m, m, rad, m/s, rad]
                (``lift_state`` of a Trajectory row), and for a lateral model also ``(omega, vy)`` [rad/s, m/s].
            u: inputs, shape ``(H, 2)``, ``[-, rad]``.

        Returns:
            Predicted states, shape ``(H + 1, 5)``; row 0 is C psi(x0).
        """
        x0, u = np.asarray(x0, dtype=np.float64), np.asarray(u, dtype=np.float64)
        if x0.shape != (self.n_state,) or u.ndim != 2:
            raise InputError(
                f"KoopmanEDMDc.predict: x0 must have shape ({self.n_state},) and u (H, 2), got {x0.shape}, {u.shape}"
            )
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
        if x0.ndim != 2 or x0.shape[1] != self.n_state or u.ndim != 3 or u.shape[::2] != (len(x0), 2):
            raise InputError(
                f"KoopmanEDMDc.predict: x0 must have shape (W, {self.n_state}) and u (W, H, 2), got {x0.shape}, "
                f"{u.shape}"
            )
        if not (np.isfinite(x0).all() and np.isfinite(u).all()):
            raise InputError("KoopmanEDMDc.predict: x0 and u must be finite")
        return rollout(self.A_, self.B_, self.C_, self.lift(x0), u, self.inputs, self.wheelbase)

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
        return json_ready(
            {
                "format": MODEL_FORMAT,
                "dictionary": unwrap(self.dictionary_)[0].to_dict(),
                "feature_names": self.feature_names_,
                "state_names": list(STATE_NAMES),
                **({"lift_state_names": list(LATERAL_STATE_NAMES)} if self.lateral else {}),
                "input_names": list(input_names(self.inputs, self.feature_names_)),
                "dt": self.dt_,
                "normalization": {
                    "method": "rms",
                    "centered": False,
                    "note": "A, B, C act on unscaled features; z_scale, u_scale are the RMS the ridge was applied at",
                },
                "train_runs": self.train_runs_,
                **({"training": self.training_} if getattr(self, "training_", None) else {}),
                "fit_metrics": self.fit_metrics_,
                "ridge": self.ridge_,
                "settings": {
                    **{k: v for k, v in dataclasses.asdict(self.settings).items() if k != "wheelbase"},
                    "raw_theta": self.raw_theta,
                    **({"lateral": True} if self.lateral else {}),
                    **({"wheelbase": self.wheelbase} if self.wheelbase != WHEELBASE_M else {}),
                },
            }
        )

    def save(self, path: str | Path) -> Path:
        """Write the model file atomically (docs/design.md §5); returns its path (written as given, no suffix added)."""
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
                ``testbed.koopman.lifting.registry.dictionary_from_dict``).

        Raises:
            DataError: ``"<path>: <problem>"`` (one line) for an unreadable file, a missing array, an object
                (pickled) array, a non-numeric or non-finite array, mismatched shapes, ``meta`` that is not a
                JSON object with the required keys, a dictionary that cannot be rebuilt or disagrees with A, or a
                B whose width is not what the input lifting (``settings.inputs``) makes of (tau, delta_cmd).
        """
        path = Path(path)
        arrays, meta = read_model_file(path)
        dictionary_factory = dictionary_factory or dictionary_from_dict
        try:
            dictionary = dictionary_factory(meta["dictionary"])
            int(dictionary.n_features)
        except (ValueError, TypeError, KeyError, AttributeError) as error:
            raise DataError(f"{path}: meta 'dictionary' cannot be rebuilt ({first_line(error)})") from None
        saved = meta.get("settings") if isinstance(meta.get("settings"), dict) else {}
        structure = {
            WithoutRawTheta.part: saved.get("raw_theta", True) is False,
            WithLateral.part: saved.get("lateral") is True,
        }
        try:
            for part, wrap in WRAPPERS.items():
                dictionary = wrap(dictionary) if structure[part] else dictionary
            settings = EDMDSettings(**{"ridge": meta["ridge"], **{k: saved[k] for k in SETTINGS_KEYS if k in saved}})
            model = cls(dictionary, settings)
        except (ConfigError, TypeError) as error:
            raise DataError(f"{path}: meta 'settings': {first_line(error)}") from None
        if dictionary.n_features != arrays["A"].shape[0]:
            raise DataError(f"{path}: the dictionary has {dictionary.n_features} features but A is {arrays['A'].shape}")
        model.dictionary_, model.feature_names_ = dictionary, [str(n) for n in dictionary.feature_names]
        model.A_, model.B_, model.C_ = arrays["A"], arrays["B"], arrays["C"]
        model.z_scale_, model.u_scale_ = arrays["z_scale"], arrays["u_scale"]
        model.ridge_, model.dt_ = float(meta["ridge"]), float(meta["dt"])
        model.train_runs_, model.fit_metrics_ = list(meta["train_runs"]), dict(meta["fit_metrics"])
        model.training_ = dict(meta["training"]) if isinstance(meta.get("training"), dict) else {}
        try:
            model.cv_ = CVResult.from_dict(meta["fit_metrics"]["cv"]) if "cv" in meta["fit_metrics"] else None
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"{path}: meta 'fit_metrics.cv' is malformed ({first_line(error)})") from None
        return model

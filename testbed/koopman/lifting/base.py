"""The base of every lifting dictionary Psi and their composition with ``+``.

``Dictionary`` maps states X = (x, y, theta, v, delta), shape ``(n, 5)``, ``[m, m, rad, m/s, rad]``, to
lifted states z = Psi(X), shape ``(n, N)``, the state first and then the features a subclass provides
(``_extra_names``, ``_extras``, and ``_fit``, ``_learned``, ``_set_learned`` if it learns from data); it
holds the scikit-learn estimator contract, the names, ``to_dict`` and pickling. ``Sum`` is ``a + b``: the
state once, then a's features, then b's not already there. The concrete dictionaries are in
``testbed.koopman.lifting.dictionaries``, the registry in ``testbed.koopman.lifting.registry``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any, ClassVar, Self

import numpy as np

from testbed.errors import ConfigError, DataError, NotFittedError

STATE_NAMES = ("x", "y", "theta", "v", "delta")
"""Columns of the state X every dictionary lifts (and returns first)."""
STATE_UNITS = ("m", "m", "rad", "m/s", "rad")
"""Units of ``STATE_NAMES``."""
N_STATE = len(STATE_NAMES)


def check_state(X: Any, what: str = "X") -> np.ndarray:
    """``X`` as a float array of shape ``(n, 5)``, finite (a new array if it had to be converted)."""
    try:
        array = np.asarray(X, dtype=float)
    except (TypeError, ValueError):
        raise DataError(f"{what} must be a numeric array of shape (n, {N_STATE}), got {type(X).__name__}") from None
    if array.ndim != 2 or array.shape[1] != N_STATE:
        hint = "; pass one state as X.reshape(1, -1)" if array.ndim == 1 else ""
        raise DataError(
            f"{what} must have shape (n, {N_STATE}) with columns {', '.join(STATE_NAMES)}, got {array.shape}{hint}"
        )
    bad = ~np.isfinite(array)
    if bad.any():
        row, column = np.argwhere(bad)[0]
        raise DataError(f"{what}: column {STATE_NAMES[column]!r} row {row} is {array[row, column]}, expected finite")
    return array


@dataclasses.dataclass(frozen=True, kw_only=True)
class Dictionary:
    """Base of every dictionary: the state, then ``_extras``. Subclasses are frozen settings dataclasses."""

    name: ClassVar[str] = ""
    needs_fit: ClassVar[bool] = False

    @property
    def feature_names(self) -> list[str]:
        """The name of each column of ``transform``'s output: the state's, then the features'."""
        return [*STATE_NAMES, *self._extra_names()]

    @property
    def n_features(self) -> int:
        """N, the number of columns of ``transform``'s output (state included)."""
        return N_STATE + len(self._extra_names())

    def params(self) -> dict[str, Any]:
        """The settings, JSON-ready."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}

    def fit(self, X: Any, y: Any = None) -> Self:
        """Learn what the dictionary needs from states ``X``, shape ``(n, 5)``; ``y`` is ignored.

        Raises:
            DataError: ``X`` of the wrong shape or not finite, or too little data to learn from.
        """
        self._fit(check_state(X))
        return self

    def transform(self, X: Any) -> np.ndarray:
        """The lifted states z = Psi(X), shape ``(n, N)``; ``z[:, :5]`` equals ``X``.

        Args:
            X: states, shape ``(n, 5)``, ``[m, m, rad, m/s, rad]``; not modified.

        Raises:
            DataError: ``X`` of the wrong shape or not finite.
            NotFittedError: the dictionary learns from data and ``fit`` was not called.
        """
        X = check_state(X)
        if not self.is_fitted():
            raise NotFittedError(f"the {self.name!r} dictionary is not fitted; call fit(X) before transform")
        out = np.empty((X.shape[0], self.n_features))
        out[:, :N_STATE] = X
        out[:, N_STATE:] = self._extras(X)
        return out

    def transform_one(self, x: Any) -> np.ndarray:
        """The lifted state of one state ``x``, shape ``(5,)`` -> ``(N,)``: ``transform(x[None])[0]``.

        Raises:
            DataError, NotFittedError: as ``transform``.
        """
        return self.transform(np.reshape(np.asarray(x, dtype=float), (1, -1)))[0]

    def fit_transform(self, X: Any, y: Any = None) -> np.ndarray:
        """``fit(X).transform(X)``."""
        return self.fit(X).transform(X)

    def is_fitted(self) -> bool:
        """Whether ``transform`` may be called (always, for dictionaries that learn nothing)."""
        return not self.needs_fit or all(v is not None for v in self._learned().values())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``name``, ``params``, ``learned`` (arrays as nested lists; empty if nothing is
        learned or not fitted yet) and ``feature_names``. ``dictionary_from_dict`` rebuilds it exactly."""
        learned = {k: v.tolist() for k, v in self._learned().items() if v is not None}
        return {"name": self.name, "params": self.params(), "learned": learned, "feature_names": self.feature_names}

    def __getstate__(self) -> dict[str, Any]:
        # Compiled (lambdified) functions are cached on the instance and do not pickle; they are rebuilt.
        cached: set[str] = set()
        for cls in type(self).__mro__:
            cached |= {k for k, v in vars(cls).items() if isinstance(v, functools.cached_property)}
        return {k: v for k, v in self.__dict__.items() if k not in cached}

    def __add__(self, other: object) -> Sum:
        if not isinstance(other, Dictionary):
            return NotImplemented
        return Sum(parts=(*_parts(self), *_parts(other)))

    def set_learned(self, learned: Mapping[str, Any]) -> None:
        """Restore what ``fit`` learned, as ``to_dict()["learned"]`` holds it (a model file's dictionary).

        Raises:
            DataError: arrays that this dictionary does not learn, or of the wrong shape.
        """
        self._set_learned(learned)

    # What subclasses provide.
    def _extra_names(self) -> list[str]:
        return []

    def _extras(self, X: np.ndarray) -> np.ndarray:
        return np.empty((X.shape[0], 0))

    def _fit(self, X: np.ndarray) -> None:
        pass

    def _learned(self) -> dict[str, np.ndarray | None]:
        return {}

    def _set_learned(self, learned: Mapping[str, Any]) -> None:
        if learned:
            raise DataError(f"dictionary {self.name!r} learns nothing, got learned arrays {sorted(learned)}")


def _parts(dictionary: Dictionary) -> tuple[Dictionary, ...]:
    return dictionary.parts if isinstance(dictionary, Sum) else (dictionary,)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Sum(Dictionary):
    """Dictionaries composed with ``+``: the state once, then each part's features not already there.

    A part equal to an earlier one (same kind and settings) is dropped; two parts of the same kind with
    different settings, or parts with different wheelbases, are refused: their features would share names
    but differ. Features of different parts with the same name are the same function and kept once.
    ``fit`` fits every part in place.

    Attributes:
        parts: the dictionaries, in order; nested sums are flattened.

    Raises:
        ConfigError: no parts, a part that is not a dictionary, or the conflicts above.
    """

    name = "sum"
    parts: tuple[Dictionary, ...] = ()

    def __post_init__(self) -> None:
        parts: list[Dictionary] = []
        for part in (p for given in self.parts for p in _parts(given)):
            if not isinstance(part, Dictionary):
                raise ConfigError(f"'parts' must be dictionaries, got {type(part).__name__}")
            same = [p for p in parts if p.name == part.name]
            if same and same[0].params() != part.params():
                raise ConfigError(
                    f"cannot add two {part.name!r} dictionaries with different settings "
                    f"({same[0].params()} and {part.params()}): their features would share names"
                )
            if not same:
                parts.append(part)
        if not parts:
            raise ConfigError("'parts' must hold at least one dictionary")
        wheelbases = {p.params()["wheelbase"] for p in parts if "wheelbase" in p.params()}
        if len(wheelbases) > 1:
            raise ConfigError(f"parts have different 'wheelbase' values {sorted(wheelbases)}; use one wheelbase")
        object.__setattr__(self, "parts", tuple(parts))

    @functools.cached_property
    def _selection(self) -> list[tuple[list[int], list[str]]]:
        seen = set(STATE_NAMES)
        selection = []
        for part in self.parts:
            names = part.feature_names[N_STATE:]
            keep = [k for k, name in enumerate(names) if not (name in seen or seen.add(name))]
            selection.append((keep, [names[k] for k in keep]))
        return selection

    def _extra_names(self) -> list[str]:
        return [name for _, names in self._selection for name in names]

    def is_fitted(self) -> bool:
        return all(p.is_fitted() for p in self.parts)

    def _fit(self, X: np.ndarray) -> None:
        for part in self.parts:
            part._fit(X)

    def _extras(self, X: np.ndarray) -> np.ndarray:
        columns = [p._extras(X)[:, keep] for p, (keep, _) in zip(self.parts, self._selection, strict=True)]
        return np.concatenate(columns, axis=1)

    def params(self) -> dict[str, Any]:
        return {}

    def to_dict(self) -> dict[str, Any]:
        """``{"name": "sum", "parts": [each part's to_dict()], "feature_names": [...]}``."""
        return {"name": self.name, "parts": [p.to_dict() for p in self.parts], "feature_names": self.feature_names}

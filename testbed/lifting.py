"""Lifting dictionaries Psi: the observables EDMD fits a linear model in (DESIGN.md §6, paper eqs. 7-10, 17).

Every dictionary maps states X = (x, y, theta, v, delta), shape ``(n, 5)``, ``[m, m, rad, m/s, rad]``
(theta unwrapped), to lifted states z = Psi(X), shape ``(n, N)``, whose first five columns are X itself, so
the output matrix C of the lifted model is a selection; its own features follow. Dictionaries follow the
scikit-learn estimator contract: the constructor stores (frozen, validated) settings, ``fit(X)`` returns
``self`` and sets the learned attributes (ending in ``_``; only ``rbf`` learns anything), ``transform``
before a needed ``fit`` raises ``NotFittedError``. ``feature_names`` names every column; names of
closed-form features are sympy expressions (``"v*cos(theta)"``, with ``L`` the wheelbase), so the same
name means the same function. ``a + b`` composes: the state once, then a's features, then b's not already
there. ``to_dict`` / ``dictionary_from_dict`` round-trip a dictionary, learned arrays included, through JSON.

Registered (``DICTIONARIES``; ``make_dictionary(name, **params)``; ``describe_dictionaries`` lists them):

- ``identity``: the state only (plain DMDc).
- ``lie``: the candidates ``lie.derive`` finds for the Ackermann car (the corrected derivation of
  DESIGN.md §6): cos(theta), sin(theta), tan(delta)/L, 1/(L*cos(delta)**2), sin(theta)/(L*cos(delta)**2),
  cos(theta)/(L*cos(delta)**2), v*cos(theta), v*sin(theta), v*tan(delta)/L (14 columns with the state).
- ``lie-paper``: eq. (17) as printed, with cos^2(theta) guarded: v*cos(theta), v*sin(theta), tan(delta)/L,
  1/(L*Max(eps, cos(theta)**2)), sin(theta)/(L*Max(eps, cos(theta)**2)),
  -cos(theta)/(L*Max(eps, cos(theta)**2)) (11 columns).
- ``dubins``: the Dubins-car set of Joglekar et al. (2023): 1, cos(theta), sin(theta), v*cos(theta),
  v*sin(theta), y*cos(theta), x*cos(theta), y*sin(theta), x*sin(theta) (14 columns).
- ``poly``: every monomial of the state of degree 0 (optional) and 2..``degree``.
- ``rbf``: thin-plate splines r^2 log r about ``n_centers`` seeded centres picked from the data.

Theta is unwrapped (it grows by 2 pi a lap): trigonometric features are periodic in it, but ``poly`` and
``rbf`` see the raw angle, so laps the data did not cover lift to values it never showed.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Self

import numpy as np
import sympy as sp

from testbed import lie, vehicle
from testbed.config import from_mapping, settable_fields
from testbed.errors import ConfigError, DataError, NotFittedError

STATE_NAMES = ("x", "y", "theta", "v", "delta")
"""Columns of the state X every dictionary lifts (and returns first)."""
STATE_UNITS = ("m", "m", "rad", "m/s", "rad")
"""Units of ``STATE_NAMES``."""
N_STATE = len(STATE_NAMES)
_STATE_SYMBOLS = (lie.X, lie.Y, lie.THETA, lie.V, lie.DELTA)
EPS = sp.Symbol("eps", positive=True)
"""The guard symbol of ``lie-paper``."""


def _check_state(X: Any, what: str = "X") -> np.ndarray:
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


def _check(name: str, ok: bool, expected: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{name!r} must be {expected}, got {value!r}")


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
        self._fit(_check_state(X))
        return self

    def transform(self, X: Any) -> np.ndarray:
        """The lifted states z = Psi(X), shape ``(n, N)``; ``z[:, :5]`` equals ``X``.

        Args:
            X: states, shape ``(n, 5)``, ``[m, m, rad, m/s, rad]``; not modified.

        Raises:
            DataError: ``X`` of the wrong shape or not finite.
            NotFittedError: the dictionary learns from data and ``fit`` was not called.
        """
        X = _check_state(X)
        if not self.is_fitted():
            raise NotFittedError(f"the {self.name!r} dictionary is not fitted; call fit(X) before transform")
        out = np.empty((X.shape[0], self.n_features))
        out[:, :N_STATE] = X
        out[:, N_STATE:] = self._extras(X)
        return out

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


@dataclasses.dataclass(frozen=True, kw_only=True)
class Identity(Dictionary):
    """The state only, N = 5 (plain DMDc)."""

    name = "identity"


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Expressions(Dictionary):
    """Features given as sympy expressions in the state symbols and parameters, compiled to numpy."""

    def _expressions(self) -> list[sp.Expr]:
        raise NotImplementedError

    def _parameters(self) -> dict[sp.Symbol, float]:
        return {}

    @functools.cached_property
    def _compiled(self) -> tuple[list[str], Callable[[np.ndarray], np.ndarray]]:
        exprs = self._expressions()
        return [str(e) for e in exprs], lie.compile_functions(exprs, _STATE_SYMBOLS, self._parameters())

    def _extra_names(self) -> list[str]:
        return list(self._compiled[0])

    def _extras(self, X: np.ndarray) -> np.ndarray:
        return self._compiled[1](X)


@dataclasses.dataclass(frozen=True, kw_only=True)
class _CarExpressions(_Expressions):
    """Expressions in the car's wheelbase L (a setting, in m)."""

    wheelbase: float = vehicle.WHEELBASE_M

    def __post_init__(self) -> None:
        _check(
            "wheelbase", math.isfinite(self.wheelbase) and self.wheelbase > 0, "a positive length in m", self.wheelbase
        )

    def _parameters(self) -> dict[sp.Symbol, float]:
        return {lie.L: self.wheelbase}


@functools.cache
def _car_candidates() -> tuple[lie.Candidate, ...]:
    """The Ackermann car's derivation (symbolic in L), derived once per process: it takes about 0.5 s."""
    return lie.derive(lie.ackermann_car()).candidates


@dataclasses.dataclass(frozen=True, kw_only=True)
class LieFeatures(_CarExpressions):
    """Candidates of the corrected Lie-bracket derivation of the Ackermann car (DESIGN.md §6), N = 14.

    ``lie.derive(lie.ackermann_car())`` gives g1 = (0, 0, 0, 1), g2 = (cos theta, sin theta, tan(delta)/L,
    0), g3 = [g1, g2] = (0, 0, 1/(L cos^2 delta), 0), g4 = [g2, g3] = (sin theta, -cos theta, 0, 0) /
    (L cos^2 delta). The features are their distinct non-constant components up to sign and constant
    factor, then v times g2's non-zero components (the velocities x', y', theta'):
    cos(theta), sin(theta), tan(delta)/L, 1/(L*cos(delta)**2), sin(theta)/(L*cos(delta)**2),
    cos(theta)/(L*cos(delta)**2), v*cos(theta), v*sin(theta), v*tan(delta)/L.
    Finite for |delta| < pi/2 (the car steers at most 0.5236 rad).

    Attributes:
        wheelbase: L, m, > 0.
    """

    name = "lie"

    def _expressions(self) -> list[sp.Expr]:
        return [c.expression for c in _car_candidates()]


@dataclasses.dataclass(frozen=True, kw_only=True)
class LiePaper(_CarExpressions):
    """The paper's eq. (17) as printed, cos^2(theta) guarded by ``eps``, N = 11.

    Eq. (17) is [x, y, v, delta, v cos theta, v sin theta, tan(delta)/l, 1/(l cos^2 theta),
    sin theta/(l cos^2 theta), -cos theta/(l cos^2 theta)]; with the state first (theta added) the features
    are v*cos(theta), v*sin(theta), tan(delta)/L, 1/(L*Max(eps, cos(theta)**2)),
    sin(theta)/(L*Max(eps, cos(theta)**2)), -cos(theta)/(L*Max(eps, cos(theta)**2)).
    The printed features are infinite at theta = pi/2 + k pi, which every turning maneuver crosses; the
    guard replaces cos^2(theta) by max(cos^2(theta), eps). With the default eps = 0.01 it acts only within
    asin(0.1) = 0.100 rad (5.7 deg) of those headings, and everywhere |1/(L max)| <= 1/(L eps) = 707,
    |sin/(L max)| <= 1/(L eps) = 707 and |cos/(L max)| <= 1/(L sqrt(eps)) = 70.7 (L = 0.1415 m). The
    smallest eps keeping 1/(L eps) <= 1e3 is 0.0071; 0.01 is the round value above it. The guarded
    features are continuous (not smooth) in theta.

    Attributes:
        wheelbase: L, m, > 0.
        eps: the floor of cos^2(theta), in (0, 1].
    """

    name = "lie-paper"
    eps: float = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        _check("eps", math.isfinite(self.eps) and 0 < self.eps <= 1, "in (0, 1]", self.eps)

    def _expressions(self) -> list[sp.Expr]:
        theta, delta, v, length = lie.THETA, lie.DELTA, lie.V, lie.L
        guarded = length * sp.Max(sp.cos(theta) ** 2, EPS)
        return [
            v * sp.cos(theta),
            v * sp.sin(theta),
            sp.tan(delta) / length,
            1 / guarded,
            sp.sin(theta) / guarded,
            -sp.cos(theta) / guarded,
        ]

    def _parameters(self) -> dict[sp.Symbol, float]:
        return {**super()._parameters(), EPS: self.eps}


@dataclasses.dataclass(frozen=True, kw_only=True)
class LieTower(_CarExpressions):
    """The Lie-bracket features closed one step further under the car's own flow, N = 17.

    ``lie`` holds the velocities v cos(theta), v sin(theta) and the yaw rate w = v tan(delta)/L, but their
    time derivatives are not linear in those features: d/dt (v cos theta) = v' cos theta - w v sin theta,
    and so on. This dictionary adds the products the derivatives need, to second order in w:
    w*v*cos(theta), w*v*sin(theta), w**2*v*cos(theta), w**2*v*sin(theta) (the rotation of the velocity),
    and tan(delta)/L*cos(theta), tan(delta)/L*sin(theta) (the curvature vector), after cos(theta),
    sin(theta), tan(delta)/L, w, v*cos(theta), v*sin(theta).

    Attributes:
        wheelbase: L, m, > 0.
    """

    name = "lie-tower"

    def _expressions(self) -> list[sp.Expr]:
        theta, delta, v, length = lie.THETA, lie.DELTA, lie.V, lie.L
        c, s, kappa = sp.cos(theta), sp.sin(theta), sp.tan(delta) / length
        w = v * kappa
        return [c, s, kappa, w, v * c, v * s, w * v * c, w * v * s, w**2 * v * c, w**2 * v * s, kappa * c, kappa * s]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Dubins(_Expressions):
    """The Dubins-car set of Joglekar et al. (2023), N = 14.

    [1, x, y, v, theta, cos theta, sin theta, v cos theta, v sin theta, y cos theta, x cos theta,
    y sin theta, x sin theta], with the state first: 1, cos(theta), sin(theta), v*cos(theta),
    v*sin(theta), y*cos(theta), x*cos(theta), y*sin(theta), x*sin(theta) after (x, y, theta, v, delta).
    """

    name = "dubins"

    def _expressions(self) -> list[sp.Expr]:
        x, y, theta, v = lie.X, lie.Y, lie.THETA, lie.V
        c, s = sp.cos(theta), sp.sin(theta)
        return [sp.Integer(1), c, s, v * c, v * s, y * c, x * c, y * s, x * s]


_MAX_DEGREE = 8


@dataclasses.dataclass(frozen=True, kw_only=True)
class Poly(Dictionary):
    """All monomials of the state up to ``degree``: N = C(5 + degree, degree) with the bias.

    After the state (degree 1): the constant 1 (if ``include_bias``), then degrees 2..``degree`` in graded
    order (``"x**2"``, ``"x*y"``, ..., ``"delta**2"``, ``"x**3"``, ...).

    Theta enters raw (unwrapped), so powers of it grow with the laps driven.

    Attributes:
        degree: the highest degree, 1..8 (1: the state and the bias only).
        include_bias: whether the constant 1 is a feature.
    """

    name = "poly"
    degree: int = 2
    include_bias: bool = True

    def __post_init__(self) -> None:
        ok = isinstance(self.degree, int) and 1 <= self.degree <= _MAX_DEGREE
        _check("degree", ok, f"an integer in 1..{_MAX_DEGREE}", self.degree)

    @functools.cached_property
    def _monomials(self) -> list[tuple[int, ...]]:
        return [
            m for d in range(2, self.degree + 1) for m in itertools.combinations_with_replacement(range(N_STATE), d)
        ]

    def _extra_names(self) -> list[str]:
        names = ["1"] if self.include_bias else []
        for monomial in self._monomials:
            powers = [(STATE_NAMES[i], monomial.count(i)) for i in sorted(set(monomial))]
            names.append("*".join(name if p == 1 else f"{name}**{p}" for name, p in powers))
        return names

    def _extras(self, X: np.ndarray) -> np.ndarray:
        columns = [np.ones(X.shape[0])] if self.include_bias else []
        columns += [np.prod(X[:, list(m)], axis=1) for m in self._monomials]
        return np.column_stack(columns) if columns else np.empty((X.shape[0], 0))


@dataclasses.dataclass(frozen=True, kw_only=True)
class Rbf(Dictionary):
    """Thin-plate splines phi(r) = r^2 log r about centres picked from the data, on the standardized state.

    ``fit`` standardizes with the data's mean and standard deviation per column (a constant column gets
    scale 1) and picks ``n_centers`` distinct states at random (``numpy.random.default_rng(seed)``) as
    centres; feature i is phi(|z - c_i|) with z = (X - mean_) / scale_ (phi(0) = 0). Theta enters raw.

    Attributes:
        n_centers: number of centres, 1..10000.
        seed: seed of the centre choice, >= 0.
        centers_: the centres in standardized coordinates, shape ``(n_centers, 5)``, after ``fit``.
        mean_: per-column mean of the data, shape ``(5,)``, ``[m, m, rad, m/s, rad]``, after ``fit``.
        scale_: per-column standard deviation of the data, shape ``(5,)``, same units, after ``fit``.
    """

    name = "rbf"
    needs_fit = True
    n_centers: int = 20
    seed: int = 0
    centers_: np.ndarray | None = dataclasses.field(default=None, init=False, compare=False, repr=False)
    mean_: np.ndarray | None = dataclasses.field(default=None, init=False, compare=False, repr=False)
    scale_: np.ndarray | None = dataclasses.field(default=None, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        _check(
            "n_centers", isinstance(self.n_centers, int) and 1 <= self.n_centers <= 10000, "in 1..10000", self.n_centers
        )
        _check("seed", isinstance(self.seed, int) and self.seed >= 0, "an integer >= 0", self.seed)

    def _extra_names(self) -> list[str]:
        return [f"tps_{i}" for i in range(self.n_centers)]

    def _fit(self, X: np.ndarray) -> None:
        distinct = np.unique(X, axis=0)
        if len(distinct) < self.n_centers:
            raise DataError(
                f"rbf: 'n_centers' is {self.n_centers} but X has only {len(distinct)} distinct states; "
                "pass more data or fewer centres"
            )
        mean = X.mean(axis=0)
        scale = X.std(axis=0)
        scale[scale == 0] = 1.0
        chosen = np.random.default_rng(self.seed).choice(len(distinct), size=self.n_centers, replace=False)
        self._store(centers_=(distinct[chosen] - mean) / scale, mean_=mean, scale_=scale)

    def _store(self, **arrays: np.ndarray) -> None:
        for key, value in arrays.items():
            value = np.array(value, dtype=float)
            value.flags.writeable = False
            object.__setattr__(self, key, value)

    def _extras(self, X: np.ndarray) -> np.ndarray:
        z = (X - self.mean_) / self.scale_
        c = self.centers_
        # |z - c|^2 expanded: memory (n, n_centers), not (n, n_centers, 5); rounding can make it slightly < 0.
        r2 = np.maximum((z**2).sum(axis=1)[:, None] + (c**2).sum(axis=1)[None, :] - 2.0 * z @ c.T, 0.0)
        log = np.log(r2, out=np.zeros_like(r2), where=r2 > 0)
        return 0.5 * r2 * log  # r^2 log r = r^2 log(r^2) / 2

    def _learned(self) -> dict[str, np.ndarray | None]:
        return {"centers_": self.centers_, "mean_": self.mean_, "scale_": self.scale_}

    def _set_learned(self, learned: Mapping[str, Any]) -> None:
        if not learned:
            return
        shapes = {"centers_": (self.n_centers, N_STATE), "mean_": (N_STATE,), "scale_": (N_STATE,)}
        if set(learned) != set(shapes):
            raise DataError(f"rbf: learned arrays must be {sorted(shapes)}, got {sorted(learned)}")
        arrays = {}
        for key, shape in shapes.items():
            try:
                arrays[key] = np.array(learned[key], dtype=float)
            except (TypeError, ValueError):
                raise DataError(f"rbf: learned {key!r} must be a numeric array of shape {shape}") from None
            if arrays[key].shape != shape or not np.isfinite(arrays[key]).all():
                raise DataError(f"rbf: learned {key!r} must be finite, shape {shape}, got shape {arrays[key].shape}")
        if (arrays["scale_"] <= 0).any():
            raise DataError("rbf: learned 'scale_' must be positive")
        self._store(**arrays)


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


DICTIONARIES: Mapping[str, type[Dictionary]] = {
    cls.name: cls for cls in (Identity, LieFeatures, LiePaper, LieTower, Dubins, Poly, Rbf)
}
"""Every registered dictionary by name."""


def make_dictionary(name: str, **params: Any) -> Dictionary:
    """The dictionary ``name`` with ``params`` (strings are converted, as given on the command line).

    Raises:
        ConfigError: unknown name (the valid ones listed), unknown parameter (the valid ones listed),
            wrong type or out of range (the message names the parameter).
    """
    if name not in DICTIONARIES:
        raise ConfigError(f"unknown lifting dictionary {name!r}; valid dictionaries: {', '.join(DICTIONARIES)}")
    return from_mapping(DICTIONARIES[name], params, f"lifting {name!r}")


def describe_dictionaries() -> list[dict[str, Any]]:
    """Each registered dictionary: ``name``, ``summary`` (its docstring's first line), ``parameters``
    (``{name: {"type", "default"}}``), and at the defaults ``n_features`` and ``feature_names``."""
    described = []
    for name, cls in DICTIONARIES.items():
        defaults = cls()
        fields = settable_fields(cls)
        described.append(
            {
                "name": name,
                "summary": (cls.__doc__ or "").strip().splitlines()[0],
                "parameters": {k: {"type": t.__name__, "default": getattr(defaults, k)} for k, t in fields.items()},
                "needs_fit": cls.needs_fit,
                "n_features": defaults.n_features,
                "feature_names": defaults.feature_names,
            }
        )
    return described


def dictionary_from_dict(data: Mapping[str, Any]) -> Dictionary:
    """Rebuild a dictionary from ``Dictionary.to_dict()`` (e.g. a model file's JSON meta).

    Raises:
        DataError: not a mapping, unknown name, bad parameters, learned arrays of the wrong shape, or
            feature names that differ from what this version of the package computes.
    """
    if not isinstance(data, Mapping) or not isinstance(data.get("name"), str):
        raise DataError(f"lifting dictionary must be a mapping with a 'name' string, got {data!r:.80}")
    name = data["name"]
    if name == Sum.name:
        parts = data.get("parts")
        if not isinstance(parts, list) or not parts:
            raise DataError("lifting 'sum': 'parts' must be a non-empty list of dictionaries")
        try:
            dictionary: Dictionary = Sum(parts=tuple(dictionary_from_dict(p) for p in parts))
        except ConfigError as error:
            raise DataError(f"lifting 'sum': {error}") from None
    else:
        params = data.get("params", {})
        learned = data.get("learned", {})
        if not isinstance(params, Mapping) or not isinstance(learned, Mapping):
            raise DataError(f"lifting {name!r}: 'params' and 'learned' must be mappings")
        try:
            dictionary = make_dictionary(name, **params)
        except ConfigError as error:
            raise DataError(f"lifting dictionary in file: {error}") from None
        dictionary._set_learned(learned)
    names = data.get("feature_names")
    if names is not None and list(names) != dictionary.feature_names:
        raise DataError(
            f"lifting {name!r}: the saved feature names differ from this package's "
            f"({len(names)} saved, {dictionary.n_features} now); refit the model"
        )
    return dictionary

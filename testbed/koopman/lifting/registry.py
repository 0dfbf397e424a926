"""Lifting dictionaries Psi: the observables EDMD fits a linear model in (docs/design.md §6, paper eqs. 7-10, 17).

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
  docs/design.md §6): cos(theta), sin(theta), tan(delta)/L, 1/(L*cos(delta)**2), sin(theta)/(L*cos(delta)**2),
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

Wrappers change a dictionary's lift in its structure, and compose by name (``WRAPPERS``; ``describe_wrappers``):

- ``no-raw-theta``: the lift without the raw heading column (``testbed.koopman.lifting.heading``): theta enters
  only through cos(theta) and sin(theta); the dictionary must have both.
- ``lateral``: the lift of (x, y, theta, v, delta, omega, vy), the yaw rate and the lateral velocity as well
  (``testbed.koopman.lifting.lateral``); a model on it fits only on runs with a ``vy`` column.

The grammar of a lifting name is ``BASE[+WRAPPER]...``: ``BASE`` a registered dictionary, each ``WRAPPER`` at
most once and in any order (``lie+lateral``, ``lie+no-raw-theta+lateral``). The wrappers apply in the order of
``WRAPPERS`` (they commute: no-raw-theta drops a column of the dictionary's part, lateral appends its own), and
the lift's ``name`` lists them in that order, so one lift has one name. ``make_dictionary``'s parameters are the
base dictionary's. A sum of dictionaries (``a + b``) has no name to parse; it is built in Python.

This module holds the registry; the base class and ``Sum`` live in ``testbed.koopman.lifting.base``, the
dictionaries in ``testbed.koopman.lifting.dictionaries``, the wrappers' base in ``testbed.koopman.lifting.wrapper``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from testbed.config import from_mapping, settable_fields, type_name
from testbed.errors import ConfigError, DataError
from testbed.koopman.lifting.base import Dictionary, Sum
from testbed.koopman.lifting.dictionaries import Dubins, Identity, LieFeatures, LiePaper, LieTower, Poly, Rbf
from testbed.koopman.lifting.heading import WithoutRawTheta
from testbed.koopman.lifting.lateral import WithLateral
from testbed.koopman.lifting.wrapper import Wrapper, dictionary_name

DICTIONARIES: Mapping[str, type[Dictionary]] = {
    cls.name: cls for cls in (Identity, LieFeatures, LiePaper, LieTower, Dubins, Poly, Rbf)
}
"""Every registered dictionary by name."""


WRAPPERS: Mapping[str, type[Wrapper]] = {cls.part: cls for cls in (WithoutRawTheta, WithLateral)}
"""Every wrapper by its part of a composed name, in the order they apply."""


def parse_lifting(name: str) -> tuple[str, tuple[str, ...]]:
    """The base dictionary of the lifting name ``name`` (``BASE[+WRAPPER]...``) and its wrappers, in ``WRAPPERS``
    order.

    Raises:
        ConfigError: an unknown base or wrapper (the valid ones listed), or a wrapper given twice.
    """
    if not isinstance(name, str):
        raise ConfigError(f"a lifting name must be a string like 'lie' or 'lie+lateral', got {name!r}")
    base, *parts = name.split("+")
    if base not in DICTIONARIES:
        raise ConfigError(
            f"unknown lifting dictionary {base!r}; valid dictionaries: {', '.join(DICTIONARIES)} "
            f"(each may be wrapped: NAME+{'+'.join(WRAPPERS)})"
        )
    for part in parts:
        if part not in WRAPPERS:
            raise ConfigError(
                f"lifting {name!r}: unknown wrapper {part!r}; valid wrappers: {', '.join(WRAPPERS)} "
                "(written NAME+WRAPPER+..., each at most once; a sum of dictionaries, a + b, is built in Python)"
            )
        if parts.count(part) > 1:
            raise ConfigError(f"lifting {name!r}: the wrapper {part!r} is given twice; each applies at most once")
    return base, tuple(part for part in WRAPPERS if part in parts)


def make_dictionary(name: str, **params: Any) -> Dictionary | Wrapper:
    """The lifting ``name`` (``BASE[+WRAPPER]...``, module docstring): the base dictionary with ``params`` (strings
    are converted, as given on the command line), wrapped by each wrapper in ``WRAPPERS`` order.

    Raises:
        ConfigError: unknown dictionary or wrapper (the valid ones listed), a wrapper given twice, unknown
            parameter (the valid ones listed), wrong type or out of range (the message names the parameter), a
            wrapper the dictionary cannot take (``no-raw-theta`` without cos(theta) and sin(theta) features).
    """
    base, parts = parse_lifting(name)
    dictionary: Any = from_mapping(DICTIONARIES[base], params, f"lifting {base!r}")
    for part in parts:
        dictionary = WRAPPERS[part](dictionary)
    return dictionary


def dictionary_parameters(name: str) -> tuple[str, ...]:
    """The parameters ``make_dictionary(name, ...)`` takes: its base dictionary's.

    Raises:
        ConfigError: as ``parse_lifting``.
    """
    return tuple(settable_fields(DICTIONARIES[parse_lifting(name)[0]]))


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
                "parameters": {k: {"type": type_name(t), "default": getattr(defaults, k)} for k, t in fields.items()},
                "needs_fit": cls.needs_fit,
                "n_features": defaults.n_features,
                "feature_names": defaults.feature_names,
            }
        )
    return described


def describe_wrappers() -> list[dict[str, Any]]:
    """Each wrapper: ``name`` (its part of a composed name), ``summary`` (its docstring's first sentence), and what
    it makes of ``lie``: ``example`` (the composed name), ``n_features`` and ``feature_names``."""
    described = []
    for part, cls in WRAPPERS.items():
        example = cls(LieFeatures())
        described.append(
            {
                "name": part,
                "summary": " ".join((cls.__doc__ or "").split("\n\n")[0].split()),
                "example": example.name,
                "n_features": example.n_features,
                "feature_names": example.feature_names,
            }
        )
    return described


def dictionary_from_dict(data: Mapping[str, Any]) -> Dictionary | Wrapper:
    """Rebuild a dictionary (or a wrapper of one) from its ``to_dict()`` (e.g. a model file's JSON meta).

    Raises:
        DataError: not a mapping, unknown name, bad parameters, learned arrays of the wrong shape, a wrapper
            whose ``wraps`` is missing or named otherwise, or feature names that differ from what this version of
            the package computes.
    """
    if not isinstance(data, Mapping) or not isinstance(data.get("name"), str):
        raise DataError(f"lifting dictionary must be a mapping with a 'name' string, got {data!r:.80}")
    name = data["name"]
    dictionary: Any
    if "+" in name:
        inner, _, part = name.rpartition("+")
        wrapped = data.get("wraps")
        if part not in WRAPPERS or not isinstance(wrapped, Mapping):
            raise DataError(
                f"lifting {name!r}: a wrapper needs a known part ({', '.join(WRAPPERS)}) and 'wraps', the wrapped "
                "dictionary"
            )
        base = dictionary_from_dict(wrapped)
        if dictionary_name(base) != inner:
            raise DataError(f"lifting {name!r}: 'wraps' holds {dictionary_name(base)!r}, expected {inner!r}")
        try:
            dictionary = WRAPPERS[part](base)
        except ConfigError as error:
            raise DataError(f"lifting {name!r}: {error}") from None
    elif name == Sum.name:
        parts = data.get("parts")
        if not isinstance(parts, list) or not parts:
            raise DataError("lifting 'sum': 'parts' must be a non-empty list of dictionaries")
        try:
            dictionary = Sum(parts=tuple(dictionary_from_dict(p) for p in parts))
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
        dictionary.set_learned(learned)
    names = data.get("feature_names")
    if names is not None and list(names) != dictionary.feature_names:
        raise DataError(
            f"lifting {name!r}: the saved feature names differ from this package's "
            f"({len(names)} saved, {dictionary.n_features} now); refit the model"
        )
    return dictionary

"""The base of the dictionary wrappers: a dictionary's lift changed in its structure, named ``BASE+PART``.

A wrapper holds a dictionary (or another wrapper of one) and changes what its lift is: ``WithoutRawTheta``
(``testbed.koopman.lifting.heading``, part ``no-raw-theta``) drops the raw heading column, ``WithLateral``
(``testbed.koopman.lifting.lateral``, part ``lateral``) lifts the yaw rate and the lateral velocity as well.
``fit`` fits the wrapped dictionary in place; ``to_dict`` names the composition (``lie+no-raw-theta+lateral``)
and holds the wrapped dictionary's ``to_dict`` under ``wraps``. The registry
(``testbed.koopman.lifting.registry``) builds wrappers from composed names.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Self

import numpy as np


def dictionary_name(dictionary: Any) -> str:
    """A dictionary's (or wrapper's) name: its ``name``, else its ``to_dict()``'s, else its type's."""
    name = getattr(dictionary, "name", None)
    if isinstance(name, str) and name:
        return name
    return str(dictionary.to_dict().get("name", type(dictionary).__name__))


@dataclasses.dataclass(frozen=True)
class Wrapper:
    """A fitted or unfitted dictionary ``base`` whose lift a subclass changes (``feature_names``, ``transform``).

    Attributes:
        base: the wrapped dictionary (or a wrapper of one).
    """

    part: ClassVar[str] = ""
    """The wrapper's part of a composed name (``lie+<part>``)."""

    base: Any

    @property
    def name(self) -> str:
        """The composed name: the wrapped one's, ``+``, ``part``."""
        return f"{dictionary_name(self.base)}+{self.part}"

    @property
    def feature_names(self) -> list[str]:
        raise NotImplementedError

    @property
    def n_features(self) -> int:
        """N, the number of columns of ``transform``'s output."""
        return len(self.feature_names)

    def fit(self, X: Any, y: Any = None) -> Self:
        """Fit the wrapped dictionary (in place) on states ``X``, shape ``(n, 5)``; ``y`` is ignored."""
        self.base.fit(X)
        return self

    def transform(self, X: Any) -> np.ndarray:
        raise NotImplementedError

    def transform_one(self, x: Any) -> np.ndarray:
        """The lift of one state, ``transform(x[None])[0]``."""
        return self.transform(np.reshape(np.asarray(x, dtype=np.float64), (1, -1)))[0]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``name`` (composed), ``wraps`` (the wrapped one's ``to_dict()``) and ``feature_names``."""
        return {"name": self.name, "wraps": self.base.to_dict(), "feature_names": self.feature_names}

    def base_one(self, x: np.ndarray) -> np.ndarray:
        """The wrapped dictionary's lift of one state ``x`` (its ``transform_one`` where it has one)."""
        one = getattr(self.base, "transform_one", None)
        lifted = one(x) if one is not None else self.base.transform(np.reshape(x, (1, -1)))[0]
        return np.asarray(lifted, dtype=np.float64)


def unwrap(dictionary: Any) -> tuple[Any, tuple[str, ...]]:
    """The dictionary under every wrapper of ``dictionary``, and the wrappers' parts, innermost first."""
    parts: list[str] = []
    while isinstance(dictionary, Wrapper):
        parts.append(dictionary.part)
        dictionary = dictionary.base
    return dictionary, tuple(reversed(parts))

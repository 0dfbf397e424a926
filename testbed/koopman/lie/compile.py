"""Sympy expressions compiled to fast numeric code: vectorized numpy, and plain floats for one row."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import sympy as sp

from testbed.errors import ConfigError


def compile_functions(
    expressions: Sequence[sp.Expr], symbols: Sequence[sp.Symbol], parameters: Mapping[sp.Symbol, float] | None = None
) -> Callable[[np.ndarray], np.ndarray]:
    """Expressions as vectorized numpy code (``sympy.lambdify``, common subexpressions shared).

    Args:
        expressions: ``k`` expressions in ``symbols`` and the keys of ``parameters``.
        symbols: the ``m`` symbols, in the column order of the argument.
        parameters: the value of each other free symbol, bound at compile time.

    Returns:
        ``f(values)``: ``values`` shape ``(rows, m)`` -> shape ``(rows, k)``, float64; constant expressions
        are broadcast over the rows. One row is evaluated on floats with ``math`` (the path of a
        controller's per-step lift, without numpy's per-call overhead), which may differ from the numpy
        path in the last bit; ``f.one(point)`` is that evaluation, a list of ``m`` floats in and of ``k``
        floats out.

    Raises:
        ConfigError: an expression has a free symbol that is neither in ``symbols`` nor in ``parameters``.
    """
    parameters = dict(parameters or {})
    symbols = tuple(symbols)
    exprs = [sp.sympify(e) for e in expressions]
    free = set().union(*(e.free_symbols for e in exprs)) if exprs else set()
    unknown = free - set(symbols) - set(parameters)
    if unknown:
        raise ConfigError(f"expressions use unbound symbols {sorted(map(str, unknown))}; pass their values")
    names = tuple(parameters)
    function = sp.lambdify(symbols + names, exprs, modules="numpy", cse=True)
    scalar = sp.lambdify(symbols + names, exprs, modules="math", cse=True)  # one row, on floats
    values = tuple(float(parameters[p]) for p in names)
    m = len(symbols)

    def one(row: Sequence[float]) -> list[float]:
        """The expressions at one point given as ``m`` floats; ArithmeticError or ValueError where
        ``math`` raises (a pole, a logarithm of a negative number) and numpy would return inf or nan."""
        return list(scalar(*row, *values)) if exprs else []

    def evaluate(points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != m:
            raise ConfigError(f"values must have shape (rows, {m}), got {points.shape}")
        rows = points.shape[0]
        if rows == 1 and exprs:  # a controller's step: plain floats, no array per subexpression
            try:
                return np.array([one(points[0].tolist())], dtype=float)
            except (ArithmeticError, ValueError):
                pass
        out = np.empty((rows, len(exprs)))
        if exprs:
            for k, column in enumerate(function(*points.T, *values)):
                out[:, k] = column
        return out

    evaluate.one = one  # type: ignore[attr-defined]
    return evaluate

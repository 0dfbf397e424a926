"""The streaming least squares of ``KoopmanEDMDc.fit`` (paper eq. 9-10) and the record of its ridge CV.

The rows [z_k, u_k, z_k+1 (, x_k)] of the pairs are lifted a chunk at a time and folded into a running R
factor (TSQR: ``Accumulator``, ``_r_factor``), so memory does not grow with the number of samples and the
normal equations are never formed. ``_solve`` takes [A B] from R with the ridge acting on columns scaled
to unit RMS, maps it back to unscaled features, and takes C from eq. 10 or as the selection of the state.
``_rollout`` predicts a batch of windows open loop (``KoopmanEDMDc.predict_batch``, the CV score), and
``CVResult`` is the ridge cross-validation of a fit (re-exported by ``testbed.edmd``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import scipy.linalg

from testbed.car.vehicle import WHEELBASE_M
from testbed.errors import DataError
from testbed.files import json_ready
from testbed.koopman.inputs import lift_inputs
from testbed.koopman.lifting.wrapper import dictionary_name
from testbed.koopman.snapshots import Piece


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
        return json_ready(dataclasses.asdict(self))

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


class Layout(NamedTuple):
    """Columns of the rows folded into the R factor: [z (N), u (m), z+ (N), x (n_state, eq. 10 only)]."""

    n_features: int
    n_inputs: int
    n_state: int

    @property
    def width(self) -> int:
        return 2 * self.n_features + self.n_inputs + self.n_state


def rollout(
    a: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
    z: np.ndarray,
    u: np.ndarray,
    inputs: str = "linear",
    wheelbase: float = WHEELBASE_M,
) -> np.ndarray:
    """x_k = C z_k with z_k+1 = A z_k + B phi(x_k, u_k), for a batch: z (W, N), u (W, H, 2) -> (W, H + 1, n);
    ``wheelbase``: phi's L, m."""
    out = np.empty((len(z), u.shape[1] + 1, c.shape[0]))
    at, bt, ct = a.T, b.T, c.T
    out[:, 0] = z @ ct
    for k in range(u.shape[1]):
        z = z @ at + lift_inputs(inputs, out[:, k], u[:, k], z, wheelbase) @ bt
        out[:, k + 1] = z @ ct
    return out


class Accumulator:
    """The R factor of all rows [z_k, u_k, z_k+1 (, x_k)] seen so far (TSQR), built a chunk at a time."""

    def __init__(self, dictionary: Any, layout: Layout, chunk_size: int, inputs: str = "linear") -> None:
        self.dictionary, self.layout, self.chunk_size, self.inputs = dictionary, layout, chunk_size, inputs
        self.r = np.zeros((0, layout.width))
        self.n = 0
        self._pieces: list[Piece] = []
        self._rows = 0

    def add(self, piece: Piece) -> None:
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
                f"run {piece.run_id!r}: dictionary {dictionary_name(self.dictionary)!r} gave non-finite features "
                f"for state {x[row].tolist()}"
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
        u = np.concatenate([p.u for p in pieces]) if len(pieces) > 1 else pieces[0].u
        rows[r:, n : n + m] = lift_inputs("generic", x, u, z[current]) if self.inputs == "generic" else u
        rows[r:, n + m : 2 * n + m] = z[following]
        if self.layout.n_state:
            rows[r:, 2 * n + m :] = x[current][:, : self.layout.n_state]
        self.r = _r_factor(rows)
        self.n += k

    def finish(self) -> None:
        """Flush, and pad R with zero rows to be square."""
        self.flush()
        width = self.layout.width
        if len(self.r) < width:
            self.r = np.vstack([self.r, np.zeros((width - len(self.r), width))])

    @classmethod
    def merge(cls, accumulators: Sequence[Accumulator]) -> Accumulator:
        """One accumulator for the union of the (finished) accumulators' rows."""
        first = accumulators[0]
        merged = cls(first.dictionary, first.layout, first.chunk_size, first.inputs)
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


class Solution(NamedTuple):
    """A fit's matrices (acting on unscaled features), the RMS scales the ridge acted at, and fit metrics."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    z_scale: np.ndarray
    u_scale: np.ndarray
    metrics: dict[str, Any]


def solve(acc: Accumulator, ridge: float) -> Solution:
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
    return Solution(a, b, c, z_scale, u_scale, metrics)

"""The Hessian that OSQP holds for a condensed Koopman MPC (``testbed.control.lmpc``), and when it takes a new one.

The QP in the stacked inputs U (2H) has the Hessian H = H_t + D' Pb D / dt^2: its tracking part
H_t = Gamma' Qb Gamma and the constant input-rate part. A linear model's Gamma, hence H, is constant. An
LTV-MPC's Gamma changes every step, and a new H costs OSQP a refactorization of its KKT matrix; the rule
(``LMPCSettings.hessian``) says when a step's H_t replaces the one held:

- ``"exact"``: every step (each QP is the linearized problem's own);
- ``"keep"``: when the step's Gamma differs from the one the held H was made of by more than ``tolerance``
  times that Gamma's largest entry (the largest absolute difference of an entry: the check needs no matrix product).
  A tolerance too large to be reached keeps the H of the nominal point OSQP was set up at.

The caller gives the QP the exact gradient at the plan U_bar it linearized about, with the H_t held
(``tracking``): g = Gamma' Qb (Y_bar - R) - H_t U_bar (and the rate term), so that a kept H changes the step
(a quasi-Newton step), not the point it starts from.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sparse

HESSIANS = ("exact", "keep")
"""The rules for taking a new Hessian (module docstring)."""


class HeldHessian:
    """The Hessian an LMPC's OSQP problem holds, the rule for replacing it, and, if asked, its inverse.

    Args:
        rate_hessian: the constant part D' Pb D / dt^2, dense ``(2H, 2H)``.
        rule: ``"exact"`` or ``"keep"`` (module docstring).
        tolerance: the relative change a ``"keep"`` rule tolerates, >= 0.
        inverse: keep H^-1 with H (for a warm start at the unconstrained optimum, -H^-1 g).

    Attributes:
        tracking: the tracking part H_t held, dense ``(2H, 2H)`` (set by ``hold``), and ``gamma`` the Gamma it was
            made of.
        dense: H itself, dense ``(2H, 2H)`` (what DAQP takes); ``values`` its upper triangle (what OSQP takes).
        inverse: H^-1, dense ``(2H, 2H)``, or None unless asked for.
        updates: the times ``hold`` took a Hessian.
    """

    def __init__(self, rate_hessian: np.ndarray, *, rule: str, tolerance: float, inverse: bool) -> None:
        self.rate, self.rule, self.tolerance, self._want_inverse = rate_hessian, rule, tolerance, inverse
        size = len(rate_hessian)
        cols = np.repeat(np.arange(size), np.arange(1, size + 1))  # the full upper triangle, column-major
        self._triu = (np.concatenate([np.arange(j + 1) for j in range(size)]), cols)
        self._indptr = np.concatenate([[0], np.cumsum(np.arange(1, size + 1))])
        self.tracking = self.gamma = self.dense = self.inverse = self._values = None
        self.updates, self._limit = 0, -1.0

    def hold(self, tracking: np.ndarray, gamma: np.ndarray) -> None:
        """Hold H = ``tracking`` + the rate part, ``tracking`` made of ``gamma``."""
        hessian = tracking + self.rate
        self.tracking, self.gamma, self.dense, self._values = tracking, gamma, hessian, None
        self._limit = self.tolerance * float(np.abs(gamma).max()) if self.rule == "keep" else -1.0
        self.inverse = np.linalg.inv(hessian) if self._want_inverse else None
        self.updates += 1

    @property
    def values(self) -> np.ndarray:
        """H's upper triangle, column by column (the CSC data order OSQP takes), ``(H (2H + 1),)``; made when
        first asked for (DAQP takes ``dense`` and never asks)."""
        if self._values is None:
            self._values = self.dense[self._triu]
        return self._values

    @property
    def held(self) -> tuple[np.ndarray, np.ndarray, float]:
        """What the rule compares a step's Gamma with (``testbed.control.kernels.qp_data`` applies it): (the
        Gamma the held H was made of, its tracking part, the largest change of an entry of Gamma that keeps it:
        ``tolerance`` times that Gamma's largest entry under ``"keep"``, -1 (never) under ``"exact"``)."""
        return self.gamma, self.tracking, self._limit

    def values_with(self, tracking: np.ndarray | None) -> np.ndarray:
        """The ``values`` H would have with ``tracking`` (None: the one held), without holding it."""
        return self.values if tracking is None else (tracking + self.rate)[self._triu]

    def csc(self, values: np.ndarray) -> sparse.csc_matrix:
        """The upper-triangular sparse matrix ``(2H, 2H)`` of ``values``."""
        size = len(self.rate)
        return sparse.csc_matrix((values, self._triu[0], self._indptr), shape=(size, size))

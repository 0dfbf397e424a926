"""The solvers of a condensed Koopman MPC's QP (``testbed.control.lmpc``): OSQP (the default) and DAQP.

The QP is min 1/2 U' H U + g' U s.t. l <= U <= u, in the stacked inputs U (2H): a dense Hessian and box
bounds only. Each backend is set up once with the first H, then takes per step the gradient g and, when
the LMPC holds a new Hessian, its new H:

- ``"osqp"`` (ADMM, the paper's stack's kind of solver): H's upper triangle as a sparse matrix; a new H makes it
  refactor its KKT matrix (``osqp_update``); warm-started with the shifted previous plan and duals.
- ``"daqp"`` (a dual active-set solver for dense QPs, Arnström et al. 2022): H as a dense matrix, factored
  once per H (a Cholesky factor of 2H x 2H); it keeps its working set (the bounds active at the previous
  solution) from solve to solve, which is its warm start: with a tracking MPC's few active bounds most
  solves take one or two iterations. It solves to its own tolerances (primal 1e-6, exact at the active set),
  not OSQP's ``eps_abs``/``eps_rel``. ``benchmarks/mpc_speed.py --solver osqp,daqp`` times both on the same QPs.

Both report ``(status, iterations, primal, dual)`` with status ``"solved"`` on success (``SOLVED``), else a text
naming the solver's own status; the LMPC falls back on anything else.
"""

from __future__ import annotations

from typing import Any

import daqp
import numpy as np
import osqp
import scipy.sparse as sparse

from testbed.control.hessian import HeldHessian
from testbed.control.plan import osqp_solve, osqp_update
from testbed.errors import SolverError

SOLVED = "solved"
"""The status text of a successful solve."""
SOLVERS = ("osqp", "daqp")
"""The QP solvers an LMPC can use (``LMPCSettings.solver``)."""
_DAQP_EXITFLAGS = {
    2: "soft optimal",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "overdetermined initial active set",
}


class OsqpBackend:
    """OSQP on the QP (module docstring); ``solver`` is the ``osqp.OSQP`` problem.

    Raises:
        SolverError: OSQP cannot set up the QP.
    """

    name = "osqp"
    takes_warm_start = True

    def __init__(self, hessian: HeldHessian, bounds: tuple[np.ndarray, np.ndarray], settings: dict[str, Any]) -> None:
        self._hessian = hessian
        self._ill = False
        self.solver = osqp.OSQP()
        size = len(bounds[0])
        try:
            upper = hessian.csc(hessian.values)
            self.solver.setup(upper, np.zeros(size), sparse.eye(size, format="csc"), *bounds, **settings)
        except osqp.OSQPException as error:
            raise SolverError(
                f"KoopmanLMPC: OSQP cannot set up this model's QP (error {error}); the model's A_ or B_ is not "
                "fit to plan with (check its spectral radius)"
            ) from None

    def update(self, g: np.ndarray, new_hessian: bool) -> None:
        """This step's gradient and, with ``new_hessian``, the Hessian the ``HeldHessian`` now holds; a Hessian
        beyond ``HESSIAN_LIMIT`` (a model whose predictions blow up over the horizon) is not handed to OSQP,
        and the step's solve fails (OSQP would refactor it into a KKT matrix that is not quasidefinite and
        print that to stdout, into a ``--json`` report)."""
        values = self._hessian.values if new_hessian else None
        if values is not None:
            self._ill = not bool(np.all(np.abs(values) <= HESSIAN_LIMIT))
        if not self._ill:
            osqp_update(self.solver, g, values)

    def warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        """Start the next solve from the inputs ``x`` and the duals ``y``."""
        self.solver.warm_start(x=x, y=y)

    def solve(self) -> tuple[str, int, np.ndarray | None, np.ndarray | None]:
        """(status, iterations, primal, dual); an OSQP error is a status, not an exception."""
        if self._ill:
            return "qp: Hessian beyond the limit (the model's predictions blow up)", 0, None, None
        try:
            return osqp_solve(self.solver)
        except osqp.OSQPException as error:
            return f"error: {error}", 0, None, None


HESSIAN_LIMIT = 1e12
"""Largest Hessian entry the OSQP backend hands to OSQP (its KKT regularization, sigma = 1e-6, is lost beyond)."""


class DaqpBackend:
    """DAQP on the QP (module docstring); ``solver`` is the ``daqp.Model``.

    Raises:
        SolverError: DAQP cannot set up the QP (a Hessian that is not positive definite).
    """

    name = "daqp"
    takes_warm_start = False  # it starts from its previous working set

    def __init__(self, hessian: HeldHessian, bounds: tuple[np.ndarray, np.ndarray], settings: dict[str, Any]) -> None:
        self._hessian = hessian
        self._no_rows = np.zeros((0, len(bounds[0])))
        self.solver = daqp.Model()
        # the arrays DAQP was handed stay referenced here while it may read them
        self._held, self._bounds = (hessian.dense, np.zeros(len(bounds[0]))), bounds
        flag, _ = self.solver.setup(*self._held, self._no_rows, bounds[1], bounds[0])
        if flag < 0:
            raise SolverError(
                f"KoopmanLMPC: DAQP cannot set up this model's QP (exit flag {flag}: "
                f"{_DAQP_EXITFLAGS.get(flag, 'unknown')}); the Hessian is not positive definite"
            )
        self.solver.settings = {**self.solver.settings, **settings}

    def update(self, g: np.ndarray, new_hessian: bool) -> None:
        """This step's gradient and, with ``new_hessian``, the Hessian the ``HeldHessian`` now holds."""
        if not new_hessian:
            self._held = (self._held[0], g)
            self.solver.update(f=g)
        else:
            self._held = (self._hessian.dense, g)
            self.solver.update(H=self._held[0], f=g)

    def warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        """Nothing: DAQP starts from the working set of its previous solve."""
        del x, y

    def solve(self) -> tuple[str, int, np.ndarray | None, np.ndarray | None]:
        """(status, iterations, primal, dual: DAQP's multipliers, + at an upper bound, - at a lower one)."""
        primal, _, flag, info = self.solver.solve()
        if flag != 1:
            return f"daqp: {_DAQP_EXITFLAGS.get(flag, f'exit flag {flag}')}", int(info["iterations"]), None, None
        return SOLVED, int(info["iterations"]), primal, info["lam"]


def make_backend(
    solver: str, hessian: HeldHessian, bounds: tuple[np.ndarray, np.ndarray], settings: Any
) -> OsqpBackend | DaqpBackend:
    """The backend ``solver`` (``SOLVERS``) set up with the Hessian ``hessian`` holds, the bounds (lower, upper)
    and the LMPC's ``settings`` (``LMPCSettings``)."""
    if solver == "osqp":
        return OsqpBackend(hessian, bounds, settings.osqp_settings())
    return DaqpBackend(hessian, bounds, {"iter_limit": settings.max_iter})

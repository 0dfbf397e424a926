"""Koopman MPC (paper eq. 18-19, docs/design.md §7): a condensed QP in the inputs, solved by OSQP (or DAQP:
``LMPCSettings.solver``, ``testbed.control.qp_backends``).

Linear model (``KoopmanEDMDc`` with ``inputs="linear"``, the paper's eq. 18): z_k+1 = A z_k + B u_k. The
tracked outputs y_k = (x, y, theta, v)_k = C_r z_k (C_r: the first four rows of C) follow from the lifted
measured state z_0 = psi(x) and the inputs U = (u_0, ..., u_H-1) as

    Y = Phi z_0 + Gamma U,   Phi = [C_r A; ...; C_r A^H],   Gamma[k, j] = C_r A^(k-j) B for j <= k (else 0).

Eq. 19 over steps 1 .. H, with D the first-difference operator and u_-1 the input applied before the step,

    min_U  (Y - R)' Qb (Y - R) + (D U - d)' Pb (D U - d) / dt^2   s.t.  u_min <= u_k <= u_max,

is the QP  min 1/2 U' H U + g' U,  l <= I U <= u,  with H = Gamma' Qb Gamma + D' Pb D / dt^2 and
g = Gamma' Qb (Phi z_0 - R) - [P u_-1 / dt^2, 0, ...] (eq. 19 halved). Its size (2H variables, 2H box rows)
does not depend on the lifted dimension N. H is constant: it and the constraints are built, and OSQP set
up, once; each step computes g (and the predicted outputs' free response) with one matrix-vector
product, updates only g and warm-starts from the shifted previous plan (or, ``warm_start_from=
"unconstrained"``, from the QP's minimizer without its bounds, -H^-1 g, clipped to them).

Bilinear model (``inputs="bilinear"``): z_k+1 = A z_k + B phi(C z_k, u_k) is not linear in u, so each step
linearizes it (LTV-MPC, one QP per step) about the shifted previous plan U_bar and its rollout z_bar from
z_0: z_k+1 - z_bar_k+1 ~ A_k (z_k - z_bar_k) + B_k (u_k - u_bar_k) with A_k = A + B d(phi)/dx C and
B_k = B d(phi)/du, whence Y = Y_bar + Gamma (U - U_bar) with Gamma[k, j] = C_r A_k ... A_j+1 B_j
(``testbed.control.lifted.Condensing``). The gradient is exact at U_bar, g = Gamma' Qb (Y_bar - R) - H_t U_bar
- [P u_-1 / dt^2, 0, ...], with H_t the tracking part of the Hessian OSQP holds: this step's own by default, or
one kept (``LMPCSettings.hessian``, ``testbed.control.hessian``). H keeps its (dense upper-triangular)
sparsity, so OSQP is set up once and only the values of P and g are updated.

Heading: the reference theta is unwrapped like the state; it is moved by the multiple of 2 pi that brings
its first sample within pi of the measured theta, so the errors the cost sees are the wrapped ones.

Failure policy: a solve whose status is not ``"solved"``, that the solver raises on or whose
solution is not finite (DAQP called NaN solved at gradients near 1e80), and a step whose QP data overflowed
(``NON_FINITE_QP``: nothing is solved) apply the shifted previous plan (its last input held once it runs out), say
so in ``Plan.fallback``, count it in ``failures`` and start the next solve from that plan, not the failed iterate.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import time
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sparse

from testbed.angles import turns_between
from testbed.control.hessian import HeldHessian
from testbed.control.lifted import (
    N_INPUTS,
    N_REFERENCE,
    Condensing,
    anchor,
    check_model,
    into_frame,
    out_of_frame,
    toeplitz_gamma,
)
from testbed.control.lmpc_settings import LMPCSettings
from testbed.control.plan import Plan
from testbed.control.qp_backends import SOLVED, make_backend
from testbed.errors import InputError
from testbed.files import json_ready

_NOMINAL_STATE = (0.0, 0.0, 0.0, 0.15, 0.0)
"""Where a bilinear model is linearized for OSQP's setup (its scaling), holding ``_NOMINAL_INPUT``."""
_NOMINAL_INPUT = (0.5, 0.0)
NON_FINITE_QP = "QP data not finite"
"""A step's status when its QP data overflowed (the rollout along the plan or the gradient): it falls back."""


class QP(NamedTuple):
    """min 1/2 U' P U + q' U s.t. l <= A U <= u, in the stacked inputs U = (u_0, ..., u_H-1), shape ``(2H,)``.

    Attributes:
        P: the Hessian's upper triangle, sparse CSC ``(2H, 2H)``. q: ``(2H,)``. A: sparse CSC identity
        ``(2H, 2H)``. lower, upper: the input bounds l, u, ``(2H,)``.
    """

    P: sparse.csc_matrix
    q: np.ndarray
    A: sparse.csc_matrix
    lower: np.ndarray
    upper: np.ndarray


class _Condensed(NamedTuple):
    """One step's QP data: ``tracking``, a new tracking part Gamma' Qb Gamma of the Hessian for OSQP to take
    (None: keep the one it holds), the gradient ``g`` ``(2H,)``; the predicted outputs: ``y`` ``((H + 1) n_out,)``,
    y_0 now, then Y_bar, to which ``gamma`` (U - ``u_bar``) adds at steps 1 .. H (``gamma`` ``(n_out H, 2H)``;
    ``u_bar`` None for a linear model: its Y_bar is the free response, about U = 0)."""

    tracking: np.ndarray | None
    g: np.ndarray
    y: np.ndarray
    gamma: np.ndarray
    u_bar: np.ndarray | None


class KoopmanLMPC:
    """MPC on a lifted Koopman model, paper eq. 18-19 (module docstring); a ``testbed.control.Controller``.

    Args:
        model: a fitted lifted model with ``A_`` (N, N), ``B_`` (N, m), ``C_`` (n >= 4, N) whose first four
            rows give (x, y, theta, v), ``dt_`` (s), ``inputs`` (``"linear"``, ``"bilinear"`` or ``"generic"``,
            see ``testbed.koopman.inputs``; missing means linear), optionally ``raw_theta`` (False: the heading
            is tracked through the lift's cos and sin, ``testbed.control.lifted``) and ``lift(x (n, 5)) ->
            (n, N)`` (and, if it has one, ``lift_one(x (5,)) -> (N,)``, used instead): a ``KoopmanEDMDc``.
        settings: controller and solver settings; defaults if None.
        name: what the controller is called in results (``"koopman"``; the registry's name, e.g.
            ``"koopman-linear"``).

    Attributes:
        name: as given.
        horizon: H, steps.
        dt: the model's sample period, s.
        failures: solves that did not return ``"solved"`` since construction (each one fell back).
        hessian: the Hessian OSQP holds (``hessian.updates``: the times it took one, setup included).
        backend: the QP solver's backend (``testbed.control.qp_backends``), set up once; ``solver`` its solver
            object (the ``osqp.OSQP`` problem or the ``daqp.Model``; for inspection, ``step`` owns its data).

    Raises:
        ConfigError: a model that is not fitted, has inconsistent shapes or non-finite entries, or an
            unknown ``inputs``.
        SolverError: the solver cannot set up the model's QP (values that overflow it).
    """

    def __init__(self, model: Any, settings: LMPCSettings | None = None, *, name: str = "koopman") -> None:
        self.name = name
        self.settings = settings = settings or LMPCSettings()
        self._m = lm = check_model(model)
        self.model, self.dt, self.horizon, self.failures = model, lm.dt, settings.horizon, 0
        self.bilinear = lm.kind != "linear"  # the LTV-MPC: linearized along the previous plan every step
        self.delay_steps = round(settings.delay_s / self.dt) if settings.compensate_delay else 0
        self.lookahead = self.horizon + self.delay_steps
        one = getattr(model, "lift_one", None)  # KoopmanEDMDc's one-state path, else lift of one row
        self._lift = one if callable(one) else (lambda x: np.asarray(model.lift(x[None]), dtype=float)[0])
        h, m, n_out = settings.horizon, N_INPUTS, lm.n_out
        q = np.asarray(settings.q, dtype=float)
        self._weights = np.tile(np.insert(q, 3, q[2]) if lm.sincos else q, h)  # cos and sin share theta's weight
        self._rate = np.asarray(settings.p, dtype=float) / self.dt**2
        diff = sparse.eye(h * m) - sparse.eye(h * m, k=-m)
        self.hessian = HeldHessian(
            (diff.T @ sparse.diags(np.tile(self._rate, h)) @ diff).toarray(),
            rule=settings.hessian,
            tolerance=settings.hessian_tolerance,
            inverse=settings.warm_start_from == "unconstrained" and settings.solver == "osqp",  # DAQP takes none
        )
        self._shift = np.concatenate([np.arange(m, h * m), np.arange((h - 1) * m, h * m)])
        # a lateral model lifts (x, y, theta, v, delta, omega, vy): where vy is not measured (NaN) the controller
        # uses the model's own one-step prediction of it from the previous step
        self.state_size = int(getattr(model, "n_state", 5))
        self._vy_feature = list(model.feature_names_).index("vy") if self.state_size == 7 else None
        self._predicted_vy = 0.0
        self.reset(np.zeros(self.state_size), np.zeros(m))
        if self.bilinear:
            self._ltv = Condensing(lm, h)
            nominal = np.array([(*_NOMINAL_STATE, 0.0, 0.0)[: self.state_size]])
            z0 = np.asarray(model.lift(nominal), dtype=float)[0]
            gamma = self._ltv.condense(z0, np.tile(_NOMINAL_INPUT, h))[1]
        else:
            a, b = lm.a, lm.b
            powers = np.empty((h + 1, n_out, a.shape[0]))  # C_out A^k, k = 0..H
            powers[0] = lm.outputs
            for k in range(1, h + 1):
                powers[k] = powers[k - 1] @ a
            gamma = toeplitz_gamma(powers[:h] @ b)
            wg = self._weights[:, None] * gamma
            g_z = wg.T @ powers[1:].reshape(h * n_out, -1)  # g = G_z z0 - G_r r
            s_z = powers.reshape((h + 1) * n_out, -1)  # outputs = S_z z0 + S_u U
            # (g, S_z z0) = [[G_z, -G_r], [S_z, 0]] (z0, r): one product per step
            self._affine = np.block([[g_z, -wg.T], [s_z, np.zeros((len(s_z), h * n_out))]])
            self._gamma = gamma
        self.hessian.hold(gamma.T @ (self._weights[:, None] * gamma), gamma)
        self._bounds = (np.tile(np.asarray(settings.u_min, float), h), np.tile(np.asarray(settings.u_max, float), h))
        self.backend = make_backend(settings.solver, self.hessian, self._bounds, settings)
        self.solver = self.backend.solver

    def describe(self) -> dict[str, Any]:
        """The settings, JSON-ready (``dataclasses.asdict``, tuples as lists)."""
        return json_ready(dataclasses.asdict(self.settings))

    def reset(self, x0: np.ndarray, u0: np.ndarray) -> None:
        """Forget the previous plan: plan to hold ``u0`` and use it as u_-1 of the first step's rate penalty.

        Args:
            x0: the initial state (x, y, theta, v, delta), shape ``(5,)``, and for a lateral model omega and vy
                after it, shape ``(7,)`` (checked, otherwise unused; vy may be NaN: not measured).
            u0: the input held before the first step (tau, delta_cmd), shape ``(2,)``, ``[-, rad]``.

        Raises:
            InputError: wrong shapes or non-finite values.
        """
        x0, u0 = np.asarray(x0, dtype=float), np.asarray(u0, dtype=float)
        size = self.state_size
        if x0.shape != (size,) or u0.shape != (N_INPUTS,) or not (np.isfinite(x0[:6]).all() and np.isfinite(u0).all()):
            raise InputError(f"KoopmanLMPC.reset: x0 must be finite ({size},) and u0 finite (2,), got {x0!r}, {u0!r}")
        self._u_prev = u0.copy()
        self._predicted_vy = 0.0
        self._sent = collections.deque([u0.copy()] * self.delay_steps, maxlen=self.delay_steps or None)
        self._plan = np.tile(u0, self.horizon)
        self._dual = np.zeros(self.horizon * N_INPUTS)

    def step(self, x: np.ndarray, reference: np.ndarray) -> Plan:
        """Solve eq. 19 from the measured state and return the plan (or the fallback plan).

        Args:
            x: measured state (x, y, theta, v, delta), shape ``(5,)``, ``[m, m, rad (unwrapped), m/s, rad]``;
                for a lateral model (``state_size`` 7) omega and vy after it, vy NaN where it is not measured.
            reference: (x, y, theta, v) at steps 1 .. H + ``delay_steps`` (``lookahead`` rows), shape
                ``(lookahead, 4)``, theta unwrapped; not modified. With delay compensation the plan starts
                ``delay_steps`` ahead and follows the last H rows.

        Returns:
            The ``Plan``. ``states`` are the tracked outputs predicted under ``inputs`` (by the linearized model
            for an LTV-MPC), as (x, y, theta, v) in the world frame.

        Raises:
            InputError: wrong shapes, or a non-finite state, reference or lifted state.
        """
        start = time.perf_counter()
        plan = self._plan.take(self._shift)
        x = np.array(x, dtype=float)
        if x.shape != (self.state_size,) or np.shape(reference) != (self.lookahead, N_REFERENCE):
            raise InputError(
                f"KoopmanLMPC.step: x must have shape ({self.state_size},) and reference ({self.lookahead}, 4), got "
                f"{x.shape} and {np.shape(reference)}"
            )
        if self._vy_feature is not None and not math.isfinite(x[6]):
            x[6] = self._predicted_vy
        x, ref, pose = self._in_frame(x, reference)
        qp = self._condense(x, ref, plan)
        with np.errstate(invalid="ignore", over="ignore"):  # the sum of an overflowed gradient: inf - inf
            finite = math.isfinite(qp.g.sum())
        if finite:
            status, iterations, primal, dual = self._solve(qp, plan)
        else:  # a state, lift or reference that is not finite is refused; else the rollout or gradient overflowed
            self._refuse_non_finite(x, ref)
            status, iterations, primal, dual = NON_FINITE_QP, 0, None, None
        fallback = status != SOLVED
        if fallback:
            self.failures += 1
            self._dual = np.zeros(self.horizon * N_INPUTS)
        else:  # OSQP meets the bounds to its tolerance, the plan exactly (primal: the solver's own new array)
            low, high = self._bounds
            plan, self._dual = np.minimum(np.maximum(primal, low, out=primal), high, out=primal), dual
        self._plan, self._u_prev = plan, plan[:N_INPUTS]
        if self._vy_feature is not None:
            self._predicted_vy = float(self._m.step(self._z0, plan[:N_INPUTS])[self._vy_feature])
        if self.delay_steps:
            self._sent.append(plan[:N_INPUTS].copy())
        outputs = qp.y  # y_0, then Y_bar + Gamma (U - U_bar), in place (this step's own array)
        quiet = contextlib.nullcontext() if finite else np.errstate(invalid="ignore", over="ignore")
        with quiet:  # an overflowed rollout (a fallback step, counted) predicts non-finite states, not a warning
            outputs[self._m.n_out :] += qp.gamma @ (plan if qp.u_bar is None else plan - qp.u_bar)
        states = self._m.plan_states(outputs.reshape(self.horizon + 1, -1), float(x[2]))
        if pose is not None:
            states = out_of_frame(pose, states)
        inputs = plan.reshape(self.horizon, N_INPUTS).copy()
        elapsed = time.perf_counter() - start
        return Plan(inputs[0].copy(), inputs, states, status, iterations, solve_time_s=elapsed, fallback=fallback)

    def _solve(self, qp: _Condensed, plan: np.ndarray) -> tuple[str, int, np.ndarray | None, np.ndarray | None]:
        """The solver's (status, iterations, primal, dual) on this step's QP, warm-started from ``plan`` (shifted)."""
        backend = self.backend
        if qp.tracking is not None:
            self.hessian.hold(qp.tracking, qp.gamma)
        backend.update(qp.g, qp.tracking is not None)
        if self.settings.warm_start and backend.takes_warm_start:
            inputs = plan
            if self.hessian.inverse is not None:  # the QP's minimizer without its bounds, clipped to them
                inputs = np.minimum(np.maximum(self.hessian.inverse @ -qp.g, self._bounds[0]), self._bounds[1])
            backend.warm_start(inputs, self._dual.take(self._shift))
        status, iterations, primal, dual = backend.solve()
        if status == SOLVED and not math.isfinite(primal.sum()):  # DAQP calls a QP it overflowed on solved
            status = f"{backend.name}: non-finite solution"
        return status, iterations, primal, dual

    def qp(self, x: np.ndarray, reference: np.ndarray) -> QP:
        """The QP that ``step(x, reference)`` would solve now (for inspection; changes nothing).

        Args:
            x: measured state, shape ``(5,)``. reference: shape ``(lookahead, 4)`` (as for ``step``).

        Raises:
            InputError: as ``step``.
        """
        x, ref, _ = self._in_frame(np.asarray(x, dtype=float), reference)
        qp = self._condense(x, ref, self._plan.take(self._shift))
        self._refuse_non_finite(x, ref)
        a = sparse.eye(self.horizon * N_INPUTS, format="csc")
        hessian = self.hessian.csc(self.hessian.values_with(qp.tracking))
        return QP(hessian, qp.g, a, *(bound.copy() for bound in self._bounds))

    def _in_frame(self, x: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray, Any]:
        """(x, the H reference rows the plan follows, the frame's anchor pose or None), in the planning frame."""
        ref = np.asarray(reference, dtype=float)[self.delay_steps :]
        pose = anchor(self.settings.frame, x, ref)
        return (x, ref, None) if pose is None else (into_frame(pose, x), into_frame(pose, ref), pose)

    def _condense(self, x: np.ndarray, ref: np.ndarray, plan: np.ndarray) -> _Condensed:
        """This step's QP data (``_Condensed``) from ``x`` and the H reference rows ``ref``, both already in the
        planning frame, about the shifted previous plan ``plan``."""
        h, lm = self.horizon, self._m
        if x.shape != (self.state_size,) or ref.shape != (h, N_REFERENCE):
            raise InputError(
                f"KoopmanLMPC.step: x must have shape ({self.state_size},) and reference rows (H, 4), got {ref.shape}"
            )
        z0 = self._z0 = self._ahead(self._lift(x))  # kept: a lateral model predicts vy from it after the solve
        turns = turns_between(x.item(2), ref.item(0, 2))
        if turns:
            ref = ref.copy()
            ref[:, 2] += turns * math.tau
        tracked = lm.tracked(ref).reshape(-1)
        if self.bilinear:  # the exact gradient at the plan, and the Hessian the rule takes (or None)
            rate_term = self._rate * self._u_prev
            y, gamma, tracking, g = self._ltv.qp(z0, plan, tracked, self._weights, self.hessian.held, rate_term)
            u_bar = plan
        else:
            gamma, u_bar, tracking = self._gamma, None, None
            both = self._affine @ np.concatenate([z0, tracked])
            g, y = both[: h * N_INPUTS], both[h * N_INPUTS :]
            g[:N_INPUTS] -= self._rate * self._u_prev
        return _Condensed(tracking, g, y, gamma, u_bar)

    def _refuse_non_finite(self, x: np.ndarray, ref: np.ndarray) -> None:
        """Raise InputError if the state ``x``, its lift (``_z0``) or the reference rows ``ref`` are not finite."""
        if not (np.isfinite(x).all() and np.isfinite(self._z0).all() and np.isfinite(ref).all()):
            raise InputError(
                f"KoopmanLMPC.step: the state {x.tolist()}, its lift or the reference is not finite "
                "(a controller cannot plan from it)"
            )

    def _ahead(self, z: np.ndarray) -> np.ndarray:
        """The lifted state ``delay_steps`` ahead under the commands sent but not yet applied (the model's own
        prediction)."""
        for u in self._sent if self.delay_steps else ():
            z = self._m.step(z, u)
        return z

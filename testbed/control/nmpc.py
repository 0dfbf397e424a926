"""Kinematic-bicycle NMPC, the paper's baseline (docs/design.md §7): Gauss-Newton SQP on OSQP.

Model: the exact discrete kinematic bicycle f of ``testbed.control.bicycle``, state s = (x, y, theta, v),
input u = (v_cmd, delta), with the wheelbase, speed lag and tau -> v map of an identified
``BicycleSettings`` (``testbed.identify.kinematic.identify_bicycle``), taken as they are.

Nonlinear program over the states s_1..H and inputs u_0..H-1, with s_0 the measured state and u_-1 the
input applied at the previous step:

    min  sum_k=1..H (s_k - r_k)' Q (s_k - r_k) + sum_k=0..H-1 ((u_k - u_k-1) / dt)' R ((u_k - u_k-1) / dt)
    s.t. s_k+1 = f(s_k, u_k),  |v_cmd,k| <= v_max,  |delta_k| <= delta_max.

SQP (Gauss-Newton), single-shooting iterates in a sparse QP. Every iterate is a rollout: its states are
f applied to its inputs from s_0, so it satisfies the dynamics and the merit function is the cost J
itself. About the iterate (s, u) the QP in the step d = (ds_1..H, du_0..H-1) (6H variables) is

    min  1/2 d' P d + g' d
    s.t. ds_k+1 - A_k ds_k - B_k du_k = 0   (ds_0 = 0; 4H rows),
         lb - u_k <= du_k <= ub - u_k       (2H rows),

with g the gradient of J, A_k, B_k the Jacobians of f at (s_k, u_k), and P = blkdiag(2Q, ..., 2Q,
2 D' Rb D / dt^2) (D the first difference): J is quadratic, so P is its exact Hessian, the dynamics'
curvature is left out (Gauss-Newton), and P never changes. The constraint matrix's pattern is fixed
(identities, the structural nonzeros of A_k and B_k, the bounds' identity); each iteration updates ``Ax``,
``q``, ``l``, ``u`` and warm-starts OSQP from d = 0 and the previous duals. Globalization: Armijo
backtracking on J along du (trial inputs clipped to the bounds and rolled out; all halvings in one
vectorized rollout). Iterations stop when max |d| <= ``step_tolerance`` or after ``max_iterations``;
``real_time`` takes one iteration per control step (real-time iteration). Each step starts from the
previous plan's inputs shifted by one (the last held) and the previous duals shifted likewise.

Heading: the reference theta is moved by the multiple of 2 pi that brings its first sample within pi
of the measured theta, so the cost sees wrapped errors (the predicted states start at the measured theta).

Applied input: tau = speed_map.throttle(v_cmd,0) (clipped to [-1, 1]), delta_cmd = delta_0.

Failure policy: a QP that OSQP does not report ``"solved"``, a non-finite step, or
a first iteration whose line search finds no decrease applies the shifted previous plan (its last input
held), says so in ``Plan.fallback``, counts it in ``failures`` and warm-starts the next step from that
plan with zero duals.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sparse

from testbed.angles import turns_between
from testbed.car import vehicle
from testbed.control.bicycle import N_INPUTS, N_STATES, QUADRATURE_NODES, Discretization
from testbed.control.plan import TRACKING_WEIGHTS, Plan, check_solver_fields, is_real
from testbed.errors import ConfigError, InputError
from testbed.files import json_ready
from testbed.plants.kinematic import BicycleSettings

SOLVED = "solved"
"""Status of a successful step (and OSQP's status text of a successful QP)."""
_ARMIJO = 1e-4
_NEGLIGIBLE = 1e-8
"""A predicted decrease below this times (1 + J) is rounding: a failed line search then means converged."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class NMPCSettings:
    """Settings of ``BicycleNMPC``: cost, bounds, SQP and OSQP (the model is its ``BicycleSettings``).

    Attributes:
        horizon: prediction and control horizon H, steps.
        q: weights Q on the errors of (x, y, theta, v), ``[1/m^2, 1/m^2, 1/rad^2, s^2/m^2]``, each >= 0;
            default ``testbed.control.plan.TRACKING_WEIGHTS``, as the Koopman MPC's.
        r: weights R on the input rates of (v_cmd, delta), ``[s^4/m^2, s^2/rad^2]``, each >= 0.
        steer_max: steering bound, |delta| <= steer_max, rad, in (0, pi/2).
        quadrature_nodes: Gauss-Legendre nodes of the position quadrature over one period, 1..10.
        max_iterations: SQP iteration limit per step (converged mode).
        step_tolerance: the SQP has converged when max |d| <= this (mixed units m, rad, m/s, rad).
        real_time: one SQP iteration per step (real-time iteration) instead of iterating to convergence.
        line_search_steps: step halvings the line search tries before giving up.
        eps_abs: OSQP absolute tolerance.
        eps_rel: OSQP relative tolerance.
        osqp_max_iter: OSQP iteration limit per QP.
        check_termination: OSQP checks convergence every this many iterations.
        adaptive_rho_interval: OSQP adapts rho every this many iterations (0: by setup time, not repeatable).
        polish: OSQP solution polishing.
        verbose: OSQP printing.
        delay_s: the loop's known delay from a measurement to the moment its command reaches the actuators,
            s, compensated to the nearest model step (as ``LMPCSettings.delay_s``).
        compensate_delay: predict the measured state forward over ``delay_s`` with the model and the
            commands sent but not yet applied, and plan from there.
    """

    horizon: int = 20
    q: tuple[float, ...] = TRACKING_WEIGHTS
    r: tuple[float, ...] = (1e-2, 1e-3)
    steer_max: float = vehicle.STEER_MAX_RAD
    quadrature_nodes: int = QUADRATURE_NODES
    max_iterations: int = 10
    step_tolerance: float = 1e-6
    real_time: bool = False
    line_search_steps: int = 10
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    osqp_max_iter: int = 4000
    check_termination: int = 5
    adaptive_rho_interval: int = 25
    polish: bool = False
    verbose: bool = False
    delay_s: float = 0.0
    compensate_delay: bool = True

    def __post_init__(self) -> None:
        if not (is_real(self.delay_s) and self.delay_s >= 0):
            raise ConfigError(f"NMPCSettings: delay_s must be a finite number >= 0, got {self.delay_s!r}")
        integers = (
            ("horizon", 1, None),
            ("quadrature_nodes", 1, 10),
            ("max_iterations", 1, None),
            ("line_search_steps", 0, None),
            ("osqp_max_iter", 1, None),
            ("check_termination", 0, None),
            ("adaptive_rho_interval", 0, None),
        )
        for name, low, high in integers:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low or (high and value > high):
                bound = f"in [{low}, {high}]" if high else f">= {low}"
                raise ConfigError(f"NMPCSettings: {name} must be an integer {bound}, got {value!r}")
        if not (is_real(self.steer_max) and 0 < self.steer_max < math.pi / 2):
            raise ConfigError(f"NMPCSettings: steer_max must be in (0, pi/2) rad, got {self.steer_max!r}")
        for name, size in (("q", N_STATES), ("r", N_INPUTS)):
            value = getattr(self, name)
            if not (isinstance(value, tuple) and len(value) == size and all(is_real(v) and v >= 0 for v in value)):
                raise ConfigError(f"NMPCSettings: {name} must be a tuple of {size} finite weights >= 0, got {value!r}")
        check_solver_fields(
            "NMPCSettings",
            self,
            tolerances=("step_tolerance", "eps_abs", "eps_rel"),
            flags=("real_time", "polish", "verbose", "compensate_delay"),
        )

    def osqp_settings(self) -> dict[str, Any]:
        """The keyword settings passed to ``osqp.OSQP.setup``."""
        return {
            "eps_abs": float(self.eps_abs),
            "eps_rel": float(self.eps_rel),
            "max_iter": self.osqp_max_iter,
            "check_termination": self.check_termination,
            "adaptive_rho_interval": self.adaptive_rho_interval,
            "polishing": self.polish,
            "verbose": self.verbose,
            "warm_starting": True,
        }


class BicycleNMPC:
    """Kinematic-bicycle NMPC solved by SQP on OSQP (module docstring); a ``testbed.control.plan.Controller``.

    Args:
        bicycle: the model: wheelbase, speed lag, tau -> v map and control rate (an identified
            ``BicycleSettings``, or its defaults, the published table, if None).
        settings: cost, bounds and solver settings; defaults if None.

    Attributes:
        name: ``"bicycle"``.
        horizon: H, steps.
        dt: control period, s (of the bicycle's control rate).
        bicycle: the model's settings.
        settings: the settings.
        speed_map: the tau <-> v_ss map that turns v_cmd into the applied throttle.
        v_max: the speed-command bound, |v_cmd| <= v_max: the map's speed at full drive ``drive_max`` (the
            vehicle's full throttle, or a speed car's top commanded speed), m/s.
        failures: steps that fell back to the shifted previous plan since the last ``reset``.
        sqp_iterations: SQP iterations of the last step (``Plan.iterations`` counts OSQP iterations).
        solver: the OSQP problem, set up once (for inspection; ``step`` owns its data).
    """

    name = "bicycle"

    def __init__(
        self,
        bicycle: BicycleSettings | None = None,
        settings: NMPCSettings | None = None,
        drive_max: float = vehicle.THROTTLE_MAX,
    ) -> None:
        self.bicycle = bicycle = bicycle or BicycleSettings()
        self.drive_max = drive_max
        self.settings = settings = settings or NMPCSettings()
        self.horizon, self.dt = h, dt = settings.horizon, 1.0 / bicycle.control_rate_hz
        self.delay_steps = round(settings.delay_s / dt) if settings.compensate_delay else 0
        self.lookahead = h + self.delay_steps
        self.speed_map = bicycle.speed_map()
        self._model = self._make_model()
        self._n = n_x = self._model.n_states
        self._a_mask, self._b_mask = self._model.a_mask, self._model.b_mask
        self._q = np.concatenate([np.asarray(settings.q, dtype=float), np.zeros(n_x - N_STATES)])
        self._rate = np.asarray(settings.r, dtype=float) / dt**2
        self.v_max = float(self.speed_map.speed(drive_max))
        self._u_max = np.array([self.v_max, settings.steer_max])
        n_s, n_u = n_x * h, N_INPUTS * h
        diff = sparse.eye(n_u) - sparse.eye(n_u, k=-N_INPUTS)
        self._p_uu = 2.0 * (diff.T @ sparse.diags(np.tile(self._rate, h)) @ diff).toarray()
        hessian = sparse.block_diag([sparse.diags(np.tile(2.0 * self._q, h)), sparse.csc_matrix(self._p_uu)])
        # constraint matrix: entries in the order of self._values, permuted once into CSC order
        rows, cols = [np.arange(n_s)], [np.arange(n_s)]
        ai, aj = np.nonzero(self._a_mask)
        bi, bj = np.nonzero(self._b_mask)
        for k in range(1, h):
            rows.append(n_x * k + ai)
            cols.append(n_x * (k - 1) + aj)
        for k in range(h):
            rows.append(n_x * k + bi)
            cols.append(n_s + N_INPUTS * k + bj)
        rows.append(n_s + np.arange(n_u))
        cols.append(n_s + np.arange(n_u))
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        order = sparse.coo_matrix((np.arange(1.0, len(rows) + 1), (rows, cols)), shape=(n_s + n_u, n_s + n_u)).tocsc()
        self._perm = order.data.astype(int) - 1
        self._values = np.ones(len(rows))
        self._a_slots = slice(n_s, n_s + (h - 1) * len(ai))
        self._b_slots = slice(self._a_slots.stop, self._a_slots.stop + h * len(bi))
        pattern = sparse.csc_matrix((self._values[self._perm], order.indices, order.indptr), shape=order.shape)
        self.solver = osqp.OSQP()
        self.solver.setup(
            sparse.triu(hessian, format="csc"),
            np.zeros(n_s + n_u),
            pattern,
            -np.ones(n_s + n_u),
            np.ones(n_s + n_u),
            **settings.osqp_settings(),
        )
        self.sqp_iterations = 0
        self.reset(np.zeros(self.state_size), np.zeros(N_INPUTS))

    state_size = 5
    """Entries of the state ``step`` takes: (x, y, theta, v, delta)."""

    def _make_model(self) -> Any:
        """The prediction model: ``step``, ``rollout``, ``linearize``, ``n_states`` and the Jacobians' masks."""
        return Discretization(self.bicycle, self.settings.quadrature_nodes)

    def _initial_state(self, x: np.ndarray) -> np.ndarray:
        """The model state the plan starts from, given ``step``'s measured state."""
        return x[:N_STATES].copy()

    def objective(self, s0: np.ndarray, inputs: np.ndarray, reference: np.ndarray) -> float:
        """The NLP's cost J of planning ``inputs`` (v_cmd, delta) ``(H, 2)`` from model state ``s0`` against
        ``reference`` ``(H, 4)`` (steps 1..H), with the last applied input as u_-1 (module docstring)."""
        states = self._model.rollout(np.asarray(s0, dtype=float), np.asarray(inputs, dtype=float))
        return float(self._cost(states[1:], inputs, self._padded(np.asarray(reference, dtype=float))))

    def _padded(self, reference: np.ndarray) -> np.ndarray:
        """The reference (..., 4) widened to the model's states (zero weight on the extra ones)."""
        extra = np.zeros((*reference.shape[:-1], self._n - N_STATES))
        return np.concatenate([reference, extra], axis=-1)

    def describe(self) -> dict[str, Any]:
        """The settings and, under ``"bicycle"``, the model's, JSON-ready."""
        return json_ready({**dataclasses.asdict(self.settings), "bicycle": dataclasses.asdict(self.bicycle)})

    def reset(self, x0: np.ndarray, u0: np.ndarray) -> None:
        """Forget the previous plan and the failure count: plan to hold ``u0`` from ``x0``.

        Args:
            x0: the initial state (x, y, theta, v, delta), shape ``(5,)`` (checked; each step starts from the
                measured state, so only the inputs are warm-started).
            u0: the input held before the first step (tau, delta_cmd), shape ``(2,)``, ``[-, rad]``; its
                speed and steering command (clipped to the bounds) are u_-1 of the first rate penalty.

        Raises:
            InputError: wrong shapes or non-finite values.
        """
        x0, u0 = np.asarray(x0, dtype=float), np.asarray(u0, dtype=float)
        size = self.state_size
        if x0.shape != (size,) or u0.shape != (N_INPUTS,) or not (np.isfinite(x0[:5]).all() and np.isfinite(u0).all()):
            raise InputError(
                f"{type(self).__name__}.reset: x0 must be finite ({size},) and u0 finite (2,), got {x0!r}, {u0!r}"
            )
        command = np.array([float(self.speed_map.speed(u0[0])), u0[1]])
        self._u_prev = np.clip(command, -self._u_max, self._u_max)
        self._sent = collections.deque([self._u_prev.copy()] * self.delay_steps, maxlen=self.delay_steps or None)
        self.failures = 0
        self._restart(np.tile(self._u_prev, (self.horizon, 1)))

    def _restart(self, inputs: np.ndarray) -> None:
        """Warm start from ``inputs`` (H, 2) with zero duals."""
        self._inputs = inputs
        self._dual = np.zeros((self._n + N_INPUTS) * self.horizon)

    def step(self, x: np.ndarray, reference: np.ndarray) -> Plan:
        """Solve the NLP from the measured state and return the plan (or the fallback plan).

        Args:
            x: measured state (x, y, theta, v, delta), shape ``(5,)``, ``[m, m, rad (unwrapped), m/s, rad]``.
            reference: (x, y, theta, v) at steps 1 .. H + ``delay_steps`` (``lookahead`` rows), shape
                ``(lookahead, 4)``, theta unwrapped; not modified (with delay compensation the plan starts
                ``delay_steps`` ahead and follows the last H rows).

        Returns:
            The ``Plan``: ``inputs`` (tau, delta_cmd); ``states`` the model's prediction under the planned
            (v_cmd, delta) from the measured state (also for a fallback); ``iterations`` OSQP iterations
            summed over the SQP iterations (``sqp_iterations`` has the SQP count); ``status`` ``"solved"``
            (converged, or the real-time iteration taken), ``"iteration limit"`` or ``"stalled"`` (no
            decrease after the first iteration; the last iterate is used; a failed line search whose predicted
            decrease is at rounding level counts as converged), or, with ``fallback``,
            ``"qp: <OSQP status>"``, ``"non-finite step"`` or ``"no progress"``.

        Raises:
            InputError: wrong shapes, or a non-finite state or reference.
        """
        start = time.perf_counter()
        h = self.horizon
        x = np.asarray(x, dtype=float)
        if x.shape != (self.state_size,) or np.shape(reference) != (self.lookahead, N_STATES):
            raise InputError(
                f"{type(self).__name__}.step: x must have shape ({self.state_size},) and reference "
                f"({self.lookahead}, 4), got {x.shape} and {np.shape(reference)}"
            )
        ref = np.array(reference, dtype=float)[self.delay_steps :]
        if not (np.isfinite(x[:5]).all() and np.isfinite(ref).all()):
            raise InputError(f"{type(self).__name__}.step: the state {x.tolist()} or the reference is not finite")
        s0 = self._initial_state(x)
        for u in self._sent if self.delay_steps else ():  # the commands sent but not yet applied
            s0 = self._model.step(s0, u)
        turns = turns_between(s0[2], ref[0, 2])
        if turns:
            ref[:, 2] += turns * math.tau
        n_s = self._n * h
        shifted = np.vstack([self._inputs[1:], self._inputs[-1:]])
        dyn, box = self._dual[:n_s].reshape(h, self._n), self._dual[n_s:].reshape(h, N_INPUTS)
        dual = np.concatenate([dyn[1:].ravel(), dyn[-1], box[1:].ravel(), box[-1]])
        inputs, states, status, iterations = self._sqp(s0, shifted, dual, self._padded(ref))
        fallback = inputs is None
        if fallback:
            self.failures += 1
            inputs = shifted
            states = self._model.rollout(s0, inputs)
            self._restart(inputs)
        else:
            self._inputs = inputs
        self._u_prev = inputs[0].copy()
        if self.delay_steps:
            self._sent.append(inputs[0].copy())
        tau = np.clip(self.speed_map.throttle(inputs[:, 0]), -self.drive_max, self.drive_max)
        applied = np.column_stack([tau, inputs[:, 1]])
        self._planned = states
        return Plan(
            u=applied[0].copy(),
            inputs=applied,
            states=states[:, :N_STATES],
            status=status,
            iterations=iterations,
            solve_time_s=time.perf_counter() - start,
            fallback=fallback,
        )

    def _cost(self, states: np.ndarray, inputs: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """J of ``states`` (steps 1..H, (..., H, 4)) and ``inputs`` ((..., H, 2)) against the aligned reference
        (H, 4), with u_-1 the last applied input; shape (...)."""
        rates = np.diff(inputs, axis=-2, prepend=np.broadcast_to(self._u_prev, inputs[..., :1, :].shape))
        return (self._q * (states - reference) ** 2).sum((-2, -1)) + (self._rate * rates**2).sum((-2, -1))

    def _sqp(
        self, s0: np.ndarray, inputs: np.ndarray, dual: np.ndarray, ref: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray, str, int]:
        """SQP from the guess ``inputs``; (inputs (H, 2) or None on failure, states (H+1, 4), status, OSQP
        iterations). Iterates are rollouts (defects zero), so the merit is the cost itself."""
        settings, h = self.settings, self.horizon
        n_s = self._n * h
        zeros = np.zeros(n_s + N_INPUTS * h)
        bound = np.tile(self._u_max, h)
        lower, upper = np.zeros(n_s + N_INPUTS * h), np.zeros(n_s + N_INPUTS * h)
        states = self._model.rollout(s0, inputs)
        cost = float(self._cost(states[1:], inputs, ref))
        total, status = 0, "iteration limit"
        self.sqp_iterations = 0
        for iteration in range(1 if settings.real_time else settings.max_iterations):
            self.sqp_iterations = iteration + 1
            _, a, b = self._model.linearize(states[:-1], inputs)
            self._values[self._a_slots] = -a[1:, self._a_mask].ravel()
            self._values[self._b_slots] = -b[:, self._b_mask].ravel()
            grad_u = self._p_uu @ inputs.ravel()
            grad_u[:N_INPUTS] -= 2.0 * self._rate * self._u_prev
            grad = np.concatenate([(2.0 * self._q * (states[1:] - ref)).ravel(), grad_u])
            lower[n_s:] = -bound - inputs.ravel()
            upper[n_s:] = bound - inputs.ravel()
            self.solver.update(Ax=self._values[self._perm], q=grad, l=lower, u=upper)
            self.solver.warm_start(x=zeros, y=dual)
            result = self.solver.solve(raise_error=False)
            total += int(result.info.iter)
            if result.info.status != SOLVED:
                return None, states, f"qp: {result.info.status}", total
            d, dual = np.array(result.x), np.array(result.y)
            if not (np.isfinite(d).all() and np.isfinite(dual).all()):
                return None, states, "non-finite step", total
            if np.abs(d).max() <= settings.step_tolerance:
                status = SOLVED
                break
            step = d[n_s:].reshape(h, N_INPUTS)
            slope = min(float(grad @ d), 0.0)
            trial_u = np.clip(inputs + step, -self._u_max, self._u_max)
            trial_s = self._model.rollout(s0, trial_u)
            trial = float(self._cost(trial_s[1:], trial_u, ref))
            if not trial <= cost + _ARMIJO * slope:
                alphas = 0.5 ** np.arange(1, settings.line_search_steps + 1)
                trial_u = np.clip(inputs + alphas[:, None, None] * step, -self._u_max, self._u_max)
                trial_s = self._model.rollout(s0, trial_u)
                trials = self._cost(trial_s[..., 1:, :], trial_u, ref)
                accepted = np.nonzero(trials <= cost + _ARMIJO * alphas * slope)[0]
                if not len(accepted):
                    if -slope <= _NEGLIGIBLE * (1.0 + cost):
                        status = SOLVED
                        break
                    if iteration == 0:
                        return None, states, "no progress", total
                    status = "stalled"
                    break
                i = accepted[0]
                trial_u, trial_s, trial = trial_u[i], trial_s[i], float(trials[i])
            inputs, states, cost = trial_u, trial_s, trial
            if settings.real_time:
                status = SOLVED
        self._dual = dual
        return inputs, states, status, total

"""What a Koopman MPC needs of a lifted model: its matrices checked, the outputs it tracks, one model step, the
linearization along a plan and its condensed form over a horizon (``Condensing``), and the frames it can plan in.

The model is z_k+1 = A z_k + B g(z_k, u_k) with g the input lifting of ``testbed.koopman.inputs``: u itself
(``"linear"``), phi(C z, u) (``"bilinear"``) or (u, u_1 z, u_2 z) (``"generic"``). The tracked outputs are
(x, y, theta, v) = C_r z, the first four rows of C, or, for a model whose lift has no raw heading
(a ``+no-raw-theta`` dictionary: ``model.raw_theta`` False), (x, y, cos theta, sin theta, v) read from the lift's
own features: the heading is then tracked through its cosine and sine (an error of e rad costs 2 (1 - cos e) ~ e^2).

A frame moves and turns the coordinates the model plans in (``LMPCSettings.frame``): the anchor pose
(x_a, y_a, theta_a) becomes the origin with heading 0; plans are turned back to the world before they leave.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.car.vehicle import WHEELBASE_M
from testbed.control import kernels
from testbed.control.plan import is_real
from testbed.errors import ConfigError
from testbed.koopman.inputs import (
    INPUT_LIFTINGS,
    lift_inputs,
    n_lifted_inputs,
    phi_one,
)

N_INPUTS = 2
"""Inputs (tau, delta_cmd)."""
N_REFERENCE = 4
"""Reference columns (x, y, theta, v)."""


@dataclasses.dataclass(frozen=True, eq=False)
class LiftedModel:
    """A lifted model's matrices and what an MPC reads from them.

    Attributes:
        a: A, shape ``(N, N)``. b: B, shape ``(N, m)``. c: C, shape ``(>= 4, N)``. dt: the sample period, s.
        kind: the input lifting, ``"linear"``, ``"bilinear"`` or ``"generic"``.
        outputs: the rows giving the tracked outputs from z, shape ``(n_out, N)``: (x, y, theta, v), or
            (x, y, cos theta, sin theta, v) when ``sincos``.
        sincos: the heading is tracked through cos and sin (the lift has no raw theta).
        theta_v: the rows giving (theta, v) from z, shape ``(2, N)`` (phi's state dependence), and whether they
            select z[2:4] (``selects``).
        wheelbase: the car's L in the bilinear input map, m.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    dt: float
    kind: str
    outputs: np.ndarray
    sincos: bool
    theta_v: np.ndarray
    selects: bool
    wheelbase: float = WHEELBASE_M

    @property
    def n_out(self) -> int:
        return len(self.outputs)

    def step(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """z+ = A z + B g(z, u) for one lifted state ``z`` (N,) and input ``u`` (2,)."""
        if self.kind == "linear":
            return self.a @ z + self.b @ u
        if self.kind == "generic":
            return self.a @ z + self.b @ lift_inputs("generic", z, u, z)
        theta, v = (float(z[2]), float(z[3])) if self.selects else (self.theta_v @ z).tolist()
        return self.a @ z + self.b @ np.array(phi_one(float(u[0]), float(u[1]), theta, v, self.wheelbase))

    def linearize(self, z0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rollout z_bar from ``z0`` under inputs ``u`` (H, 2) and the model's Jacobians along it.

        Returns:
            (z_bar ``(H + 1, N)``, A_k = d z_k+1 / d z_k ``(H, N, N)``, B_k = d z_k+1 / d u_k ``(H, N, 2)``).
        """
        h, n = len(u), len(z0)
        if self.kind == "generic":
            zbar = np.empty((h + 1, n))
            zbar[0] = z0
            b_u, n1, n2 = self.b[:, :N_INPUTS], self.b[:, N_INPUTS : N_INPUTS + n], self.b[:, N_INPUTS + n :]
            for k in range(h):
                zbar[k + 1] = self.step(zbar[k], u[k])
            a_k = self.a + u[:, 0, None, None] * n1 + u[:, 1, None, None] * n2
            b_k = np.stack([b_u[:, 0] + zbar[:-1] @ n1.T, b_u[:, 1] + zbar[:-1] @ n2.T], axis=-1)
            return zbar, a_k, b_k
        g_t = _rollout_matrix_t(self)
        zbar, ju, jx = kernels.roll_out(g_t, self.theta_v, _floats(z0), _floats(u), self.wheelbase)
        return zbar, self.a + (self.b @ jx) @ self.theta_v, self.b @ ju

    def tracked(self, reference: np.ndarray) -> np.ndarray:
        """A reference (x, y, theta, v), shape ``(L, 4)``, as the tracked outputs, ``(L, n_out)``."""
        if not self.sincos:
            return reference
        return np.column_stack(
            [reference[:, 0], reference[:, 1], np.cos(reference[:, 2]), np.sin(reference[:, 2]), reference[:, 3]]
        )

    def plan_states(self, outputs: np.ndarray, theta_near: float) -> np.ndarray:
        """Tracked outputs ``(H + 1, n_out)`` as (x, y, theta, v) ``(H + 1, 4)``; a heading from cos and sin is
        unwrapped from the one nearest ``theta_near``."""
        if not self.sincos:
            return outputs
        theta = np.arctan2(outputs[:, 3], outputs[:, 2])
        if np.abs(np.diff(theta)).max() > math.pi:  # np.unwrap would change nothing otherwise (and costs ~10 us)
            theta = np.unwrap(theta)
        theta += math.tau * round((theta_near - theta.item(0)) / math.tau)
        return np.column_stack([outputs[:, 0], outputs[:, 1], theta, outputs[:, 4]])


def check_model(model: Any) -> LiftedModel:
    """The lifted model of ``model`` (a fitted or loaded ``KoopmanEDMDc``, or anything with its attributes).

    Raises:
        ConfigError: a model that is not fitted, has inconsistent shapes or non-finite entries, an unknown
            ``inputs``, or a lift without raw theta and without cos(theta), sin(theta) features.
    """
    missing = [name for name in ("A_", "B_", "C_", "dt_") if not hasattr(model, name)]
    if missing or not callable(getattr(model, "lift", None)):
        raise ConfigError(
            f"KoopmanLMPC: model {type(model).__name__} lacks {', '.join(missing) or 'lift()'}; pass a fitted "
            "(or loaded) KoopmanEDMDc"
        )
    kind = getattr(model, "inputs", "linear")
    if kind not in INPUT_LIFTINGS:
        raise ConfigError(f"KoopmanLMPC: model inputs must be one of {', '.join(INPUT_LIFTINGS)}, got {kind!r}")
    a, b, c = (np.asarray(getattr(model, name), dtype=float) for name in ("A_", "B_", "C_"))
    n = a.shape[0] if a.ndim == 2 else -1
    m = n_lifted_inputs(kind, n)
    if a.shape != (n, n) or b.shape != (n, m) or c.ndim != 2 or c.shape[0] < N_REFERENCE or c.shape[1] != n:
        raise ConfigError(
            f"KoopmanLMPC: a model with inputs={kind!r} must have A (N, N), B (N, {m}), C (>= 4, N); got "
            f"A {a.shape}, B {b.shape}, C {c.shape}"
        )
    if not (np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(c).all()):
        raise ConfigError("KoopmanLMPC: the model's A_, B_ or C_ has non-finite entries")
    dt = model.dt_
    if not (is_real(dt) and dt > 0):
        raise ConfigError(f"KoopmanLMPC: model dt_ must be a positive number of seconds, got {dt!r}")
    sincos = getattr(model, "raw_theta", True) is False
    if sincos:
        names = [str(v) for v in getattr(model, "feature_names_", [])]
        wanted = ("x", "y", "cos(theta)", "sin(theta)", "v")
        if not set(wanted) <= set(names) or len(names) != n:
            raise ConfigError("KoopmanLMPC: a lift without raw theta must have x, y, cos(theta), sin(theta), v")
        outputs = np.eye(n)[[names.index(w) for w in wanted]]
    else:
        outputs = np.ascontiguousarray(c[:N_REFERENCE])
    selects = n >= 4 and np.array_equal(c[2:4], np.eye(2, n, 2))
    wheelbase = float(getattr(model, "wheelbase", WHEELBASE_M))
    return LiftedModel(
        a, b, c, float(dt), kind, outputs, sincos, np.ascontiguousarray(c[2:4]), bool(selects), wheelbase
    )


def _rollout_matrix_t(model: LiftedModel) -> np.ndarray:
    """G transposed, C-contiguous ``(N + 2 + 7, N + 2)`` (the rollout kernel's layout), with (z_k+1, theta_k+1,
    v_k+1) = G (z_k, theta_k, v_k, phi_k): G = [[A, 0, B], [T A, 0, T B]], T = theta_v."""
    n, m = model.b.shape
    g = np.zeros((n + 2, n + 2 + m))
    g[:n, :n], g[:n, n + 2 :] = model.a, model.b
    g[n:, :n], g[n:, n + 2 :] = model.theta_v @ model.a, model.theta_v @ model.b
    return np.ascontiguousarray(g.T)


def _floats(array: np.ndarray) -> np.ndarray:
    """``array`` as a C-contiguous float64 array (what the compiled kernel is compiled for; no copy if it is one)."""
    return np.ascontiguousarray(array, dtype=np.float64)


class Condensing:
    """The LTV-MPC's prediction along a plan, condensed over the horizon: Y_bar, the outputs at steps 1 .. H of
    the model's rollout from z_0 under the plan U_bar, and Gamma = d Y / d U there (``condensed_gamma``).

    For the physics-informed input map the state enters phi only through e = (theta, v) = T z (T = ``theta_v``),
    so the linearized model is the LTI system (A, B) driven by w_k = J^x_k de_k + J^u_k du_k (phi's Jacobians).
    With K_i = C_out A^i B and M_i = T A^i B, fixed for a model and horizon, and W, dE, dU stacked over the
    horizon:

        dY = Kb W,   dE = Mb W,   W = Jx dE + Ju dU,

    Kb block lower-triangular Toeplitz (block (k, j) = K_k-j for j <= k), Mb strictly lower (M_k-1-j for
    j < k), Jx, Ju block diagonal. Hence dE = S dU with (I - Mb Jx) S = Mb Ju, a unit lower-triangular
    system of size 2H, and Gamma = Kb Ju + Kb Jx S. ``testbed.control.kernels`` computes it compiled: the
    sequential rollout (which evaluates phi's Jacobians on the way), every K_i J_j and M_i J_j in one matrix
    product, the blocks, a forward substitution and one product for Gamma. A generic bilinear model (full-rank
    A_k) takes ``LiftedModel.linearize`` and ``condensed_gamma``.

    Args:
        model: a lifted model with ``kind`` ``"bilinear"`` or ``"generic"``.
        horizon: H, steps.
    """

    def __init__(self, model: LiftedModel, horizon: int) -> None:
        self.model, self.horizon = model, horizon
        if model.kind != "bilinear":
            return
        h, (n, m), n_out = horizon, model.b.shape, model.n_out
        self._g_t = _rollout_matrix_t(model)
        impulse = np.empty((h, n, m))  # A^i B
        impulse[0] = model.b
        for i in range(1, h):
            impulse[i] = model.a @ impulse[i - 1]
        outputs, heading_speed = model.outputs @ impulse, model.theta_v @ impulse
        self._km = np.vstack([outputs.reshape(h * n_out, m), heading_speed.reshape(2 * h, m)])
        self._outputs = _floats(model.outputs)

    def condense(self, z0: np.ndarray, plan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the outputs of the rollout at steps 0 .. H, ``((H + 1) n_out,)``: y_0 = C_out z_0, then Y_bar; Gamma
        ``(H n_out, 2H)``) from the lifted state ``z0`` ``(N,)`` about the plan ``plan`` = (u_0, ..., u_H-1), shape
        ``(2H,)``; neither is modified."""
        model, h = self.model, self.horizon
        u = plan.reshape(h, N_INPUTS)
        if model.kind != "bilinear":
            zbar, a_k, b_k = model.linearize(z0, u)
            return (zbar @ model.outputs.T).ravel(), condensed_gamma(model.outputs, a_k, b_k)
        return kernels.condense(
            self._g_t, model.theta_v, self._km, self._outputs, _floats(z0), _floats(u), model.wheelbase
        )

    def qp(
        self,
        z0: np.ndarray,
        plan: np.ndarray,
        tracked: np.ndarray,
        weights: np.ndarray,
        held: tuple[np.ndarray, np.ndarray, float],
        rate_term: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """(the outputs at steps 0 .. H and Gamma, as ``condense``; the tracking part Gamma' Qb Gamma of the Hessian
        if the rule takes it, else None; the exact gradient at the plan) from ``z0`` about ``plan``, for the
        reference as tracked outputs ``tracked`` ``(H n_out,)`` under Qb's diagonal ``weights``, the Hessian
        ``held`` (``HeldHessian.held``) and the input-rate penalty's ``rate_term`` ``(2,)``
        (``testbed.control.kernels.qp_data``)."""
        y, gamma = self.condense(z0, plan)
        y_bar = y[self.model.n_out :]
        tracking, g = kernels.qp_data(y_bar, gamma, _floats(plan), _floats(tracked), weights, held, rate_term)
        return y, gamma, tracking if tracking.size else None, g


def condensed_gamma(outputs: np.ndarray, a_k: np.ndarray, b_k: np.ndarray) -> np.ndarray:
    """Gamma = d Y / d U of the linearized model, Y the outputs at steps 1 .. H, shape ``(H n_out, 2H)``:
    Gamma[k, j] = C_out A_k ... A_j+1 B_j for j <= k (else 0)."""
    h, n = b_k.shape[0], b_k.shape[1]
    sens = np.zeros((h, n, h * N_INPUTS))  # sens[k] = d z_k+1 / dU (zero for inputs after step k)
    for k in range(h):
        if k:
            np.matmul(a_k[k], sens[k - 1], out=sens[k])
        sens[k, :, N_INPUTS * k : N_INPUTS * k + N_INPUTS] = b_k[k]
    return (outputs @ sens).reshape(h * len(outputs), h * N_INPUTS)


def toeplitz_gamma(impulse: np.ndarray) -> np.ndarray:
    """Block lower-triangular Toeplitz Gamma ``(H n_out, 2H)`` from impulse responses C_out A^i B, shape
    ``(H, n_out, 2)`` (the linear model's)."""
    h, n_out = impulse.shape[:2]
    gamma = np.zeros((h, n_out, h, N_INPUTS))
    for k in range(h):
        for j in range(k + 1):
            gamma[k, :, j] = impulse[k - j]
    return gamma.reshape(h * n_out, h * N_INPUTS)


def anchor(frame: str, x: np.ndarray, reference: np.ndarray) -> tuple[float, float, float] | None:
    """The pose (x, y, theta) that ``frame`` moves to the origin: None for ``"world"``, the reference's first
    row for ``"reference"``, the measured state ``x`` for ``"car"``."""
    if frame == "world":
        return None
    pose = reference[0] if frame == "reference" else x
    return float(pose[0]), float(pose[1]), float(pose[2])


def into_frame(pose: tuple[float, float, float], rows: np.ndarray) -> np.ndarray:
    """``rows`` (..., >= 3) whose first three columns are (x, y, theta), in the frame anchored at ``pose``."""
    xa, ya, ta = pose
    c, s = math.cos(ta), math.sin(ta)
    out = np.array(rows, dtype=float)
    dx, dy = out[..., 0] - xa, out[..., 1] - ya
    out[..., 0], out[..., 1], out[..., 2] = c * dx + s * dy, -s * dx + c * dy, out[..., 2] - ta
    return out


def out_of_frame(pose: tuple[float, float, float], rows: np.ndarray) -> np.ndarray:
    """The inverse of ``into_frame``: rows in the frame anchored at ``pose`` back in the world."""
    xa, ya, ta = pose
    c, s = math.cos(ta), math.sin(ta)
    out = np.array(rows, dtype=float)
    px, py = out[..., 0].copy(), out[..., 1].copy()
    out[..., 0], out[..., 1], out[..., 2] = xa + c * px - s * py, ya + s * px + c * py, out[..., 2] + ta
    return out

"""The LTV-MPC's QP data, compiled with numba: the bilinear model's rollout with phi's Jacobians (``roll_out``),
the condensed prediction Y_bar, Gamma = d Y / d U (``condense``), and from them the Hessian's tracking part and the
exact gradient under the held-Hessian rule (``qp_data``): two calls a step, no Python between the horizon's steps.

The algebra is ``testbed.control.lifted.Condensing``'s: the state enters phi only through e = (theta, v) = T z,
so with K_i = C_out A^i B and M_i = T A^i B (fixed for a model and horizon, the rows of ``km``) the outputs'
and e's sensitivities to the stacked phi-perturbations W are the block Toeplitz Kb and Mb; W = Jx dE + Ju dU
gives dE = S dU with (I - Mb Jx) S = Mb Ju (unit lower triangular: a forward substitution that skips the
zero blocks) and Gamma = Kb Ju + Kb Jx S (one BLAS product). In NumPy the rollout alone was 20 Python-level
steps of about 3 us each, and the rest about 40 small NumPy calls (``docs/notes.md``).

phi and its Jacobian entries (``phi_and_jacobians``) are written out here, not compiled from
``testbed.koopman.inputs``, where phi is defined: numba's cache (``cache=True``, machine code in ``__pycache__``
next to this file, so that only the first process after a change compiles it) is invalidated by changes to this
file only, and would keep running a changed phi's old code. ``tests/test_ltv_speed.py`` checks phi equal to
``inputs.phi_one`` bit for bit and the Jacobians against them written out and against finite differences.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from testbed.koopman.inputs import BILINEAR_NAMES

_M = len(BILINEAR_NAMES)
JACOBIAN_ENTRIES = (
    ("theta", 3),
    ("theta", 4),
    ("theta", 5),
    ("theta", 6),
    ("v", 2),
    ("v", 5),
    ("v", 6),
    ("tau", 3),
    ("tau", 4),
    ("delta_cmd", 2),
    ("delta_cmd", 5),
    ("delta_cmd", 6),
)
"""(variable, component of phi) of each entry of phi's Jacobians that varies, in the order ``phi_and_jacobians``
gives them; the others are 0 except d tau / d tau = d delta_cmd / d delta_cmd = 1."""
_VARIABLES = ("tau", "delta_cmd", "theta", "v")
_PLACES = np.array(
    [
        [_VARIABLES.index(variable) // 2, component, _VARIABLES.index(variable) % 2]
        for variable, component in JACOBIAN_ENTRIES
    ]
)
"""Where each of the 12 Jacobian entries goes: (0 for J^u / 1 for J^x, component of phi, column)."""


@numba.njit(cache=True)
def phi_and_jacobians(tau: float, delta_cmd: float, theta: float, v: float, wheelbase: float, out: np.ndarray) -> None:
    """phi's 7 components (``testbed.koopman.inputs.phi_one``'s, in its order of operations), then the 12 entries
    ``JACOBIAN_ENTRIES`` of its Jacobians, into ``out`` ``(19,)``."""
    kappa = math.tan(delta_cmd) / wheelbase
    w = v * kappa
    c, s = math.cos(theta), math.sin(theta)
    tc, ts, wv = tau * c, tau * s, w * v
    cos_delta = math.cos(delta_cmd)
    vd = v / (wheelbase * (cos_delta * cos_delta))
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = tau, delta_cmd, w, tc, ts, wv * c, wv * s
    out[7], out[8], out[9], out[10], out[11], out[12] = -ts, tc, -wv * s, wv * c, kappa, 2 * w * c
    out[13], out[14], out[15], out[16], out[17], out[18] = 2 * w * s, c, s, vd, vd * v * c, vd * v * s


@numba.njit(cache=True)
def roll_out(
    g: np.ndarray, theta_v: np.ndarray, z0: np.ndarray, u: np.ndarray, wheelbase: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bilinear model's rollout from ``z0`` (N,) under the inputs ``u`` (H, 2) and phi's Jacobians along it.

    Args:
        g: G with (z_k+1, theta_k+1, v_k+1) = G (z_k, theta_k, v_k, phi_k), ``(N + 2, N + 2 + 7)``
            (``testbed.control.lifted``'s rollout matrix). theta_v: T, ``(2, N)``. wheelbase: L, m.

    Returns:
        (z_bar ``(H + 1, N)``, J^u_k = d phi_k / d u_k ``(H, 7, 2)``, J^x_k = d phi_k / d (theta_k, v_k)
        ``(H, 7, 2)``).
    """
    h, n = u.shape[0], z0.shape[0]
    width = n + 2 + _M
    row = np.empty(width)
    zbar = np.empty((h + 1, n))
    jacobians = np.zeros((2, h, _M, 2))
    values = np.empty(_M + len(_PLACES))
    row[:n] = z0
    zbar[0] = z0
    for i in range(2):
        row[n + i] = np.dot(theta_v[i], z0)
    for k in range(h):
        phi_and_jacobians(u[k, 0], u[k, 1], row[n], row[n + 1], wheelbase, values)
        row[n + 2 :] = values[:_M]
        for e in range(len(_PLACES)):
            jacobians[_PLACES[e, 0], k, _PLACES[e, 1], _PLACES[e, 2]] = values[_M + e]
        jacobians[0, k, 0, 0] = jacobians[0, k, 1, 1] = 1.0  # d tau / d tau, d delta_cmd / d delta_cmd
        for i in range(n + 2):
            total = 0.0
            for j in range(width):
                total += g[i, j] * row[j]
            if i < n:
                zbar[k + 1, i] = total
            else:
                row[i] = total
        row[:n] = zbar[k + 1]
    return zbar, jacobians[0], jacobians[1]


@numba.njit(cache=True)
def condense(
    g: np.ndarray,
    theta_v: np.ndarray,
    km: np.ndarray,
    outputs_t: np.ndarray,
    z0: np.ndarray,
    u: np.ndarray,
    wheelbase: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(Y_bar ``(H n_out,)``, Gamma ``(H n_out, 2H)``) about the inputs ``u`` (H, 2) from ``z0`` (N,).

    Args:
        g, theta_v, wheelbase: as ``roll_out``. km: the rows K_0 .. K_H-1 (each ``(n_out, 7)``) then M_0 ..
            M_H-1 (each ``(2, 7)``), ``(H n_out + 2H, 7)``. outputs_t: C_out transposed, ``(N, n_out)``.
    """
    h, n_out = u.shape[0], outputs_t.shape[1]
    zbar, ju, jx = roll_out(g, theta_v, z0, u, wheelbase)
    jac = np.empty((_M, 4 * h))  # columns (J^u | J^x, step j, input)
    for j in range(h):
        for b in range(2):
            for i in range(_M):
                jac[i, 2 * j + b] = ju[j, i, b]
                jac[i, 2 * h + 2 * j + b] = jx[j, i, b]
    products = np.dot(km, jac)  # K_i J_j and M_i J_j
    kb_ju, kb_jx = np.zeros((h * n_out, 2 * h)), np.zeros((h * n_out, 2 * h))
    for k in range(h):
        for j in range(k + 1):
            for o in range(n_out):
                for b in range(2):
                    kb_ju[k * n_out + o, 2 * j + b] = products[(k - j) * n_out + o, 2 * j + b]
                    kb_jx[k * n_out + o, 2 * j + b] = products[(k - j) * n_out + o, 2 * h + 2 * j + b]
    sens = np.zeros((2 * h, 2 * h))  # dE / dU: row (k, r) depends on the inputs before step k only
    for k in range(1, h):
        for r in range(2):
            row = 2 * k + r
            for j in range(k):
                base = h * n_out + 2 * (k - 1 - j) + r
                for b in range(2):
                    sens[row, 2 * j + b] = products[base, 2 * j + b]  # Mb Ju
            for j in range(k):
                base = h * n_out + 2 * (k - 1 - j) + r
                for b in range(2):
                    coef = products[base, 2 * h + 2 * j + b]  # (Mb Jx)[row, (j, b)]
                    for col in range(2 * j):  # row (j, b) of S is zero from column 2j on
                        sens[row, col] += coef * sens[2 * j + b, col]
    gamma = kb_ju + np.dot(kb_jx, sens)
    y_bar = np.dot(zbar[1:], outputs_t)
    return y_bar.reshape(-1), gamma


@numba.njit(cache=True)
def qp_data(
    y_bar: np.ndarray,
    gamma: np.ndarray,
    plan: np.ndarray,
    tracked: np.ndarray,
    weights: np.ndarray,
    held: tuple[np.ndarray, np.ndarray, float],
    rate_term: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(the new tracking part of the Hessian or a (0, 0) array to keep the held one, the exact gradient at the plan)
    of the prediction Y_bar ``(H n_out,)``, Gamma ``(H n_out, 2H)`` about ``plan`` ``(2H,)``.

    Args:
        tracked: the reference as tracked outputs, ``(H n_out,)``. weights: Qb's diagonal, ``(H n_out,)``. held:
            (the Gamma the held Hessian was made of, its tracking part, the largest change of an entry of Gamma
            that keeps it; < 0: never keep, the ``testbed.control.hessian`` rule). rate_term: what the input-rate
            penalty adds to the gradient's first two entries, ``(2,)``.

    The gradient is Gamma' Qb (Y_bar - R) - H_t U_bar with H_t the tracking part used: with this step's own,
    Gamma' Qb (Y_bar - R - Gamma U_bar).
    """
    held_gamma, held_tracking, limit = held
    keep = limit >= 0.0 and np.abs(gamma - held_gamma).max() <= limit
    weighted = np.empty_like(gamma)
    for i in range(gamma.shape[0]):
        weighted[i] = weights[i] * gamma[i]
    if keep:
        tracking = np.zeros((0, 0))
        gradient = np.dot(weighted.T, y_bar - tracked) - np.dot(held_tracking, plan)
    else:
        tracking = np.dot(gamma.T, weighted)
        gradient = np.dot(weighted.T, y_bar - tracked - np.dot(gamma, plan))
    gradient[:2] -= rate_term
    return tracking, gradient

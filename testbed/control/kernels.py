"""The LTV-MPC's QP data, compiled with numba: the bilinear model's rollout with phi's Jacobians (``roll_out``),
the outputs along it (y_0, then the condensed prediction Y_bar) and Gamma = d Y / d U (``condense``), and from them
the Hessian's tracking part and the exact gradient under the held-Hessian rule (``qp_data``): two calls a step, no
Python between the horizon's steps.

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


@numba.njit(cache=True)
def phi_and_jacobians(
    tau: float,
    delta_cmd: float,
    theta: float,
    v: float,
    wheelbase: float,
    phi: np.ndarray,
    ju: np.ndarray,
    jx: np.ndarray,
) -> None:
    """phi's 7 components (``testbed.koopman.inputs.phi_one``'s, in its order of operations) into ``phi`` ``(7,)``,
    and the entries of its Jacobians d phi / d(tau, delta_cmd) and d phi / d(theta, v) that are not 0 into ``ju``
    and ``jx`` ``(7, 2)`` (give them zeros: the others are not written)."""
    kappa = math.tan(delta_cmd) / wheelbase
    w = v * kappa
    c, s = math.cos(theta), math.sin(theta)
    tc, ts, wv = tau * c, tau * s, w * v
    cos_delta = math.cos(delta_cmd)
    vd = v / (wheelbase * (cos_delta * cos_delta))  # v d(kappa) / d(delta_cmd)
    phi[0], phi[1], phi[2], phi[3], phi[4], phi[5], phi[6] = tau, delta_cmd, w, tc, ts, wv * c, wv * s
    jx[3, 0], jx[4, 0], jx[5, 0], jx[6, 0] = -ts, tc, -wv * s, wv * c
    jx[2, 1], jx[5, 1], jx[6, 1] = kappa, 2 * w * c, 2 * w * s
    ju[0, 0], ju[3, 0], ju[4, 0] = 1.0, c, s
    ju[1, 1], ju[2, 1], ju[5, 1], ju[6, 1] = 1.0, vd, vd * v * c, vd * v * s


@numba.njit(cache=True)
def roll_out(
    g_t: np.ndarray, theta_v: np.ndarray, z0: np.ndarray, u: np.ndarray, wheelbase: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bilinear model's rollout from ``z0`` (N,) under the inputs ``u`` (H, 2) and phi's Jacobians along it.

    Args:
        g_t: G transposed, with (z_k+1, theta_k+1, v_k+1) = G (z_k, theta_k, v_k, phi_k), ``(N + 2 + 7, N + 2)``
            (``testbed.control.lifted``'s rollout matrix). theta_v: T, ``(2, N)``. wheelbase: L, m.

    Returns:
        (z_bar ``(H + 1, N)``, J^u_k = d phi_k / d u_k ``(H, 7, 2)``, J^x_k = d phi_k / d (theta_k, v_k)
        ``(H, 7, 2)``).

    Each step adds G's columns times the entries of (z_k, theta_k, v_k, phi_k) in order, each into every row at
    once (a loop the compiler vectorizes; the sums are those of the row-by-row dot products, term by term).
    """
    h, n = u.shape[0], z0.shape[0]
    width, rows = g_t.shape
    row = np.empty(width)
    total = np.empty(rows)
    zbar = np.empty((h + 1, n))
    ju, jx = np.zeros((h, _M, 2)), np.zeros((h, _M, 2))
    row[:n] = z0
    zbar[0] = z0
    for i in range(2):
        row[n + i] = np.dot(theta_v[i], z0)
    for k in range(h):
        phi_and_jacobians(u[k, 0], u[k, 1], row[n], row[n + 1], wheelbase, row[n + 2 :], ju[k], jx[k])
        total[:] = 0.0
        for j in range(width):
            entry = row[j]
            for i in range(rows):
                total[i] += g_t[j, i] * entry
        zbar[k + 1] = total[:n]
        row[:rows] = total
    return zbar, ju, jx


@numba.njit(cache=True)
def condense(
    g_t: np.ndarray,
    theta_v: np.ndarray,
    km: np.ndarray,
    outputs: np.ndarray,
    z0: np.ndarray,
    u: np.ndarray,
    wheelbase: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(the outputs at steps 0 .. H ``((H + 1) n_out,)``: y_0 = C_out z_0, then Y_bar; Gamma ``(H n_out, 2H)``)
    about the inputs ``u`` (H, 2) from ``z0`` (N,).

    Args:
        g_t, theta_v, wheelbase: as ``roll_out``. km: the rows K_0 .. K_H-1 (each ``(n_out, 7)``) then M_0 ..
            M_H-1 (each ``(2, 7)``), ``(H n_out + 2H, 7)``. outputs: C_out, ``(n_out, N)``.
    """
    h, n_out, n = u.shape[0], outputs.shape[0], z0.shape[0]
    zbar, ju, jx = roll_out(g_t, theta_v, z0, u, wheelbase)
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
    y = np.empty((h + 1) * n_out)
    for k in range(h + 1):
        for o in range(n_out):
            total = 0.0
            for i in range(n):
                total += outputs[o, i] * zbar[k, i]
            y[k * n_out + o] = total
    return y, gamma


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
    Gamma' Qb (Y_bar - R - Gamma U_bar). The rule's check stops at the first entry of Gamma that moved too far.
    """
    held_gamma, held_tracking, limit = held
    rows, size = gamma.shape
    keep = limit >= 0.0
    if keep:
        for i in range(rows):
            for c in range(size):
                if not abs(gamma[i, c] - held_gamma[i, c]) <= limit:  # a NaN does not keep it either
                    keep = False
                    break
            if not keep:
                break
    error = y_bar - tracked
    if keep:
        tracking = np.zeros((0, 0))
        scaled = weights * error
        gradient = np.dot(scaled, gamma) - np.dot(held_tracking, plan)
    else:
        weighted = np.empty_like(gamma)
        for i in range(rows):
            weighted[i] = weights[i] * gamma[i]
        tracking = np.dot(gamma.T, weighted)
        gradient = np.dot(weighted.T, error - np.dot(gamma, plan))
    gradient[:2] -= rate_term
    return tracking, gradient

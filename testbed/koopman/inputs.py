"""How the inputs enter a lifted model: as they are, through the car's input map phi(x, u) (DESIGN.md §7), or
multiplying the lifted state.

``"linear"``: z+ = A z + B u with u = (tau, delta_cmd) (eq. 7 of the paper). ``"generic"``: the generic
bilinear model z+ = A z + B u + sum_i u_i N_i z (inputs times the lifted state, no knowledge of the car),
fit as z+ = A z + [B N_1 N_2] (u, u_1 z, u_2 z). ``"bilinear"``, the physics-informed input map:
z+ = A z + B phi(x, u) with

    phi(x, u) = (tau, delta_cmd, w, tau cos theta, tau sin theta, w v cos theta, w v sin theta),
    w = v tan(delta_cmd) / L,

the yaw rate the steering command asks for: the products of state and input through which the car's
kinematics act, which no linear-in-u model can express. phi is defined once (``_phi``) and evaluated on
arrays (``lift_inputs``, EDMD's fit) or on floats (``phi_one``, an MPC's rollout), with its derivatives
on floats (``phi_and_jacobians_one``: the entries ``JACOBIAN_ENTRIES``) for the LTV-MPC's linearization.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np

from testbed.car.vehicle import WHEELBASE_M

INPUT_NAMES = ("tau", "delta_cmd")
"""The inputs u, ``[-, rad]``."""
INPUT_LIFTINGS = ("linear", "bilinear", "generic")
"""How the inputs enter: ``"linear"`` (u itself), ``"bilinear"`` (phi(x, u)) or ``"generic"`` (u, u_1 z, u_2 z)."""
BILINEAR_NAMES = (
    "tau",
    "delta_cmd",
    "w_cmd",
    "tau*cos(theta)",
    "tau*sin(theta)",
    "w_cmd*v*cos(theta)",
    "w_cmd*v*sin(theta)",
)
"""Names of the components of phi(x, u)."""


def input_names(kind: str, feature_names: Sequence[str] = ()) -> tuple[str, ...]:
    """Names of the (lifted) inputs of input lifting ``kind`` (``"generic"``: from the lift's ``feature_names``)."""
    if kind == "generic":
        return (*INPUT_NAMES, *(f"{u}*{z}" for u in INPUT_NAMES for z in feature_names))
    return INPUT_NAMES if kind == "linear" else BILINEAR_NAMES


def n_lifted_inputs(kind: str, n_features: int) -> int:
    """The number of lifted inputs of ``kind`` for a lift of ``n_features`` observables."""
    return {"linear": 2, "bilinear": len(BILINEAR_NAMES)}.get(kind, 2 + 2 * n_features)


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
"""(variable, component of phi) of each entry of phi's Jacobians that varies, in the order ``phi_and_jacobians_one``
gives them; the others are 0 except d tau / d tau = d delta_cmd / d delta_cmd = 1."""


def _phi(
    tau: Any, delta_cmd: Any, theta: Any, v: Any, lib: ModuleType, wheelbase: float, *, jacobians: bool = False
) -> tuple[Any, ...]:
    """phi's components from (tau, delta_cmd, theta, v), with ``lib``'s tan, cos and sin (numpy or math), for a
    car of wheelbase ``wheelbase`` (m); with ``jacobians``, then the entries ``JACOBIAN_ENTRIES`` of its
    derivatives."""
    kappa = lib.tan(delta_cmd) / wheelbase
    w = v * kappa
    c, s = lib.cos(theta), lib.sin(theta)
    tc, ts, wv = tau * c, tau * s, w * v
    phi = (tau, delta_cmd, w, tc, ts, wv * c, wv * s)
    if not jacobians:
        return phi
    cos_delta = lib.cos(delta_cmd)
    vd = v / (wheelbase * (cos_delta * cos_delta))  # v d(kappa)/d(delta_cmd): x * x as NumPy and the kernel square
    return (*phi, -ts, tc, -wv * s, wv * c, kappa, 2 * w * c, 2 * w * s, c, s, vd, vd * v * c, vd * v * s)


def lift_inputs(
    kind: str, x: np.ndarray, u: np.ndarray, z: np.ndarray | None = None, wheelbase: float = WHEELBASE_M
) -> np.ndarray:
    """The inputs as the model takes them: ``u`` itself, phi(x, u), or (u, u_1 z, u_2 z).

    Args:
        kind: ``"linear"``, ``"bilinear"`` or ``"generic"``.
        x: states (x, y, theta, v, delta), shape ``(..., 5)``.
        u: inputs (tau, delta_cmd), shape ``(..., 2)``.
        z: the lifted states, shape ``(..., N)`` (``"generic"`` only).
        wheelbase: the car's L in phi's w, m (Nigel's by default).

    Returns:
        shape ``(..., m)`` with m = ``n_lifted_inputs(kind, N)``.
    """
    if kind == "linear":
        return u
    if kind == "generic":
        if z is None:
            raise ValueError("lift_inputs: generic inputs need the lifted state z")
        return np.concatenate([u, u[..., :1] * z, u[..., 1:] * z], axis=-1)
    return np.stack(_phi(u[..., 0], u[..., 1], x[..., 2], x[..., 3], np, wheelbase), axis=-1)


def phi_one(tau: float, delta_cmd: float, theta: float, v: float, wheelbase: float = WHEELBASE_M) -> tuple[float, ...]:
    """phi(x, u) of one state and input, on floats: the 7 components of ``BILINEAR_NAMES``."""
    return _phi(tau, delta_cmd, theta, v, math, wheelbase)


def phi_and_jacobians_one(
    tau: float, delta_cmd: float, theta: float, v: float, wheelbase: float = WHEELBASE_M
) -> tuple[float, ...]:
    """phi(x, u) of one state and input and its Jacobians, on floats: the 7 components of ``BILINEAR_NAMES``, then
    the 12 entries of ``JACOBIAN_ENTRIES``."""
    return _phi(tau, delta_cmd, theta, v, math, wheelbase, jacobians=True)

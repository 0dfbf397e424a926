"""The kinematic-bicycle NMPC's prediction model: the exact discrete map over one control period.

State s = (x, y, theta, v), input u = (v_cmd, delta), held over a control period dt. The speed lag is
solved exactly, v(t) = v_cmd + (v - v_cmd) e^(-t/T_v) (so v+ = v + (1 - e^(-dt/T_v)) (v_cmd - v)), and with
it the heading, theta(t) = theta + tan(delta) / L * S(t), S(t) = v_cmd t + (v - v_cmd) T_v (1 - e^(-t/T_v)).
What is left, x+ = x + int_0^dt v cos(theta) dt and y+ likewise, is a quadrature of a smooth integrand, done
by n-point Gauss-Legendre. ``bicycle_jacobians`` differentiates this discrete map exactly. The servo's slew
limit is not modelled (nor was it in the paper's baseline). The model's parameters (wheelbase, speed lag,
control rate) are the identified ``BicycleSettings`` of ``testbed.plants.kinematic``.
"""

from __future__ import annotations

import math

import numpy as np

from testbed.plants.kinematic import BicycleSettings

N_STATES = 4
"""Model states (x, y, theta, v)."""
N_INPUTS = 2
"""Model inputs (v_cmd, delta)."""
QUADRATURE_NODES = 4
"""Default Gauss-Legendre nodes of the position quadrature over one period."""


class Discretization:
    """The discrete bicycle map f over one period (module docstring), vectorized over leading axes.

    ``n_states``, ``a_mask`` and ``b_mask`` (the structural nonzeros of A = df/ds and B = df/du) are what the
    NMPC's sparse QP is laid out by.

    Args:
        bicycle: the model's parameters (wheelbase, speed lag; dt is the period of its control rate).
        quadrature_nodes: Gauss-Legendre nodes of the position quadrature, 1..10.
    """

    def __init__(self, bicycle: BicycleSettings, quadrature_nodes: int = QUADRATURE_NODES):
        dt, lag = 1.0 / bicycle.control_rate_hz, bicycle.speed_lag_s
        nodes, weights = np.polynomial.legendre.leggauss(quadrature_nodes)
        self.dt, self.inv_l = dt, 1.0 / bicycle.wheelbase_m
        self.t = 0.5 * dt * (nodes + 1.0)
        self.w = 0.5 * dt * weights
        self.decay_i = np.exp(-self.t / lag)  # e^(-t_i/T_v)
        self.area_i = lag * (1.0 - self.decay_i)  # d S(t_i) / d v
        self.decay = math.exp(-dt / lag)
        self.area = lag * (1.0 - self.decay)
        self._speed_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    n_states = N_STATES
    # rows x, y, theta, v; columns s or (v_cmd, delta)
    a_mask = np.array([[1, 0, 1, 1], [0, 1, 1, 1], [0, 0, 1, 1], [0, 0, 0, 1]], dtype=bool)
    b_mask = np.array([[1, 1], [1, 1], [1, 1], [1, 0]], dtype=bool)

    def _nodes(self, s: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
        v, vc = s[..., 3], u[..., 0]
        tan = np.tan(u[..., 1])
        kappa = tan * self.inv_l
        lagging = (v - vc)[..., None]
        v_i = vc[..., None] + lagging * self.decay_i
        s_i = vc[..., None] * self.t + lagging * self.area_i
        theta_i = s[..., 2, None] + kappa[..., None] * s_i
        travel = vc * self.dt + (v - vc) * self.area
        return v, vc, tan, kappa, v_i, s_i, theta_i, travel

    def step(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        v, vc, _, kappa, v_i, _, theta_i, travel = self._nodes(s, u)
        out = np.empty(np.broadcast_shapes(s.shape, (*u.shape[:-1], N_STATES)))
        out[..., 0] = s[..., 0] + (self.w * v_i * np.cos(theta_i)).sum(-1)
        out[..., 1] = s[..., 1] + (self.w * v_i * np.sin(theta_i)).sum(-1)
        out[..., 2] = s[..., 2] + kappa * travel
        out[..., 3] = vc + (v - vc) * self.decay
        return out

    def linearize(self, s: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v, vc, tan, kappa, v_i, s_i, theta_i, travel = self._nodes(s, u)
        shape = np.broadcast_shapes(s.shape[:-1], u.shape[:-1])
        dkappa = (1.0 + tan * tan) * self.inv_l
        wc, ws = self.w * np.cos(theta_i), self.w * np.sin(theta_i)
        wvc, wvs = wc * v_i, ws * v_i
        k = kappa[..., None]
        dth_dv, dth_dvc, dth_dd = k * self.area_i, k * (self.t - self.area_i), dkappa[..., None] * s_i
        dvi_dvc = 1.0 - self.decay_i
        out = np.empty((*shape, N_STATES))
        out[..., 0] = s[..., 0] + wvc.sum(-1)
        out[..., 1] = s[..., 1] + wvs.sum(-1)
        out[..., 2] = s[..., 2] + kappa * travel
        out[..., 3] = vc + (v - vc) * self.decay
        a = np.zeros((*shape, N_STATES, N_STATES))
        b = np.zeros((*shape, N_STATES, N_INPUTS))
        a[..., 0, 0] = a[..., 1, 1] = a[..., 2, 2] = 1.0
        a[..., 0, 2] = -wvs.sum(-1)
        a[..., 0, 3] = (wc * self.decay_i - wvs * dth_dv).sum(-1)
        a[..., 1, 2] = wvc.sum(-1)
        a[..., 1, 3] = (ws * self.decay_i + wvc * dth_dv).sum(-1)
        a[..., 2, 3] = kappa * self.area
        a[..., 3, 3] = self.decay
        b[..., 0, 0] = (wc * dvi_dvc - wvs * dth_dvc).sum(-1)
        b[..., 0, 1] = -(wvs * dth_dd).sum(-1)
        b[..., 1, 0] = (ws * dvi_dvc + wvc * dth_dvc).sum(-1)
        b[..., 1, 1] = (wvc * dth_dd).sum(-1)
        b[..., 2, 0] = kappa * (self.dt - self.area)
        b[..., 2, 1] = dkappa * travel
        b[..., 3, 0] = 1.0 - self.decay
        return out, a, b

    def rollout(self, s0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States at steps 0..n, shape ``(..., n + 1, 4)``, from ``s0`` ``(..., 4)`` under ``u`` ``(..., n, 2)``.

        The same map as ``step`` applied n times, arranged so that nothing loops over time: the speed is a
        linear recurrence (a lower-triangular matrix), the heading and position are cumulative sums.
        """
        n = u.shape[-2]
        power, gain = self._speed_matrices(n)
        vc = u[..., 0]
        kappa = np.tan(u[..., 1]) * self.inv_l
        speed = s0[..., 3, None] * power + vc @ gain.T
        lagging = speed[..., :-1] - vc
        v_i = vc[..., None] + lagging[..., None] * self.decay_i
        s_i = vc[..., None] * self.t + lagging[..., None] * self.area_i
        shape = np.broadcast_shapes(s0.shape[:-1], u.shape[:-2])
        out = np.empty((*shape, n + 1, N_STATES))
        out[..., 0, :] = s0
        out[..., 1:, 2] = s0[..., 2, None] + np.cumsum(kappa * (vc * self.dt + lagging * self.area), axis=-1)
        theta_i = out[..., :-1, 2, None] + kappa[..., None] * s_i
        wv = self.w * v_i
        out[..., 1:, 0] = s0[..., 0, None] + np.cumsum((wv * np.cos(theta_i)).sum(-1), axis=-1)
        out[..., 1:, 1] = s0[..., 1, None] + np.cumsum((wv * np.sin(theta_i)).sum(-1), axis=-1)
        out[..., 1:, 3] = speed[..., 1:]
        return out

    def _speed_matrices(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(e^(-k dt/T_v), k = 0..n) and G with v_k = e^(-k dt/T_v) v_0 + sum_j G[k, j] v_cmd,j."""
        if n not in self._speed_cache:
            k = np.arange(n + 1)
            lag = np.subtract.outer(k, k[:-1]) - 1
            gain = np.where(lag >= 0, (1.0 - self.decay) * self.decay ** np.maximum(lag, 0), 0.0)
            self._speed_cache[n] = (self.decay**k, gain)
        return self._speed_cache[n]


def bicycle_step(
    s: np.ndarray, u: np.ndarray, bicycle: BicycleSettings | None = None, *, quadrature_nodes: int = QUADRATURE_NODES
) -> np.ndarray:
    """The NMPC's discrete kinematic bicycle f over one control period (module docstring).

    Args:
        s: states (x, y, theta, v), shape ``(..., 4)``, ``[m, m, rad, m/s]``.
        u: inputs (v_cmd, delta) held over the period, shape ``(..., 2)`` (broadcast against ``s``),
            ``[m/s, rad]``; not clipped.
        bicycle: the model's parameters (wheelbase, speed lag, control rate); defaults if None.
        quadrature_nodes: Gauss-Legendre nodes of the position quadrature.

    Returns:
        the states one period later, shape ``(..., 4)``.
    """
    model = Discretization(bicycle or BicycleSettings(), quadrature_nodes)
    return model.step(np.asarray(s, dtype=float), np.asarray(u, dtype=float))


def bicycle_jacobians(
    s: np.ndarray, u: np.ndarray, bicycle: BicycleSettings | None = None, *, quadrature_nodes: int = QUADRATURE_NODES
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f and its exact Jacobians (``bicycle_step``'s arguments).

    Returns:
        (f(s, u) shape ``(..., 4)``, A = df/ds shape ``(..., 4, 4)``, B = df/du shape ``(..., 4, 2)``).
    """
    model = Discretization(bicycle or BicycleSettings(), quadrature_nodes)
    return model.linearize(np.asarray(s, dtype=float), np.asarray(u, dtype=float))


def bicycle_predict(
    s0: np.ndarray, u: np.ndarray, bicycle: BicycleSettings | None = None, *, quadrature_nodes: int = QUADRATURE_NODES
) -> np.ndarray:
    """States (x, y, theta, v) at steps 0 .. n, shape ``(n + 1, 4)``, from ``s0`` ``(4,)`` under inputs
    (v_cmd, delta) ``u`` ``(n, 2)``, by ``bicycle_step``."""
    model = Discretization(bicycle or BicycleSettings(), quadrature_nodes)
    return model.rollout(np.asarray(s0, dtype=float), np.asarray(u, dtype=float))

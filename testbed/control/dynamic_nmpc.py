"""Dynamic-bicycle NMPC: the kinematic NMPC's SQP on OSQP (``testbed.control.nmpc``) over a single-track model
with saturating tires.

Model: ``testbed.plants.dynamic.dynamic_rates`` (Fiala tires, C(v) = C_0 + C_1 |v_x|, mu) with the parameters of
an identified ``DynamicBicycleSettings`` (``testbed.identify.dynamic.identify_dynamic_bicycle``), state
s = (x, y, theta, v_x, v_y, omega) at the rear axle (the car's reference point; the ODE runs at the CG),
input u = (v_cmd, delta) held over a control period, integrated by ``model_substeps`` RK4 steps. The Jacobians
A = df/ds, B = df/du are forward differences, evaluated for the whole horizon in one batched call. The cost,
bounds, SQP, line search, warm start, delay compensation and failure policy are the kinematic NMPC's; the
cost weighs (x, y, theta, v) as there, and leaves v_y and omega free.

The state the controller is given is (x, y, theta, v, delta, omega, v_y). Under ``ideal`` the closed loop hands
it the true v_y; where v_y is not measured (NaN: every realism profile, since no sensor of the car measures it)
the controller uses its own prediction, the previous plan's v_y one step ahead (0 after a reset).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.car.vehicle import THROTTLE_MAX
from testbed.control.bicycle import N_INPUTS
from testbed.control.nmpc import BicycleNMPC, NMPCSettings
from testbed.errors import ConfigError
from testbed.files import json_ready
from testbed.plants.base import rk4_step
from testbed.plants.dynamic import DynamicBicycleSettings, dynamic_rates
from testbed.plants.kinematic import BicycleSettings

N_DYNAMIC = 6
"""Model states (x, y, theta, v_x, v_y, omega)."""
_EPS = 1e-6


@dataclasses.dataclass(frozen=True, kw_only=True)
class DynamicNMPCSettings(NMPCSettings):
    """``NMPCSettings`` with the dynamic model's integration; by default one SQP iteration per step (real-time
    iteration) on one RK4 step per period (why: ``docs/notes.md``).

    Attributes:
        model_substeps: RK4 steps per control period of the prediction model.
    """

    real_time: bool = True
    model_substeps: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.model_substeps, bool) or not isinstance(self.model_substeps, int) or self.model_substeps < 1:
            raise ConfigError(
                f"DynamicNMPCSettings: model_substeps must be an integer >= 1, got {self.model_substeps!r}"
            )


class DynamicDiscretization:
    """The discrete dynamic bicycle over one control period (module docstring), vectorized over leading axes."""

    n_states = N_DYNAMIC
    a_mask = np.ones((N_DYNAMIC, N_DYNAMIC), dtype=bool)
    b_mask = np.ones((N_DYNAMIC, N_INPUTS), dtype=bool)

    def __init__(self, car: DynamicBicycleSettings, substeps: int) -> None:
        self.car = car
        self.dt = 1.0 / car.control_rate_hz
        self._h = self.dt / substeps
        self._substeps = substeps
        self._lr = car.cg_to_rear_m

    def _moved(self, state: np.ndarray, sign: float) -> np.ndarray:
        """The rear-axle state moved to the CG (``sign`` 1) or the CG state back to the rear axle (-1)."""
        out = np.array(state, dtype=float)
        lr = sign * self._lr
        out[..., 0] += lr * np.cos(state[..., 2])
        out[..., 1] += lr * np.sin(state[..., 2])
        out[..., 4] += lr * state[..., 5]
        return out

    def _advance(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The CG state one period later under ``u`` held."""
        v_cmd, delta = u[..., 0], u[..., 1]
        for _ in range(self._substeps):
            z = rk4_step(lambda _t, zz: dynamic_rates(zz, v_cmd, delta, self.car), 0.0, z, self._h)
        return z

    def step(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """f(s, u): the rear-axle state one period later, shape ``broadcast(s, u)[:-1] + (6,)``."""
        s, u = np.asarray(s, dtype=float), np.asarray(u, dtype=float)
        shape = np.broadcast_shapes(s.shape[:-1], u.shape[:-1])
        s, u = np.broadcast_to(s, (*shape, N_DYNAMIC)), np.broadcast_to(u, (*shape, N_INPUTS))
        return self._moved(self._advance(self._moved(s, 1.0), u), -1.0)

    def linearize(self, s: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f(s, u), A, B) by forward differences, every step of ``s`` ``(..., 6)``, ``u`` ``(..., 2)`` at once."""
        s, u = np.asarray(s, dtype=float), np.asarray(u, dtype=float)
        n, m = N_DYNAMIC, N_INPUTS
        hs = _EPS * np.maximum(1.0, np.abs(s))
        hu = _EPS * np.maximum(1.0, np.abs(u))
        ss = np.repeat(s[..., None, :], 1 + n + m, axis=-2)
        uu = np.repeat(u[..., None, :], 1 + n + m, axis=-2)
        idx = np.arange(n)
        ss[..., 1 + idx, idx] += hs
        uu[..., 1 + n + np.arange(m), np.arange(m)] += hu
        f = self.step(ss, uu)
        base = f[..., 0, :]
        a = np.swapaxes((f[..., 1 : 1 + n, :] - base[..., None, :]) / hs[..., :, None], -1, -2)
        b = np.swapaxes((f[..., 1 + n :, :] - base[..., None, :]) / hu[..., :, None], -1, -2)
        return base, a, b

    def rollout(self, s0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States at steps 0..n, shape ``(..., n + 1, 6)``, from ``s0`` ``(..., 6)`` under ``u`` ``(..., n, 2)``."""
        s0, u = np.asarray(s0, dtype=float), np.asarray(u, dtype=float)
        shape = np.broadcast_shapes(s0.shape[:-1], u.shape[:-2])
        out = np.empty((*shape, u.shape[-2] + 1, N_DYNAMIC))
        out[..., 0, :] = self._moved(s0, 1.0)  # integrated at the CG, moved back to the rear axle once
        for k in range(u.shape[-2]):
            out[..., k + 1, :] = self._advance(out[..., k, :], u[..., k, :])
        return self._moved(out, -1.0)


class DynamicBicycleNMPC(BicycleNMPC):
    """NMPC on the identified dynamic bicycle (module docstring); a ``testbed.control.plan.Controller``.

    Args:
        car: the identified model (``identify_dynamic_bicycle``), or Nigel's published figures with linear tires.
        settings: cost, bounds, solver and model-integration settings; defaults if None.
    """

    name = "dynamic-bicycle"
    state_size = 7

    def __init__(
        self,
        car: DynamicBicycleSettings | None = None,
        settings: DynamicNMPCSettings | None = None,
        drive_max: float = THROTTLE_MAX,
    ) -> None:
        self.car = car or DynamicBicycleSettings()
        kinematic = BicycleSettings(
            wheelbase_m=self.car.cg_to_front_m + self.car.cg_to_rear_m,
            speed_lag_s=self.car.speed_lag_s,
            control_rate_hz=self.car.control_rate_hz,
            speed_map_tau=self.car.speed_map_tau,
            speed_map_mps=self.car.speed_map_mps,
        )
        super().__init__(kinematic, settings or DynamicNMPCSettings(), drive_max)

    def _make_model(self) -> DynamicDiscretization:
        return DynamicDiscretization(self.car, self.settings.model_substeps)

    def describe(self) -> dict[str, Any]:
        """The settings and, under ``"car"``, the identified model's, JSON-ready."""
        return json_ready({**dataclasses.asdict(self.settings), "car": dataclasses.asdict(self.car)})

    def reset(self, x0: np.ndarray, u0: np.ndarray) -> None:
        self._planned = None
        super().reset(x0, u0)

    def _initial_state(self, x: np.ndarray) -> np.ndarray:
        """(x, y, theta, v, v_y, omega) from (x, y, theta, v, delta, omega, v_y); v_y predicted where not given."""
        planned = getattr(self, "_planned", None)
        predicted = float(planned[1, 4]) if planned is not None else 0.0
        vy = float(x[6]) if math.isfinite(x[6]) else predicted
        return np.array([x[0], x[1], x[2], x[3], vy, x[5]])

"""The dynamic bicycle identified from a campaign's runs, as one would on a real car's logs.

``identify_dynamic_bicycle`` takes the tau -> v map and the speed lag from the straight runs
(``identify_bicycle``), and each axle's tire (C_0, C_1 and the shared mu of ``DynamicBicycleSettings``) from
every other run's logged motion: the single-track model's force and moment balance,

    F_f cos(delta) = (m a_y l_r + I_z omega') / L,    F_r = (m a_y l_f - I_z omega') / L,
    a_y = v_y,cg' + omega v_x,    v_y,cg = v_y + l_r omega   (v_y logged at the rear axle),

gives each axle's lateral force at each quasi-steady sample (derivatives by central differences), and the slip
angles alpha_r = atan2(v_y, v_x), alpha_f = atan2(v_y + L omega, v_x) - delta where it acts. A robust
least-squares fit (``scipy.optimize.least_squares``, soft-L1 loss) of the Fiala curve to these (alpha, v_x, F)
samples, residuals scaled by the axle's load, gives the tire: first the front axle's (C_0, C_1, mu), since the
undriven axle's force plateau is the road's friction, then the rear's (C_0, C_1) at that mu (a driven rear
axle spends some grip on traction and saturates a few per cent lower; a friction circle would model it, the
single-track model here does not).

The speed term C_1 (stiffness growing with speed, C = C_0 + C_1 |v_x|) is kept only where the data ask for it:
each axle is fitted with C_1 = 0 and with C_1 free, and C_1 stays only if it lowers that axle's residual RMS by
more than ``SPEED_TERM_GAIN``. A tire's stiffness does not grow with speed (the slip-tire car's does not); MuJoCo's
contact friction, a damper on slip velocity, gives one that does (``nigel-contact``), and so may a real car's
logs if something else in them scales with speed. Mass, yaw inertia and CG position are the car's
published figures (``testbed.car.vehicle``; they are weighed and measured, not fitted). Samples below
``MIN_SPEED_MPS`` or with a sideslip beyond ``MAX_SIDESLIP_RAD`` (a spinning car) are left out.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from testbed.errors import DataError
from testbed.identify.kinematic import identify_bicycle
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.tires import fiala_force

MIN_SPEED_MPS = 0.2
"""Samples slower than this carry no usable slip angle."""
MAX_SIDESLIP_RAD = 0.6
"""Samples whose rear-axle sideslip exceeds this are a spin, not a tire curve."""
STEADY_YAW_ACC = 1.0
"""Samples whose yaw acceleration exceeds this, rad/s^2, are transients (their forces rest on noisy derivatives)."""
MAX_SAMPLES = 30000
"""At most this many samples (evenly thinned) enter the fit."""
SPEED_TERM_GAIN = 0.10
"""The speed term C_1 is kept when it lowers an axle's residual RMS by more than this share (module docstring)."""


@dataclasses.dataclass(frozen=True)
class TireFit:
    """What the tire fit used and how well it fits: samples, residual RMS per axle (N), the largest slip angle,
    and per axle whether the speed term C_1 was kept (``SPEED_TERM_GAIN``)."""

    samples: int
    rms_front_n: float
    rms_rear_n: float
    max_slip_rad: float
    speed_term_front: bool = False
    speed_term_rear: bool = False

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def axle_samples(runs: Iterable[Any], settings: DynamicBicycleSettings) -> dict[str, np.ndarray]:
    """Every usable sample's (speed, front and rear slip angle, front and rear lateral force) from the runs that
    are not straights (module docstring).

    Raises:
        DataError: a run without a ``vy`` column (written before vy was logged), or no usable sample.
    """
    m, iz = settings.mass_kg, settings.yaw_inertia_kgm2
    lf, lr = settings.cg_to_front_m, settings.cg_to_rear_m
    length = lf + lr
    parts: list[np.ndarray] = []
    for run in runs:
        if run.meta.get("maneuver") == "straight" or len(run.t) < 5:
            continue
        if run.vy is None:
            raise DataError(
                f"run {run.meta.get('run_id', '?')}: no vy column (written before vy was logged); the dynamic "
                "bicycle is identified from vy: run the campaign again"
            )
        t = run.t
        vx, omega, delta = run.states[:, 3], run.states[:, 4], run.states[:, 5]
        vy = run.vy
        vy_cg = vy + lr * omega
        a_y = np.gradient(vy_cg, t) + omega * vx
        d_omega = np.gradient(omega, t)
        front = (m * a_y * lr + iz * d_omega) / length / np.cos(delta)
        rear = (m * a_y * lf - iz * d_omega) / length
        alpha_f = np.arctan2(vy + length * omega, vx) - delta
        alpha_r = np.arctan2(vy, vx)
        keep = (vx > MIN_SPEED_MPS) & (np.abs(alpha_r) < MAX_SIDESLIP_RAD) & (np.abs(d_omega) < STEADY_YAW_ACC)
        keep[[0, -1]] = False
        parts.append(np.column_stack([vx, alpha_f, alpha_r, front, rear])[keep])
    rows = np.concatenate(parts) if parts else np.empty((0, 5))
    rows = rows[np.isfinite(rows).all(axis=1)]
    if len(rows) < 20:
        raise DataError("dynamic-bicycle identification: fewer than 20 usable samples of turning runs")
    if len(rows) > MAX_SAMPLES:
        rows = rows[np.linspace(0, len(rows) - 1, MAX_SAMPLES).astype(int)]
    return dict(zip(("speed", "alpha_f", "alpha_r", "front", "rear"), rows.T, strict=True))


def identify_dynamic_bicycle(
    runs: Iterable[Any], *, control_rate_hz: float | None = None
) -> tuple[DynamicBicycleSettings, TireFit]:
    """The dynamic bicycle's speed map, speed lag and tires identified from ``runs`` (module docstring).

    Returns:
        (the settings, the tire fit's quality).

    Raises:
        DataError: as ``axle_samples``.
    """
    runs = list(runs)
    kinematic = identify_bicycle(runs, control_rate_hz=control_rate_hz)
    base = DynamicBicycleSettings(
        speed_lag_s=kinematic.speed_lag_s,
        speed_map_tau=kinematic.speed_map_tau,
        speed_map_mps=kinematic.speed_map_mps,
        control_rate_hz=kinematic.control_rate_hz,
    )
    data = axle_samples(runs, base)
    fz_f, fz_r = base.loads()
    robust = {"loss": "soft_l1", "f_scale": 0.05}

    def rms(residuals: np.ndarray, load: float) -> float:
        return float(np.sqrt(np.mean(residuals**2))) * load

    def front_residuals(p: np.ndarray) -> np.ndarray:
        c0, c1, mu = p
        return (fiala_force(data["alpha_f"], c0 + c1 * data["speed"], mu * fz_f) - data["front"]) / fz_f

    speed_free = least_squares(front_residuals, x0=[20.0, 50.0, 0.5], bounds=([0, 0, 0.02], [1e4, 1e4, 3.0]), **robust)
    constant = least_squares(
        lambda p: front_residuals(np.array([p[0], 0.0, p[1]])),
        x0=[50.0, 0.5],
        bounds=([0, 0.02], [1e4, 3.0]),
        **robust,
    )
    keep_front = rms(speed_free.fun, fz_f) < (1 - SPEED_TERM_GAIN) * rms(constant.fun, fz_f)
    c0f, c1f, mu = (float(v) for v in (speed_free.x if keep_front else (constant.x[0], 0.0, constant.x[1])))

    def rear_residuals(p: np.ndarray) -> np.ndarray:
        c0, c1 = p
        return (fiala_force(data["alpha_r"], c0 + c1 * data["speed"], mu * fz_r) - data["rear"]) / fz_r

    speed_free = least_squares(rear_residuals, x0=[20.0, 50.0], bounds=([0, 0], [1e4, 1e4]), **robust)
    constant = least_squares(lambda p: rear_residuals(np.array([p[0], 0.0])), x0=[50.0], bounds=([0], [1e4]), **robust)
    keep_rear = rms(speed_free.fun, fz_r) < (1 - SPEED_TERM_GAIN) * rms(constant.fun, fz_r)
    c0r, c1r = (float(v) for v in speed_free.x) if keep_rear else (float(constant.x[0]), 0.0)
    settings = dataclasses.replace(
        base,
        front_stiffness_nprad=max(c0f, 1e-3),
        front_stiffness_per_mps=c1f,
        rear_stiffness_nprad=max(c0r, 1e-3),
        rear_stiffness_per_mps=c1r,
        tire_mu=mu,
    )
    front = fiala_force(data["alpha_f"], c0f + c1f * data["speed"], mu * fz_f)
    rear = fiala_force(data["alpha_r"], c0r + c1r * data["speed"], mu * fz_r)
    quality = TireFit(
        samples=len(data["speed"]),
        rms_front_n=float(np.sqrt(np.mean((front - data["front"]) ** 2))),
        rms_rear_n=float(np.sqrt(np.mean((rear - data["rear"]) ** 2))),
        max_slip_rad=float(np.abs(data["alpha_r"]).max()),
        speed_term_front=bool(keep_front),
        speed_term_rear=bool(keep_rear),
    )
    return settings, quality

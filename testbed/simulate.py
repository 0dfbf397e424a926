"""One run: a maneuver driven on a plant, logged as a ``Trajectory`` (and optionally streamed to Rerun)."""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from testbed import __version__
from testbed.errors import ConfigError
from testbed.maneuvers import Maneuver
from testbed.plant import Plant
from testbed.trajectory import Trajectory


class StepSink(Protocol):
    """Receives each logged row as the run proceeds (``recording.RunRecorder`` is one)."""

    def log_step(
        self,
        t: float,
        x: float,
        y: float,
        theta: float,
        v: float,
        omega: float,
        delta: float,
        tau: float,
        delta_cmd: float,
    ) -> None: ...


def simulate(
    plant: Plant,
    maneuver: Maneuver,
    *,
    duration_s: float | None = None,
    seed: int = 0,
    run_id: str = "",
    sink: StepSink | None = None,
    meta: dict[str, Any] | None = None,
) -> Trajectory:
    """Drive ``maneuver`` on ``plant`` from rest at the maneuver's initial pose.

    Row k of the result holds the state at t_k = k * period and the inputs applied over [t_k, t_k+1),
    as saturated by the plant; there are round(duration / period) rows.

    Args:
        plant: the plant (reset here).
        maneuver: what to drive.
        duration_s: run length, s; the maneuver's default if None.
        seed: seed of the maneuver's driver (only the eight's driver draws from it).
        run_id: id stored in the metadata.
        sink: receives every row as it is logged (e.g. a Rerun recorder).
        meta: extra metadata to store.

    Raises:
        ConfigError: non-positive duration.
        PhysicsDivergenceError, InputError: from the plant.
    """
    duration = maneuver.default_duration() if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"'duration_s' must be a positive number of seconds, got {duration_s}")
    period = plant.control_period
    n = max(2, round(duration / period))
    x0, y0, theta0 = maneuver.initial_pose()
    state = plant.reset(x=x0, y=y0, theta=theta0)
    driver = maneuver.driver(seed, period)
    rows = np.empty((n, 9))
    for k in range(n):
        tau, delta_cmd = driver.command(k, state)
        next_state = plant.step(tau, delta_cmd)
        tau, delta_cmd = plant.last_input
        row = (k * period, state.x, state.y, state.theta, state.v, state.omega, state.delta, tau, delta_cmd)
        rows[k] = row
        if sink is not None:
            sink.log_step(*row)
        state = next_state
    info = {
        "run_id": run_id,
        "maneuver": maneuver.name,
        "params": maneuver.to_dict(),
        "seed": int(seed),
        "duration_s": n * period,
        **plant.describe(),
        "package_version": __version__,
        **(meta or {}),
    }
    return Trajectory(rows[:, 0].copy(), rows[:, 1:7].copy(), rows[:, 7:9].copy(), info)

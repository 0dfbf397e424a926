"""One run: a maneuver driven on a plant, logged as a ``Trajectory`` (and optionally streamed to a sink).

``RunLogger`` is the logger of every driven run (a maneuver here, a tracking controller in
``testbed.control.closed_loop``): row k holds the state at t_k = k * period and the inputs applied over
[t_k, t_k+1), as saturated by the plant, the columns of ``testbed.data.trajectory.COLUMNS``.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from testbed._version import __version__
from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.driving.maneuvers import Maneuver
from testbed.errors import ConfigError
from testbed.plants.base import Plant, State


class StepSink(Protocol):
    """Receives each logged row as the run proceeds (``testbed.outputs.recording.RunRecorder`` is one)."""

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


class RunLogger:
    """The rows of one run, logged one control step at a time into a preallocated array.

    Args:
        steps: the run's number of control steps (rows).
        period: the control period, s; row k is logged at t_k = k * period.
        sink: also receives every row as it is logged (e.g. a Rerun recorder), or None.
    """

    def __init__(self, steps: int, period: float, *, sink: StepSink | None = None):
        self._rows = np.empty((steps, len(COLUMNS)))
        self._period = period
        self._sink = sink
        self._k = 0

    def log(self, state: State, applied: tuple[float, float]) -> float:
        """Log the state at the start of the next step and the inputs ``applied`` over it (tau, delta_cmd);
        returns the row's time t_k, s."""
        k = self._k
        tau, delta_cmd = applied
        row = (k * self._period, state.x, state.y, state.theta, state.v, state.omega, state.delta, tau, delta_cmd)
        self._rows[k] = row
        if self._sink is not None:
            self._sink.log_step(*row)
        self._k = k + 1
        return row[0]

    def trajectory(self, meta: dict[str, Any]) -> Trajectory:
        """The rows logged so far as a ``Trajectory`` with metadata ``meta``."""
        return Trajectory.from_rows(self._rows[: self._k], meta)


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
    as saturated by the plant; there are round(duration / period) rows (at least 2).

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
    logger = RunLogger(n, period, sink=sink)
    for k in range(n):
        tau, delta_cmd = driver.command(k, state)
        next_state = plant.step(tau, delta_cmd)
        logger.log(state, plant.last_input)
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
    return logger.trajectory(info)

"""Closed loop: a tracking controller and a plant at the control rate, against a reference run.

The tracking experiment of DESIGN.md §7: a held-out run is the reference; the plant starts at its
initial state (pose, speed, steering angle) and runs for its duration; at each step the controller sees
the measured state and the reference over its horizon (continued past the run's end along the arc the
car was on: its last speed and yaw rate held). Scores are Table 2's: MSE of x, y and wrapped theta
(and v) against the reference at the same times.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from testbed.angles import wrap_angle
from testbed.control.plan import Controller, Plan
from testbed.data.trajectory import Trajectory, write_parquet
from testbed.driving.simulate import RunLogger, StepSink
from testbed.errors import DataError
from testbed.plants.base import Plant

_REFERENCE_COLUMNS = (0, 1, 2, 3)
"""Columns of ``Trajectory.states`` that form the reference: x, y, theta, v."""


class PlanSink(StepSink, Protocol):
    """Receives each step's row and the controller's plan (``testbed.outputs.recording.RunRecorder`` is one)."""

    def log_plan(self, t: float, predicted_xy: np.ndarray, solve_ms: float) -> None:
        """The plan made at ``t``: its predicted path, shape ``(H + 1, 2)``, m, and the controller's time, ms."""
        ...


@dataclasses.dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """A tracking run.

    Attributes:
        controller: the controller's name.
        controller_settings: the controller's full settings (``Controller.describe()``), JSON-ready.
        trajectory: what the plant did, a ``Trajectory`` (inputs are what the controller applied).
        reference: the reference run.
        plan_states: each step's predicted (x, y, theta, v), shape ``(n, H + 1, 4)``.
        plan_inputs: each step's planned (tau, delta_cmd), shape ``(n, H, 2)``.
        status: each step's solver status, ``(n,)``.
        iterations: each step's solver iterations, ``(n,)``.
        solve_time_s: each step's controller time, ``(n,)``, s.
        fallback: each step's fallback flag, ``(n,)``.
    """

    controller: str
    controller_settings: dict[str, Any]
    trajectory: Trajectory
    reference: Trajectory
    plan_states: np.ndarray
    plan_inputs: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    solve_time_s: np.ndarray
    fallback: np.ndarray

    def errors(self) -> np.ndarray:
        """(x, y, wrapped theta, v) errors against the reference at steps 1 .. n, shape ``(n, 4)``."""
        e = self.trajectory.states[1:, :4] - self.reference.states[1 : len(self.trajectory.t), :4]
        e[:, 2] = wrap_angle(e[:, 2])
        return e

    def metrics(self) -> dict[str, Any]:
        """Table 2's MSEs, the failure count, solve-time percentiles and the controller's settings; the keys
        of ``track --json``."""
        e = self.errors()
        ms = self.solve_time_s * 1e3
        return {
            "controller": self.controller,
            "x_mse": float(np.mean(e[:, 0] ** 2)),
            "y_mse": float(np.mean(e[:, 1] ** 2)),
            "theta_mse": float(np.mean(e[:, 2] ** 2)),
            "v_mse": float(np.mean(e[:, 3] ** 2)),
            "steps": len(self.status),
            "failures": int(self.fallback.sum()),
            "solve_ms": {
                "median": float(np.median(ms)),
                "p95": float(np.percentile(ms, 95)),
                "p99": float(np.percentile(ms, 99)),
                "max": float(ms.max()),
            },
            "controller_settings": self.controller_settings,
        }

    def to_pandas(self) -> pd.DataFrame:
        """One row per step: the run's columns, the reference (``ref_x``...), and solve statistics."""
        n = len(self.status)
        frame = self.trajectory.to_pandas().iloc[:n].copy()
        for i, name in enumerate(("x", "y", "theta", "v")):
            frame[f"ref_{name}"] = self.reference.states[:n, i]
        frame["status"] = self.status
        frame["iterations"] = self.iterations
        frame["solve_ms"] = self.solve_time_s * 1e3
        frame["fallback"] = self.fallback
        return frame

    def to_parquet(self, path: str | Path) -> Path:
        """Write ``to_pandas()`` atomically to a Parquet file, the run's metadata (reference, controller and its
        settings, plant) in its schema as a run file's (``testbed.data.trajectory.write_parquet``)."""
        return write_parquet(path, self.to_pandas(), self.trajectory.meta)


def extrapolate(last: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """(x, y, theta, v) for ``steps`` steps after a run's last state (x, y, theta, v, omega, delta), moving
    on with its speed and yaw rate held (a circular arc), shape ``(steps, 4)``."""
    x, y, theta, v, omega, _ = (float(c) for c in last)
    t = dt * np.arange(1, steps + 1)
    heading = theta + omega * t
    if abs(omega) > 1e-9:
        px = x + v / omega * (np.sin(heading) - math.sin(theta))
        py = y - v / omega * (np.cos(heading) - math.cos(theta))
    else:
        px, py = x + v * t * math.cos(theta), y + v * t * math.sin(theta)
    return np.column_stack([px, py, heading, np.full(steps, v)])


def check_reference(reference: Trajectory, dt: float, source: str) -> None:
    """A reference must be a run at the controller's rate with at least two rows.

    Raises:
        DataError: naming ``source`` and what is wrong.
    """
    if len(reference.t) < 2:
        raise DataError(f"{source}: a reference needs at least 2 rows, got {len(reference.t)}")
    if abs(reference.dt - dt) > 1e-6 * dt:
        raise DataError(f"{source}: sample period {reference.dt:.6g} s, the controller runs at {dt:.6g} s")


def run_closed_loop(
    plant: Plant,
    controller: Controller,
    reference: Trajectory,
    *,
    recorder: PlanSink | None = None,
) -> ClosedLoopResult:
    """Track ``reference`` with ``controller`` on ``plant`` from the reference's initial state.

    Args:
        plant: the plant (reset here to the reference's first state).
        controller: the tracking controller (reset here).
        reference: the run to follow; its states' (x, y, theta, v) are the reference.
        recorder: receives every step and plan (a ``RunRecorder`` opened with the reference path), or None.

    Raises:
        PhysicsDivergenceError: the plant diverged (a controller that loses the car entirely).
    """
    check_reference(reference, plant.control_period, f"reference {reference.run_id or '(unnamed)'}")
    n = len(reference.t)
    horizon = controller.horizon
    ref = reference.states[:, _REFERENCE_COLUMNS]
    padded = np.vstack([ref, extrapolate(reference.states[-1], reference.dt, horizon)])
    x0, y0, theta0, v0, _, delta0 = reference.states[0]
    state = plant.reset(x=x0, y=y0, theta=theta0, v=v0, delta=delta0)
    controller.reset(np.array([x0, y0, theta0, v0, delta0]), reference.inputs[0])
    logger = RunLogger(n, plant.control_period, sink=recorder)
    plan_states = np.empty((n, horizon + 1, 4))
    plan_inputs = np.empty((n, horizon, 2))
    status, iterations = np.empty(n, dtype=object), np.empty(n, dtype=int)
    times, fallback = np.empty(n), np.empty(n, dtype=bool)
    for k in range(n):
        x = np.array([state.x, state.y, state.theta, state.v, state.delta])
        plan: Plan = controller.step(x, padded[k + 1 : k + 1 + horizon])
        next_state = plant.step(*plan.u)
        t = logger.log(state, plant.last_input)
        plan_states[k], plan_inputs[k] = plan.states, plan.inputs
        status[k], iterations[k], times[k], fallback[k] = plan.status, plan.iterations, plan.solve_time_s, plan.fallback
        if recorder is not None:
            recorder.log_plan(t, plan.states[:, :2], plan.solve_time_s * 1e3)
        state = next_state
    settings = controller.describe()
    meta = {
        "run_id": f"{controller.name}-{reference.run_id}",
        "maneuver": reference.meta.get("maneuver", "unknown"),
        "reference": reference.run_id,
        "controller": controller.name,
        "controller_settings": settings,
        **plant.describe(),
    }
    return ClosedLoopResult(
        controller=controller.name,
        controller_settings=settings,
        trajectory=logger.trajectory(meta),
        reference=reference,
        plan_states=plan_states,
        plan_inputs=plan_inputs,
        status=status.astype(str),
        iterations=iterations,
        solve_time_s=times,
        fallback=fallback,
    )

"""Closed loop: a tracking controller and a plant at the control rate, against a reference run.

The tracking experiment of docs/design.md §7: a held-out run is the reference; the car starts at its initial state
(pose, speed, steering angle; optionally offset) and runs for its duration, under a realism profile
(``testbed.realism``; ``ideal`` by default). At each step the controller sees what the profile lets it see (the
measurement, or the estimate) and the reference's (x, y, theta, v) samples over its lookahead, taken on its own
clock (continued past the run's end along the arc the car was on: its last speed and yaw rate held); nothing
else of the reference, not its recorded inputs: it starts from a neutral input, the throttle the reference's
first speed implies through the published tau -> v map and straight steering. Scores are Table 2's: MSE of the
true x, y and wrapped theta (and v) against the reference at the same (true) times, and beside them the actuator
effort (``testbed.control.effort``). A run in which more than ``max_fallback_share`` of the steps (``MOSTLY`` by
default) fell back to the controller's previous plan, or that was ever more than ``LOST_M`` from the reference,
failed: its scores are not a controller's. A fallback holds the controller's own previous plan (at the start,
the neutral input), never an input of the reference.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from testbed.angles import wrap_angle
from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.control.effort import actuator_effort
from testbed.control.plan import Controller, Plan
from testbed.data.trajectory import Trajectory, write_parquet
from testbed.driving.simulate import MeasurementSink, RunLogger, note_run
from testbed.errors import ConfigError, DataError
from testbed.plants.base import Plant
from testbed.realism.loop import Observation, RealismLoop
from testbed.realism.profile import RealismProfile

_REFERENCE_COLUMNS = (0, 1, 2, 3)
"""Columns of ``Trajectory.states`` that form the reference: x, y, theta, v."""
LOST_M = 0.3
"""A tracking run that was ever this far from the reference (about a car length, m) lost the car."""
MOSTLY = 0.5
"""The default ``max_fallback_share``: a tracking run in which more than this share of the steps fell back to the
previous plan failed."""


class PlanSink(MeasurementSink, Protocol):
    """Receives each step's row, the measured and estimated poses, the plan (``RunRecorder`` is one)."""

    def log_plan(self, t: float, predicted_xy: np.ndarray, solve_ms: float, reference_xy: np.ndarray) -> None:
        """The plan made at ``t``: its predicted path ``(H + 1, 2)``, m, the controller's time, ms, and the reference
        window it was given ``(lookahead, 2)``, m (a sink with ``note`` also gets the run's metadata and metrics)."""
        ...


@dataclasses.dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """A tracking run.

    Attributes:
        controller: the controller's name.
        controller_settings: the controller's full settings (``Controller.describe()``), JSON-ready.
        trajectory: the run as logged (under realism: measured states, commanded inputs, the truth beside).
        reference: the reference run.
        plan_states: each step's predicted (x, y, theta, v), shape ``(n, H + 1, 4)``.
        plan_inputs: each step's planned (tau, delta_cmd), shape ``(n, H, 2)``.
        status, iterations, solve_time_s, fallback: each step's solver status, solver iterations, controller
            time (s) and fallback flag, ``(n,)``.
        steer_slew_radps: the plant's steering slew-rate limit, rad/s (its vehicle's).
        max_fallback_share: the share of fallback steps (in [0, 1]) above which the run failed.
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
    steer_slew_radps: float
    max_fallback_share: float = MOSTLY

    def reference_states(self) -> np.ndarray:
        """The reference's (x, y, theta, v) at each row's true time, shape ``(n, 4)``: its own samples when the
        run kept the reference's clock, else interpolated in time (and continued past its end)."""
        n = len(self.trajectory.t)
        if self.trajectory.truth is None and on_grid(self.reference, self.trajectory.dt):
            return self.reference.states[:n, list(_REFERENCE_COLUMNS)]
        return reference_at(self.reference, self.trajectory.true_t)

    def errors(self) -> np.ndarray:
        """(x, y, wrapped theta, v) errors of the true state against the reference at rows 1 .. n, shape ``(n, 4)``."""
        e = self.trajectory.true_states[1:, :4] - self.reference_states()[1:]
        e[:, 2] = wrap_angle(e[:, 2])
        return e

    def failure(self) -> str | None:
        """Why the run failed (more than ``max_fallback_share`` of its steps fell back, or the car lost), or None."""
        steps, share = len(self.status), self.max_fallback_share
        if steps and self.fallback.sum() > share * steps:
            return (
                f"{int(self.fallback.sum())} of {steps} steps fell back to the previous plan "
                f"(more than {share:.0%} of them: the solver did not drive the car)"
            )
        e = self.errors()
        worst = float(np.hypot(e[:, 0], e[:, 1]).max()) if len(e) else 0.0
        if worst > LOST_M:
            return f"lost the car: {worst:.3f} m from the reference (more than {LOST_M} m)"
        return None

    def metrics(self) -> dict[str, Any]:
        """Table 2's MSEs (of the true state), the actuator effort (``testbed.control.effort``), the failure count
        and verdict, solve-time percentiles, the controller's settings, the realism profile's name and seed (None
        under ``ideal``) and the start offset; the keys of ``track --json``."""
        e, ms, failure = self.errors(), self.solve_time_s * 1e3, self.failure()
        run, realism = self.trajectory, self.trajectory.meta.get("realism")
        return {
            "controller": self.controller,
            "x_mse": float(np.mean(e[:, 0] ** 2)),
            "y_mse": float(np.mean(e[:, 1] ** 2)),
            "theta_mse": float(np.mean(e[:, 2] ** 2)),
            "v_mse": float(np.mean(e[:, 3] ** 2)),
            **actuator_effort(run.inputs, run.true_t, run.true_states[:, 5], self.steer_slew_radps),
            "steps": len(self.status),
            "failures": int(self.fallback.sum()),
            "max_fallback_share": self.max_fallback_share,
            "failed": failure is not None,
            "failure": failure,
            "max_pos_error_m": float(np.hypot(e[:, 0], e[:, 1]).max()) if len(e) else 0.0,
            "max_theta_error_rad": float(np.abs(e[:, 2]).max()) if len(e) else 0.0,
            "solve_ms": {
                "median": float(np.median(ms)),
                "p95": float(np.percentile(ms, 95)),
                "p99": float(np.percentile(ms, 99)),
                "max": float(ms.max()),
            },
            "controller_settings": self.controller_settings,
            "realism": realism["profile"]["name"] if realism else "ideal",
            "seed": realism["seed"] if realism else None,
            "start_offset": run.meta.get("start_offset", [0.0, 0.0, 0.0]),
        }

    def to_pandas(self) -> pd.DataFrame:
        """One row per step: the run's columns, the reference at the row's true time (``ref_x``...), and solve
        statistics."""
        n = len(self.status)
        frame = self.trajectory.to_pandas().iloc[:n].copy()
        reference = self.reference_states()
        for i, name in enumerate(("x", "y", "theta", "v")):
            frame[f"ref_{name}"] = reference[:n, i]
        frame["status"] = self.status
        frame["iterations"] = self.iterations
        frame["solve_ms"] = self.solve_time_s * 1e3
        frame["fallback"] = self.fallback
        return frame

    def to_parquet(self, path: str | Path) -> Path:
        """Write ``to_pandas()`` atomically to a Parquet file, the run's metadata (reference, controller and its
        settings, plant, realism) in its schema as a run file's (``testbed.data.trajectory.write_parquet``)."""
        return write_parquet(path, self.to_pandas(), self.trajectory.meta)


def extrapolate(last: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """(x, y, theta, v) for ``steps`` steps after a run's last state (x, y, theta, v, omega, delta), moving
    on with its speed and yaw rate held (a circular arc), shape ``(steps, 4)``."""
    return _arc(last, dt * np.arange(1, steps + 1))


def _arc(last: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(x, y, theta, v) at times ``t`` (s, shape ``(m,)``) after a state, its speed and yaw rate held."""
    x, y, theta, v, omega, _ = (float(c) for c in last)
    heading = theta + omega * t
    if abs(omega) > 1e-9:
        px = x + v / omega * (np.sin(heading) - math.sin(theta))
        py = y - v / omega * (np.cos(heading) - math.cos(theta))
    else:
        px, py = x + v * t * math.cos(theta), y + v * t * math.sin(theta)
    return np.column_stack([px, py, heading, np.full(len(t), v)])


def reference_at(reference: Trajectory, times: np.ndarray) -> np.ndarray:
    """The reference's (x, y, theta, v) at ``times`` (s, shape ``(m,)``): linear in time between its samples,
    continued along its last arc after its end, shape ``(m, 4)``."""
    times = np.asarray(times, dtype=float)
    states = reference.states[:, list(_REFERENCE_COLUMNS)]
    out = np.column_stack([np.interp(times, reference.t, states[:, i]) for i in range(4)])
    after = times > reference.t[-1]
    if after.any():
        out[after] = _arc(reference.states[-1], times[after] - reference.t[-1])
    return out


def check_reference(reference: Trajectory, dt: float, source: str) -> None:
    """A reference must be a run at the controller's rate with at least two rows.

    Raises:
        DataError: naming ``source`` and what is wrong.
    """
    if len(reference.t) < 2:
        raise DataError(f"{source}: a reference needs at least 2 rows, got {len(reference.t)}")
    if abs(reference.dt - dt) > 1e-6 * dt:
        raise DataError(f"{source}: sample period {reference.dt:.6g} s, the controller runs at {dt:.6g} s")


def neutral_input(v: float, car: VehicleSpec = NIGEL) -> np.ndarray:
    """The input a controller starts from: the drive input whose steady speed is ``v`` (a throttle car's published
    tau -> v map; a speed car's command ``v``), within the drive's range, and straight steering, shape ``(2,)``."""
    low, high = car.drive_range
    return np.array([float(np.clip(car.speed_map().throttle(v), low, high)), 0.0])


def check_share(share: float, option: str = "max_fallback_share") -> None:
    """Raise ``ConfigError`` naming ``option`` unless ``share`` is a number in [0, 1]."""
    if not (isinstance(share, int | float) and not isinstance(share, bool) and 0.0 <= share <= 1.0):
        raise ConfigError(f"{option} must be a number in [0, 1] (a share of the steps), got {share!r}")


def check_period(controller: Controller, period: float) -> None:
    """A controller that plans at a fixed step (``dt``, s: an LMPC its model's sample period, an NMPC its bicycle's
    control rate) must plan at the plant's control period.

    Raises:
        ConfigError: naming both periods.
    """
    dt = getattr(controller, "dt", None)
    if isinstance(dt, int | float) and abs(dt - period) > 1e-6 * period:
        raise ConfigError(
            f"controller {controller.name} plans with steps of {dt:.6g} s ({1 / dt:.4g} Hz), the plant runs at "
            f"{period:.6g} s ({1 / period:.4g} Hz): use a model fitted on runs at the plant's rate, or set the "
            "plant's control_rate_hz"
        )


def check_offset(offset: tuple[float, float, float]) -> None:
    """Raise ``ConfigError`` unless ``offset`` is three finite numbers (forward m, leftward m, heading rad)."""
    ok = isinstance(offset, tuple | list) and len(offset) == 3
    if not (ok and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in offset)):
        raise ConfigError(f"start offset must be three finite numbers dx,dy,dtheta [m, m, rad], got {offset!r}")


def start_pose(reference: Trajectory, offset: tuple[float, float, float]) -> tuple[float, float, float]:
    """The reference's first pose moved by ``offset``: (forward, leftward) in its own frame [m, m], and a
    heading change [rad]."""
    x0, y0, theta0 = (float(v) for v in reference.states[0, :3])
    dx, dy, dtheta = offset
    c, s = math.cos(theta0), math.sin(theta0)
    return x0 + c * dx - s * dy, y0 + s * dx + c * dy, theta0 + dtheta


def followed(reference: Trajectory) -> Trajectory:
    """The path a reference asks to follow: the true path of a run logged under realism (its measured states are
    what the car thought; the path it drove is the truth), else the run itself."""
    if reference.truth is None:
        return reference
    return Trajectory(reference.true_t.copy(), reference.true_states.copy(), reference.inputs, dict(reference.meta))


def on_grid(reference: Trajectory, period: float) -> bool:
    """Whether the reference's samples are at k * ``period`` (a loop without jitter then reads them by index)."""
    return bool(np.allclose(reference.t, period * np.arange(len(reference.t)), rtol=0.0, atol=1e-9))


def run_closed_loop(
    plant: Plant,
    controller: Controller,
    reference: Trajectory,
    *,
    realism: RealismProfile | None = None,
    seed: int = 0,
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    recorder: PlanSink | None = None,
    max_fallback_share: float = MOSTLY,
) -> ClosedLoopResult:
    """Track ``reference`` (``followed``: its true path under realism) with ``controller`` on ``plant`` from the
    reference's initial state (module docstring).

    Args:
        plant: the plant (reset here to the reference's first state, moved by ``start_offset``).
        controller: the tracking controller (reset here, to the neutral input).
        reference: the run to follow; its (true) states' (x, y, theta, v) are the reference.
        realism: the realism profile (``ideal`` if None), seeded by ``seed``.
        seed: the run's seed (the realism's noise, timing and gusts).
        start_offset: (forward, leftward, heading) offset of the start from the reference's first pose, [m, m, rad].
        recorder: receives every step, measurement and plan (a ``RunRecorder`` opened with the reference path).
        max_fallback_share: the run failed if more than this share of its steps fell back (``failure``).

    Raises:
        ConfigError: ``max_fallback_share`` not in [0, 1], or a controller planning at another period than the
            plant's (``check_period``).
        DataError: a reference at another sample period than the plant's.
        PhysicsDivergenceError: the plant diverged (a controller that loses the car entirely).
    """
    check_share(max_fallback_share)

    exact = realism is None or realism.is_ideal
    lateral = getattr(controller, "state_size", 5) == 7

    def given(observation: Observation) -> np.ndarray:
        """(x, y, theta, v, delta), and for a controller that takes them omega and v_y (the truth's v_y under
        ``ideal``; NaN where no sensor measures it)."""
        seen = observation.seen
        state = [seen[0], seen[1], seen[2], seen[3], seen[5]]
        if lateral:
            state += [seen[4], observation.truth.vy if exact else math.nan]
        return np.array(state)

    def decide(observation: Observation, window: np.ndarray) -> Plan:
        return controller.step(given(observation), window)

    def start(observation: Observation, v0: float) -> None:
        controller.reset(given(observation), neutral_input(v0, plant.vehicle))

    loop = _Drive(plant, followed(reference), realism, seed, start_offset, controller.horizon, controller.lookahead)
    check_period(controller, plant.control_period)
    result = loop.run(controller.name, controller.describe(), start, decide, recorder)
    return noted(dataclasses.replace(result, max_fallback_share=float(max_fallback_share)), recorder)


REPLAY = "replay"
"""The name of the open-loop replay baseline (``replay_reference``)."""


def replay_reference(
    plant: Plant,
    reference: Trajectory,
    *,
    realism: RealismProfile | None = None,
    seed: int = 0,
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    recorder: PlanSink | None = None,
) -> ClosedLoopResult:
    """The trivial baseline: the reference's own recorded inputs played open loop, each held from its time stamp
    on (on the loop's clock), from the reference's initial state, on ``plant`` under ``realism``; scored as a
    tracking run. Under ``ideal`` on the plant that drove the reference it reproduces it exactly (MSE 0); under a
    profile it shows what open loop costs (jitter shifts the inputs in time, latency delays them, gusts push)."""
    times, inputs = reference.t, reference.inputs

    def decide(observation: Observation, window: np.ndarray) -> Plan:
        k = max(0, int(np.searchsorted(times, observation.t + 1e-9, side="right")) - 1)
        u = inputs[k].copy()
        return Plan(u=u, inputs=u[None], states=window[:1], status=REPLAY, iterations=0, solve_time_s=0.0)

    loop = _Drive(plant, followed(reference), realism, seed, start_offset, horizon=0, lookahead=1)
    return noted(loop.run(REPLAY, {}, lambda observation, v0: None, decide, recorder), recorder)


def noted(result: ClosedLoopResult, recorder: PlanSink | None) -> ClosedLoopResult:
    """``result``, after handing its metadata and ``metrics`` to ``recorder`` if it takes them (``note``)."""
    if recorder is not None:
        note_run(recorder, {**result.trajectory.meta, "metrics": result.metrics()})
    return result


class _Drive:
    """The loop both ``run_closed_loop`` and ``replay_reference`` run: reset at the reference's first state, then
    each step the reference window on the loop's clock, a decision, a step of the realism loop, a logged row."""

    def __init__(
        self,
        plant: Plant,
        reference: Trajectory,
        realism: RealismProfile | None,
        seed: int,
        start_offset: tuple[float, float, float],
        horizon: int,
        lookahead: int,
    ) -> None:
        check_reference(reference, plant.control_period, f"reference {reference.run_id or '(unnamed)'}")
        check_offset(start_offset)
        self.plant, self.reference, self.seed, self.start_offset = plant, reference, seed, start_offset
        self.profile = realism or RealismProfile()
        self.horizon, self.lookahead = horizon, lookahead

    def run(
        self,
        name: str,
        settings: dict[str, Any],
        start: Callable[[Observation, float], None],
        decide: Callable[[Observation, np.ndarray], Plan],
        recorder: PlanSink | None,
    ) -> ClosedLoopResult:
        plant, reference, profile, ahead = self.plant, self.reference, self.profile, self.lookahead
        loop, period = RealismLoop(plant, profile, seed=self.seed), plant.control_period
        x0, y0, theta0 = start_pose(reference, self.start_offset)
        v0, delta0 = float(reference.states[0, 3]), float(reference.states[0, 5])
        observation = loop.reset(x=x0, y=y0, theta=theta0, v=v0, delta=delta0)
        start(observation, v0)
        jittered, steps = profile.timing.rate_hz_range is not None, len(reference.t)
        rows = steps if not jittered else max(2, math.ceil(reference.t[-1] * profile.timing.rate_hz_range[1]) + 2)
        padded = None
        if not jittered and on_grid(reference, period):
            ref = reference.states[:, list(_REFERENCE_COLUMNS)]
            padded = np.vstack([ref, extrapolate(reference.states[-1], reference.dt, ahead)])
        lookahead_times = period * np.arange(1, ahead + 1)
        logger = RunLogger(rows, period, sink=recorder)
        plan_states = np.empty((rows, self.horizon + 1, 4))
        plan_inputs = np.empty((rows, self.horizon, 2))
        status, iterations = np.empty(rows, dtype=object), np.empty(rows, dtype=int)
        times, fallback = np.empty(rows), np.empty(rows, dtype=bool)
        k = 0
        while k < rows and (not jittered or k < 2 or observation.t <= reference.t[-1]):
            window = (
                padded[k + 1 : k + 1 + ahead]
                if padded is not None
                else reference_at(reference, observation.t + lookahead_times)
            )
            plan: Plan = decide(observation, window)
            if loop.ideal:
                state = observation.truth
                following = loop.step(*plan.u)
                t = logger.log(state, loop.last_command)
            else:
                following = loop.step(*plan.u)
                t = logger.log_observation(observation, loop.last_command)
            plan_states[k], plan_inputs[k] = plan.states, plan.inputs[: self.horizon]
            status[k], iterations[k], times[k] = plan.status, plan.iterations, plan.solve_time_s
            fallback[k] = plan.fallback
            if recorder is not None and self.horizon:
                recorder.log_plan(t, plan.states[:, :2], plan.solve_time_s * 1e3, window[:, :2])
            observation = following
            k += 1
        meta = {
            "run_id": f"{name}-{reference.run_id}",
            "maneuver": reference.meta.get("maneuver", "unknown"),
            "reference": reference.run_id,
            "controller": name,
            "controller_settings": settings,
            "start_offset": list(self.start_offset),
            **plant.describe(),
        }
        if not loop.ideal:
            meta |= {"realism": loop.describe(), "nominal_period_s": period}
        return ClosedLoopResult(
            controller=name,
            controller_settings=settings,
            trajectory=logger.trajectory(meta),
            reference=reference,
            plan_states=plan_states[:k],
            plan_inputs=plan_inputs[:k],
            status=status[:k].astype(str),
            iterations=iterations[:k],
            solve_time_s=times[:k],
            fallback=fallback[:k],
            steer_slew_radps=plant.vehicle.steer_slew_radps,
        )

"""One run: a maneuver driven on a plant, logged as a ``Trajectory`` (and optionally streamed to a sink).

``RunLogger`` is the logger of every driven run (a maneuver here, a tracking controller in
``testbed.control.closed_loop``): row k holds the state at t_k = k * period and the inputs applied over
[t_k, t_k+1), as saturated by the plant, the columns of ``testbed.data.trajectory.COLUMNS``. Under a realism
profile (``testbed.realism``) it logs what the car's logger records: the control instant's time stamp, the
measured state and the commanded input, beside the truth and the estimate (``log_observation``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol

import numpy as np

from testbed._version import __version__
from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.driving.maneuvers import Maneuver
from testbed.errors import ConfigError
from testbed.plants.base import Plant, State
from testbed.realism.loop import Observation, RealismLoop
from testbed.realism.profile import RealismProfile

MAX_STEPS = 10_000_000
"""The most control steps (rows) one run may have: 10 million rows hold 0.8 GB of the standard columns (more under
realism), before the copies that writing, recording and fitting make."""
ROW_BYTES = (len(COLUMNS) + 1) * 8
"""Bytes of one logged row: the standard columns and the lateral velocity, float64."""


def check_steps(duration_s: float, period_s: float, *, what: str = "'duration_s'") -> int:
    """The number of control steps of a run of ``duration_s`` at period ``period_s``: round(duration / period),
    at least 2.

    Raises:
        ConfigError: more than ``MAX_STEPS``; the message names ``what``, the steps and the memory they would take.
    """
    steps = max(2, round(duration_s / period_s))
    if steps > MAX_STEPS:
        rate = 1.0 / period_s
        raise ConfigError(
            f"{what}: {duration_s:g} s at {rate:g} Hz is {steps:.3g} control steps, whose rows would take "
            f"{_size(steps * ROW_BYTES)}; a run has at most {MAX_STEPS:,} steps ({MAX_STEPS * period_s:,.0f} s "
            f"at {rate:g} Hz)"
        )
    return steps


def _size(n_bytes: float) -> str:
    """``n_bytes`` in the largest binary unit below it, e.g. ``"2.2 TiB"``."""
    units = ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")
    power = min(len(units) - 1, max(0, int(math.log(max(n_bytes, 1.0), 1024))))
    return f"{n_bytes / 1024**power:.3g} {units[power]}"


class StepSink(Protocol):
    """Receives each logged row as the run proceeds (``testbed.outputs.rerun.recording.RunRecorder`` is one)."""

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


class MeasurementSink(StepSink, Protocol):
    """Also receives, under realism, the measured and estimated poses (``RunRecorder`` is one)."""

    def log_measurement(self, t: float, measured: np.ndarray, estimate: np.ndarray | None) -> None:
        """At ``t``: the measured (x, y, theta) and the estimate's (or None), each shape ``(3,)``."""
        ...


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
        self._truth: np.ndarray | None = None
        self._estimates: np.ndarray | None = None
        self._vy = np.empty(steps)

    def log(self, state: State, applied: tuple[float, float]) -> float:
        """Log the state at the start of the next step and the inputs ``applied`` over it (tau, delta_cmd);
        returns the row's time t_k, s."""
        k = self._k
        tau, delta_cmd = applied
        row = (k * self._period, state.x, state.y, state.theta, state.v, state.omega, state.delta, tau, delta_cmd)
        self._rows[k] = row
        self._vy[k] = state.vy
        if self._sink is not None:
            self._sink.log_step(*row)
        self._k = k + 1
        return row[0]

    def log_observation(self, observation: Observation, commanded: tuple[float, float]) -> float:
        """Log a control instant under realism: its time stamp, the measured state and the ``commanded`` input
        (tau, delta_cmd), beside the true time and state and the estimate; the sink gets the true row (the car
        as it is) and, if it takes them, the measured and estimated poses. Returns the instant's time, s."""
        k = self._k
        n = len(self._rows)
        if self._truth is None:
            self._truth = np.empty((n, 7))
        if observation.estimate is not None and self._estimates is None:
            self._estimates = np.empty((n, 6))
        t = observation.t
        self._rows[k, 0] = t
        self._rows[k, 1:7] = observation.measured
        self._rows[k, 7:9] = commanded
        truth = observation.truth
        self._truth[k] = (t, truth.x, truth.y, truth.theta, truth.v, truth.omega, truth.delta)
        self._vy[k] = truth.vy
        if self._estimates is not None and observation.estimate is not None:
            self._estimates[k] = observation.estimate
        if self._sink is not None:
            self._sink.log_step(t, *self._truth[k, 1:].tolist(), *commanded)
            log_measurement = getattr(self._sink, "log_measurement", None)
            if log_measurement is not None:
                estimate = None if observation.estimate is None else observation.estimate[:3]
                log_measurement(t, observation.measured[:3], estimate)
        self._k = k + 1
        return t

    def trajectory(self, meta: dict[str, Any]) -> Trajectory:
        """The rows logged so far as a ``Trajectory`` with metadata ``meta`` (and, under realism, the truth and
        the estimates)."""
        run = dataclasses.replace(Trajectory.from_rows(self._rows[: self._k], meta), vy=self._vy[: self._k].copy())
        if self._truth is None:
            return run
        estimates = None if self._estimates is None else self._estimates[: self._k].copy()
        return dataclasses.replace(run, truth=self._truth[: self._k].copy(), estimates=estimates)


def check_run(
    plant: Plant,
    maneuver: Maneuver,
    *,
    duration_s: float | None = None,
    seed: int = 0,
    realism: RealismProfile | None = None,
) -> tuple[float, int]:
    """The duration (s) and the number of control steps of ``simulate`` with these arguments, checked as
    ``simulate`` checks them before it drives (a caller that opens outputs first checks with this).

    Raises:
        ConfigError: a negative seed; a non-positive duration, or one of more than ``MAX_STEPS`` control steps at
            the plant's rate (or the realism profile's fastest).
    """
    if seed < 0:
        raise ConfigError(f"'seed' must be an integer >= 0, got {seed}")
    duration = maneuver.default_duration() if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"'duration_s' must be a positive number of seconds, got {duration_s}")
    period = plant.control_period
    what = "'duration_s'" if duration_s is not None else maneuver.duration_source()
    n = check_steps(duration, period, what=what)
    if realism is not None and realism.timing.rate_hz_range is not None:
        check_steps(duration, 1.0 / max(realism.timing.rate_hz_range[1], 1.0 / period), what=what)
    return duration, n


def simulate(
    plant: Plant,
    maneuver: Maneuver,
    *,
    duration_s: float | None = None,
    seed: int = 0,
    run_id: str = "",
    sink: StepSink | None = None,
    meta: dict[str, Any] | None = None,
    realism: RealismProfile | None = None,
) -> Trajectory:
    """Drive ``maneuver`` on ``plant`` from rest at the maneuver's initial pose.

    Row k of the result holds the state at t_k = k * period and the inputs applied over [t_k, t_k+1),
    as saturated by the plant; there are round(duration / period) rows (at least 2). Under a ``realism``
    profile other than ``ideal`` (seeded by ``seed``) the rows are what the car's logger records
    (``RunLogger.log_observation``) and the maneuver's driver, a human watching the car, sees its true state;
    with timing jitter the rows are the control instants before ``duration_s`` (at least 2). The driver's
    ``k`` counts control steps; its time k * period is the nominal one.

    Args:
        plant: the plant (reset here).
        maneuver: what to drive.
        duration_s: run length, s; the maneuver's default if None.
        seed: seed of the maneuver's driver (only the eight's driver draws from it) and of the realism draws,
            >= 0.
        run_id: id stored in the metadata.
        sink: receives every row as it is logged (e.g. a Rerun recorder).
        meta: extra metadata to store.
        realism: the realism profile (``ideal`` if None).

    Raises:
        ConfigError: as ``check_run``, before anything runs.
        PhysicsDivergenceError, InputError: from the plant.
    """
    duration, n = check_run(plant, maneuver, duration_s=duration_s, seed=seed, realism=realism)
    period = plant.control_period
    x0, y0, theta0 = maneuver.initial_pose()
    driver = maneuver.driver(seed, period, plant.vehicle)
    logger = RunLogger(n, period, sink=sink)
    extra: dict[str, Any] = {}
    seconds = n * period
    if realism is None or realism.is_ideal:
        state = plant.reset(x=x0, y=y0, theta=theta0)
        for k in range(n):
            tau, delta_cmd = driver.command(k, state)
            next_state = plant.step(tau, delta_cmd)
            logger.log(state, plant.last_input)
            state = next_state
    else:
        rates = realism.timing.rate_hz_range
        steps = n if rates is None else max(2, math.ceil(duration * rates[1]) + 1)
        logger = RunLogger(steps, period, sink=sink)
        loop = RealismLoop(plant, realism, seed=seed)
        observation = loop.reset(x=x0, y=y0, theta=theta0)
        for k in range(steps):
            if rates is not None and k >= 2 and observation.t >= duration:
                break
            tau, delta_cmd = driver.command(k, observation.truth)
            following = loop.step(tau, delta_cmd)
            logger.log_observation(observation, loop.last_command)
            observation = following
        seconds = observation.t
        extra = {"realism": loop.describe(), "nominal_period_s": period}
    info = {
        "run_id": run_id,
        "maneuver": maneuver.name,
        "params": maneuver.to_dict(),
        "seed": int(seed),
        "duration_s": seconds,
        **plant.describe(),
        "package_version": __version__,
        **extra,
        **(meta or {}),
    }
    note_run(sink, info)
    return logger.trajectory(info)


def note_run(sink: StepSink | None, facts: dict[str, Any]) -> None:
    """Hand a finished run's facts to ``sink`` if it takes them: a sink may have ``note(facts)`` (a recorder
    writes them into its description), which the sink protocols leave optional."""
    note = getattr(sink, "note", None)
    if callable(note):
        note(facts)

"""Batched open-loop physics: input sequences run on MuJoCo plants through ``mujoco.rollout`` in threads, with
the states ``MujocoPlant.step`` would give, bit for bit.

Why the control sequence is known before the physics runs: the plant writes its inputs once per control period
(``CarRig.apply``), the throttle and a steering *rate* computed from the servo's target (``data.act``) and the
command. The target follows from the commands alone (MuJoCo integrates the rate, clamped, and clamps the
target: ``CarRig.steering_schedule`` does the same arithmetic), so every physics step's ``ctrl`` is computed up
front and one ``mujoco.rollout`` call runs a whole sequence in C.

What is read back: the plant reads its sensors at the end of each period after ``CarRig.refresh`` (position- and
velocity-stage functions and sensors of the current state); ``mj_step`` evaluates the same functions of the state
it starts from before it integrates, so the ``sensordata`` rollout returns for the first physics step of period
k+1 is the plant's readout at the end of period k (one extra physics step gives the last period's). The
``state`` rollout returns checks the run: its time must grow at every step (rollout stops stepping at the first
MuJoCo warning) and the servo target must be the precomputed one at the end of every period. A run that fails a
check or reads implausibly (``testbed.plants.mujoco.implausible``), and every run of a plant the batch does not
model (not a ``MujocoPlant``, or a vehicle whose servo has a gain or an offset or whose actuators have latency:
``VehicleSpec.ideal_actuators``), is stepped through its plant instead (``step_open_loop``), which gives its
states or raises what the plant raises.

A slip-tire plant's substeps need the tire forces between ``mj_step1`` and ``mj_step2``, which ``mujoco.rollout``
cannot call, so its runs go through the tires' own compiled loop (``SlipTires.replay``: the same controls, the
substeps, and the sensor refresh the plant does after each period) on a copy of its MjData (one per run, taken
at the start), in the same threads: the loop releases the GIL, so the threads run at once, and the states are
the plant loop's bit for bit.

Runs differ in length, and one ``mujoco.rollout`` call needs one length, so each run is one call (which releases
the GIL) on a pool of threads, each with its own ``MjData``, the longest runs first.
"""

from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import threading
from collections.abc import Callable, Sequence

import mujoco
import mujoco.rollout
import numpy as np

from testbed.angles import unwrap_next
from testbed.car.rig import CarReadout
from testbed.errors import ConfigError, InputError
from testbed.plants.base import Plant, State
from testbed.plants.mujoco import MujocoPlant, implausible

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
_BEFORE_ACT = mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL
"""The parts of a full-physics state vector before ``act`` (time first)."""


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class OpenLoopRun:
    """An open-loop input sequence and the state it starts from.

    Attributes:
        inputs: (tau, delta_cmd), shape ``(n, 2)``, ``[-, rad]``, n >= 1; row k is applied over [t_k, t_k+1).
        x, y, theta, v, delta: the start, as ``Plant.reset`` takes it, ``[m, m, rad, m/s, rad]``.
    """

    inputs: np.ndarray
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    delta: float = 0.0

    def __post_init__(self) -> None:
        inputs = np.asarray(self.inputs, dtype=float)
        if inputs.ndim != 2 or inputs.shape[1] != 2 or len(inputs) < 1:
            raise ConfigError(f"'inputs' must have shape (n, 2) with n >= 1, got {np.shape(self.inputs)}")
        object.__setattr__(self, "inputs", inputs)

    def reset(self, plant: Plant) -> State:
        """``plant`` reset to this start."""
        return plant.reset(x=self.x, y=self.y, theta=self.theta, v=self.v, delta=self.delta)


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class OpenLoopPath:
    """What a plant did under an ``OpenLoopRun`` of n rows.

    Attributes:
        t: the times t_k = k * control period, shape ``(n,)``, s.
        states: (x, y, theta, v, omega, delta) at t_k, before row k's inputs (row 0: the start), shape ``(n, 6)``,
            ``[m, m, rad, m/s, rad/s, rad]``.
        vy: the lateral velocity at t_k, shape ``(n,)``, m/s.
        applied: the inputs as the plant applied them (saturated), shape ``(n, 2)``, ``[-, rad]``.
        batched: whether ``mujoco.rollout`` ran it (else the plant was stepped).
    """

    t: np.ndarray
    states: np.ndarray
    vy: np.ndarray
    applied: np.ndarray
    batched: bool


def step_open_loop(plant: Plant, run: OpenLoopRun) -> OpenLoopPath:
    """The reference loop: ``plant`` reset to the run's start and stepped (``Plant.step``) through its inputs.

    Raises:
        InputError, PhysicsDivergenceError: as the plant raises them.
    """
    state = run.reset(plant)
    n = len(run.inputs)
    t, states, vy, applied = np.empty(n), np.empty((n, 6)), np.empty(n), np.empty((n, 2))
    for k, (tau, delta_cmd) in enumerate(run.inputs.tolist()):
        t[k], states[k], vy[k] = state.t, state.as_array(), state.vy
        state = plant.step(tau, delta_cmd)
        applied[k] = plant.last_input
    return OpenLoopPath(t=t, states=states, vy=vy, applied=applied, batched=False)


@dataclasses.dataclass(frozen=True)
class _Start:
    """A run made ready for a rollout: the plant, its reset state, its full-physics state vector and warm start, the
    servo target, and the saturated inputs; for a slip-tire plant, a copy of its whole MjData at the start."""

    plant: MujocoPlant
    state: State
    physics: np.ndarray
    warmstart: np.ndarray
    target: float
    applied: list[tuple[float, float]]
    snapshot: mujoco.MjData | None = None


def _prepare(plant: Plant, run: OpenLoopRun) -> _Start | None:
    """Reset ``plant`` to the run's start and read what its rollout starts from; None if the batch does not model
    this plant or the inputs (a non-finite input: the plant loop raises at its step)."""
    if not isinstance(plant, MujocoPlant) or not plant.vehicle.ideal_actuators:
        return None
    try:
        applied = [plant.saturate(tau, delta_cmd) for tau, delta_cmd in run.inputs.tolist()]
    except InputError:
        return None
    state = run.reset(plant)
    physics = np.empty(mujoco.mj_stateSize(plant.model, _FULL))
    mujoco.mj_getState(plant.model, plant.data, physics, _FULL)
    target = float(plant.data.act[plant.rig.steer_act])
    snapshot = copy.copy(plant.data) if plant.tires is not None else None
    return _Start(plant, state, physics, plant.data.qacc_warmstart.copy(), target, applied, snapshot)


def _roll_slip(start: _Start) -> OpenLoopPath | None:
    """One run of a slip-tire plant: its controls computed up front as ``_roll`` computes them, then every period
    in the tires' compiled loop (``SlipTires.replay``: the substeps and ``CarRig.refresh``, the GIL released) on a
    copy of the plant's MjData taken at the start; None if a check fails (see the module docstring)."""
    plant, data = start.plant, start.snapshot
    assert data is not None and plant.tires is not None
    model, rig, period, n = plant.model, plant.rig, plant.control_period, len(start.applied)
    taus, commands = zip(*start.applied, strict=True)
    rates, targets = rig.steering_schedule(commands, start.target, period, plant.substeps, plant.timestep)
    controls = np.tile(data.ctrl, (n, 1))
    controls[:, rig.throttle_ctrl] = taus
    controls[:, rig.steer_ctrl] = rates
    warnings = data.warning.number.copy()
    reads = rig.readouts(plant.tires.bind(data).replay(model, data, controls, plant.substeps))
    if any(implausible(read) for read in reads) or not np.array_equal(data.warning.number, warnings):
        return None
    if float(data.act[rig.steer_act]) != targets[-1]:
        return None
    return _path(start, reads, period)


def _roll(start: _Start, data: mujoco.MjData) -> OpenLoopPath | None:
    """One run as one ``mujoco.rollout`` call on ``data``; None if a check fails (see the module docstring)."""
    plant = start.plant
    model, rig = plant.model, plant.rig
    substeps, period, n = plant.substeps, plant.control_period, len(start.applied)
    taus, commands = zip(*start.applied, strict=True)
    rates, targets = rig.steering_schedule(commands, start.target, period, substeps, plant.timestep)
    steps = n * substeps + 1  # one more: its sensors are the state after the last period
    control = np.zeros((1, steps, model.nu))
    control[0, :-1, rig.throttle_ctrl] = np.repeat(taus, substeps)
    control[0, :-1, rig.steer_ctrl] = np.repeat(rates, substeps)
    control[0, -1] = control[0, -2]
    state = np.empty((1, steps, start.physics.size))
    sensordata = np.empty((1, steps, model.nsensordata))
    mujoco.rollout.rollout(
        model,
        data,
        start.physics[None],
        control,
        initial_warmstart=start.warmstart[None],
        state=state,
        sensordata=sensordata,
    )
    time = state[0, :, 0]
    if not (time[0] > start.physics[0] and np.all(np.diff(time) > 0)):
        return None  # a MuJoCo warning stopped the rollout
    act = mujoco.mj_stateSize(model, _BEFORE_ACT) + rig.steer_act
    if not np.array_equal(state[0, substeps - 1 :: substeps, act], targets[1:]):
        return None
    reads = rig.readouts(sensordata[0, substeps::substeps])
    if any(implausible(read) for read in reads):
        return None
    return _path(start, reads, period)


def _path(start: _Start, reads: list[CarReadout], period: float) -> OpenLoopPath:
    """The batched path of ``start``'s run from the readouts at the end of each of its periods (the last one is
    only checked, not part of the path), with the states the plant loop would give."""
    n = len(start.applied)
    t, states, vy = np.empty(n), np.empty((n, 6)), np.empty(n)
    t[0], states[0], vy[0] = start.state.t, start.state.as_array(), start.state.vy
    theta = start.state.theta
    for k, read in enumerate(reads[:-1], 1):
        theta = unwrap_next(theta, read.yaw)
        t[k] = 0.0 + k * period  # Plant._time's sum
        states[k] = (read.x, read.y, theta, read.v, read.omega, read.delta)
        vy[k] = read.v_lateral
    return OpenLoopPath(t=t, states=states, vy=vy, applied=np.array(start.applied), batched=True)


def rollout_open_loop(
    jobs: Sequence[tuple[Plant, OpenLoopRun]],
    *,
    threads: int = 2,
    done: Callable[[int, OpenLoopPath], None] | None = None,
) -> list[OpenLoopPath]:
    """Each (plant, run) of ``jobs`` as ``step_open_loop`` would give it, MuJoCo plants' runs through
    ``mujoco.rollout`` on ``threads`` threads, the others (and any run a check sends back) stepped here.

    Every plant is reset to its runs' starts (in this thread) and left as the last reset left it; a plant may
    appear in many jobs; its model is shared by the threads, its ``data`` only used here. On an error or an
    interrupt the runs not yet started are dropped and those running finish.

    Args:
        jobs: (plant, run) pairs.
        threads: threads running rollouts, >= 1 (1: all in this thread).
        done: called here with (job index, path) as each job finishes (e.g. to store it), in no fixed order.

    Returns:
        one ``OpenLoopPath`` per job, in order.

    Raises:
        ConfigError: ``threads`` < 1.
        InputError, PhysicsDivergenceError: as ``step_open_loop`` raises them.
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ConfigError(f"'threads' must be an integer >= 1, got {threads!r}")
    results: list[OpenLoopPath | None] = [None] * len(jobs)
    local = threading.local()

    def roll(start: _Start) -> OpenLoopPath | None:
        if start.snapshot is not None:
            return _roll_slip(start)
        model = start.plant.model
        datas = local.__dict__.setdefault("datas", {})  # this thread's MjData of each model
        if id(model) not in datas:
            datas[id(model)] = mujoco.MjData(model)
        return _roll(start, datas[id(model)])

    def finish(i: int, path: OpenLoopPath | None) -> None:
        results[i] = path
        if path is not None and done is not None:
            done(i, path)

    cost = [len(run.inputs) * getattr(plant, "substeps", 0) for plant, run in jobs]
    ready = ((i, _prepare(*jobs[i])) for i in sorted(range(len(jobs)), key=lambda i: -cost[i]))
    if threads == 1:
        for i, start in ready:
            if start is not None:
                finish(i, roll(start))
    else:
        pool = concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="rollout")
        try:
            futures = {pool.submit(roll, start): i for i, start in ready if start is not None}
            for future in concurrent.futures.as_completed(futures):
                finish(futures[future], future.result())
        finally:  # on an error or an interrupt, only the rollouts already running finish
            pool.shutdown(wait=True, cancel_futures=True)
    for i, path in enumerate(results):
        if path is None:
            finish(i, step_open_loop(*jobs[i]))
    return [path for path in results if path is not None]

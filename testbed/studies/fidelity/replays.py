"""Plant fidelity, open loop: held-out runs' inputs replayed on every plant, and the replays' cache.

A replay plays a run's inputs open loop on a plant from the run's initial (true) state. ``replay`` steps the
plant (``testbed.plants.rollout.step_open_loop``); ``replay_all`` runs the MuJoCo plants' replays through
``mujoco.rollout`` on threads (``rollout_open_loop``: the same states bit for bit) and steps the analytic plants
on the executor.

Each replay is stored as ``CACHE/<plant>/<run_id>.parquet``, a run file (``t``, the replayed states, the inputs as
the plant applied them, ``vy``) whose metadata holds its key (``replay_key``): the SHA-256 of the run file it
replays, the plant's name and settings (``Plant.describe``: a MuJoCo plant's model hash, timestep and substeps
among them), the package version and ``REPLAY_FORMAT``. A stored replay whose key matches is read back instead of
replayed; any other is replayed and overwritten.
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from testbed._version import __version__
from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import DataError
from testbed.plants.base import Plant
from testbed.plants.mujoco import MujocoPlant
from testbed.plants.registry import make_plant
from testbed.plants.rollout import OpenLoopPath, OpenLoopRun, rollout_open_loop, step_open_loop
from testbed.store import Tally, digest, file_sha256, result_key

REPLAY_FORMAT = 1
"""Version of what a stored replay means; part of its key, so replays stored under another version are redone."""


def open_loop_run(run: Trajectory) -> OpenLoopRun:
    """``run``'s recorded inputs from its initial true state (pose, speed and steering angle)."""
    x, y, theta, v, _, delta = run.true_states[0].tolist()
    return OpenLoopRun(inputs=run.inputs, x=x, y=y, theta=theta, v=v, delta=delta)


def replay(plant_name: str, run: Trajectory) -> np.ndarray:
    """States (x, y, theta, v, omega, delta), shape ``(n, 6)``, of ``plant_name`` stepped through ``run``'s inputs
    from its initial state (row k: the state at t_k, as in the run file)."""
    return step_open_loop(make_plant(plant_name), open_loop_run(run)).states


def run_digest(run: Trajectory, source: str) -> str:
    """SHA-256 of the run file ``source``; for a run that has no file (``"<memory>"``), of its metadata and
    samples."""
    path = Path(source)
    if path.is_file():
        return file_sha256(path)
    return digest(run.meta, run.t, run.true_states, run.inputs)


def replay_key(source_sha256: str, plant: Plant) -> str:
    """The key of ``plant``'s replay of the run file whose SHA-256 is ``source_sha256`` (see the module docstring)."""
    return result_key("replay", [REPLAY_FORMAT, source_sha256, plant.preset, plant.describe()])


def replay_trajectory(run: Trajectory, path: OpenLoopPath, plant: Plant, key: str) -> Trajectory:
    """A replay as a run file's ``Trajectory``: ``path``'s times, states, applied inputs and vy; metadata with the
    replayed run's id and maneuver, the plant's description, the package version and ``key``."""
    meta = {
        "run_id": run.run_id,
        "maneuver": run.meta.get("maneuver", "unknown"),
        "replay_of": run.run_id,
        **plant.describe(),
        "package_version": __version__,
        "replay_key": key,
    }
    return Trajectory(t=path.t, states=path.states, inputs=path.applied, meta=meta, vy=path.vy)


def stored_replay(path: Path, key: str, tally: Tally | None = None) -> Trajectory | None:
    """The replay stored at ``path`` if it was made with ``key`` (None if missing, unreadable or stale; counted
    in ``tally``). A replay's record is its own metadata (``replay_key``): the file is the result."""
    tally = tally if tally is not None else Tally()
    if not path.exists():
        tally.count("new")
        return None
    try:
        stored = Trajectory.from_parquet(path)
    except DataError:
        tally.count("incomplete")
        return None
    same = stored.meta.get("replay_key") == key
    tally.count("reused" if same else "stale")
    return stored if same else None


def _step_replays(plant_name: str, runs: Sequence[Trajectory]) -> list[OpenLoopPath]:
    """Worker: ``plant_name`` stepped through each run's inputs."""
    plant = make_plant(plant_name)
    return [step_open_loop(plant, open_loop_run(run)) for run in runs]


def replay_all(
    runs: Dataset,
    plants: Sequence[str],
    *,
    threads: int = 2,
    executor: concurrent.futures.Executor | None = None,
    cache: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Every run of ``runs`` replayed on every plant of ``plants``, or read back from ``cache``.

    Args:
        runs: the runs (their ``sources`` name the run files the cache keys hash).
        plants: registered plant names.
        threads: threads of the MuJoCo plants' rollouts.
        executor: where the other plants' replays run (a run per task); here if None.
        cache: the folder replays are stored in and reused from; None: replay everything, store nothing.
        progress: called with one line per plant.

    Returns:
        run id -> plant -> states (x, y, theta, v, omega, delta), shape ``(n, 6)``.

    Raises:
        InputError, PhysicsDivergenceError: as the plants raise them.
    """
    built = {name: make_plant(name) for name in plants}
    digests = {run.run_id: run_digest(run, source) for run, source in zip(runs, runs.sources, strict=True)}
    keys = {(name, run.run_id): replay_key(digests[run.run_id], plant) for name, plant in built.items() for run in runs}
    found: dict[tuple[str, str], Trajectory] = {}
    todo: list[tuple[str, Trajectory]] = []
    tally = Tally()
    for (name, run_id), key in keys.items():
        stored = None if cache is None else stored_replay(cache / name / f"{run_id}.parquet", key, tally)
        if stored is None:
            todo.append((name, runs[run_id]))
        else:
            found[(name, run_id)] = stored
    made: dict[tuple[str, str], OpenLoopPath] = {}
    if progress and cache is not None:
        progress(f"      {len(keys)} replays: {tally.line()}")

    def keep(name: str, run: Trajectory, path: OpenLoopPath) -> None:
        """Store a fresh replay (as it finishes, so that an interrupted study keeps it)."""
        replayed = replay_trajectory(run, path, built[name], keys[(name, run.run_id)])
        if cache is not None:
            replayed.to_parquet(cache / name / f"{run.run_id}.parquet")
        found[(name, run.run_id)], made[(name, run.run_id)] = replayed, path

    stepped = [(name, run) for name, run in todo if not isinstance(built[name], MujocoPlant)]
    pending: dict[concurrent.futures.Future, tuple[str, Trajectory]] = {}
    if executor is not None:  # submitted first: they run in the workers while the rollouts run here
        pending = {executor.submit(_step_replays, name, [run]): (name, run) for name, run in stepped}
    batched = [(name, run) for name, run in todo if isinstance(built[name], MujocoPlant)]
    if batched:
        jobs = [(built[name], open_loop_run(run)) for name, run in batched]
        rollout_open_loop(jobs, threads=threads, done=lambda i, path: keep(*batched[i], path))
    if executor is None:
        for name, run in stepped:
            keep(name, run, step_open_loop(built[name], open_loop_run(run)))
    for future in concurrent.futures.as_completed(pending):
        keep(*pending[future], future.result()[0])
    if progress:
        for name in plants:
            fresh = [made[(name, run.run_id)] for run in runs if (name, run.run_id) in made]
            how = f"{sum(p.batched for p in fresh)} batched, {sum(not p.batched for p in fresh)} stepped"
            progress(f"      {name}: {len(fresh)} replayed ({how}), {len(runs) - len(fresh)} reused")
    return {run.run_id: {name: found[(name, run.run_id)].states for name in plants} for run in runs}

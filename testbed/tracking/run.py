"""Running tracking jobs: ``track`` (one experiment, in memory), ``run_job`` (one job with its files and the
failure policy) and ``run_jobs`` (many, reused from the store where finished, the rest in worker processes).

The failure policy lives here and only here: a run whose plant diverged, whose input was refused or whose solver
failed outright is a *failed run* (its JSON says so, with the error), not a failed command or study; a run that
lost the car or mostly fell back is failed too (``ClosedLoopResult.failure``). A job with a ``path`` writes
``<path>`` (the ``to_pandas`` columns; its metadata the run's and the job's ``identity``), ``<stem>.rrd`` when it
records, and ``<stem>.json`` last, through ``testbed.store.put``: the metrics, the identity, the key and the wall
time. A stored JSON with the job's key (and its files) is reused (``finished``).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from testbed.control.closed_loop import ClosedLoopResult, PlanSink, replay_reference, run_closed_loop
from testbed.control.effort import EFFORT_KEYS
from testbed.control.registry import Given, entry_of, make_controller
from testbed.data.trajectory import write_parquet
from testbed.driving.campaign import process_pool
from testbed.errors import InputError, PhysicsDivergenceError, SolverError, first_line
from testbed.files import json_ready
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rerun.recording import recording
from testbed.plants.registry import make_plant
from testbed.signals import spawning
from testbed.store import Tally, get, put
from testbed.tracking.job import TrackingJob

BATCHES_PER_WORKER = 8
"""``run_jobs`` hands each worker about this many batches: a batch loads its model once (a worker process compiles
a dictionary once, so later loads are cheap), and more batches balance the workers' tails and report progress finer."""


class ModelCache:
    """Koopman models by path, loaded once by whoever holds the cache (a worker's batch, a command)."""

    def __init__(self) -> None:
        self._models: dict[str, KoopmanEDMDc] = {}

    def load(self, path: str) -> KoopmanEDMDc:
        """The model at ``path``, loaded the first time."""
        if path not in self._models:
            self._models[path] = KoopmanEDMDc.load(path)
        return self._models[path]


@dataclasses.dataclass(frozen=True)
class TrackingResult:
    """What a job gave.

    Attributes:
        metrics: the run's JSON: ``ClosedLoopResult.metrics()`` (or the failed run's), the job's identity, its
            ``key`` and ``wall_s``.
        closed: the run itself (None when it failed before its first step).
    """

    metrics: dict[str, Any]
    closed: ClosedLoopResult | None = None


def track(job: TrackingJob, *, model: KoopmanEDMDc | None = None, recorder: PlanSink | None = None) -> ClosedLoopResult:
    """The experiment of ``job``, in memory and without the failure policy: its controller (``model``: the job's
    model, loaded from its path if None) tracks its reference on its plant.

    Raises:
        ConfigError: as ``make_controller`` and ``make_plant``; a controller planning at another period than
            the plant's.
        DataError: a reference at another sample period than the plant's.
        PhysicsDivergenceError, InputError, SolverError: the run failed (``run_job`` records them).
    """
    if model is None and job.model_path is not None:
        model = KoopmanEDMDc.load(job.model_path)
    plant = make_plant(job.plant, dict(job.plant_settings), job.vehicle)
    loop = {"realism": job.realism, "seed": job.seed, "start_offset": job.start_offset, "recorder": recorder}
    if entry_of(job.controller).build is None:
        return replay_reference(plant, job.reference, **loop)
    given = Given(model=model, bicycle=job.bicycle, car=job.car, settings=job.settings, vehicle=job.vehicle)
    controller = make_controller(job.controller, given)
    return run_closed_loop(plant, controller, job.reference, max_fallback_share=job.max_fallback_share, **loop)


def run_job(job: TrackingJob, *, key: str | None = None, models: ModelCache | None = None) -> TrackingResult:
    """Run ``job`` under the failure policy and write its files (module docstring).

    Args:
        job: the job.
        key: its key (``job.key()`` if None; a caller that checked the store passes the one it checked).
        models: where its model is loaded from (a new cache if None).

    Raises:
        ConfigError, DataError: the job cannot run at all (as ``track``); nothing is written.
    """
    start = time.perf_counter()
    key = key or job.key()
    model = (models or ModelCache()).load(job.model_path) if job.model_path else None
    path = Path(job.path) if job.path else None
    opened = (
        recording(path.with_suffix(".rrd"), run_id=job.name, reference=job.reference)
        if job.record and path is not None
        else contextlib.nullcontext()
    )
    identity = job.identity()
    closed = None
    try:
        with opened as recorder:
            closed = track(job, model=model, recorder=recorder)
    except (PhysicsDivergenceError, InputError, SolverError) as error:  # a failed run, not a failed command
        metrics = failed_metrics(job.controller, f"{type(error).__name__}: {first_line(error)}")
        if path is not None:
            path.unlink(missing_ok=True)
    else:
        metrics = closed.metrics()
        if path is not None:
            write_parquet(path, closed.to_pandas(), {**closed.trajectory.meta, "run_id": job.name, "track": identity})
    metrics = json_ready({**metrics, **identity, "key": key, "wall_s": time.perf_counter() - start})
    if path is not None:
        metrics = put(path.with_suffix(".json"), key, metrics)
    return TrackingResult(metrics=metrics, closed=closed)


def failed_metrics(controller: str, failure: str) -> dict[str, Any]:
    """The metrics of a run that ended before it could be scored (``failure``: why): no score, no effort."""
    metrics: dict[str, Any] = dict.fromkeys(
        ("x_mse", "y_mse", "theta_mse", "v_mse", *EFFORT_KEYS, "max_pos_error_m", "max_theta_error_rad"), None
    )
    return metrics | {
        "controller": controller,
        "steps": 0,
        "failures": 0,
        "failed": True,
        "failure": failure,
        "solve_ms": dict.fromkeys(("median", "p95", "p99", "max"), 0.0),
    }


def finished(job: TrackingJob, key: str, tally: Tally | None = None) -> dict[str, Any] | None:
    """The stored JSON of ``job`` if a run with ``key`` finished: and, unless it failed before its first step, its
    ``.parquet`` and (if it records) its ``.rrd``."""
    if job.path is None:
        return None
    path = Path(job.path)

    def files(stored: dict[str, Any]) -> list[Path]:
        return [path, *([path.with_suffix(".rrd")] if job.record else [])] if stored.get("steps") else []

    return (tally.lookup if tally is not None else get)(path.with_suffix(".json"), key, files)


def _batch(jobs: Sequence[tuple[TrackingJob, str]]) -> list[dict[str, Any]]:
    """Worker: run each (job, key) with one model cache; their metrics."""
    models = ModelCache()
    return [run_job(job, key=key, models=models).metrics for job, key in jobs]


def _cost(job: TrackingJob) -> float:
    """A job's expected run time, relative (the NMPCs plan slower than the LMPC)."""
    return len(job.reference.t) * (3.0 if "bicycle" in job.controller else 1.0)


def batches(todo: Sequence[int], jobs: Sequence[TrackingJob], workers: int) -> list[list[int]]:
    """``todo`` (indices into ``jobs``) in batches for ``workers``: jobs of one model together, about
    ``BATCHES_PER_WORKER`` batches per worker, the costliest batches first."""
    size = max(1, math.ceil(len(todo) / (BATCHES_PER_WORKER * workers)))
    groups: dict[str | None, list[int]] = {}
    for i in sorted(todo, key=lambda i: -_cost(jobs[i])):
        groups.setdefault(jobs[i].model_path, []).append(i)
    made = [group[k : k + size] for group in groups.values() for k in range(0, len(group), size)]
    return sorted(made, key=lambda batch: -sum(_cost(jobs[i]) for i in batch))


def run_jobs(
    jobs: Sequence[TrackingJob],
    *,
    workers: int = 1,
    executor: concurrent.futures.Executor | None = None,
    say: Callable[[str], None] = lambda message: None,
    what: str = "tracking runs",
) -> list[dict[str, Any]]:
    """Every job's metrics (its JSON), in ``jobs`` order: reused from the store where finished, else run, on
    ``executor`` if given, else on ``workers`` processes (here if 1); says what it reused and recomputed, then how
    far it is every tenth."""
    keys = [job.key() for job in jobs]
    tally = Tally()
    results: dict[int, dict[str, Any]] = {}
    for i, (job, key) in enumerate(zip(jobs, keys, strict=True)):
        found = finished(job, key, tally)
        if found is not None:
            results[i] = found
    todo = [i for i in range(len(jobs)) if i not in results]
    where = "here" if executor is None and workers == 1 else "on the executor" if executor else f"on {workers} workers"
    say(f"      {len(jobs)} {what}: {tally.line()}{f', {where}' if todo else ''}")
    if todo:
        start, tenths, count = time.perf_counter(), 0, 0
        for indices, metrics in _completed(jobs, keys, todo, workers, executor):
            for i, m in zip(indices, metrics, strict=True):
                results[i] = m
            count += len(indices)
            if 10 * count // len(todo) > tenths:
                tenths = 10 * count // len(todo)
                say(f"        {count}/{len(todo)} {what}, {time.perf_counter() - start:.0f} s")
    return [results[i] for i in range(len(jobs))]


def _completed(
    jobs: Sequence[TrackingJob],
    keys: Sequence[str],
    todo: Sequence[int],
    workers: int,
    executor: concurrent.futures.Executor | None,
) -> Iterable[tuple[list[int], list[dict[str, Any]]]]:
    """(indices, their metrics) as batches of ``todo`` finish."""
    if executor is None and workers == 1:
        models = ModelCache()
        for i in sorted(todo, key=lambda i: -_cost(jobs[i])):
            yield [i], [run_job(jobs[i], key=keys[i], models=models).metrics]
        return
    made = batches(todo, jobs, workers if executor is None else max(workers, 2))
    with contextlib.ExitStack() as stack:
        pool = executor if executor is not None else stack.enter_context(process_pool(workers))
        with spawning() if executor is None else contextlib.nullcontext():  # the workers start on the submissions
            futures = {pool.submit(_batch, [(jobs[i], keys[i]) for i in batch]): batch for batch in made}
        for future in concurrent.futures.as_completed(futures):
            yield futures[future], future.result()

"""Tracking jobs of a study: one method following one reference under one seed, run in worker processes and
reused from disk when nothing they depend on changed.

A job writes ``<folder>/<method>/<reference>.seed<k>.parquet`` (the ``track`` columns with the reference and
solver statistics), its ``.json`` of metrics last (a ``.json`` means a finished job) and, when asked, an
``.rrd`` recording. Its key is ``testbed.studies.common.run_key`` of the method's controller (type, full
settings, model matrices), the reference, the plant, the realism profile, the seed and the start offset: a
stored result with another key is tracked again.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from testbed.control.closed_loop import replay_reference
from testbed.control.registry import make_controller, track
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import process_pool
from testbed.errors import InputError, PhysicsDivergenceError, SolverError, first_line
from testbed.files import write_text_atomic
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rerun.recording import recording
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.plants.registry import make_plant
from testbed.realism.profile import RealismProfile
from testbed.signals import spawning
from testbed.studies.common import controller_key, run_key

PLANT = "nigel"
"""The plant every study tracking job drives."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Job:
    """One tracking run of a study.

    Attributes:
        method: the row's key (its folder). controller: the controller's registry name, or ``replay``.
        model_path: the Koopman model's ``.npz`` (None for the NMPC and the replay).
        bicycle: the NMPC's identified bicycle. settings: the controller's settings (None for the replay).
        reference: the run to follow. seed: the realism draws' seed. realism: the profile.
        start_offset: (forward, leftward, heading) start offset, [m, m, rad].
        path: the run's ``.parquet``. record: also write its ``.rrd``.
        key: what the result is computed from (module docstring).
        plant, plant_settings: the registered plant driven and its settings over the preset.
        car: the dynamic-bicycle NMPC's identified model (None for the others).
    """

    method: str
    controller: str
    model_path: str | None
    bicycle: BicycleSettings
    settings: Any
    reference: Trajectory
    seed: int
    realism: RealismProfile
    start_offset: tuple[float, float, float]
    path: str
    record: bool
    key: str
    plant: str = PLANT
    plant_settings: dict[str, Any] = dataclasses.field(default_factory=dict)
    car: DynamicBicycleSettings | None = None


def method_key(
    controller: str, model: KoopmanEDMDc | None, bicycle: BicycleSettings, settings: Any, car: Any = None
) -> str:
    """``controller_key`` of the controller a method runs (``"replay"`` for the replay)."""
    if controller == "replay":
        return "replay"
    return controller_key(make_controller(controller, model, bicycle, settings, car), model)


def job_key(
    controller_fingerprint: str,
    reference: Trajectory,
    realism: RealismProfile,
    seed: int,
    offset: Any,
    *,
    plant: str = PLANT,
    plant_settings: dict[str, Any] | None = None,
) -> str:
    """The key of a job (module docstring)."""
    return run_key(
        controller_fingerprint,
        reference,
        plant,
        realism=realism,
        seed=seed,
        start_offset=offset,
        plant_settings=plant_settings,
    )


def job_path(folder: Path, method: str, reference: Trajectory, seed: int) -> Path:
    """Where a job's files go."""
    return folder / method / f"{reference.run_id}.seed{seed}.parquet"


_MODELS: dict[str, KoopmanEDMDc] = {}
"""Models a worker process has loaded, by path (a dictionary is compiled once per process)."""


def run_job(job: Job) -> dict[str, Any]:
    """Worker: track (or replay) ``job``, write its files, return its metrics with ``method``, ``reference``,
    ``maneuver``, ``seed``, ``key`` and ``wall_s``."""
    start = time.perf_counter()
    path = Path(job.path)
    model = None
    if job.model_path is not None:
        model = _MODELS.get(job.model_path) or _MODELS.setdefault(job.model_path, KoopmanEDMDc.load(job.model_path))
    options = {"realism": job.realism, "seed": job.seed, "start_offset": job.start_offset}
    opened = (
        recording(path.with_suffix(".rrd"), run_id=path.stem, reference_xy=job.reference.states[:, :2])
        if job.record
        else contextlib.nullcontext()
    )
    try:
        with opened as recorder:
            if job.controller == "replay":
                plant = make_plant(job.plant, job.plant_settings)
                result = replay_reference(plant, job.reference, recorder=recorder, **options)
            else:
                result = track(
                    job.controller,
                    model,
                    job.bicycle,
                    job.reference,
                    settings=job.settings,
                    recorder=recorder,
                    plant_name=job.plant,
                    plant_settings=job.plant_settings,
                    car=job.car,
                    **options,
                )
    except (PhysicsDivergenceError, InputError, SolverError) as error:  # a failed run, not a failed study
        metrics = dict.fromkeys(
            ("x_mse", "y_mse", "theta_mse", "v_mse", "max_pos_error_m", "max_theta_error_rad"), None
        )
        metrics |= {
            "steps": 0,
            "failures": 0,
            "failed": True,
            "failure": f"{type(error).__name__}: {first_line(error)}",
        }
        metrics |= {"solve_ms": dict.fromkeys(("median", "p95", "p99", "max"), 0.0), "controller": job.controller}
        path.unlink(missing_ok=True)
    else:
        result.to_parquet(path)
        metrics = result.metrics()
    metrics |= {
        "method": job.method,
        "reference": job.reference.run_id,
        "maneuver": job.reference.meta.get("maneuver", "unknown"),
        "seed": job.seed,
        "key": job.key,
        "wall_s": time.perf_counter() - start,
    }
    write_text_atomic(path.with_suffix(".json"), json.dumps(metrics))
    return metrics


def finished(job: Job) -> dict[str, Any] | None:
    """The stored metrics of ``job`` if a run with its key finished: its ``.json`` and, unless it crashed
    before its first step (diverged, refused), its ``.parquet`` and (if asked) its ``.rrd``."""
    path = Path(job.path)
    try:
        metrics = json.loads(path.with_suffix(".json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(metrics, dict) or metrics.get("key") != job.key:
        return None
    if metrics.get("steps"):
        if not path.exists() or (job.record and not path.with_suffix(".rrd").exists()):
            return None
    return metrics


def run_jobs(
    jobs: Sequence[Job], *, workers: int, say: Callable[[str], None] = lambda message: None
) -> list[dict[str, Any]]:
    """Every job's metrics, in ``jobs`` order: reused where finished, else run on ``workers`` processes (longest
    references first, so the pool's tail stays short); says how far it is every tenth."""
    results: dict[int, dict[str, Any]] = {}
    todo = []
    for i, job in enumerate(jobs):
        found = finished(job)
        if found is None:
            todo.append(i)
        else:
            results[i] = found
    say(f"      {len(jobs)} tracking runs: {len(results)} reused, {len(todo)} to run on {workers} workers")
    todo.sort(key=lambda i: -len(jobs[i].reference.t) * (3.0 if "bicycle" in jobs[i].controller else 1.0))
    if not todo:
        return [results[i] for i in range(len(jobs))]
    start, tenths = time.perf_counter(), 0
    with process_pool(workers) if workers > 1 else contextlib.nullcontext() as pool:
        if pool is None:
            done: Any = ((i, run_job(jobs[i])) for i in todo)
        else:
            with spawning():  # the workers start on the first submissions
                futures = {pool.submit(run_job, jobs[i]): i for i in todo}
            done = ((futures[f], f.result()) for f in concurrent.futures.as_completed(futures))
        for count, (i, metrics) in enumerate(done, 1):
            results[i] = metrics
            if 10 * count // len(todo) > tenths:
                tenths = 10 * count // len(todo)
                say(f"        {count}/{len(todo)} tracking runs, {time.perf_counter() - start:.0f} s")
    return [results[i] for i in range(len(jobs))]

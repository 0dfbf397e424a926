"""The search: Optuna's TPE sampler over a controller's settings (``testbed.tuning.space``), each trial's runs
tracking stage jobs (``testbed.tracking``: reused by key), scored by ``testbed.tuning.objective``.

A study lives in an Optuna storage: an RDB URL (``sqlite:///path.db``, what ``testbed tune`` makes next to its
``--out`` by default) or ``journal:PATH`` (Optuna's journal file). Its name is the controller and the key of the
problem (the references and their samples, the seeds, the profile, the plant, the vehicle, the identified models, the
base settings, the objective's weight, the search space's version and the sampler's seed), so that another problem in
the same storage is another study. ``tune`` runs trials until the study holds ``budget`` complete ones: run again
with the same budget, it reuses every finished trial and computes nothing; with a larger one it adds the rest.
Workers may share a storage (each runs trials until the budget is reached; the last may overshoot it by one each).

The first trial of a new study is the base settings (brought inside the space: ``space.base_params``), the
baseline the others are measured against. Trial k (the k-th to complete, counting from 0) is drawn by a TPE sampler
seeded with ``trial_seed(seed, k)`` from the trials completed before it: the same seed, problem and budget give the
same trials and the same chosen settings, whether the study ran at once or was interrupted and resumed (one
worker). A trial's runs go to ``FOLDER/<controller>-<settings digest>/<reference>.seed<k>.parquet``: two trials
that draw the same settings share their runs.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.config import to_mapping
from testbed.control.registry import controller_settings
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import process_pool
from testbed.errors import ConfigError, first_line
from testbed.files import json_ready
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.realism.profile import RealismProfile
from testbed.store import digest, file_sha256
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import finished, run_jobs
from testbed.tuning import objective, space
from testbed.tuning.references import check_disjoint

RECORDED = ("pos_mse", "steer_step_rms", "drive_step_rms", "failed_runs", "runs")
"""What the record keeps of the best and the baseline trial."""
STARTUP_TRIALS = 5
"""Trials drawn at random (uniformly in the space) before TPE models the ones completed."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuningSettings:
    """How a search runs.

    Attributes:
        budget: complete trials the study is to hold (>= 1).
        seeds: realism seeds 0 .. seeds - 1 of every reference (>= 1; under ``ideal`` a run does not depend on its
            seed, and one is run).
        sampler_seed: the TPE sampler's seed (>= 0).
        effort_weight: the objective's weight on the steering step RMS squared, m^2/rad^2 (>= 0).
        workers: worker processes of each trial's runs (>= 1).
    """

    budget: int
    seeds: int = 1
    sampler_seed: int = 0
    effort_weight: float = objective.EFFORT_WEIGHT
    workers: int = 1

    def __post_init__(self) -> None:
        for name, low in (("budget", 1), ("seeds", 1), ("sampler_seed", 0), ("workers", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"TuningSettings: {name} must be an integer >= {low}, got {value!r}")
        weight = self.effort_weight
        if isinstance(weight, bool) or not isinstance(weight, int | float) or not 0 <= weight < float("inf"):
            raise ConfigError(f"TuningSettings: effort_weight must be a finite number >= 0, got {weight!r}")


@dataclasses.dataclass(frozen=True)
class TuningResult:
    """What a search chose.

    Attributes:
        settings: the controller's settings of the best trial.
        realism: the profile it ran under (the given one, or it with the estimator the trial chose).
        record: the study as JSON: the problem, the objective, the space, every trial and the best.
    """

    settings: Any
    realism: RealismProfile
    record: dict[str, Any]


def trial_seed(seed: int, k: int) -> int:
    """The sampler seed of the k-th trial to complete of a study seeded ``seed``."""
    return (seed * 1_000_003 + k) % 2**32


def open_storage(storage: str) -> Any:
    """An Optuna storage: ``journal:PATH`` (a journal file), else an RDB URL (``sqlite:///path.db``).

    Raises:
        ConfigError: a URL Optuna cannot open.
    """
    import optuna
    import sqlalchemy.exc

    if storage.startswith("journal:"):
        path = Path(storage.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(path)))
    try:
        return optuna.storages.RDBStorage(storage)
    except (ValueError, ImportError, sqlalchemy.exc.SQLAlchemyError) as error:
        raise ConfigError(f"--storage {storage}: Optuna cannot open it ({first_line(error)})") from None


def tune(
    references: Sequence[Trajectory],
    controller: str,
    *,
    realism: RealismProfile,
    settings: TuningSettings,
    storage: str,
    folder: str | Path,
    held_out: Sequence[Trajectory] = (),
    model_path: str | None = None,
    bicycle: BicycleSettings | None = None,
    car: DynamicBicycleSettings | None = None,
    plant: str = "nigel",
    plant_settings: Mapping[str, Any] | None = None,
    vehicle: VehicleSpec = NIGEL,
    base: Mapping[str, str] | None = None,
    say: Callable[[str], None] = lambda message: None,
) -> TuningResult:
    """Search ``controller``'s settings on ``references`` (module docstring).

    Args:
        references: the training references, none of them held out (checked against ``held_out``).
        controller: a controller of ``testbed.control.registry.REGISTRY`` that takes settings.
        realism: the profile of every run (its estimator searched when it has one, ``testbed.tuning.space``).
        settings: budget, seeds, sampler seed, the effort weight and workers.
        storage: the study's Optuna storage (``open_storage``).
        folder: where the trials' tracking runs go.
        held_out: the held-out runs: a reference that is one of them, or a mirror image or repeat of one, is refused.
        model_path, bicycle, car, plant, plant_settings, vehicle: what every run is built from (``TrackingJob``).
        base: ``controller_settings`` pairs the searched fields are set over (the other fields keep them).
        say: progress lines.

    Returns:
        The best trial's settings, its profile and the study's record.

    Raises:
        ConfigError: no references, a held-out one, a bad ``base`` pair, a storage Optuna cannot open, or what
            ``TrackingJob`` refuses (a Koopman controller without a model).
    """
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # its own progress lines: ours say more

    if not references:
        raise ConfigError("tune: no references to tune on")
    check_disjoint(references, held_out)
    space.rate_field(controller)
    seeds = [0] if realism.is_ideal else list(range(settings.seeds))
    problem = _Problem(
        controller=controller,
        references=tuple(references),
        realism=realism,
        seeds=tuple(seeds),
        folder=Path(folder),
        model_path=model_path,
        model_sha256=file_sha256(Path(model_path)) if model_path else None,
        bicycle=bicycle,
        car=car,
        plant=plant,
        plant_settings=dict(plant_settings or {}),
        vehicle=vehicle,
        base=dict(base or {}),
        effort_weight=float(settings.effort_weight),
        workers=settings.workers,
    )
    base_settings = controller_settings(problem.base, [controller], realism=realism, vehicle=vehicle)[controller]
    name = f"{controller}-{problem.key(settings.sampler_seed)[:16]}"
    study = optuna.create_study(
        storage=open_storage(storage), study_name=name, direction="minimize", load_if_exists=True
    )
    baseline = space.base_params(controller, base_settings, realism)
    if not study.get_trials(deepcopy=False):  # the first trial: the base settings, the baseline of the others
        study.enqueue_trial(baseline)
    complete = optuna.trial.TrialState.COMPLETE
    done = len(study.get_trials(deepcopy=False, states=(complete,)))
    say(
        f"study {name} in {storage}: {done} of {settings.budget} trials complete; {len(references)} references x "
        f"{len(seeds)} seeds per trial"
    )
    start, new = time.perf_counter(), 0
    with contextlib.ExitStack() as stack:  # one pool for every trial: its workers import and compile once
        pool = (
            stack.enter_context(process_pool(settings.workers))
            if settings.workers > 1 and done < settings.budget
            else None
        )
        done, new = _run_trials(study, problem, settings, realism, baseline, done, pool, say)
    trials = study.get_trials(deepcopy=False, states=(complete,))
    best = min(trials, key=lambda t: (t.value, t.number))
    chosen = space.trial_settings(controller, best.params, realism, base=problem.base, vehicle=vehicle)
    record = problem.record(name, storage, settings, trials, best, chosen)
    walls = [t.user_attrs["wall_s"] for t in trials if "wall_s" in t.user_attrs]
    record |= {
        "new_trials": new,
        "wall_s": time.perf_counter() - start,
        "trial_wall_s": {"mean": sum(walls) / len(walls), "max": max(walls)} if walls else None,
    }
    return TuningResult(settings=chosen, realism=space.trial_realism(realism, best.params), record=record)


def _run_trials(
    study: Any,
    problem: _Problem,
    settings: TuningSettings,
    realism: RealismProfile,
    baseline: Mapping[str, Any],
    done: int,
    pool: concurrent.futures.Executor | None,
    say: Callable[[str], None],
) -> tuple[int, int]:
    """Ask, run and tell trials until ``settings.budget`` are complete; (complete, new)."""
    import optuna

    new = 0
    while done < settings.budget:
        study.sampler = optuna.samplers.TPESampler(
            seed=trial_seed(settings.sampler_seed, done), n_startup_trials=STARTUP_TRIALS
        )
        trial = study.ask()
        params = space.suggest(trial, realism)
        began = time.perf_counter()
        result = problem.evaluate(params, pool)
        for key, value in {**result, "base": params == baseline, "wall_s": time.perf_counter() - began}.items():
            trial.set_user_attr(key, value)
        study.tell(trial, result["objective"])
        done, new = done + 1, new + 1
        say(
            f"  trial {trial.number} ({done}/{settings.budget}): objective {result['objective']:.4g} (pos_mse "
            f"{_number(result['pos_mse'])} m^2, steer step RMS {_number(result['steer_step_rms'])} rad, drive step RMS "
            f"{_number(result['drive_step_rms'])}, "
            f"{result['failed_runs']} of {result['runs']} runs failed; {result['reused']} reused), "
            f"{time.perf_counter() - began:.1f} s"
        )
    return done, new


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Problem:
    """What every trial's runs are made of but its settings, and how a trial is run and scored."""

    controller: str
    references: tuple[Trajectory, ...]
    realism: RealismProfile
    seeds: tuple[int, ...]
    folder: Path
    model_path: str | None
    model_sha256: str | None
    bicycle: BicycleSettings | None
    car: DynamicBicycleSettings | None
    plant: str
    plant_settings: dict[str, Any]
    vehicle: VehicleSpec
    base: dict[str, str]
    effort_weight: float
    workers: int

    def how(self) -> dict[str, Any]:
        """The problem as JSON (the references' samples apart)."""
        return json_ready(
            {
                "controller": self.controller,
                "references": [r.run_id for r in self.references],
                "realism": self.realism.to_dict(),
                "seeds": list(self.seeds),
                "model_sha256": self.model_sha256,
                "bicycle": None if self.bicycle is None else dataclasses.asdict(self.bicycle),
                "car": None if self.car is None else dataclasses.asdict(self.car),
                "plant": self.plant,
                "plant_settings": self.plant_settings,
                "vehicle": self.vehicle.to_dict(),
                "base": self.base,
                "effort_weight": self.effort_weight,
                "failed_score": objective.FAILED_SCORE,
                "objective_version": objective.OBJECTIVE_VERSION,
                "space": space.describe(self.controller, self.realism),
            }
        )

    def key(self, sampler_seed: int) -> str:
        """The study's key: ``how()``, the sampler's seed and start, and the references' samples."""
        arrays = [a for r in self.references for a in (r.t, r.states, r.inputs)]
        return digest([self.how(), sampler_seed, STARTUP_TRIALS], *arrays)

    def jobs(self, params: Mapping[str, Any]) -> list[TrackingJob]:
        """A trial's tracking jobs: every reference under every seed."""
        settings = space.trial_settings(self.controller, params, self.realism, base=self.base, vehicle=self.vehicle)
        realism = space.trial_realism(self.realism, params)
        stem = f"{self.controller}-{digest([to_mapping(settings), realism.to_dict()])[:12]}"
        return [
            TrackingJob(
                controller=self.controller,
                reference=reference,
                settings=settings,
                model_path=self.model_path,
                model_sha256=self.model_sha256,
                bicycle=self.bicycle,
                car=self.car,
                plant=self.plant,
                plant_settings=self.plant_settings,
                vehicle=self.vehicle,
                realism=realism,
                seed=seed,
                path=str(self.folder / stem / f"{reference.run_id}.seed{seed}.parquet"),
            )
            for reference in self.references
            for seed in self.seeds
        ]

    def evaluate(self, params: Mapping[str, Any], pool: concurrent.futures.Executor | None = None) -> dict[str, Any]:
        """A trial's runs (reused where finished) and its objective (``objective.trial_value``), with how many runs
        were reused and the runs' scores."""
        jobs = self.jobs(params)
        reused = sum(finished(job, job.key()) is not None for job in jobs)
        metrics = run_jobs(jobs, workers=self.workers, executor=pool)
        scores = [objective.run_score(m, self.effort_weight) for m in metrics]
        runs = [
            {"reference": job.reference.run_id, "seed": job.seed, **score, "failure": m.get("failure")}
            for job, m, score in zip(jobs, metrics, scores, strict=True)
        ]
        return {
            **objective.trial_value(scores),
            "reused": reused,
            "folder": str(Path(jobs[0].path or "").parent),
            "scores": runs,
        }

    def record(
        self,
        name: str,
        storage: str,
        settings: TuningSettings,
        trials: Sequence[Any],
        best: Any,
        chosen: Any,
    ) -> dict[str, Any]:
        """The study's record (``TuningResult.record``)."""
        return json_ready(
            {
                "controller": self.controller,
                "study": name,
                "storage": storage,
                "objective": objective.describe(self.effort_weight),
                "space": space.describe(self.controller, self.realism),
                "sampler": {
                    "name": "TPESampler",
                    "seed": settings.sampler_seed,
                    "n_startup_trials": STARTUP_TRIALS,
                    "trial_seed": "trial k (the k-th to complete) is drawn with seed (seed * 1000003 + k) mod 2^32",
                },
                "budget": settings.budget,
                "trials_complete": len(trials),
                "references": [
                    {"run_id": r.run_id, "maneuver": r.maneuver, "params": r.meta.get("params") or {}}
                    for r in self.references
                ],
                "seeds": list(self.seeds),
                "realism": self.realism.name,
                "plant": self.plant,
                "plant_settings": self.plant_settings,
                "vehicle": self.vehicle.name,
                "model_sha256": self.model_sha256,
                "base": self.base,
                "best": {
                    "trial": best.number,
                    "objective": best.value,
                    "params": best.params,
                    **{k: best.user_attrs.get(k) for k in RECORDED},
                },
                "baseline": next(
                    (
                        {"trial": t.number, "objective": t.value, "params": t.params}
                        | {
                            k: t.user_attrs.get(k)
                            for k in ("pos_mse", "steer_step_rms", "drive_step_rms", "failed_runs", "runs")
                        }
                        for t in sorted(trials, key=lambda t: t.number)
                        if t.user_attrs.get("base")
                    ),
                    None,
                ),
                "settings": to_mapping(chosen),
                "estimator": space.trial_realism(self.realism, best.params).estimator.kind,
                "trials": [
                    {"number": t.number, "objective": t.value, "params": t.params, **t.user_attrs}
                    for t in sorted(trials, key=lambda t: t.number)
                ],
            }
        )

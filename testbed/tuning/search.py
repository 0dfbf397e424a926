"""The search: Optuna's TPE sampler over a controller's settings (``testbed.tuning.space``), each trial's runs
tracking stage jobs (``testbed.tracking``: reused by key), scored by ``testbed.tuning.objective``.

A study lives in an Optuna storage: an RDB URL (``sqlite:///path.db``, what ``testbed tune`` makes next to its
``--out`` by default) or ``journal:PATH`` (Optuna's journal file). Its name is the controller and the key of the
problem (``testbed.tuning.problem``: the references and their samples, the seeds, the profile, the plant, the
vehicle, the identified models, the base settings, the objective's weight, the search space's version and the
sampler's seed), so that another problem in the same storage is another study. ``tune`` scores every reference on
the same models and plant settings; ``tune_groups`` takes the references in groups, each group's runs with its own
(the regime map tunes on two floors, each with the models fitted on it), and a trial's objective is the mean over
every group's runs. ``tune`` runs trials until the study holds ``budget`` complete ones: run again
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
from testbed.control.registry import controller_settings
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import process_pool
from testbed.errors import ConfigError, first_line
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.realism.profile import RealismProfile
from testbed.tuning import objective, space
from testbed.tuning.problem import STARTUP_TRIALS, Problem, ReferenceGroup
from testbed.tuning.references import check_disjoint


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuningSettings:
    """How a search runs.

    Attributes:
        budget: complete trials the study is to hold (>= 1).
        seeds: realism seeds 0 .. seeds - 1 of every reference (>= 1; under ``ideal`` a run does not depend on its
            seed, and one is run).
        sampler_seed: the TPE sampler's seed (>= 0).
        effort_weight: the objective's weight on the steering and drive step RMS squared, m^2 per unit^2 (>= 0).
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
    """Search ``controller``'s settings on ``references``, every run built from the same models and plant
    settings (module docstring; ``tune_groups`` with one group).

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
        ConfigError: as ``tune_groups``.
    """
    group = ReferenceGroup(
        references=references, model_path=model_path, bicycle=bicycle, car=car, plant_settings=plant_settings or {}
    )
    return tune_groups(
        [group],
        controller,
        realism=realism,
        settings=settings,
        storage=storage,
        folder=folder,
        held_out=held_out,
        plant=plant,
        vehicle=vehicle,
        base=base,
        say=say,
    )


def tune_groups(
    groups: Sequence[ReferenceGroup],
    controller: str,
    *,
    realism: RealismProfile,
    settings: TuningSettings,
    storage: str,
    folder: str | Path,
    held_out: Sequence[Trajectory] = (),
    plant: str = "nigel",
    vehicle: VehicleSpec = NIGEL,
    base: Mapping[str, str] | None = None,
    say: Callable[[str], None] = lambda message: None,
) -> TuningResult:
    """Search ``controller``'s settings on every group's references, each group's runs built from its own models
    and plant settings (module docstring); a trial's objective is the mean over all of them.

    Args:
        groups: the training references in groups (``ReferenceGroup``), none of them held out (checked against
            ``held_out``), no run id in two groups.
        controller, realism, settings, storage, folder, held_out, plant, vehicle, base, say: as ``tune``.

    Returns:
        The best trial's settings, its profile and the study's record.

    Raises:
        ConfigError: no references (or a group without any), a reference in two groups, a held-out one, a bad
            ``base`` pair, a storage Optuna cannot open, or what ``TrackingJob`` refuses (a Koopman controller
            without a model).
    """
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # its own progress lines: ours say more

    references = [r for group in groups for r in group.references]
    if not references or not all(group.references for group in groups):
        raise ConfigError("tune: no references to tune on" + (" in a group" if references else ""))
    ids = [r.run_id for r in references]
    if len(set(ids)) != len(ids):
        twice = next(i for i in ids if ids.count(i) > 1)
        raise ConfigError(f"tune: reference {twice} is in two groups: each run is tuned on once")
    check_disjoint(references, held_out)
    space.rate_field(controller)
    seeds = [0] if realism.is_ideal else list(range(settings.seeds))
    problem = Problem(
        controller=controller,
        groups=tuple(groups),
        realism=realism,
        seeds=tuple(seeds),
        folder=Path(folder),
        plant=plant,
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
    problem: Problem,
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

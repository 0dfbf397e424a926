"""The regime map's tuning: each controller of the map searched with Optuna (``testbed.tuning.search.tune_groups``)
under the map's realism profile on training references only; one setting per controller serves the whole map.

The references are the skidpads and slaloms at ``TUNE_SPEEDS`` (training speeds, never a map speed) with the
map's steering amplitude, both directions, on the floors ``TUNE_MUS``: one group per floor, its runs on that floor
(plant settings ``{"mu": mu}``) with the models fitted on it (the Koopman model file, the identified kinematic
bicycle, the dynamic bicycle). The map holds out whole speeds: every campaign run at a map speed is held out, and a
held-out reference's mirror image and repeats are at its speed, so ``check_training`` refuses a reference that is a
held-out run or at a map speed. (``testbed.tuning.references.check_disjoint`` compares runs by (maneuver, tau,
|delta|): a run at a held speed keeps the default tau its speed replaces, 0.5, so it would take every skidpad of an
amplitude for a repeat of every other; the map's check is by speed.) A trial's objective is
``testbed.tuning.objective``'s (position MSE plus the declared effort term, a lost run scoring ``FAILED_SCORE``),
its mean over both floors' runs.

The first trial is the controller's given settings: ``--controller-settings`` and ``--controller-set`` pairs
(``NAME.KEY`` of the controller, or a ``KEY`` its settings have) over the delay-aware defaults, each Koopman method
planning in its own frame (``KOOPMAN``: the lateral model in the car's). ``budget`` complete trials per controller.
Every study lives in ``OUT/tuning/studies.db`` and every trial's runs are tracking jobs under
``OUT/tuning/<controller>/``, so a re-run reuses every finished trial and computes nothing new; each choice is
written as ``OUT/tuning/<controller>.toml`` (a ``--controller-settings`` file of its planner) and ``.json`` (the
search's record). Without tuning (``--no-tune``) the map runs the given settings.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from testbed.config import settable_fields, to_mapping
from testbed.control.registry import controller_settings, entry_of
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.realism.profile import RealismProfile
from testbed.studies.tuned import TUNING_SEEDS, tuning_summary
from testbed.tuning.output import write_tuning
from testbed.tuning.problem import ReferenceGroup
from testbed.tuning.search import TuningResult, TuningSettings, tune_groups

KOOPMAN = {"koopman": (False, "world"), "koopman-lateral": (True, "car")}
"""Each Koopman method's model (lateral or not) and the frame its LTV-MPC plans in."""
TUNE_SPEEDS = (1.25, 1.75)
"""The speeds of the references the controllers are tuned on: training speeds, never a map speed."""
TUNE_MUS = (1.0, 0.4)
"""The floors they are tuned on, each with its own models."""
TUNE_BUDGET = 14
"""Complete trials per controller of the full map: the given settings, ``STARTUP_TRIALS`` (5) drawn at random, and
8 of TPE's; about 16 s a trial on 2 workers (16 runs of 8 s), so that ``make regime`` stays near 10 minutes on 2
cores (docs/regime.md)."""
QUICK_TUNE_BUDGET = 3
"""Complete trials per controller of ``--quick`` (the given settings and two drawn at random)."""


def speed_of(run: Trajectory) -> float | None:
    """The speed a run was held at (``params["speed_mps"]``), None for a run at constant throttle."""
    value = run.meta.get("params", {}).get("speed_mps")
    return float(value) if isinstance(value, int | float) and value > 0 else None


def check_training(references: Sequence[Trajectory], held_out: Sequence[Trajectory]) -> None:
    """Raise ``ConfigError`` naming the first reference that is a held-out run or at a held-out run's speed (so its
    mirror image or a repeat: module docstring)."""
    ids = {r.run_id for r in held_out}
    speeds = {speed for r in held_out if (speed := speed_of(r)) is not None}
    for run in references:
        if run.run_id in ids or speed_of(run) in speeds:
            raise ConfigError(
                f"reference {run.run_id} is held out, or at the speed of a held-out run (its mirror image or a "
                f"repeat): the regime map tunes on training speeds only"
            )


def planner(method: str) -> str:
    """The registry controller of a map method: ``koopman`` for both Koopman methods, else the method itself."""
    return "koopman" if method in KOOPMAN else method


def given_pairs(pairs: Mapping[str, str], method: str) -> dict[str, str]:
    """The ``controller_settings`` pairs of ``method``'s planner among ``pairs`` (a ``NAME.KEY`` of it, or a ``KEY``
    its settings have), with a Koopman method's frame."""
    controller = planner(method)
    fields = settable_fields(entry_of(controller).settings_type)  # type: ignore[arg-type]
    chosen = {}
    for key, value in pairs.items():
        target, dot, field = key.rpartition(".")
        if (target == controller) if dot else field in fields:
            chosen[key] = value
    if method in KOOPMAN:
        chosen = {k: v for k, v in chosen.items() if k.rpartition(".")[2] != "frame"} | {"frame": KOOPMAN[method][1]}
    return chosen


def given_settings(pairs: Mapping[str, str], method: str, realism: RealismProfile) -> Any:
    """``method``'s given settings (``given_pairs`` over the delay-aware defaults).

    Raises:
        ConfigError: a bad pair (naming its key).
    """
    controller = planner(method)
    return controller_settings(given_pairs(pairs, method), [controller], realism=realism)[controller]


@dataclasses.dataclass(frozen=True)
class Chosen:
    """What the map runs a method with: its settings, the profile (the tuned estimator's), and the record
    ``regime.json`` keeps (``tuning_record``)."""

    settings: Any
    realism: RealismProfile
    record: dict[str, Any]


def tuning_groups(
    method: str,
    references: Mapping[float, Sequence[Trajectory]],
    fitted: Mapping[float, Mapping[str, Any]],
) -> list[ReferenceGroup]:
    """One group per floor: its references on that floor with that floor's models (the ones ``method`` reads)."""
    uses = entry_of(planner(method)).uses
    return [
        ReferenceGroup(
            references=runs,
            model_path=str(fitted[mu]["koopman"][method]) if method in KOOPMAN else None,
            bicycle=fitted[mu]["bicycle"] if "bicycle" in uses else None,
            car=fitted[mu]["car"] if "car" in uses else None,
            plant_settings={"mu": mu},
        )
        for mu, runs in references.items()
    ]


def tune_methods(
    methods: Sequence[str],
    references: Mapping[float, Sequence[Trajectory]],
    held_out: Sequence[Trajectory],
    fitted: Mapping[float, Mapping[str, Any]],
    *,
    plant: str,
    realism: RealismProfile,
    pairs: Mapping[str, str],
    budget: int | None,
    seeds: int,
    workers: int,
    out: Path,
    say: Callable[[str], None],
) -> dict[str, Chosen]:
    """Each method's settings for the map (module docstring): tuned with ``budget`` trials on ``references`` (floor
    -> its training references; ``check_training`` against ``held_out``), or, with ``budget`` None, as given.

    Raises:
        ConfigError: a reference that is held out or at a held-out speed, or what ``tune_groups`` refuses.
    """
    if budget is None:
        given = {m: given_settings(pairs, m, realism) for m in methods}
        return {m: Chosen(s, realism, tuning_record(s, None, pairs, m, realism)) for m, s in given.items()}
    for runs in references.values():
        check_training(runs, held_out)
    folder = Path(out) / "tuning"
    folder.mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{(folder / 'studies.db').resolve()}"
    search = TuningSettings(budget=budget, seeds=min(seeds, TUNING_SEEDS), workers=workers)
    chosen = {}
    for method in methods:
        result = tune_groups(
            tuning_groups(method, references, fitted),
            planner(method),
            realism=realism,
            settings=search,
            storage=storage,
            folder=folder / method,  # held_out checked above, by speed (module docstring)
            plant=plant,
            base=given_pairs(pairs, method),
            say=lambda line: say(f"      {line}"),
        )
        written = write_tuning(result, folder / f"{method}.toml", realism)
        best, baseline = result.record["best"], result.record["baseline"] or {}
        say(
            f"      {method}: objective {baseline.get('objective', float('nan')):.4g} (its settings as given) -> "
            f"{best['objective']:.4g} (trial {best['trial']}); {result.record['new_trials']} new trials"
        )
        record = tuning_record(result.settings, result, pairs, method, result.realism, files=written)
        chosen[method] = Chosen(result.settings, result.realism, record)
    return chosen


def tuning_record(
    settings: Any,
    result: TuningResult | None,
    pairs: Mapping[str, str],
    method: str,
    realism: RealismProfile,
    *,
    files: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """What ``regime.json`` records of a method's settings: the planner, every field, the estimator it runs with
    (``realism``'s, the tuned one's), the pairs they were given, and the search (None untuned): ``tuning_summary``
    (trials, best and baseline objective, best trial, references, objective), with the budget, the new trials, the
    best and baseline trials' parameters and lost runs, the references per floor and the search's ``files``
    (``write_tuning``'s)."""
    search = None
    if result is not None:
        record = result.record
        best, baseline = record["best"], record["baseline"] or {}
        search = tuning_summary(result) | {
            "budget": record["budget"],
            "new_trials": record["new_trials"],
            "study": record["study"],
            "best_params": best["params"],
            "best_failed_runs": best["failed_runs"],
            "best_pos_mse": best["pos_mse"],
            "baseline_params": baseline.get("params"),
            "baseline_failed_runs": baseline.get("failed_runs"),
            "baseline_pos_mse": baseline.get("pos_mse"),
            "runs": best["runs"],
            "groups": record["groups"],
            "files": dict(files or {}),
        }
    return {
        "controller": planner(method),
        "given": given_pairs(pairs, method),
        "settings": to_mapping(settings),
        "estimator": realism.estimator.kind,
        "search": search,
    }

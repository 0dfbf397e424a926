"""Tuning as a study's stage: each controller a study runs is tuned (``testbed.tuning.search.tune``) under the
study's realism profile on training references only, and the study tracks with the settings it chose.

A controller is tuned once per study, on the model of the first of its rows (Table 2's ``koopman`` and
``koopman-linear`` rows, the identified bicycle for the NMPC); the rows that plan with the same controller on other
models (the ablations) take the same settings. The references are ``per_maneuver`` training runs of each tracked
maneuver that share no condition with a held-out run (``testbed.tuning.references.training_references``: never a
held-out reference, its mirror image or a repeat). Every study of a folder lives in one Optuna storage,
``OUT/tuning/studies.db``, and every trial's runs are tracking jobs under ``OUT/tuning/<controller>/``, so a re-run
reuses every finished trial and computes nothing new. Each controller's choice is written as
``OUT/tuning/<controller>.toml`` (a settings file ``--controller-settings`` reads) and ``<controller>.json`` (the
search's record).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from testbed.data.dataset import Dataset
from testbed.realism.profile import RealismProfile
from testbed.tuning.output import write_tuning
from testbed.tuning.references import training_references
from testbed.tuning.search import TuningResult, TuningSettings, tune

MANEUVERS = ("skidpad", "slalom", "eight")
"""The maneuvers a study tracks, and so tunes on."""
TUNING_SEEDS = 1
"""Realism seeds per reference in a trial: one; two references of each maneuver (``StageSettings.per_maneuver``)
tell a trial more than one reference under two draws of the noise, at the same cost."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Target:
    """One controller to tune, the model file it plans with and the identified bicycle (on the study's plant,
    ``nigel``, and vehicle)."""

    controller: str
    model_path: str | None = None
    bicycle: Any = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class StageSettings:
    """How much a study tunes: ``budget`` complete trials per controller, ``per_maneuver`` training references of
    each maneuver, under the study's profile and seeds (at most ``TUNING_SEEDS``), on ``workers`` processes."""

    budget: int
    per_maneuver: int = 2
    seeds: int = 1
    workers: int = 2
    sampler_seed: int = 0


def tune_stage(
    targets: Sequence[Target],
    train: Dataset,
    held_out: Dataset,
    *,
    realism: RealismProfile,
    stage: StageSettings,
    base: Mapping[str, str],
    out: Path,
    say: Callable[[str], None],
    maneuvers: Sequence[str] = MANEUVERS,
) -> dict[str, TuningResult]:
    """Tune every target (module docstring); each controller's result by name."""
    references = training_references(train, held_out, maneuvers, per_maneuver=stage.per_maneuver)
    folder = Path(out) / "tuning"
    folder.mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{(folder / 'studies.db').resolve()}"
    search = TuningSettings(
        budget=stage.budget,
        seeds=min(stage.seeds, TUNING_SEEDS),
        sampler_seed=stage.sampler_seed,
        workers=stage.workers,
    )
    results = {}
    for target in targets:
        say(f"      {target.controller}: {stage.budget} trials on {len(references)} training references")
        result = tune(
            references,
            target.controller,
            realism=realism,
            settings=search,
            storage=storage,
            folder=folder / target.controller,
            held_out=list(held_out),
            model_path=target.model_path,
            bicycle=target.bicycle,
            base=base,
            say=lambda line: say(f"      {line}"),
        )
        write_tuning(result, folder / f"{target.controller}.toml", realism)
        best, baseline = result.record["best"], result.record["baseline"] or {}
        say(
            f"      {target.controller}: objective {baseline.get('objective', float('nan')):.4g} (its settings as "
            f"given) -> {best['objective']:.4g} (trial {best['trial']}); {result.record['new_trials']} new trials"
        )
        results[target.controller] = result
    return results


def tuning_summary(result: TuningResult) -> dict[str, Any]:
    """What a table's row records of its controller's search: the trials, the best and the given settings'
    objective, the chosen estimator and the settings file."""
    record = result.record
    return {
        "trials": record["trials_complete"],
        "best_objective": record["best"]["objective"],
        "baseline_objective": (record["baseline"] or {}).get("objective"),
        "best_trial": record["best"]["trial"],
        "estimator": record["estimator"],
        "references": [r["run_id"] for r in record["references"]],
        "objective": record["objective"],
    }

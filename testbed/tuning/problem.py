"""A search's problem: what every trial's runs are made of but its settings, how a trial is run and scored, the
study's key and its record (``testbed.tuning.search``).

The references come in groups (``ReferenceGroup``): each group's runs are built from its own Koopman model file,
identified bicycles and plant settings, so that one study may score a controller on several floors, each with the
models fitted on it (the regime map's mu = 1.0 and 0.4). A problem of one group keeps the key it had before groups
existed (the references, the model's SHA-256, the bicycles and the plant settings at the top of ``how()``), so
that the studies already stored resume.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from testbed.car.spec import VehicleSpec
from testbed.config import to_mapping
from testbed.data.trajectory import Trajectory
from testbed.files import json_ready
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.realism.profile import RealismProfile
from testbed.store import digest, file_sha256
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import finished, run_jobs
from testbed.tuning import objective, space

RECORDED = ("pos_mse", "steer_step_rms", "drive_step_rms", "failed_runs", "runs")
"""What the record keeps of the best and the baseline trial."""
STARTUP_TRIALS = 5
"""Trials drawn at random (uniformly in the space) before TPE models the ones completed."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReferenceGroup:
    """References whose runs are built from the same models and plant settings (``TrackingJob``'s fields).

    Attributes:
        references: training references (their run ids distinct from every other group's).
        model_path: the Koopman model file of a Koopman controller (None for an NMPC).
        bicycle: the identified kinematic bicycle (None: the published table).
        car: the identified dynamic bicycle (None: Nigel's figures with linear tires).
        plant_settings: the plant's settings of the group's runs (e.g. ``{"mu": 0.4}``).
    """

    references: Sequence[Trajectory]
    model_path: str | None = None
    bicycle: BicycleSettings | None = None
    car: DynamicBicycleSettings | None = None
    plant_settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "references", tuple(self.references))
        object.__setattr__(self, "plant_settings", dict(self.plant_settings or {}))


@dataclasses.dataclass(frozen=True, kw_only=True)
class Problem:
    """What every trial's runs are made of but its settings, and how a trial is run and scored."""

    controller: str
    groups: tuple[ReferenceGroup, ...]
    realism: RealismProfile
    seeds: tuple[int, ...]
    folder: Path
    plant: str
    vehicle: VehicleSpec
    base: dict[str, str]
    effort_weight: float
    workers: int
    model_sha256: tuple[str | None, ...] = dataclasses.field(init=False)
    """Each group's model file's SHA-256 (None without one), taken when the problem is made."""

    def __post_init__(self) -> None:
        shas = tuple(file_sha256(Path(g.model_path)) if g.model_path else None for g in self.groups)
        object.__setattr__(self, "model_sha256", shas)

    @property
    def references(self) -> tuple[Trajectory, ...]:
        """Every group's references, in group order."""
        return tuple(r for group in self.groups for r in group.references)

    def _group_how(self, i: int) -> dict[str, Any]:
        group = self.groups[i]
        return {
            "references": [r.run_id for r in group.references],
            "model_sha256": self.model_sha256[i],
            "bicycle": None if group.bicycle is None else dataclasses.asdict(group.bicycle),
            "car": None if group.car is None else dataclasses.asdict(group.car),
            "plant_settings": dict(group.plant_settings),
        }

    def how(self) -> dict[str, Any]:
        """The problem as JSON (the references' samples apart): one group's fields at the top level (the key of a
        problem before groups), several as ``groups``."""
        groups = [self._group_how(i) for i in range(len(self.groups))]
        return json_ready(
            {
                "controller": self.controller,
                **(groups[0] if len(groups) == 1 else {"groups": groups}),
                "realism": self.realism.to_dict(),
                "seeds": list(self.seeds),
                "plant": self.plant,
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
        """A trial's tracking jobs: every group's references under every seed."""
        settings = space.trial_settings(self.controller, params, self.realism, base=self.base, vehicle=self.vehicle)
        realism = space.trial_realism(self.realism, params)
        stem = f"{self.controller}-{digest([to_mapping(settings), realism.to_dict()])[:12]}"
        return [
            TrackingJob(
                controller=self.controller,
                reference=reference,
                settings=settings,
                model_path=group.model_path,
                model_sha256=sha256,
                bicycle=group.bicycle,
                car=group.car,
                plant=self.plant,
                plant_settings=dict(group.plant_settings),
                vehicle=self.vehicle,
                realism=realism,
                seed=seed,
                path=str(self.folder / stem / f"{reference.run_id}.seed{seed}.parquet"),
            )
            for group, sha256 in zip(self.groups, self.model_sha256, strict=True)
            for reference in group.references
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
        settings: Any,
        trials: Sequence[Any],
        best: Any,
        chosen: Any,
    ) -> dict[str, Any]:
        """The study's record (``TuningResult.record``; ``settings`` the search's ``TuningSettings``). ``groups``
        lists each group's references, model and plant settings; ``model_sha256`` and ``plant_settings`` are the
        one group's (None with several)."""
        single = len(self.groups) == 1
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
                "groups": [
                    {k: self._group_how(i)[k] for k in ("references", "model_sha256", "plant_settings")}
                    for i in range(len(self.groups))
                ],
                "seeds": list(self.seeds),
                "realism": self.realism.name,
                "plant": self.plant,
                "plant_settings": dict(self.groups[0].plant_settings) if single else None,
                "vehicle": self.vehicle.name,
                "model_sha256": self.model_sha256[0] if single else None,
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
                        | {k: t.user_attrs.get(k) for k in RECORDED}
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

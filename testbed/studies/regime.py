"""The regime map: where in (speed, mu) each controller tracks the fast car, and where it loses it.

``run_regime`` drives the built-in ``fast`` campaign (``nigel-fast`` over mu = 1.0, 0.6, 0.4, 0.2), and for each
mu fits and identifies every controller's model on that mu's runs at the training speeds (0.3, 0.75, 1.25,
1.75, 2.25 m/s): two Koopman models for the LTV-MPC (the paper's ``lie`` dictionary with bilinear inputs, and the
same with the lateral features, ``lie+lateral``, planning in the car's frame), the kinematic
bicycle (tau -> v map, speed lag) and the dynamic bicycle (its tires too, ``identify_dynamic_bicycle``).

Every controller's settings were chosen for Nigel at 0.27 m/s; the fast car's throttle is 11 times stronger.
Before the map, each controller's weights and horizon are tuned with Optuna (``testbed.studies.regime_tuning``:
``tune_budget`` trials, ``TUNE_BUDGET`` or ``QUICK_TUNE_BUDGET``, the first the settings as given) under the map's
profile on *training* runs (skidpads and slaloms at ``TUNE_SPEEDS`` on ``TUNE_MUS``, each floor's runs with its own
models; never a map speed); what the best trial chose is the controller's for the whole map, and ``regime.json``
``tuning`` records it and its search. Without tuning (``tune`` off, ``--no-tune``) the controllers run their given
settings (``controller_set``: ``--controller-settings``, ``--controller-set``). The map then tracks the held-out
references, the skidpads and slaloms at the map's speeds (0.5, 1.0, 1.5, 2.0 m/s) with steering
amplitude ``steer_rad`` (0.15 rad: a lateral acceleration v^2 tan(delta) / L of 0.03 to 0.44 g over the
speeds; ``--steer 0.3`` doubles it), both directions, that no training run shares, with each controller on the
plant of their cell, under the realism profile and seeds asked for. Under a profile the campaign is logged
through the same loop (as Table 2's): the models are fitted on measured states; the logs' ``vy`` is the true
one (a motion-capture-grade velocity), while the controllers see no vy and predict their own.

A cell is (mu, speed, maneuver, controller). A run is *lost* when it failed by the one rule every study and
``testbed track`` use (``testbed.tracking.run``, ``ClosedLoopResult.failure``): the car was ever more than
``testbed.control.closed_loop.LOST_M`` from the reference, most of its steps fell back to the previous plan, or
the plant diverged. ``lost_fraction`` counts those, and the cell's ``pos_mse`` (x
and y MSEs summed, m^2) and ``theta_mse`` average the runs that were not lost (None when every run was);
``pos_mse_ci95`` is the bootstrap interval over references and seeds (``testbed.studies.table2.bootstrap_ci``);
the actuator effort (``testbed.control.effort.EFFORT_KEYS``) averages the same runs. A reference whose own car
slid beyond ``SLIDING_RAD`` of sideslip is marked: the plant itself was past its grip there.

Files under ``--out``: ``campaign/`` (the fast campaign), ``models/`` (the fits), ``tuning/`` (the Optuna storage
``studies.db``, each controller's trial runs in ``tuning/<controller>/`` and its choice as ``<controller>.toml``
and ``.json``), ``runs/mu<mu>/<controller>/`` (each tracking run's Parquet, metrics JSON and recording),
``regime.json``, ``regime.md`` and ``regime_<controller>.png``. Everything is reused when its inputs did not change
(``testbed.tracking``; a finished trial by its study in the storage).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from testbed.control.closed_loop import LOST_M
from testbed.control.effort import EFFORT_KEYS
from testbed.control.registry import controller_settings
from testbed.data.dataset import Dataset, load_dataset
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import CampaignSpec, load_spec, parse_spec
from testbed.errors import ConfigError
from testbed.files import json_ready, write_text_atomic
from testbed.identify.dynamic import identify_dynamic_bicycle
from testbed.identify.kinematic import identify_bicycle
from testbed.outputs.regime_map import regime_heatmap
from testbed.realism.profile import RealismProfile, load_profile
from testbed.store import Tally, file_sha256
from testbed.studies.common import fit_or_reuse, tracking_path
from testbed.studies.regime_report import CONTROLLERS, summarize
from testbed.studies.regime_tuning import (
    KOOPMAN,
    QUICK_TUNE_BUDGET,
    TUNE_BUDGET,
    TUNE_MUS,
    TUNE_SPEEDS,
    Chosen,
    planner,
    speed_of,
    tune_methods,
)
from testbed.studies.table2 import bootstrap_ci, mean_of
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import run_jobs

PLANT = "nigel-fast"
"""The plant of the map."""
SPEEDS = (0.5, 1.0, 1.5, 2.0)
"""The map's speed levels, m/s: the held-out references' speeds."""
MUS = (1.0, 0.6, 0.4, 0.2)
"""The map's friction levels."""
MANEUVERS = ("skidpad", "slalom")
"""The maneuvers tracked in every cell."""
SLIDING_RAD = 0.3
"""A reference whose own sideslip exceeded this (rad) was driven past the grip of its plant."""
QUICK_SPEC = {
    "name": "fast-quick",
    "root_seed": 2026,
    "plant": PLANT,
    "variants": {"mu": [0.4]},
    "maneuvers": [
        {"maneuver": "straight", "grid": {"tau": [0.2, 0.6, 1.0]}, "duration_s": 3},
        {
            "maneuver": "skidpad",
            "grid": {"speed_mps": [1.25, 1.5, 1.75], "delta": [0.15, 0.3]},
            "params": {"foot_noise": 0.04},
            "duration_s": 4,
        },
        {
            "maneuver": "slalom",
            "grid": {"speed_mps": [1.25, 1.5, 1.75], "delta": [0.15, 0.3]},
            "params": {"frequency_radps": 2.0, "foot_noise": 0.04},
            "duration_s": 4,
        },
    ],
}
"""``--quick``: one cell (mu = 0.4, 1.5 m/s) of each maneuver, trained at 1.25 and 1.75 m/s, 4 s runs."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class RegimeConfig:
    """What ``run_regime`` runs (module docstring).

    Attributes:
        out: the output folder. quick: the one-cell map (``QUICK_SPEC``). realism: the profile (``ideal`` if None).
        seeds: tracking seeds per reference (under ``ideal`` a run does not depend on its seed: use 1).
        workers: worker processes. record: write a recording of every tracking run.
        controllers: the controllers compared (``CONTROLLERS``).
        steer_rad: the references' steering amplitude (the fast campaign has 0.15 and 0.3 rad).
        controller_set: ``controller_settings`` pairs (``KEY`` or ``NAME.KEY``; ``--controller-settings`` and
            ``--controller-set``): the given settings, the tuner's first trial (``regime_tuning.given_pairs``).
        tune: tune each controller before the map; off, the map runs the given settings.
        tune_budget: complete trials per controller (None: ``TUNE_BUDGET``, or ``QUICK_TUNE_BUDGET`` with quick).
    """

    out: Path
    quick: bool = False
    realism: RealismProfile | None = None
    seeds: int = 1
    workers: int = 2
    record: bool = True
    controllers: tuple[str, ...] = CONTROLLERS
    steer_rad: float = 0.15
    controller_set: Mapping[str, str] = dataclasses.field(default_factory=dict)
    tune: bool = True
    tune_budget: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "controller_set", dict(self.controller_set))
        budget = self.budget()
        if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
            raise ConfigError(f"--tune-budget must be an integer >= 1, got {budget!r}")
        unknown = [c for c in self.controllers if c not in CONTROLLERS]
        if unknown or not self.controllers:
            name = unknown[0] if unknown else "(none)"
            raise ConfigError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
        planners = sorted({planner(c) for c in self.controllers})
        controller_settings(self.controller_set, planners, realism=self.realism)  # a bad pair: its key, now

    def budget(self) -> int:
        """The tuning budget: complete trials per controller."""
        if self.tune_budget is not None:
            return self.tune_budget
        return QUICK_TUNE_BUDGET if self.quick else TUNE_BUDGET

    def spec(self) -> CampaignSpec:
        return parse_spec(QUICK_SPEC) if self.quick else load_spec("fast")

    def speeds(self) -> tuple[float, ...]:
        return (1.5,) if self.quick else SPEEDS

    def tune_speeds(self) -> tuple[float, ...]:
        return (1.25,) if self.quick else TUNE_SPEEDS


def _training(runs: Dataset, mu: float, speeds: tuple[float, ...]) -> Dataset:
    """The runs of ``mu`` that are not at a map speed (the straights included)."""
    return runs.select(
        run_ids=[r.run_id for r in runs if r.meta.get("variant", {}).get("mu") == mu and speed_of(r) not in speeds]
    )


def _references(runs: Dataset, mu: float, speeds: tuple[float, ...], steer: float) -> list[Trajectory]:
    """The skidpads and slaloms of ``mu`` at ``speeds`` with amplitude ``steer``, both directions."""
    chosen = [
        r
        for r in runs
        if r.meta.get("variant", {}).get("mu") == mu
        and r.meta.get("maneuver") in MANEUVERS
        and speed_of(r) in speeds
        and abs(float(r.meta["params"].get("delta", 0.0)) - steer) < 1e-9
    ]
    return sorted(chosen, key=lambda r: r.run_id)


def _sideslip(run: Trajectory) -> float:
    if run.vy is None:
        return 0.0
    return float(np.abs(np.arctan2(run.vy, np.maximum(np.abs(run.states[:, 3]), 0.05))).max())


def lost(metrics: dict[str, Any]) -> bool:
    """Whether a tracking run lost the car: it failed (module docstring), or never ran a step."""
    return bool(not metrics.get("steps") or metrics.get("failed"))


def run_regime(config: RegimeConfig, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) the map (module docstring); returns what ``regime.json`` holds."""
    start = time.perf_counter()
    out = Path(config.out)
    realism = config.realism or load_profile("ideal")
    spec = config.spec().with_realism(None if realism.is_ideal else realism)  # logged through the same loop
    say(f"[1/5] campaign {spec.name} ({realism.name}): {len(spec.runs)} runs on {PLANT}")
    run_campaign(spec, out / "campaign", workers=config.workers)
    runs = load_dataset(out / "campaign")
    mus = tuple(spec.variants.get("mu", [1.0]))
    say("[2/5] fits per mu: Koopman (lie, bilinear; and with the lateral features), kinematic and dynamic bicycle")
    fitted: dict[float, dict[str, Any]] = {}
    models: dict[str, Any] = {}
    fits = Tally()
    for mu in mus:
        train = _training(runs, mu, config.speeds())
        koopman = {}
        for method, (lateral, _) in KOOPMAN.items():
            path = out / "models" / f"{method}_mu{mu:g}.npz"
            koopman[method] = fit_or_reuse(path, "lie", "bilinear", train, 0, lateral=lateral, tally=fits)
        bicycle = identify_bicycle(train)
        car, fit = identify_dynamic_bicycle(train)
        fitted[mu] = {"koopman": koopman, "bicycle": bicycle, "car": car}
        models[f"{mu:g}"] = {"dynamic_bicycle": dataclasses.asdict(car), "tire_fit": fit.to_dict()}
    say(f"      {len(mus) * len(KOOPMAN)} Koopman fits: {fits.line()}")
    tune_mus = tuple(mu for mu in TUNE_MUS if mu in mus) or mus[:1]
    validation = {mu: _references(runs, mu, config.tune_speeds(), config.steer_rad) for mu in tune_mus}
    held_out = [r for r in runs if speed_of(r) in config.speeds()]  # every run at a map speed: never tuned on
    if config.tune:
        speeds = ", ".join(f"{v:g}" for v in config.tune_speeds())
        say(
            f"[3/5] tuning {', '.join(config.controllers)} under {realism.name}, {config.budget()} trials each, on "
            f"{sum(map(len, validation.values()))} training runs at {speeds} m/s, mu "
            f"{', '.join(f'{m:g}' for m in tune_mus)} -> {out / 'tuning'}"
        )
    else:
        say("[3/5] tuning: off (the controllers' settings as given)")
    chosen = tune_methods(
        config.controllers,
        validation,
        held_out,
        fitted,
        plant=PLANT,
        realism=realism,
        pairs=config.controller_set,
        budget=config.budget() if config.tune else None,
        seeds=config.seeds,
        workers=config.workers,
        out=out,
        say=say,
    )
    jobs, cells = [], []
    for mu in mus:
        references = _references(runs, mu, config.speeds(), config.steer_rad)
        for method in config.controllers:
            folder = out / "runs" / f"mu{mu:g}"
            made = _jobs(config, chosen[method], fitted[mu], mu, method, references, folder, record=config.record)
            jobs += made
            cells += [(mu, job.reference, method) for job in made]
    say(f"[4/5] tracking: {len(jobs)} runs ({len(config.controllers)} controllers, {config.seeds} seed(s))")
    results = run_jobs(jobs, workers=config.workers, say=say)
    say("[5/5] regime.json, regime.md, heatmaps")
    table = _cells(cells, results)
    report = {
        "plant": PLANT,
        "realism": realism.name,
        "seeds": config.seeds,
        "quick": config.quick,
        "steer_rad": config.steer_rad,
        "speeds_mps": list(config.speeds()),
        "mus": list(mus),
        "controllers": list(config.controllers),
        "lost_m": LOST_M,
        "tune": {
            "budget": config.budget() if config.tune else None,
            "speeds_mps": list(config.tune_speeds()),
            "mus": list(tune_mus),
            "references": {f"{mu:g}": [r.run_id for r in refs] for mu, refs in validation.items()},
            "storage": str(out / "tuning" / "studies.db") if config.tune else None,
        },
        "tuning": {method: c.record for method, c in chosen.items()},
        "models": models,
        "cells": table,
        "wall_s": time.perf_counter() - start,
    }
    write_text_atomic(out / "regime.json", json.dumps(json_ready(report), indent=1))
    write_text_atomic(out / "regime.md", summarize(report))
    for controller in config.controllers:
        regime_heatmap(table, controller, out / f"regime_{controller}.png", speeds=config.speeds(), mus=mus)
    say(f"done in {time.perf_counter() - start:.0f} s: {out / 'regime.md'}")
    return report


def _jobs(
    config: RegimeConfig,
    chosen: Chosen,
    fitted: dict[str, Any],
    mu: float,
    method: str,
    references: list[Trajectory],
    folder: Path,
    *,
    record: bool,
) -> list[TrackingJob]:
    """The tracking jobs of one method with its chosen settings and profile on ``references`` (recorded with
    ``record``)."""
    path = fitted["koopman"].get(method)  # the model file of a Koopman method, None for an NMPC
    sha256 = file_sha256(path) if path is not None else None
    return [
        TrackingJob(
            controller=planner(method),
            reference=reference,
            settings=chosen.settings,
            model_path=str(path) if path is not None else None,
            model_sha256=sha256,
            bicycle=fitted["bicycle"],
            car=fitted["car"],
            plant=PLANT,
            plant_settings={"mu": mu},
            realism=chosen.realism,
            seed=seed,
            path=str(tracking_path(folder, method, reference, seed)),
            record=record,
            label={"method": method, "seed": seed},
        )
        for reference in references
        for seed in range(config.seeds)
    ]


def _cells(cells: list[tuple[float, Trajectory, str]], results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (mu, speed, maneuver, controller) (module docstring)."""
    groups: dict[tuple[float, float, str, str], list[tuple[Trajectory, dict[str, Any]]]] = {}
    for (mu, reference, controller), metrics in zip(cells, results, strict=True):
        key = (mu, speed_of(reference) or 0.0, reference.meta["maneuver"], controller)
        groups.setdefault(key, []).append((reference, metrics))
    rows = []
    for (mu, speed, maneuver, controller), members in sorted(groups.items()):
        by_reference: dict[str, list[dict[str, Any]]] = {}
        for reference, metrics in members:
            by_reference.setdefault(reference.run_id, []).append(metrics)
        grid = np.array(
            [[math.nan if lost(m) else m["x_mse"] + m["y_mse"] for m in runs] for runs in by_reference.values()]
        )
        kept = [m for _, m in members if not lost(m)]
        theta = [m["theta_mse"] for m in kept]
        is_lost = [lost(m) for _, m in members]
        interval = bootstrap_ci(grid)
        rows.append(
            {
                "plant": PLANT,
                "mu": mu,
                "speed_mps": speed,
                "maneuver": maneuver,
                "controller": controller,
                "pos_mse": float(np.nanmean(grid)) if np.isfinite(grid).any() else None,
                "theta_mse": float(np.mean(theta)) if theta else None,
                "pos_mse_ci95": list(interval) if interval else None,
                **{key: mean_of(kept, key) for key in EFFORT_KEYS},
                "lost_fraction": float(np.mean(is_lost)),
                "n_runs": len(members),
                "references": sorted(by_reference),
                "references_sliding": sum(_sideslip(r) > SLIDING_RAD for r in {id(r): r for r, _ in members}.values()),
                "fallbacks": int(sum(m.get("failures") or 0 for _, m in members)),
                "failed": sum(bool(m.get("failed")) for _, m in members),
                "solve_ms_median": float(np.median([m["solve_ms"]["median"] for _, m in members])),
            }
        )
    return rows

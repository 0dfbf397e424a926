"""The regime map: where in (speed, mu) each controller tracks the fast car, and where it loses it.

``run_regime`` drives the built-in ``fast`` campaign (``nigel-fast`` over mu = 1.0, 0.6, 0.4, 0.2), and for each
mu fits and identifies every controller's model on that mu's runs at the training speeds (0.3, 0.75, 1.25,
1.75, 2.25 m/s): two Koopman models for the LTV-MPC (the paper's ``lie`` dictionary with bilinear inputs, and the
same with the lateral features, ``lie+lateral``, planning in the car's frame), the kinematic
bicycle (tau -> v map, speed lag) and the dynamic bicycle (its tires too, ``identify_dynamic_bicycle``).

Every controller's input-rate weights were chosen for Nigel at 0.27 m/s; the fast car's throttle is 11 times
stronger. Before the map, each controller's weights are scaled by each factor of ``TUNE_SCALES`` and tried on
*training* runs (skidpads and slaloms at ``TUNE_SPEEDS`` on ``TUNE_MUS``); the factor with the fewest lost runs,
then the lowest MSE, is the controller's for the whole map (``regime.json`` ``tuning``). The map then tracks the
held-out references, the skidpads and slaloms at the map's speeds (0.5, 1.0, 1.5, 2.0 m/s) with steering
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

Files under ``--out``: ``campaign/`` (the fast campaign), ``models/`` (the fits), ``tune/`` (the tuning
runs), ``runs/mu<mu>/<controller>[@x<scale>]/`` (each tracking run's Parquet, metrics JSON and recording; the
folder names the weights' factor), ``regime.json``, ``regime.md`` and ``regime_<controller>.png``. Everything is
reused when its inputs did not change (``testbed.tracking``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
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
from testbed.files import json_ready, write_text_atomic
from testbed.identify.dynamic import identify_dynamic_bicycle
from testbed.identify.kinematic import identify_bicycle
from testbed.outputs.regime_map import regime_heatmap
from testbed.realism.profile import RealismProfile, load_profile
from testbed.store import Tally, file_sha256
from testbed.studies.common import fit_or_reuse, tracking_path
from testbed.studies.regime_report import CONTROLLERS, summarize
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
KOOPMAN = {"koopman": (False, "world"), "koopman-lateral": (True, "car")}
"""Each Koopman method's model (lateral or not) and the frame its LTV-MPC plans in."""
TUNE_SPEEDS = (1.25, 1.75)
"""The speeds of the runs the input-rate weights are tuned on: training speeds, never a map speed."""
TUNE_MUS = (1.0, 0.4)
"""The floors they are tuned on."""
TUNE_SCALES = (1.0, 10.0, 100.0)
"""The factors tried on each controller's input-rate weights (``NMPCSettings.r``, ``LMPCSettings.p``: chosen
for Nigel at 0.27 m/s; the fast car's throttle is 11 times stronger)."""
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
    """

    out: Path
    quick: bool = False
    realism: RealismProfile | None = None
    seeds: int = 1
    workers: int = 2
    record: bool = True
    controllers: tuple[str, ...] = CONTROLLERS
    steer_rad: float = 0.15

    def spec(self) -> CampaignSpec:
        return parse_spec(QUICK_SPEC) if self.quick else load_spec("fast")

    def speeds(self) -> tuple[float, ...]:
        return (1.5,) if self.quick else SPEEDS

    def tune_speeds(self) -> tuple[float, ...]:
        return (1.25,) if self.quick else TUNE_SPEEDS

    def tune_scales(self) -> tuple[float, ...]:
        return (1.0, 100.0) if self.quick else TUNE_SCALES


def _speed(run: Trajectory) -> float | None:
    value = run.meta.get("params", {}).get("speed_mps")
    return float(value) if isinstance(value, int | float) and value > 0 else None


def _training(runs: Dataset, mu: float, speeds: tuple[float, ...]) -> Dataset:
    """The runs of ``mu`` that are not at a map speed (the straights included)."""
    return runs.select(
        run_ids=[r.run_id for r in runs if r.meta.get("variant", {}).get("mu") == mu and _speed(r) not in speeds]
    )


def _references(runs: Dataset, mu: float, speeds: tuple[float, ...], steer: float) -> list[Trajectory]:
    """The skidpads and slaloms of ``mu`` at ``speeds`` with amplitude ``steer``, both directions."""
    chosen = [
        r
        for r in runs
        if r.meta.get("variant", {}).get("mu") == mu
        and r.meta.get("maneuver") in MANEUVERS
        and _speed(r) in speeds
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
    scales = config.tune_scales()
    tune_mus = tuple(mu for mu in TUNE_MUS if mu in mus) or mus[:1]
    validation = {mu: _references(runs, mu, config.tune_speeds(), config.steer_rad) for mu in tune_mus}
    say(
        f"[3/5] tuning the input-rate weights (x{', x'.join(f'{k:g}' for k in scales)}) on training runs at "
        f"{', '.join(f'{v:g}' for v in config.tune_speeds())} m/s, mu {', '.join(f'{m:g}' for m in tune_mus)}"
    )
    tune_jobs, tune_cells = [], []
    for mu, references in validation.items():
        for method in config.controllers:
            for scale in scales:
                folder = out / "tune" / f"mu{mu:g}"
                made = _jobs(config, realism, fitted[mu], mu, method, scale, references, folder, record=False)
                tune_jobs += made
                tune_cells += [(method, scale)] * len(made)
    tune_results = run_jobs(tune_jobs, workers=config.workers, say=say)
    tuning = _tuning(config.controllers, scales, tune_cells, tune_results)
    say("      chosen: " + ", ".join(f"{m} x{t['chosen_scale']:g}" for m, t in tuning.items()))
    jobs, cells = [], []
    for mu in mus:
        references = _references(runs, mu, config.speeds(), config.steer_rad)
        for method in config.controllers:
            scale = tuning[method]["chosen_scale"]
            folder = out / "runs" / f"mu{mu:g}"
            made = _jobs(config, realism, fitted[mu], mu, method, scale, references, folder, record=config.record)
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
        "tuning": tuning,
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
    realism: RealismProfile,
    fitted: dict[str, Any],
    mu: float,
    method: str,
    scale: float,
    references: list[Trajectory],
    folder: Path,
    *,
    record: bool,
) -> list[TrackingJob]:
    """The tracking jobs of one method, its input-rate weights scaled by ``scale``, on ``references`` (recorded
    with ``record``)."""
    path = fitted["koopman"].get(method)  # the model file of a Koopman method, None for an NMPC
    controller = "koopman" if path is not None else method
    settings = controller_settings({}, [controller], realism=realism)[controller]  # delay-aware defaults
    if path is not None:
        settings = dataclasses.replace(settings, frame=KOOPMAN[method][1], p=tuple(scale * w for w in settings.p))
    else:
        settings = dataclasses.replace(settings, r=tuple(scale * w for w in settings.r))
    plant_settings = {"mu": mu}
    name = method if scale == 1 else f"{method}@x{scale:g}"
    sha256 = file_sha256(path) if path is not None else None
    return [
        TrackingJob(
            controller=controller,
            reference=reference,
            settings=settings,
            model_path=str(path) if path is not None else None,
            model_sha256=sha256,
            bicycle=fitted["bicycle"],
            car=fitted["car"],
            plant=PLANT,
            plant_settings=plant_settings,
            realism=realism,
            seed=seed,
            path=str(tracking_path(folder, name, reference, seed)),
            record=record,
            label={"method": name, "seed": seed},
        )
        for reference in references
        for seed in range(config.seeds)
    ]


def _tuning(
    controllers: tuple[str, ...], scales: tuple[float, ...], cells: list[tuple[str, float]], results: list[dict]
) -> dict[str, Any]:
    """Per controller, each scale's lost runs and mean position MSE of the rest on the validation runs, and the
    chosen scale: fewest lost, then lowest MSE."""
    tuning: dict[str, Any] = {}
    for method in controllers:
        rows = {}
        for scale in scales:
            mine = [m for (c, k), m in zip(cells, results, strict=True) if c == method and k == scale]
            kept = [m["x_mse"] + m["y_mse"] for m in mine if not lost(m)]
            rows[f"{scale:g}"] = {
                "lost": sum(lost(m) for m in mine),
                "runs": len(mine),
                "pos_mse": float(np.mean(kept)) if kept else None,
            }
        best = min(scales, key=lambda k: (rows[f"{k:g}"]["lost"], rows[f"{k:g}"]["pos_mse"] or math.inf))
        tuning[method] = {"scales": rows, "chosen_scale": best}
    return tuning


def _cells(cells: list[tuple[float, Trajectory, str]], results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (mu, speed, maneuver, controller) (module docstring)."""
    groups: dict[tuple[float, float, str, str], list[tuple[Trajectory, dict[str, Any]]]] = {}
    for (mu, reference, controller), metrics in zip(cells, results, strict=True):
        key = (mu, _speed(reference) or 0.0, reference.meta["maneuver"], controller)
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

"""Plant fidelity, closed loop: models identified on each plant track the same references on every plant.

For every plant P of the set, the campaign (``table1``, or ``quick``) is run on P and the bilinear-input
``lie`` Koopman EDMDc model is fit on its training split: controller ``koopman@P`` (the LTV-MPC on that
model). The kinematic-bicycle NMPC is identified once, on the reference plant's training straight runs:
``bicycle@nigel``. Every controller tracks the same held-out runs of the reference plant (skidpad, slalom
and eight runs, chosen as ``reproduce`` chooses Table 2's) on every plant of the set.

One tracking run is a *cell*: a ``testbed.tracking.job.TrackingJob`` whose files are
``OUT/closed_loop/cells/<controller>/<plant>/<reference>.parquet`` and ``.json`` (its metrics and key); a cell
whose key still matches is reused from the store, so an interrupted study resumes. A tracking run whose plant
diverges is a failed cell (status and error recorded), not a failure of the study.

The matrix: rows are controllers, columns the driven plants, entries the mean over the references of the
position MSE (x-MSE + y-MSE, m²) and of the wrapped-heading MSE (rad²), per maneuver and over all of them, and
beside them the mean actuator effort (``testbed.control.effort``). On the diagonal a model drives the plant it
was identified on; the off-diagonal loss is the sim-to-sim gap.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.control.registry import controller_settings
from testbed.data.dataset import Dataset, load_dataset
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import load_spec
from testbed.identify.kinematic import identify_bicycle
from testbed.plants.kinematic import BicycleSettings
from testbed.plants.registry import parse_settings
from testbed.realism.profile import RealismProfile
from testbed.store import Tally
from testbed.studies.common import fit_or_reuse, held_out_references
from testbed.studies.fidelity.cells import Cell, matrix_rows
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import run_jobs

CLOSED_LOOP_PLANTS = ("nigel", "nigel-contact", "nigel-mu0.2", "kinematic-bicycle")
"""The full study's plants: the car (slip tires), the same car on MuJoCo's contact friction (the default before
the slip tire), low friction, and the kinematic bicycle (the NMPC's own model); the dynamic bicycle, which
drifts from nigel much as the kinematic one does open loop, is left to ``--plants``."""
QUICK_CLOSED_LOOP_PLANTS = ("nigel", "kinematic-bicycle", "dynamic-bicycle")
LIFTING = "lie"
STUDY_SEED = 0
"""The seed of every tracking run's realism draws (the same noise for every controller and plant)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrackingController:
    """A controller of the matrix and what it is made of.

    Attributes:
        name: ``koopman@<plant>`` or ``bicycle@<plant>``.
        kind: ``koopman`` (LTV-MPC on a Koopman model) or ``bicycle`` (kinematic-bicycle NMPC).
        fit_plant: the plant whose data identified it.
        model_path: the Koopman model's ``.npz`` (None for the NMPC).
        bicycle: the NMPC's identified bicycle (tau -> v map, speed lag).
        settings: the controller's settings (``LMPCSettings`` or ``NMPCSettings``).
        realism: the profile its tracking runs are driven under (seeded by the study's seed).
    """

    name: str
    kind: str
    fit_plant: str
    model_path: str | None
    bicycle: BicycleSettings
    settings: Any
    realism: RealismProfile = dataclasses.field(default_factory=RealismProfile)


def cell_job(controller: TrackingController, plant: str, reference: Trajectory, folder: Path) -> TrackingJob:
    """The tracking run of one cell: ``controller`` follows ``reference`` on ``plant``, its files under
    ``folder/<controller>/<plant>/<reference>``."""
    return TrackingJob(
        controller=controller.kind,
        reference=reference,
        settings=controller.settings,
        model_path=controller.model_path,
        bicycle=controller.bicycle,
        plant=plant,
        realism=controller.realism,
        seed=STUDY_SEED,
        path=str(folder / controller.name / plant / f"{reference.run_id}.parquet"),
        label={"method": controller.name, "fit_plant": controller.fit_plant},
    )


Progress = Callable[[str], None]


@dataclasses.dataclass(frozen=True, kw_only=True)
class ClosedLoopStudy:
    """What the closed-loop study did.

    Attributes:
        plants: driven plants (the matrix's columns); also the plants models were fit on.
        reference_plant: where the references and the NMPC's identification come from.
        controllers: the matrix's rows.
        references: (run id, maneuver) of each reference.
        campaigns: plant -> {"dir", "runs", "failed"} of its campaign.
        speed_map_spread: plant -> the largest relative difference of the tau -> v map identified on that
            plant's training runs from the reference plant's, [-].
        cells: every tracking run. rows: ``matrix_rows(cells, ...)``.
        wall_s: seconds this call took (campaigns, fits and tracking that were not reused).
    """

    plants: tuple[str, ...]
    reference_plant: str
    controllers: tuple[TrackingController, ...]
    references: tuple[tuple[str, str], ...]
    campaigns: dict[str, dict[str, Any]]
    speed_map_spread: dict[str, float]
    cells: tuple[Cell, ...]
    rows: list[dict[str, Any]]
    wall_s: float

    def to_pandas(self) -> pd.DataFrame:
        """The matrix in long form: one row per (controller, driven plant, maneuver), the keys of ``rows``."""
        return pd.DataFrame(self.rows)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: everything but the cells (they are in ``OUT/closed_loop/cells``)."""
        nmpc = next(c for c in self.controllers if c.kind == "bicycle")
        return {
            "plants": list(self.plants),
            "reference_plant": self.reference_plant,
            "controllers": [
                {"name": c.name, "kind": c.kind, "fit_plant": c.fit_plant, "model": c.model_path}
                for c in self.controllers
            ],
            "references": [{"run_id": r, "maneuver": m} for r, m in self.references],
            "campaigns": self.campaigns,
            "bicycle": {
                "identified_on": nmpc.fit_plant,
                "speed_map_tau": list(nmpc.bicycle.speed_map_tau),
                "speed_map_mps": list(nmpc.bicycle.speed_map_mps),
                "speed_lag_s": nmpc.bicycle.speed_lag_s,
                "speed_map_spread": self.speed_map_spread,
            },
            "rows": self.rows,
            "wall_s": self.wall_s,
        }


def closed_loop_study(
    reference_data: Path,
    out: Path,
    *,
    campaign: str,
    plants: Sequence[str] = CLOSED_LOOP_PLANTS,
    reference_plant: str = "nigel",
    references_per_maneuver: int = 3,
    seed: int = 0,
    split: str = "condition",
    controller_set: Mapping[str, str] | None = None,
    realism: RealismProfile | None = None,
    executor: concurrent.futures.Executor | None = None,
    progress: Progress | None = None,
) -> ClosedLoopStudy:
    """Run (or resume) the closed-loop study into ``out`` (``OUT/closed_loop``).

    Args:
        reference_data: the reference plant's campaign directory (already run).
        out: output folder.
        campaign: the built-in campaign run on every other plant (``table1`` or ``quick``).
        plants: the plants of the matrix.
        reference_plant: the plant ``reference_data`` was recorded on.
        references_per_maneuver: held-out runs tracked per maneuver.
        seed: seed of the split and of the ridge cross-validation.
        split: ``"condition"`` or ``"run"`` (``testbed.data.splits``), as every plant's campaign is split.
        controller_set: ``--controller-set`` pairs for the controllers (``koopman``: every ``koopman@P``,
            ``bicycle``: the NMPC; see ``testbed.control.registry.controller_settings``).
        realism: the profile every campaign and tracking run is driven under (``ideal`` if None).
        executor: where campaign runs and tracking runs execute; in this process if None.
        progress: called with one line per stage, campaign and finished (controller, plant) pair.

    Raises:
        ConfigError: an unknown plant, or a campaign folder that holds another campaign.
        RuntimeError: a plant's campaign left no run to fit on.
    """
    say = progress or (lambda message: None)
    start = time.perf_counter()
    out = Path(out)
    for plant in (*plants, reference_plant):
        parse_settings(plant, {})
    profile = realism or RealismProfile()
    configs = controller_settings(controller_set or {}, ("koopman", "bicycle"), realism=profile)
    spec = load_spec(campaign)
    datasets: dict[str, Dataset] = {}
    campaigns: dict[str, dict[str, Any]] = {}
    for i, plant in enumerate(dict.fromkeys([reference_plant, *plants])):
        folder = reference_data if plant == reference_plant else out / plant / "campaign"
        say(f"      campaign {campaign} on {plant} ({i + 1}/{len(set(plants) | {reference_plant})}) -> {folder}")
        result = run_campaign(
            dataclasses.replace(spec, plant=plant).with_realism(None if profile.is_ideal else profile),
            folder,
            executor=executor,
            progress=campaign_progress(say),
        )
        if not result.succeeded:
            raise RuntimeError(f"campaign {campaign} on {plant}: every run failed; see {folder / 'manifest.json'}")
        campaigns[plant] = {"dir": str(folder), "runs": result.runs, "failed": result.failed}
        datasets[plant] = load_dataset(folder)
    splits = {plant: data.split(test_fraction=0.2, seed=seed, by=split) for plant, data in datasets.items()}

    say(f"      fits: {LIFTING} (bilinear inputs) on each plant's training runs; NMPC on {reference_plant}'s")
    fitting = [_submit(executor, _fit_koopman, out / plant / "koopman.npz", splits[plant][0], seed) for plant in plants]
    bicycle = identify_bicycle(splits[reference_plant][0])  # here, while the executor fits
    fits = Tally()
    for future in fitting:
        fits.add(future.result())
    controllers = [_koopman(plant, out, configs["koopman"], profile) for plant in plants]
    say(f"      {len(plants)} Koopman fits: {fits.line()}")
    controllers.append(_bicycle(reference_plant, bicycle, configs["bicycle"], profile))
    spread = {plant: _speed_map_spread(identify_bicycle(splits[plant][0]), bicycle) for plant in plants}
    references = held_out_references(splits[reference_plant][1], references_per_maneuver)

    cells = _track_all(controllers, plants, references, out / "cells", executor, say)
    rows = matrix_rows(cells, fit_plants={c.name: c.fit_plant for c in controllers}, plants=plants)
    return ClosedLoopStudy(
        plants=tuple(plants),
        reference_plant=reference_plant,
        controllers=tuple(controllers),
        references=tuple((r.run_id, r.meta.get("maneuver", "unknown")) for r in references),
        campaigns=campaigns,
        speed_map_spread=spread,
        cells=tuple(cells),
        rows=rows,
        wall_s=time.perf_counter() - start,
    )


def campaign_progress(say: Progress) -> Callable[[int, int, int, float], None]:
    """A ``run_campaign`` progress callback saying, through ``say``, how far it is at every quarter (nothing for a
    campaign that was already finished)."""
    reported = {-1}

    def report(done: int, total: int, failed: int, elapsed: float) -> None:
        quarter = 4 * done // max(total, 1)
        if elapsed > 0 and quarter not in reported:
            reported.add(quarter)
            say(f"        {done}/{total} runs, {failed} failed, {elapsed:.0f} s")

    return report


def _submit(
    executor: concurrent.futures.Executor | None, fn: Callable[..., Any], *args: Any
) -> concurrent.futures.Future:
    """``fn(*args)`` on ``executor``, or here (a finished future) without one."""
    if executor is not None:
        return executor.submit(fn, *args)
    future: concurrent.futures.Future = concurrent.futures.Future()
    future.set_result(fn(*args))
    return future


def _fit_koopman(path: Path, train: Dataset, seed: int) -> Tally:
    """The ``LIFTING`` model with bilinear inputs fit on ``train`` into ``path``, or the one there reused (a task
    of the executor: the plants' fits run side by side); how it went, counted."""
    tally = Tally()
    fit_or_reuse(path, LIFTING, "bilinear", train, seed, tally=tally)
    return tally


def _koopman(plant: str, out: Path, settings: Any, realism: RealismProfile) -> TrackingController:
    path = out / plant / "koopman.npz"
    return TrackingController(
        name=f"koopman@{plant}",
        kind="koopman",
        fit_plant=plant,
        model_path=str(path),
        bicycle=BicycleSettings(),
        settings=settings,
        realism=realism,
    )


def _bicycle(plant: str, bicycle: BicycleSettings, settings: Any, realism: RealismProfile) -> TrackingController:
    return TrackingController(
        name=f"bicycle@{plant}",
        kind="bicycle",
        fit_plant=plant,
        model_path=None,
        bicycle=bicycle,
        settings=settings,
        realism=realism,
    )


def _speed_map_spread(other: BicycleSettings, reference: BicycleSettings) -> float:
    """The largest relative difference of ``other``'s tau -> v map from ``reference``'s, at its throttles."""
    tau = np.asarray(reference.speed_map_tau)
    mine = np.interp(tau, other.speed_map_tau, other.speed_map_mps)
    return float(np.max(np.abs(mine / np.asarray(reference.speed_map_mps) - 1.0)))


def _track_all(
    controllers: Sequence[TrackingController],
    plants: Sequence[str],
    references: Sequence[Trajectory],
    folder: Path,
    executor: concurrent.futures.Executor | None,
    say: Progress,
) -> list[Cell]:
    """Every cell, in matrix order: reused from ``folder`` where finished, else tracked (``run_jobs``); then each
    (controller, plant) pair's mean."""
    jobs = [cell_job(c, p, r, folder) for c in controllers for p in plants for r in references]
    say(f"      tracking: {len(controllers)} controllers x {len(plants)} plants x {len(references)} references")
    cells = [Cell.from_metrics(m) for m in run_jobs(jobs, executor=executor, say=say, what="cells")]
    for c in controllers:
        for p in plants:
            group = [x for x in cells if (x.controller, x.plant) == (c.name, p)]
            ok = [x for x in group if x.status == "ok"]
            means = f"{np.mean([x.pos_mse for x in ok]):.2e} m², {np.mean([x.theta_mse for x in ok]):.2e} rad²"
            failed = f", {len(group) - len(ok)} failed" if ok and len(ok) < len(group) else ""
            say(f"        {c.name} on {p}: {means if ok else 'all failed'}{failed}")
    return cells

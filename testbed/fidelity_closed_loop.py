"""Plant fidelity, closed loop: models identified on each plant track the same references on every plant
(issue 6, part b).

For every plant P of the set, the campaign (``table1``, or ``quick``) is run on P and the bilinear-input
``lie`` Koopman EDMDc model is fit on its training split: controller ``koopman@P`` (the LTV-MPC on that
model). The kinematic-bicycle NMPC is identified once, on the reference plant's training straight runs:
``bicycle@nigel``. Every controller tracks the same held-out runs of the reference plant (skidpad, slalom
and eight runs, chosen as ``reproduce`` chooses Table 2's) on every plant of the set.

One tracking run is a *cell*, ``OUT/closed_loop/cells/<controller>/<plant>/<reference>.json`` (its metrics
and a fingerprint of the controller, plant and reference it was computed from) beside its ``.parquet``; a
cell whose fingerprint still matches is reused, so an interrupted study resumes. A tracking run whose
plant diverges is a failed cell (status and error recorded), not a failure of the study.

The matrix: rows are controllers, columns the driven plants, entries the mean over the references of the
position MSE (x-MSE + y-MSE, m²) and of the wrapped-heading MSE (rad²), per maneuver and over all of them.
On the diagonal a model drives the plant it was identified on; the off-diagonal loss is the sim-to-sim gap.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.analytic import BicycleSettings
from testbed.campaign import load_spec, run_campaign
from testbed.dataset import Dataset, load_dataset
from testbed.edmd import KoopmanEDMDc
from testbed.errors import InputError, PhysicsDivergenceError, SolverError
from testbed.evaluate import identify_bicycle
from testbed.plant import parse_settings
from testbed.reproduce import (
    TRACKED,
    controller_key,
    fit_or_reuse,
    held_out_references,
    make_controller,
    run_key,
    track,
)
from testbed.trajectory import Trajectory, write_atomic

CLOSED_LOOP_PLANTS = ("nigel", "nigel-mu0.2", "nigel-cylinder", "kinematic-bicycle")
"""The full study's plants: the car, low friction, the cylinder tires (the largest open-loop divergence) and
the kinematic bicycle (the NMPC's own model). The dynamic bicycle (``--plants``) drifts from nigel much as the
kinematic one does, open loop; with it the full study took 8 min 7 s instead of 5 min 45 s here."""
QUICK_CLOSED_LOOP_PLANTS = ("nigel", "kinematic-bicycle", "dynamic-bicycle")
ALL = "all"
"""The maneuver key of the mean over every reference."""
LOST_M = 0.3
"""A tracking run that was ever this far from the reference (about a car length, m) lost the car."""
LIFTING = "lie"


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrackingController:
    """A controller of the matrix and what it is made of.

    Attributes:
        name: ``koopman@<plant>`` or ``bicycle@<plant>``.
        kind: ``koopman`` (LTV-MPC on a Koopman model) or ``bicycle`` (kinematic-bicycle NMPC).
        fit_plant: the plant whose data identified it.
        model_path: the Koopman model's ``.npz`` (None for the NMPC).
        bicycle: the NMPC's identified bicycle (tau -> v map, speed lag).
        fingerprint: ``reproduce.controller_key``: the controller's type and settings (the NMPC's hold the
            identified bicycle) and the model's matrices.
    """

    name: str
    kind: str
    fit_plant: str
    model_path: str | None
    bicycle: BicycleSettings
    fingerprint: str


@dataclasses.dataclass(frozen=True, kw_only=True)
class Cell:
    """One tracking run of the matrix: ``controller`` follows ``reference`` on ``plant``.

    Attributes:
        status: ``ok``, or ``failed`` (the plant diverged or rejected the controller's input: ``error``).
        x_mse, y_mse: position MSEs, m² (NaN if failed). theta_mse: wrapped-heading MSE, rad². v_mse: m²/s².
        max_pos_error_m: the largest distance from the reference, m.
        steps: control steps run. fallbacks: steps whose solve failed and fell back to the previous plan.
        solve_ms_median: the controller's median time per step, ms (not part of the results' identity).
        fingerprint: what the cell was computed from (see ``cell_fingerprint``).
    """

    controller: str
    plant: str
    reference: str
    maneuver: str
    status: str
    error: str | None
    x_mse: float
    y_mse: float
    theta_mse: float
    v_mse: float
    max_pos_error_m: float
    steps: int
    fallbacks: int
    solve_ms_median: float
    fingerprint: str

    @property
    def pos_mse(self) -> float:
        """x-MSE + y-MSE: the mean squared distance from the reference, m²."""
        return self.x_mse + self.y_mse

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN as None)."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Cell:
        floats = ("x_mse", "y_mse", "theta_mse", "v_mse", "max_pos_error_m", "solve_ms_median")
        return cls(**{k: (math.nan if k in floats and v is None else v) for k, v in values.items()})


def cell_fingerprint(controller: TrackingController, plant: str, reference: Trajectory) -> str:
    """``reproduce.run_key`` of the controller's key, the plant and the reference (as ``reproduce`` keys
    Table 2's tracking runs)."""
    return run_key(controller.fingerprint, reference, plant)


def track_cell(controller: TrackingController, plant: str, reference: Trajectory, folder: str) -> dict[str, Any]:
    """Worker: track ``reference`` with ``controller`` on ``plant``; writes the cell's ``.parquet`` and ``.json``
    (last, so that a ``.json`` means a finished cell) under ``folder``; returns ``Cell.to_dict()``."""
    start = time.perf_counter()
    base = Path(folder) / controller.name / plant
    model = KoopmanEDMDc.load(controller.model_path) if controller.model_path else None
    common = {
        "controller": controller.name,
        "plant": plant,
        "reference": reference.run_id,
        "maneuver": reference.meta.get("maneuver", "unknown"),
        "fingerprint": cell_fingerprint(controller, plant, reference),
    }
    try:
        closed = track(controller.kind, model, controller.bicycle, reference, plant_name=plant)
    except (PhysicsDivergenceError, InputError, SolverError) as error:
        nan = dict.fromkeys(("x_mse", "y_mse", "theta_mse", "v_mse", "max_pos_error_m", "solve_ms_median"), math.nan)
        reason = f"{type(error).__name__}: {error}".splitlines()[0]
        cell = Cell(**common, status="failed", error=reason, **nan, steps=0, fallbacks=0)
    else:
        closed.to_parquet(base / f"{reference.run_id}.parquet")
        metrics, errors = closed.metrics(), closed.errors()
        cell = Cell(
            **common,
            **{k: metrics[k] for k in ("x_mse", "y_mse", "theta_mse", "v_mse", "steps")},
            status="ok",
            error=None,
            max_pos_error_m=float(np.hypot(errors[:, 0], errors[:, 1]).max()),
            fallbacks=metrics["failures"],
            solve_ms_median=metrics["solve_ms"]["median"],
        )
    values = {**cell.to_dict(), "wall_s": time.perf_counter() - start}
    write_atomic(base / f"{reference.run_id}.json", lambda tmp: Path(tmp).write_text(json.dumps(values, indent=1)))
    return cell.to_dict()


def _finished(path: Path, fingerprint: str) -> Cell | None:
    """The cell stored at ``path`` (``.json``) if it was computed from ``fingerprint`` and is complete."""
    if not path.exists():
        return None
    try:
        values = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    if values.get("fingerprint") != fingerprint:
        return None
    if values.get("status") == "ok" and not path.with_suffix(".parquet").exists():
        return None
    values.pop("wall_s", None)
    return Cell.from_dict(values)


def matrix_rows(cells: Sequence[Cell], *, fit_plants: Mapping[str, str], plants: Sequence[str]) -> list[dict[str, Any]]:
    """The matrix as flat rows, one per (controller, driven plant, maneuver), the maneuvers of ``TRACKED`` that
    the cells have and ``ALL`` (every reference).

    Args:
        cells: tracking runs.
        fit_plants: controller name -> the plant it was identified on (controllers in row order).
        plants: driven plants, in column order.

    Returns:
        dicts with ``controller, fit_plant, plant, maneuver, diagonal`` (identified on the plant it drives),
        ``pos_mse`` [m²], ``x_mse``, ``y_mse``, ``theta_mse`` [rad²] (means over the references that did not
        fail; None if all failed), ``max_pos_error_m``, ``n_references``, ``failed``, ``lost`` (ever more than
        ``LOST_M`` from the reference), ``fallbacks`` (solver fallback steps, summed).
    """
    by_key: dict[tuple[str, str, str], list[Cell]] = {}
    for cell in cells:
        for maneuver in (cell.maneuver, ALL):
            by_key.setdefault((cell.controller, cell.plant, maneuver), []).append(cell)
    maneuvers = [m for m in TRACKED if any(c.maneuver == m for c in cells)] + [ALL]
    rows = []
    for controller, fit_plant in fit_plants.items():
        for plant in plants:
            for maneuver in maneuvers:
                group = by_key.get((controller, plant, maneuver), [])
                ok = [c for c in group if c.status == "ok"]

                def mean(values: list[float], ok: list[Cell] = ok) -> float | None:
                    return float(np.mean(values)) if ok else None

                rows.append(
                    {
                        "controller": controller,
                        "fit_plant": fit_plant,
                        "plant": plant,
                        "maneuver": maneuver,
                        "diagonal": fit_plant == plant,
                        "pos_mse": mean([c.pos_mse for c in ok]),
                        "x_mse": mean([c.x_mse for c in ok]),
                        "y_mse": mean([c.y_mse for c in ok]),
                        "theta_mse": mean([c.theta_mse for c in ok]),
                        "max_pos_error_m": float(max(c.max_pos_error_m for c in ok)) if ok else None,
                        "n_references": len(group),
                        "failed": len(group) - len(ok),
                        "lost": sum(c.max_pos_error_m > LOST_M for c in ok),
                        "fallbacks": int(sum(c.fallbacks for c in ok)),
                    }
                )
    return rows


def matrix_arrays(
    rows: Sequence[Mapping[str, Any]], key: str, controllers: Sequence[str], plants: Sequence[str]
) -> dict[str, np.ndarray]:
    """maneuver -> the matrix of ``key`` (controllers x plants; NaN where every reference failed or none ran)."""
    out: dict[str, np.ndarray] = {}
    for row in rows:
        matrix = out.setdefault(row["maneuver"], np.full((len(controllers), len(plants)), math.nan))
        value = row[key]
        matrix[controllers.index(row["controller"]), plants.index(row["plant"])] = math.nan if value is None else value
    return out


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
    spec = load_spec(campaign)
    datasets: dict[str, Dataset] = {}
    campaigns: dict[str, dict[str, Any]] = {}
    for i, plant in enumerate(dict.fromkeys([reference_plant, *plants])):
        folder = reference_data if plant == reference_plant else out / plant / "campaign"
        say(f"      campaign {campaign} on {plant} ({i + 1}/{len(set(plants) | {reference_plant})}) -> {folder}")
        result = run_campaign(
            dataclasses.replace(spec, plant=plant), folder, executor=executor, progress=campaign_progress(say)
        )
        if not result.succeeded:
            raise RuntimeError(f"campaign {campaign} on {plant}: every run failed; see {folder / 'manifest.json'}")
        campaigns[plant] = {"dir": str(folder), "runs": result.runs, "failed": result.failed}
        datasets[plant] = load_dataset(folder)
    splits = {plant: data.split(test_fraction=0.2, seed=seed) for plant, data in datasets.items()}

    say(f"      fits: {LIFTING} (bilinear inputs) on each plant's training runs; NMPC on {reference_plant}'s")
    controllers = [_koopman(plant, out, splits[plant][0], seed) for plant in plants]
    bicycle = identify_bicycle(splits[reference_plant][0])
    controllers.append(_bicycle(reference_plant, bicycle))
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


def _koopman(plant: str, out: Path, train: Dataset, seed: int) -> TrackingController:
    path = out / plant / "koopman.npz"
    model = fit_or_reuse(path, LIFTING, "bilinear", train, seed)
    return TrackingController(
        name=f"koopman@{plant}",
        kind="koopman",
        fit_plant=plant,
        model_path=str(path),
        bicycle=BicycleSettings(),
        fingerprint=controller_key(make_controller("koopman", model, None), model),
    )


def _bicycle(plant: str, bicycle: BicycleSettings) -> TrackingController:
    return TrackingController(
        name=f"bicycle@{plant}",
        kind="bicycle",
        fit_plant=plant,
        model_path=None,
        bicycle=bicycle,
        fingerprint=controller_key(make_controller("bicycle", None, bicycle), None),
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
    """Every cell, in matrix order: reused from ``folder`` where finished, else tracked (longest first); says
    each (controller, plant) pair's mean when its last reference finishes."""
    everything = [(c, p, r) for c in controllers for p in plants for r in references]
    cells: dict[tuple[str, str, str], Cell] = {}
    todo = []
    for c, p, r in everything:
        found = _finished(folder / c.name / p / f"{r.run_id}.json", cell_fingerprint(c, p, r))
        if found is None:
            todo.append((c, p, r))
        else:
            cells[(c.name, p, r.run_id)] = found
    say(
        f"      tracking: {len(controllers)} controllers x {len(plants)} plants x {len(references)} references "
        f"({len(cells)} cells reused, {len(todo)} to run)"
    )
    todo.sort(key=lambda task: -len(task[2].t) * (2.0 if task[0].kind == "bicycle" else 1.0))
    left = collections.Counter((c.name, p) for c, p, _ in todo)
    if executor is None:
        results: Any = (track_cell(c, p, r, str(folder)) for c, p, r in todo)
    else:
        futures = [executor.submit(track_cell, c, p, r, str(folder)) for c, p, r in todo]
        results = (future.result() for future in concurrent.futures.as_completed(futures))
    start, pairs, tenths = time.perf_counter(), len(controllers) * len(plants), 0
    for done, values in enumerate(results, 1):
        cell = Cell.from_dict(values)
        cells[(cell.controller, cell.plant, cell.reference)] = cell
        if 10 * done // len(todo) > tenths and done < len(todo):
            tenths = 10 * done // len(todo)
            say(f"        {done}/{len(todo)} tracking runs, {time.perf_counter() - start:.0f} s")
        pair = (cell.controller, cell.plant)
        left[pair] -= 1
        if not left[pair]:
            group = [x for x in cells.values() if (x.controller, x.plant) == pair]
            ok = [x for x in group if x.status == "ok"]
            means = f"{np.mean([x.pos_mse for x in ok]):.2e} m², {np.mean([x.theta_mse for x in ok]):.2e} rad²"
            say(
                f"        {cell.controller} on {cell.plant}: {means if ok else 'all failed'}"
                f"{f', {len(group) - len(ok)} failed' if ok and len(ok) < len(group) else ''} "
                f"[{pairs - sum(1 for n in left.values() if n)}/{pairs}, {time.perf_counter() - start:.0f} s]"
            )
    return [cells[(c.name, p, r.run_id)] for c, p, r in everything]


def matrix_markdown(
    rows: Sequence[Mapping[str, Any]],
    *,
    controllers: Sequence[str],
    plants: Sequence[str],
    references: Sequence[tuple[str, str]],
) -> str:
    """The matrix as Markdown tables: position and heading MSE over all references, position MSE per maneuver,
    and the cells with failures, lost cars or solver fallbacks."""
    by_key = {(r["controller"], r["plant"], r["maneuver"]): r for r in rows}
    maneuvers = list(dict.fromkeys(m for _, m in references))
    counts = ", ".join(f"{sum(m == n for _, m in references)} {n}" for n in maneuvers)
    lines = [
        f"Each controller tracks the same {len(references)} held-out reference-plant runs ({counts}) on each plant. "
        f"Rows: `koopman@P` is the LTV-MPC on the bilinear-input `{LIFTING}` Koopman model fit on plant P's "
        "training runs, `bicycle@P` the kinematic-bicycle NMPC identified on P's straight runs; columns: the plant "
        "driven; **bold**: the controller drives the plant it was identified on; † some references failed "
        "(mean over the others).",
        "",
    ]

    def table(caption: str, maneuver: str, key: str) -> None:
        lines.extend([caption, "", "| controller | " + " | ".join(plants) + " |", "|---" * (len(plants) + 1) + "|"])
        for controller in controllers:
            cells = []
            for plant in plants:
                row = by_key[(controller, plant, maneuver)]
                text = "failed" if row[key] is None else f"{row[key]:.2e}"
                text = f"**{text}**" if row["diagonal"] else text
                cells.append(text + (" †" if row["failed"] and row[key] is not None else ""))
            lines.append(f"| {controller} | " + " | ".join(cells) + " |")
        lines.append("")

    table("Position MSE (x-MSE + y-MSE) [m²], mean over all references:", ALL, "pos_mse")
    table("Heading MSE [rad²], mean over all references:", ALL, "theta_mse")
    for maneuver in maneuvers:
        table(f"Position MSE [m²], {maneuver}:", maneuver, "pos_mse")
    notes = [
        f"- {r['controller']} on {r['plant']}: {r['failed']} of {r['n_references']} failed, {r['lost']} lost the car "
        f"(> {LOST_M} m off), {r['fallbacks']} solver fallback steps"
        for r in rows
        if r["maneuver"] == ALL and (r["failed"] or r["lost"] or r["fallbacks"])
    ]
    lines += ["Failures, lost cars and solver fallbacks:", "", *(notes or ["- none"]), ""]
    return "\n".join(lines)


def cell_path(folder: Path, cell: Cell) -> Path:
    """The ``.parquet`` of a finished cell under the cells ``folder``."""
    return folder / cell.controller / cell.plant / f"{cell.reference}.parquet"

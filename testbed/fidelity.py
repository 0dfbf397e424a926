"""Plant fidelity: the same inputs and the same controllers on plants of different fidelity (issue 6).

Open loop (part a): each held-out run's recorded inputs are replayed on every plant from the run's
initial pose and speed; each plant's path is compared with the reference plant's replay of the same
inputs: position error at 1 s, 5 s and at the end, and heading and speed RMSE over the run, averaged over
the runs. Closed loop (part b, ``testbed.fidelity_closed_loop``): Koopman models identified on each plant,
and the bicycle NMPC, track the same references on every plant. ``run_fidelity`` runs both and writes the
report (part c): ``OUT/fidelity.json``, ``OUT/fidelity.md`` (tables and a summary computed from the
numbers), the figures and the overlay recordings.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from testbed.errors import ConfigError
from testbed.plant import make_plant
from testbed.trajectory import Trajectory

DEFAULT_PLANTS = (
    "nigel",
    "nigel-mu0.2",
    "nigel-mu1.0",
    "nigel-dt1ms",
    "nigel-dt5ms",
    "nigel-cylinder",
    "nigel-light",
    "nigel-heavy",
    "nigel-suspended",
    "kinematic-bicycle",
    "dynamic-bicycle",
)
"""The open loop's plants (the reference plant first)."""


def replay(plant_name: str, run: Trajectory) -> np.ndarray:
    """States (x, y, theta, v, omega, delta), shape ``(n, 6)``, of ``plant_name`` under ``run``'s inputs
    from its initial state (row k: the state at t_k, as in the run file)."""
    plant = make_plant(plant_name)
    x, y, theta, v, _, delta = run.states[0]
    state = plant.reset(x=x, y=y, theta=theta, v=v, delta=delta)
    out = np.empty((len(run.t), 6))
    for k, (tau, delta_cmd) in enumerate(run.inputs):
        out[k] = state.as_array()
        state = plant.step(tau, delta_cmd)
    return out


@dataclasses.dataclass(frozen=True)
class Divergence:
    """One plant's departure from the reference plant, averaged over runs."""

    plant: str
    pos_error_1s_m: float
    pos_error_5s_m: float
    pos_error_end_m: float
    theta_rmse_rad: float
    v_rmse_mps: float
    runs: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def divergence(reference: np.ndarray, other: np.ndarray, dt: float) -> dict[str, float]:
    """Position error at 1 s, 5 s (NaN if the run is shorter) and at the end, heading and speed RMSE."""
    position = np.hypot(other[:, 0] - reference[:, 0], other[:, 1] - reference[:, 1])

    def at(seconds: float) -> float:
        k = round(seconds / dt)
        return float(position[k]) if k < len(position) else math.nan

    heading = np.remainder(other[:, 2] - reference[:, 2] + math.pi, 2 * math.pi) - math.pi
    return {
        "pos_error_1s_m": at(1.0),
        "pos_error_5s_m": at(5.0),
        "pos_error_end_m": float(position[-1]),
        "theta_rmse_rad": float(np.sqrt(np.mean(heading**2))),
        "v_rmse_mps": float(np.sqrt(np.mean((other[:, 3] - reference[:, 3]) ** 2))),
    }


def replay_all(plants: Sequence[str], run: Trajectory) -> dict[str, np.ndarray]:
    """``replay(plant, run)`` for each plant: plant -> states ``(n, 6)`` (a worker's task)."""
    return {p: replay(p, run) for p in plants}


def open_loop_study(
    runs: Sequence[Trajectory],
    *,
    plants: Sequence[str] = DEFAULT_PLANTS,
    reference_plant: str = "nigel",
    executor: concurrent.futures.Executor | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[Divergence], dict[str, dict[str, np.ndarray]]]:
    """Replay every run on every plant (on ``executor`` if given, a run per task); returns each plant's
    averaged divergence from ``reference_plant`` and the paths ``{run_id: {plant: states (n, 6)}}``."""
    every = list(dict.fromkeys([reference_plant, *plants]))
    if executor is None:
        results: Any = ((run, replay_all(every, run)) for run in runs)
    else:
        futures = {executor.submit(replay_all, every, run): run for run in sorted(runs, key=lambda r: -len(r.t))}
        results = ((futures[f], f.result()) for f in concurrent.futures.as_completed(futures))
    paths: dict[str, dict[str, np.ndarray]] = {}
    for i, (run, replayed) in enumerate(results):
        if progress:
            progress(f"      {i + 1}/{len(runs)} {run.run_id}")
        paths[run.run_id] = replayed
    scores: dict[str, list[dict[str, float]]] = {p: [] for p in plants}
    for run in runs:  # in the runs' order, whatever order the replays finished in
        for p in plants:
            scores[p].append(divergence(paths[run.run_id][reference_plant], paths[run.run_id][p], run.dt))
    table = []
    for p in plants:
        mean = {
            k: float(np.nanmean([s[k] for s in scores[p]])) if any(np.isfinite(s[k]) for s in scores[p]) else math.nan
            for k in scores[p][0]
        }
        table.append(Divergence(plant=p, runs=len(scores[p]), **mean))
    return table, {run.run_id: paths[run.run_id] for run in runs}


def markdown(table: Sequence[Divergence], reference_plant: str) -> str:
    lines = [
        f"Open loop: each plant against `{reference_plant}` under the same inputs (mean over runs).",
        "",
        "| plant | pos error 1 s [mm] | pos error 5 s [mm] | pos error end [mm] | θ RMSE [mrad] | v RMSE [mm/s] |",
        "|---|---|---|---|---|---|",
    ]
    for d in table:
        lines.append(
            f"| {d.plant} | {d.pos_error_1s_m * 1e3:.2f} | {d.pos_error_5s_m * 1e3:.2f} | "
            f"{d.pos_error_end_m * 1e3:.1f} | {d.theta_rmse_rad * 1e3:.1f} | {d.v_rmse_mps * 1e3:.2f} |"
        )
    return "\n".join(lines) + "\n"


def record_overlay(
    path: Path, run: Trajectory, states: dict[str, np.ndarray], *, group: str = "plants", reference: bool = False
) -> Path:
    """An .rrd of paths over one run: each entry of ``states`` (shape ``(n, >= 2)``, x and y [m] first) under
    ``map/<group>/<name>``, where a ``/`` in the name nests (``plant/controller``) and the name's last part
    picks the colour; with ``reference``, ``run``'s own path in black under ``map/reference``."""
    import rerun as rr

    from testbed.recording import PATHS, verify_rrd

    stream = rr.RecordingStream("testbed-fidelity", recording_id=f"fidelity-{group}-{run.run_id}")
    stream.save(path)
    stream.log(PATHS.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    if reference:
        stream.log(PATHS.reference, rr.LineStrips2D([run.states[:, :2]], colors=[(0, 0, 0)], radii=0.006), static=True)
    from testbed.figures import plant_colours

    last = list(dict.fromkeys(name.split("/")[-1] for name in states))
    palette = np.round(plant_colours(len(last))[:, :3] * 255).astype(np.uint8)
    for name, xy in states.items():
        colour = palette[last.index(name.split("/")[-1])]
        strip = rr.LineStrips2D([xy[:, :2]], colors=[colour], radii=0.003)
        stream.log([PATHS.map, group, *name.split("/")], strip, static=True)
    stream.flush()
    stream.disconnect()
    verify_rrd(path)
    return path


@dataclasses.dataclass(frozen=True, kw_only=True)
class FidelitySettings:
    """What ``run_fidelity`` does.

    Attributes:
        out: output folder.
        quick: the small ``quick`` campaign on every plant, fewer plants, one reference per maneuver (the tests).
        plants: the closed-loop plants (the matrix's columns and the plants models are fit on); None: the
            default set, ``CLOSED_LOOP_PLANTS`` (quick: ``QUICK_CLOSED_LOOP_PLANTS``).
        references_per_maneuver: held-out nigel runs tracked per maneuver (quick: 1).
        seed: seed of the splits and of the ridge cross-validation.
        workers: worker processes for campaign runs, replays and tracking runs.
    """

    out: Path = Path("runs/fidelity")
    quick: bool = False
    plants: tuple[str, ...] | None = None
    references_per_maneuver: int = 3
    seed: int = 0
    workers: int = 2

    def __post_init__(self) -> None:
        from testbed.plant import PRESETS

        if self.plants is not None:
            if not self.plants or len(set(self.plants)) != len(self.plants):
                raise ConfigError(f"'plants' must be distinct plant names, at least one, got {list(self.plants)}")
            for plant in self.plants:
                if plant not in PRESETS:
                    raise ConfigError(f"'plants': unknown plant {plant!r}; valid plants: {', '.join(PRESETS)}")
        for name in ("references_per_maneuver", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name!r} must be an integer >= 1, got {value!r}")

    def open_loop_plants(self) -> tuple[str, ...]:
        return (*DEFAULT_PLANTS[:4], "kinematic-bicycle", "dynamic-bicycle") if self.quick else DEFAULT_PLANTS

    def closed_loop_plants(self) -> tuple[str, ...]:
        from testbed.fidelity_closed_loop import CLOSED_LOOP_PLANTS, QUICK_CLOSED_LOOP_PLANTS

        return self.plants or (QUICK_CLOSED_LOOP_PLANTS if self.quick else CLOSED_LOOP_PLANTS)


REFERENCE_PLANT = "nigel"


def run_fidelity(settings: FidelitySettings, *, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) both halves and write the report; returns the contents of ``OUT/fidelity.json``
    (``open_loop``, ``closed_loop``, ``summary``) and ``outputs`` (name -> path).

    Raises:
        ConfigError: a folder under ``out`` holds another campaign.
        RuntimeError: the reference plant's campaign had failed runs.
    """
    from testbed.campaign import load_spec, run_campaign
    from testbed.dataset import load_dataset
    from testbed.fidelity_closed_loop import campaign_progress, closed_loop_study

    start = time.perf_counter()

    def say(message: str) -> None:
        if progress:
            progress(message if not message.startswith("[") else f"{message} (at {time.perf_counter() - start:.0f} s)")

    out = Path(settings.out)
    campaign = "quick" if settings.quick else "table1"
    plants = settings.open_loop_plants()
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=settings.workers, mp_context=multiprocessing.get_context("spawn")
    ) as pool:
        say(f"[1/4] campaign {campaign} on {REFERENCE_PLANT} -> {out / 'campaign'}")
        result = run_campaign(load_spec(campaign), out / "campaign", executor=pool, progress=campaign_progress(say))
        if result.failed:
            raise RuntimeError(f"campaign {campaign}: {result.failed} runs failed; see {out / 'campaign'}")
        _, test = load_dataset(out / "campaign").split(test_fraction=0.2, seed=settings.seed)
        say(f"[2/4] open loop: {len(test)} held-out runs replayed on {len(plants)} plants")
        table, paths = open_loop_study(
            list(test), plants=plants, reference_plant=REFERENCE_PLANT, executor=pool, progress=say
        )
        closed_plants = settings.closed_loop_plants()
        say(f"[3/4] closed loop on {', '.join(closed_plants)}")
        study = closed_loop_study(
            out / "campaign",
            out / "closed_loop",
            campaign=campaign,
            plants=closed_plants,
            reference_plant=REFERENCE_PLANT,
            references_per_maneuver=1 if settings.quick else settings.references_per_maneuver,
            seed=settings.seed,
            executor=pool,
            progress=say,
        )
    say(f"[4/4] tables, figures and recordings -> {out}")
    return _write_report(out, table, paths, test, study)


def _write_report(
    out: Path, table: list[Divergence], paths: dict[str, dict[str, np.ndarray]], test: Any, study: Any
) -> dict[str, Any]:
    """``fidelity.json``, ``fidelity.md``, both figures, and the open- and closed-loop overlay recordings."""
    import pandas as pd

    from testbed.fidelity_closed_loop import cell_path, matrix_arrays, matrix_markdown
    from testbed.figures import closed_loop_figure, fidelity_figure
    from testbed.trajectory import write_atomic

    names, plants = [c.name for c in study.controllers], list(study.plants)
    sentences = summarize(table, study.rows, reference_plant=study.reference_plant, spread=study.speed_map_spread)
    document = {"open_loop": [d.to_dict() for d in table], "closed_loop": study.to_dict(), "summary": sentences}
    text = "\n".join(
        [
            "# Plant fidelity",
            "",
            "## Open loop",
            "",
            markdown(table, study.reference_plant),
            "## Closed loop",
            "",
            matrix_markdown(study.rows, controllers=names, plants=study.plants, references=study.references),
            "## What the numbers say",
            "",
            *(f"- {s}" for s in sentences),
        ]
    )
    strict = _null_nan(document)  # NaN (e.g. the 5 s error of a shorter run) as null: the file stays JSON
    write_atomic(out / "fidelity.json", lambda tmp: Path(tmp).write_text(json.dumps(strict, indent=1, allow_nan=False)))
    write_atomic(out / "fidelity.md", lambda tmp: Path(tmp).write_text(text + "\n"))
    shown: dict[str, Trajectory] = {}
    for run, maneuver in zip(test, test.maneuvers, strict=True):
        shown.setdefault(maneuver, run)
    figure = fidelity_figure(shown, paths, out / "fidelity.png")
    heatmap = closed_loop_figure(
        {
            "position MSE (x + y) [m²]": matrix_arrays(study.rows, "pos_mse", names, plants),
            "heading MSE [rad²]": matrix_arrays(study.rows, "theta_mse", names, plants),
        },
        names,
        plants,
        out / "fidelity_closed_loop.png",
        outlined=[(i, plants.index(c.fit_plant)) for i, c in enumerate(study.controllers) if c.fit_plant in plants],
        title=f"closed loop: each controller (row) tracks the same {len(study.references)} held-out "
        f"{study.reference_plant} runs on each plant (column); boxed: identified on the plant it drives",
    )
    (out / "rrd").mkdir(parents=True, exist_ok=True)
    for run in test:
        record_overlay(out / "rrd" / f"{run.run_id}.rrd", run, paths[run.run_id])
    folder = out / "closed_loop" / "cells"
    for run_id, _ in study.references:
        xy = {
            f"{cell.plant}/{cell.controller}": pd.read_parquet(cell_path(folder, cell), columns=["x", "y"]).to_numpy()
            for cell in study.cells
            if cell.reference == run_id and cell.status == "ok"
        }
        overlay = out / "closed_loop" / "rrd" / f"{run_id}.rrd"
        overlay.parent.mkdir(parents=True, exist_ok=True)
        record_overlay(overlay, test[run_id], xy, group="closed_loop", reference=True)
    return {
        **strict,
        "outputs": {
            "json": str(out / "fidelity.json"),
            "markdown": str(out / "fidelity.md"),
            "open_loop_figure": str(figure),
            "closed_loop_figure": str(heatmap),
            "open_loop_recordings": str(out / "rrd"),
            "closed_loop_recordings": str(out / "closed_loop" / "rrd"),
        },
    }


def summarize(
    open_loop: Sequence[Divergence],
    rows: Sequence[dict[str, Any]],
    *,
    reference_plant: str,
    spread: dict[str, float] | None = None,
) -> list[str]:
    """Sentences computed from the numbers: the open loop's extremes; the Koopman models on their own plant, how
    much the driven plant matters, the loss of a model identified elsewhere against the driven plant's own model,
    the reference plant's model on and off its plant; the largest sim-to-sim gap; the NMPC against the Koopman
    models; whether open-loop divergence and closed-loop loss rank the plants alike; failures. A sentence whose
    numbers are missing is left out.

    Args:
        open_loop: each plant's divergence from ``reference_plant``.
        rows: the closed-loop matrix (``fidelity_closed_loop.matrix_rows``).
        reference_plant: the plant the references (and the NMPC's identification) come from.
        spread: plant -> largest relative difference of its identified tau -> v map from the reference plant's.
    """
    from testbed.fidelity_closed_loop import ALL, LOST_M

    overall = {(r["controller"], r["plant"]): r for r in rows if r["maneuver"] == ALL}
    plants = list(dict.fromkeys(r["plant"] for r in rows))
    koopman = {r["fit_plant"]: r["controller"] for r in rows if r["controller"].startswith("koopman@")}
    nmpcs = [c for c in dict.fromkeys(r["controller"] for r in rows) if c.startswith("bicycle@")]

    def value(controller: str, plant: str, key: str = "pos_mse") -> float | None:
        return overall.get((controller, plant), {}).get(key)

    said = []
    others = [d for d in open_loop if d.plant != reference_plant and math.isfinite(d.pos_error_end_m)]
    if others:
        far, near = max(others, key=_end), min(others, key=_end)
        said.append(
            f"Open loop, the same inputs take {far.plant} furthest from {reference_plant} "
            f"({far.pos_error_end_m * 1e3:.0f} mm by the end of a run, mean over runs)"
            + (f" and {near.plant} the least ({near.pos_error_end_m * 1e3:.1f} mm)." if near is not far else ".")
        )
    own = {p: v for p in koopman if p in plants and (v := value(koopman[p], p)) is not None and v > 0}
    if own:
        best, worst = min(own, key=own.__getitem__), max(own, key=own.__getitem__)
        said.append(
            f"On the plant it was identified on, each Koopman model tracks to a position MSE of "
            f"{own[best]:.1e} ({best}) to {own[worst]:.1e} m² ({worst}), {_rms_mm(own[best])} to "
            f"{_rms_mm(own[worst])} mm RMS."
        )
    # Against the driven plant's own model (the column's diagonal): the plants differ in how hard they are to
    # track, so a ratio to the row's diagonal would mostly measure the plant, not the model.
    columns = {q: {p: v for p in koopman if (v := value(koopman[p], q)) is not None} for q in own}
    if len(columns) > 1 and all(len(c) > 1 for c in columns.values()):
        best = {q: min(c.values()) for q, c in columns.items()}
        spreads = [max(c.values()) / min(c.values()) for c in columns.values()]
        easy, hard = min(best, key=best.__getitem__), max(best, key=best.__getitem__)
        lead = (
            "The driven plant matters more than where the model was identified"
            if best[hard] / best[easy] > float(np.median(spreads))
            else "Where the model was identified matters more than the driven plant"
        )
        said.append(
            f"{lead}: the best Koopman model on each plant tracks to "
            f"{best[easy]:.1e} m² ({easy}) to {best[hard]:.1e} m² ({hard}), {_times(best[hard] / best[easy])}, "
            f"while on one plant the Koopman models differ by {_times(float(np.median(spreads)))} "
            f"(median over the plants; at most {_times(max(spreads))})."
        )
    off = [(v / own[q], p, q) for q in own for p, v in columns[q].items() if p != q]
    if off:
        ratios = [r for r, _, _ in off]
        said.append(
            f"Against the driven plant's own model, a Koopman model identified on another plant tracks to "
            f"{_times(float(np.median(ratios)))} its position MSE (median over the {len(off)} off-diagonal cells; "
            f"{_times(min(ratios))} to {_times(max(ratios))})."
        )
    mine = {q: v for q in plants if q != reference_plant and (v := value(koopman.get(reference_plant, ""), q))}
    if mine and reference_plant in own:
        base, low, high = own[reference_plant], min(mine.values()), max(mine.values())
        where = f"{low:.1e} m² on {next(iter(mine))}" if len(mine) == 1 else f"{low:.1e} to {high:.1e} m² on the others"
        times = _times(low / base) if len(mine) == 1 else f"{_times(low / base)} to {_times(high / base)}"
        span = ", ".join(f"{_times(v / own[q])} on {q}" for q, v in mine.items() if q in own)
        said.append(
            f"koopman@{reference_plant} tracks to {base:.1e} m² on {reference_plant} and to {where} ({times} its "
            f"value on {reference_plant}); against each plant's own model that is {span}."
        )
    for key, unit, label in (("pos_mse", "m²", "position"), ("theta_mse", "rad²", "heading")):
        gaps = [
            (v / base, p, q, v, base)
            for q in own
            if (base := value(koopman[q], q, key))
            for p in koopman
            if p != q and (v := value(koopman[p], q, key)) is not None
        ]
        if gaps:
            r, p, q, v, base = max(gaps)
            said.append(
                f"The largest sim-to-sim gap in {label}: koopman@{p} driving {q} tracks to {v:.1e} {unit}, "
                f"{_times(r)} the {base:.1e} {unit} of {q}'s own model."
            )
    for nmpc in nmpcs:
        mpc = {q: v for q in plants if (v := value(nmpc, q)) is not None}
        if not mpc:
            continue
        beaten = [q for q in mpc if q in own and mpc[q] < own[q]]
        compared = [q for q in mpc if q in own]
        said.append(
            f"The bicycle NMPC ({nmpc}) tracks to {min(mpc.values()):.1e} to {max(mpc.values()):.1e} m²; it beats the "
            f"driven plant's own Koopman model on {len(beaten)} of {len(compared)} plants"
            + (f" ({', '.join(beaten)})." if beaten else ".")
        )
    if spread and (rest := {p: s for p, s in spread.items() if p != reference_plant}):
        p = max(rest, key=rest.__getitem__)
        said.append(
            f"The NMPC is identified once, on {reference_plant}'s training straight runs: the tau -> v maps "
            f"identified on the other plants differ from it by at most {rest[p] * 100:.2g} % ({p})."
        )
    if reference_plant in koopman:
        mine = koopman[reference_plant]
        common = [d for d in others if value(mine, d.plant) is not None]
        if len(common) >= 3:
            loss = [value(mine, d.plant) for d in common]
            rho = _spearman([d.pos_error_end_m for d in common], loss)
            verdict = "agree" if rho >= 0.7 else "partly agree" if rho >= 0.3 else "do not agree"
            drift = max(common, key=_end)
            lost_most = common[int(np.argmax(loss))]
            said.append(
                f"Open-loop divergence and closed-loop loss {verdict} on how the {len(common)} other plants rank "
                f"(Spearman rho = {rho:.2f} between the end position error and {mine}'s position MSE): the plant "
                f"that drifts furthest open loop ({drift.plant}, {drift.pos_error_end_m * 1e3:.0f} mm) is "
                f"{'also' if drift is lost_most else 'not'} where the loop loses most ({lost_most.plant}); there "
                f"feedback holds the error to {_rms_mm(value(mine, drift.plant))} mm RMS."
            )
    every = list(overall.values())
    failed, lost = sum(r["failed"] for r in every), sum(r["lost"] for r in every)
    runs = sum(r["n_references"] for r in every)
    if failed or lost:
        bad = [f"{r['controller']} on {r['plant']}" for r in every if r["failed"] or r["lost"]]
        said.append(
            f"{failed} of {runs} tracking runs failed and {lost} lost the car (more than {LOST_M} m off the "
            f"reference): {', '.join(bad)}."
        )
    elif every:
        largest = max(r["max_pos_error_m"] for r in every if r["max_pos_error_m"] is not None)
        fallbacks = sum(r["fallbacks"] for r in every)
        said.append(
            f"None of the {runs} tracking runs failed or lost the car (the largest distance from a reference was "
            f"{largest * 1e3:.1f} mm); {fallbacks} steps in all fell back to the previous plan."
        )
    return said


def _end(d: Divergence) -> float:
    return d.pos_error_end_m


def _rms_mm(mse: float | None) -> str:
    return "-" if mse is None else f"{math.sqrt(mse) * 1e3:.2g}"


def _times(ratio: float) -> str:
    return f"×{ratio:.0f}" if ratio >= 10 else f"×{ratio:.2g}"


def _spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rank correlation (ties ranked in order of appearance)."""
    ra = np.argsort(np.argsort(a, kind="stable"), kind="stable").astype(float)
    rb = np.argsort(np.argsort(b, kind="stable"), kind="stable").astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def _null_nan(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON null), recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _null_nan(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_null_nan(v) for v in value]
    return value

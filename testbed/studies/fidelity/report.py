"""Plant fidelity, the report: the closed-loop matrix as Markdown, sentences computed from the numbers, and
``fidelity.json``, ``fidelity.md``, the figures and the overlay recordings.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.stats

from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.files import json_ready, write_text_atomic
from testbed.outputs.figures import closed_loop_figure, fidelity_figure
from testbed.outputs.overlay import record_overlay
from testbed.studies.fidelity.cells import ALL, LOST_M, cell_path, matrix_arrays
from testbed.studies.fidelity.closed_loop import LIFTING, ClosedLoopStudy
from testbed.studies.fidelity.open_loop import Divergence, open_loop_markdown


def write_report(
    out: Path, table: list[Divergence], paths: dict[str, dict[str, np.ndarray]], test: Dataset, study: ClosedLoopStudy
) -> dict[str, Any]:
    """``fidelity.json``, ``fidelity.md``, both figures, and the open- and closed-loop overlay recordings."""
    names, plants = [c.name for c in study.controllers], list(study.plants)
    sentences = summarize(table, study.rows, reference_plant=study.reference_plant, spread=study.speed_map_spread)
    document = {"open_loop": [d.to_dict() for d in table], "closed_loop": study.to_dict(), "summary": sentences}
    text = "\n".join(
        [
            "# Plant fidelity",
            "",
            "## Open loop",
            "",
            open_loop_markdown(table, study.reference_plant),
            "## Closed loop",
            "",
            matrix_markdown(study.rows, controllers=names, plants=study.plants, references=study.references),
            "## What the numbers say",
            "",
            *(f"- {s}" for s in sentences),
        ]
    )
    strict = json_ready(document)  # NaN (e.g. the 5 s error of a shorter run) as null: the file stays JSON
    write_text_atomic(out / "fidelity.json", json.dumps(strict, indent=1, allow_nan=False))
    write_text_atomic(out / "fidelity.md", text + "\n")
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
        rows: the closed-loop matrix (``testbed.studies.fidelity.closed_loop.matrix_rows``).
        reference_plant: the plant the references (and the NMPC's identification) come from.
        spread: plant -> largest relative difference of its identified tau -> v map from the reference plant's.
    """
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
            rho = float(scipy.stats.spearmanr([d.pos_error_end_m for d in common], loss).statistic)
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

"""Plant fidelity, the report: the closed-loop matrix as Markdown, and ``fidelity.json``, ``fidelity.md`` (with
the findings of ``testbed.studies.fidelity.summary``), the figures and the overlay recordings.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.control.closed_loop import LOST_M
from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.files import json_ready, write_text_atomic
from testbed.outputs.figures import closed_loop_figure, fidelity_figure
from testbed.outputs.overlay import record_overlay
from testbed.studies.fidelity.cells import ALL, cell_path, matrix_arrays
from testbed.studies.fidelity.closed_loop import LIFTING, ClosedLoopStudy
from testbed.studies.fidelity.open_loop import Divergence, open_loop_markdown
from testbed.studies.fidelity.summary import summarize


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
        f"- {r['controller']} on {r['plant']}: {r['failed']} of {r['n_references']} failed ({r['lost']} lost the car, "
        f"> {LOST_M} m off), {r['fallbacks']} solver fallback steps in the others"
        for r in rows
        if r["maneuver"] == ALL and (r["failed"] or r["lost"] or r["fallbacks"])
    ]
    lines += ["Failures, lost cars and solver fallbacks:", "", *(notes or ["- none"]), ""]
    return "\n".join(lines)

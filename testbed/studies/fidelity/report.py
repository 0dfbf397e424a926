"""Plant fidelity, the report: the closed-loop matrix as Markdown, and ``fidelity.json``, ``fidelity.md`` (with
the findings of ``testbed.studies.fidelity.summary``), the figures and the overlay recordings.
"""

from __future__ import annotations

import concurrent.futures
import functools
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.control.closed_loop import LOST_M
from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.files import json_ready, write_text_atomic
from testbed.outputs.figures import closed_loop_figure, fidelity_figure
from testbed.outputs.rerun.overlay import Compared, record_overlay
from testbed.store import result_key, write_unless_current
from testbed.studies.fidelity.cells import ALL, cell_path, matrix_arrays
from testbed.studies.fidelity.closed_loop import LIFTING, ClosedLoopStudy
from testbed.studies.fidelity.open_loop import Divergence, open_loop_markdown
from testbed.studies.fidelity.summary import summarize
from testbed.studies.table2 import EFFORT_HEADERS, effort_cells


def write_report(
    out: Path, table: list[Divergence], paths: dict[str, dict[str, np.ndarray]], test: Dataset, study: ClosedLoopStudy
) -> dict[str, Any]:
    """``fidelity.json``, ``fidelity.md``, both figures, and the open- and closed-loop overlay recordings (the
    figures and recordings redrawn only when what they show changed: ``testbed.store.write_unless_current``)."""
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
    figure, heatmap = out / "fidelity.png", out / "fidelity_closed_loop.png"
    drawn = {maneuver: paths[run.run_id] for maneuver, run in shown.items()}
    how = [[m, run.run_id, list(drawn[m])] for m, run in shown.items()]
    write_unless_current(
        figure,
        result_key("figure", [figure.name, how], *(states for d in drawn.values() for states in d.values())),
        lambda: fidelity_figure(shown, paths, figure),
    )
    metrics = {
        "position MSE (x + y) [m²]": matrix_arrays(study.rows, "pos_mse", names, plants),
        "heading MSE [rad²]": matrix_arrays(study.rows, "theta_mse", names, plants),
    }
    outlined = [(i, plants.index(c.fit_plant)) for i, c in enumerate(study.controllers) if c.fit_plant in plants]
    title = (
        f"closed loop: each controller (row) tracks the same {len(study.references)} held-out "
        f"{study.reference_plant} runs on each plant (column); boxed: identified on the plant it drives"
    )
    panels = [(label, maneuver) for label, by_maneuver in metrics.items() for maneuver in by_maneuver]
    write_unless_current(
        heatmap,
        result_key(
            "figure",
            [heatmap.name, names, plants, outlined, title, panels],
            *(values for by_maneuver in metrics.values() for values in by_maneuver.values()),
        ),
        lambda: closed_loop_figure(metrics, names, plants, heatmap, outlined=outlined, title=title),
    )
    write_overlays(out, paths, test, study)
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


OVERLAY_THREADS = 2
"""Overlay recordings written at once: each one's check (``rerun rrd verify``, a subprocess) waits outside the GIL."""


def write_overlays(out: Path, paths: dict[str, dict[str, np.ndarray]], test: Dataset, study: ClosedLoopStudy) -> None:
    """The overlay recordings: ``out/rrd/<run>.rrd`` (open loop: each plant's replay against the reference plant's)
    and ``out/closed_loop/rrd/<reference>.rrd`` (each plant x controller tracking run against its reference),
    ``OVERLAY_THREADS`` at a time; the first error is raised once the others have finished."""
    with concurrent.futures.ThreadPoolExecutor(OVERLAY_THREADS, thread_name_prefix="overlay") as pool:
        futures = [pool.submit(write) for write in _overlays(out, paths, test, study)]
    for future in futures:
        future.result()


def _overlays(
    out: Path, paths: dict[str, dict[str, np.ndarray]], test: Dataset, study: ClosedLoopStudy
) -> Iterator[Callable[[], Path]]:
    """Each overlay recording, as a call of ``record_overlay`` to make."""
    plant = study.reference_plant
    (out / "rrd").mkdir(parents=True, exist_ok=True)
    for run, maneuver in zip(test, test.maneuvers, strict=True):
        own = paths[run.run_id][plant][:, :2]
        replays = {p: Compared(run.t, states, own) for p, states in paths[run.run_id].items() if p != plant}
        yield functools.partial(
            record_overlay,
            out / "rrd" / f"{run.run_id}.rrd",
            run.t,
            own,
            replays,
            group="plants",
            reference_label=f"{plant} replay (the reference plant)",
            title=f"Open loop, run {run.run_id}",
            what=f"A held-out {maneuver} run's recorded inputs replayed open loop on each plant from the run's "
            f"first state; each replay is compared with {plant}'s replay of the same inputs.",
        )
    folder = out / "closed_loop" / "cells"
    (out / "closed_loop" / "rrd").mkdir(parents=True, exist_ok=True)
    for run_id, maneuver in study.references:
        cells = [c for c in study.cells if c.reference == run_id and c.steps > 0 and cell_path(folder, c).exists()]
        if not cells:  # every run diverged: nothing to draw
            continue
        runs = {f"{cell.plant}/{cell.controller}": _tracked(cell_path(folder, cell)) for cell in cells}
        failed = [f"{c.controller} on {c.plant}" for c in cells if c.status != "ok"]
        diverged = [f"{c.controller} on {c.plant}" for c in study.cells if c.reference == run_id and c not in cells]
        yield functools.partial(
            record_overlay,
            out / "closed_loop" / "rrd" / f"{run_id}.rrd",
            test[run_id].true_t,
            test[run_id].true_states,
            runs,
            group="closed_loop",
            reference_label="reference",
            title=f"Closed loop, reference {run_id}",
            what=f"Each controller tracks the same held-out {plant} {maneuver} run on each plant (koopman@P: the "
            "Koopman LTV-MPC identified on plant P; bicycle@P: the kinematic-bicycle NMPC identified on P)."
            + (f" Failed (lost the car or mostly fell back): {', '.join(failed)}." if failed else "")
            + (f" Diverged, not drawn: {', '.join(diverged)}." if diverged else ""),
        )


def _tracked(path: Path) -> Compared:
    """A tracking run's true path and the reference at its true times, from the cell's ``.parquet``."""
    frame = pd.read_parquet(path)
    true = "true_" if "true_x" in frame else ""
    columns = frame[[f"{true}t", f"{true}x", f"{true}y", "ref_x", "ref_y"]].to_numpy()
    return Compared(columns[:, 0], columns[:, 1:3], columns[:, 3:5])


def matrix_markdown(
    rows: Sequence[Mapping[str, Any]],
    *,
    controllers: Sequence[str],
    plants: Sequence[str],
    references: Sequence[tuple[str, str]],
) -> str:
    """The matrix as Markdown tables: position and heading MSE over all references, position MSE per maneuver,
    the actuator effort over all references, and the cells with failures, lost cars or solver fallbacks."""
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
    lines += [
        "Actuator effort, mean over all references (of the runs that did not fail; `testbed.control.effort`):",
        "",
        "| controller | plant | " + " | ".join(EFFORT_HEADERS) + " |",
        "|---|---|" + "---|" * len(EFFORT_HEADERS),
        *(f"| {c} | {p} | {effort_cells(by_key[(c, p, ALL)])} |" for c in controllers for p in plants),
        "",
    ]
    notes = [
        f"- {r['controller']} on {r['plant']}: {r['failed']} of {r['n_references']} failed ({r['lost']} lost the car, "
        f"> {LOST_M} m off), {r['fallbacks']} solver fallback steps in the others"
        for r in rows
        if r["maneuver"] == ALL and (r["failed"] or r["lost"] or r["fallbacks"])
    ]
    lines += ["Failures, lost cars and solver fallbacks:", "", *(notes or ["- none"]), ""]
    return "\n".join(lines)

"""Table 2 as rows that say what they are: the methods tracked, and their scores over references and seeds.

A ``Method`` is a row: a controller and, for the Koopman LMPCs, the model it plans with (dictionary, how the
inputs enter, whether the lift keeps the raw heading) and the frame it plans in. ``METHODS`` are, in order:

- Table 2 proper: the paper's Koopman model with linear inputs (eq. 18) in its linear MPC (eq. 19); ours, the
  same dictionary with the physics-informed input map in an LTV-MPC; the kinematic-bicycle NMPC; and the
  replay of the reference's own inputs, open loop (the trivial baseline: 0 under ``ideal``);
- what each ingredient is worth: the generic bilinear model z+ = A z + B u + sum_i u_i N_i z (inputs times the
  lifted state, no knowledge of the car) and the physics-informed input map on the ``identity``, ``poly`` and
  ``dubins`` dictionaries, each in the same LTV-MPC;
- the paper's method given its best chance: eq. 18-19 with the lift's raw heading dropped (cos and sin only),
  planned in the reference's frame, and re-anchored at the car every step.

``table_rows`` averages each (maneuver, method) over its references x seeds, leaving failed runs out of the
mean (and counting them), with a 95 % bootstrap confidence interval over references and seeds; beside the MSEs,
the same mean of each run's actuator effort (``testbed.control.effort``: the replay's is that of the reference's
own inputs, as it plays them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from testbed.control.effort import EFFORT_KEYS
from testbed.studies.common import TRACKED

PAPER_TABLE2 = {
    ("skidpad", "koopman"): (1.7e-4, 1.9e-3, 1.09e-6),
    ("skidpad", "bicycle"): (4.9e-4, 2.8e-4, 0.08),
    ("slalom", "koopman"): (1.8e-5, 5.8e-5, 3.4e-5),
    ("slalom", "bicycle"): (1.4e-4, 0.010, 0.0015),
    ("eight", "koopman"): (0.0024, 0.0093, 0.039),
    ("eight", "bicycle"): (1e-4, 9.0e-4, 1e-4),
}
"""Table 2 of the paper: (x-MSE m², y-MSE m², theta-MSE rad²) per (maneuver, Koopman MPC or NMPC). Their plant
(AutoDRIVE), noise and rate differ from ours; they stand beside the rows they correspond to, in brackets."""
GROUPS = ("Table 2", "What each ingredient is worth", "The paper's method, given its best chance")
BOOTSTRAP = 2000
"""Bootstrap resamples of a cell's confidence interval."""
METRICS = ("x_mse", "y_mse", "theta_mse", "v_mse", "pos_mse")
"""The averaged scores: Table 2's MSEs and the position MSE x + y (m²)."""
EFFORT_HEADERS = ("steer step RMS [rad]", "steer rate RMS [rad/s]", "at slew limit", "drive step RMS")
"""The Markdown headers of ``EFFORT_KEYS``."""


@dataclasses.dataclass(frozen=True)
class Method:
    """A row of the tables.

    Attributes:
        key: its name in files and JSON (``tracking/<key>/``).
        label: what it is, in words.
        group: the table it is in (``GROUPS``).
        controller: ``koopman`` (LTV-MPC), ``koopman-linear`` (linear MPC), ``bicycle`` (NMPC) or ``replay``.
        lifting: the Koopman model's dictionary. inputs: how its inputs enter. raw_theta: whether its lift keeps
            the raw heading.
        frame: the frame the LMPC plans in (``LMPCSettings.frame``).
        paper: the paper's row it corresponds to (``koopman`` or ``bicycle``), or None.
    """

    key: str
    label: str
    group: str
    controller: str
    lifting: str | None = None
    inputs: str | None = None
    raw_theta: bool = True
    frame: str = "world"
    paper: str | None = None

    @property
    def model(self) -> str | None:
        """The model file's stem (``models/<model>.npz``), shared by the methods that plan with one model."""
        if self.lifting is None:
            return None
        return f"{self.lifting}-{self.inputs}" + ("" if self.raw_theta else "-sincos")


METHODS = (
    Method(
        "koopman-linear",
        "Koopman, linear inputs (eq. 18) + linear MPC (eq. 19)",
        GROUPS[0],
        "koopman-linear",
        "lie",
        "linear",
        paper="koopman",
    ),
    Method(
        "koopman",
        "Koopman, physics-informed input map + LTV-MPC (one SQP iteration)",
        GROUPS[0],
        "koopman",
        "lie",
        "bilinear",
        paper="koopman",
    ),
    Method("bicycle", "kinematic bicycle + NMPC", GROUPS[0], "bicycle", paper="bicycle"),
    Method("replay", "replay of the reference's inputs, open loop", GROUPS[0], "replay"),
    Method(
        "generic-bilinear",
        "Koopman (lie), generic bilinear z⁺ = Az + Bu + Σ uᵢNᵢz + LTV-MPC",
        GROUPS[1],
        "koopman",
        "lie",
        "generic",
    ),
    Method(
        "map-identity",
        "identity dictionary, physics-informed map + LTV-MPC",
        GROUPS[1],
        "koopman",
        "identity",
        "bilinear",
    ),
    Method("map-poly", "poly dictionary, physics-informed map + LTV-MPC", GROUPS[1], "koopman", "poly", "bilinear"),
    Method(
        "map-dubins", "dubins dictionary, physics-informed map + LTV-MPC", GROUPS[1], "koopman", "dubins", "bilinear"
    ),
    Method(
        "linear-sincos",
        "eq. 18–19, lift without raw θ (cos/sin only)",
        GROUPS[2],
        "koopman-linear",
        "lie",
        "linear",
        raw_theta=False,
    ),
    Method(
        "linear-reference-frame",
        "eq. 18–19, planned in the reference's frame",
        GROUPS[2],
        "koopman-linear",
        "lie",
        "linear",
        frame="reference",
    ),
    Method(
        "linear-car-frame",
        "eq. 18–19, θ re-anchored at the car every step",
        GROUPS[2],
        "koopman-linear",
        "lie",
        "linear",
        frame="car",
    ),
)
"""Every row, in table order (module docstring)."""
METHOD = {m.key: m for m in METHODS}


def bootstrap_ci(values: np.ndarray, *, seed: int = 0, resamples: int = BOOTSTRAP) -> tuple[float, float] | None:
    """95 % percentile interval of the mean of ``values`` (references x seeds, NaN where a run failed), resampling
    references and seeds with replacement (seeded); None when no run is finite.

    Each resample draws references and, independently, seeds, and averages the finite runs of the drawn
    sub-grid (a draw with none is skipped). With one reference and one seed the interval is the value itself.
    """
    values = np.asarray(values, dtype=float)
    if values.ndim != 2 or not np.isfinite(values).any():
        return None
    n_ref, n_seed = values.shape
    rng = np.random.default_rng([seed, n_ref, n_seed])
    rows = rng.integers(0, n_ref, (resamples, n_ref))
    cols = rng.integers(0, n_seed, (resamples, n_seed))
    means = np.empty(resamples)
    for b in range(resamples):
        grid = values[np.ix_(rows[b], cols[b])]
        finite = np.isfinite(grid)
        means[b] = grid[finite].mean() if finite.any() else np.nan
    means = means[np.isfinite(means)]
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


def table_rows(
    results: Mapping[tuple[str, str], Sequence[dict[str, Any]]],
    *,
    methods: Sequence[Method] = METHODS,
    realism: str = "ideal",
    seeds: Sequence[int] = (0,),
    split: str = "condition",
) -> list[dict[str, Any]]:
    """One row per (maneuver, method) with runs: the mean of each MSE over the runs that did not fail, its 95 %
    bootstrap CI (``*_ci95``, [low, high]; None if every run failed), the mean of each effort metric
    (``EFFORT_KEYS``) over the same runs (None if every run failed), the counts and the paper's numbers.

    Args:
        results: (maneuver, method key) -> the metrics (``ClosedLoopResult.metrics()`` plus ``reference`` and
            ``seed``) of each of its runs.
        methods: the rows, in order.
        realism: the profile's name. seeds: the seeds tracked. split: how the references were held out.
    """
    rows = []
    for maneuver in TRACKED:
        for method in methods:
            runs = results.get((maneuver, method.key), [])
            if not runs:
                continue
            references = sorted({r["reference"] for r in runs})
            seed_list = sorted({r["seed"] for r in runs})
            grid = {key: np.full((len(references), len(seed_list)), np.nan) for key in METRICS}
            runs = [r | {"pos_mse": None if r["failed"] else r["x_mse"] + r["y_mse"]} for r in runs]
            for r in runs:
                i, j = references.index(r["reference"]), seed_list.index(r["seed"])
                for key in METRICS:
                    grid[key][i, j] = np.nan if r["failed"] else r[key]
            scored = [r for r in runs if not r["failed"]]
            row: dict[str, Any] = {"maneuver": maneuver, "method": method.key, "label": method.label}
            row |= {"group": method.group, "controller": method.controller}
            for key in METRICS:
                row[key] = float(np.mean([r[key] for r in scored])) if scored else None
                row[f"{key}_ci95"] = bootstrap_ci(grid[key]) if key != "v_mse" else None
            row |= {key: mean_of(scored, key) for key in EFFORT_KEYS}
            paper = PAPER_TABLE2.get((maneuver, method.paper)) if method.paper else None
            row |= {
                "n_references": len(references),
                "n_seeds": len(seed_list),
                "n_runs": len(runs),
                "n_failed": len(runs) - len(scored),
                "failures": [f"{r['reference']} seed {r['seed']}: {r['failure']}" for r in runs if r["failed"]],
                "fallbacks": int(sum(r["failures"] for r in runs)),
                "references": references,
                "realism": realism,
                "seeds": list(seeds),
                "split": split,
                "solve_ms_median": float(np.median([r["solve_ms"]["median"] for r in runs])),
                "controller_settings": runs[0].get("controller_settings"),
                "paper_x_mse": paper[0] if paper else None,
                "paper_y_mse": paper[1] if paper else None,
                "paper_theta_mse": paper[2] if paper else None,
            }
            rows.append(row)
    return rows


def mean_of(runs: Sequence[Mapping[str, Any]], key: str) -> float | None:
    """The mean of ``key`` over ``runs`` that have it (not None), or None where none has."""
    values = [r[key] for r in runs if r.get(key) is not None]
    return float(np.mean(values)) if values else None


def effort_cells(row: Mapping[str, Any]) -> str:
    """A row's effort (``EFFORT_KEYS``) as Markdown cells ``a | b | c | d`` ("-" where it has none)."""
    formats = ("{:.3g}", "{:.3g}", "{:.1%}", "{:.3g}")
    return " | ".join(
        "-" if row.get(k) is None else f.format(row[k]) for k, f in zip(EFFORT_KEYS, formats, strict=True)
    )


def _cell(row: Mapping[str, Any], key: str) -> str:
    value, ci = row[key], row.get(f"{key}_ci95")
    if value is None:
        return "failed"
    text = f"{value:.2e}"
    if ci is not None and row["n_runs"] - row["n_failed"] > 1:
        text += f" [{ci[0]:.1e}, {ci[1]:.1e}]"
    return text


def _runs(row: Mapping[str, Any]) -> str:
    text = f"{row['n_references']}×{row['n_seeds']}"
    return text + (f" ({row['n_failed']} failed)" if row["n_failed"] else "")


def table2_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The tables as Markdown: Table 2 (x, y and θ MSE with CIs, the paper's in brackets), then the ingredients
    and the paper's variants (position MSE x + y and θ-MSE with CIs), each row with its actuator effort; runs =
    references × seeds."""
    lines: list[str] = []
    main = [r for r in rows if r["group"] == GROUPS[0]]
    if main:
        lines += [
            f"**{GROUPS[0]}** (mean over references × seeds [95 % CI]; in brackets the paper's number, measured on "
            "AutoDRIVE: another plant, noise and rate):",
            "",
            "| maneuver | method | x-MSE [m²] | y-MSE [m²] | θ-MSE [rad²] | runs | fallbacks | median step [ms] | "
            + " | ".join(EFFORT_HEADERS)
            + " |",
            "|---|---|---|---|---|---|---|---|" + "---|" * len(EFFORT_HEADERS),
        ]
        for r in main:

            def paper(key: str, r: Mapping[str, Any] = r) -> str:
                return f" ({r[f'paper_{key}']:.2g})" if r.get(f"paper_{key}") is not None else ""

            lines.append(
                f"| {r['maneuver']} | {r['label']} | {_cell(r, 'x_mse')}{paper('x_mse')} | "
                f"{_cell(r, 'y_mse')}{paper('y_mse')} | {_cell(r, 'theta_mse')}{paper('theta_mse')} | {_runs(r)} | "
                f"{r['fallbacks']} | {r['solve_ms_median']:.2f} | {effort_cells(r)} |"
            )
        replay = [r for r in main if r["method"] == "replay"]
        if replay and all(r["x_mse"] == r["y_mse"] == r["theta_mse"] == 0.0 for r in replay):
            lines += [
                "",
                "The replay row is exactly 0: the reference's own inputs, played open loop, reproduce it. Each "
                "reference is a feasible run of this deterministic plant, so the table measures how close a "
                "controller gets to a path its plant can drive exactly.",
            ]
        elif replay:
            lines += [
                "",
                "The replay row is what the reference's own inputs score when played open loop on this loop "
                "(its jitter, latency and noise): what feedback has to beat.",
            ]
    for group in GROUPS[1:]:
        mine = [r for r in rows if r["group"] == group]
        if not mine:
            continue
        lines += ["", f"**{group}** (mean [95 % CI]):", ""]
        lines += [
            "| maneuver | method | position MSE x + y [m²] | θ-MSE [rad²] | runs | fallbacks | "
            + " | ".join(EFFORT_HEADERS)
            + " |",
            "|---|---|---|---|---|---|" + "---|" * len(EFFORT_HEADERS),
        ]
        for r in mine:
            lines.append(
                f"| {r['maneuver']} | {r['label']} | {_cell(r, 'pos_mse')} | {_cell(r, 'theta_mse')} | "
                f"{_runs(r)} | {r['fallbacks']} | {effort_cells(r)} |"
            )
    return "\n".join(lines) + "\n"


def table2_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows' numbers as CSV (one row per maneuver and method; CI ends as their own columns; the effort last)."""
    flat = []
    for r in rows:
        item = {k: r[k] for k in ("maneuver", "method", "group", *METRICS, "n_references", "n_seeds", "n_failed")}
        for key in ("x_mse", "y_mse", "theta_mse", "pos_mse"):
            ci = r[f"{key}_ci95"] or (None, None)
            item[f"{key}_ci_low"], item[f"{key}_ci_high"] = ci
        item |= {k: r[k] for k in ("fallbacks", "solve_ms_median", "paper_x_mse", "paper_y_mse", "paper_theta_mse")}
        item |= {k: r.get(k) for k in EFFORT_KEYS}
        flat.append(item)
    return pd.DataFrame(flat).to_csv(index=False, lineterminator="\n")

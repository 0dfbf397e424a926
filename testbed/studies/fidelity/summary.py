"""What the fidelity numbers say: findings computed from the open-loop table and the closed-loop matrix.

Each ``Finding`` has a key, the values it rests on and a sentence that states them; ``summarize`` returns the
sentences (``fidelity.md``'s "What the numbers say"). A finding whose numbers are missing is left out; a cell
where some reference failed is compared with nothing (its mean covers fewer references than the others').
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.stats

from testbed.control.closed_loop import LOST_M
from testbed.studies.fidelity.cells import ALL
from testbed.studies.fidelity.open_loop import Divergence


@dataclasses.dataclass(frozen=True)
class Finding:
    """One thing the numbers say.

    Attributes:
        key: what it is about (``open_loop_extremes``, ``own_plant``, ``plant_or_model``, ``off_diagonal``,
            ``reference_model``, ``largest_gap_pos_mse``, ``largest_gap_theta_mse``, ``nmpc``,
            ``nmpc_identification``, ``rank_agreement``, ``failures``).
        values: the numbers and names it rests on.
        text: the sentence that states them.
    """

    key: str
    values: dict[str, Any]
    text: str


def summarize(
    open_loop: Sequence[Divergence],
    rows: Sequence[dict[str, Any]],
    *,
    reference_plant: str,
    spread: dict[str, float] | None = None,
) -> list[str]:
    """The sentences of ``findings`` (same arguments)."""
    return [f.text for f in findings(open_loop, rows, reference_plant=reference_plant, spread=spread)]


def findings(
    open_loop: Sequence[Divergence],
    rows: Sequence[dict[str, Any]],
    *,
    reference_plant: str,
    spread: dict[str, float] | None = None,
) -> list[Finding]:
    """The open loop's extremes; the Koopman models on their own plant, how much the driven plant matters, the
    loss of a model identified elsewhere against the driven plant's own model, the reference plant's model on
    and off its plant; the largest sim-to-sim gaps; the NMPC against the Koopman models; whether open-loop
    divergence and closed-loop loss rank the plants alike; failures.

    Args:
        open_loop: each plant's divergence from ``reference_plant``.
        rows: the closed-loop matrix (``testbed.studies.fidelity.cells.matrix_rows``).
        reference_plant: the plant the references (and the NMPC's identification) come from.
        spread: plant -> largest relative difference of its identified tau -> v map from the reference plant's.
    """
    overall = {(r["controller"], r["plant"]): r for r in rows if r["maneuver"] == ALL}
    plants = list(dict.fromkeys(r["plant"] for r in rows))
    koopman = {r["fit_plant"]: r["controller"] for r in rows if r["controller"].startswith("koopman@")}
    nmpcs = [c for c in dict.fromkeys(r["controller"] for r in rows) if c.startswith("bicycle@")]

    def value(controller: str, plant: str, key: str = "pos_mse") -> float | None:
        """A cell's mean, None where a reference failed (its mean covers fewer references: not comparable)."""
        row = overall.get((controller, plant), {})
        return None if row.get("failed") else row.get(key)

    found: list[Finding] = []

    def say(key: str, text: str, **values: Any) -> None:
        found.append(Finding(key, values, text))

    others = [d for d in open_loop if d.plant != reference_plant and math.isfinite(d.pos_error_end_m)]
    if others:
        far, near = max(others, key=_end), min(others, key=_end)
        say(
            "open_loop_extremes",
            f"Open loop, the same inputs take {far.plant} furthest from {reference_plant} "
            f"({far.pos_error_end_m * 1e3:.0f} mm by the end of a run, mean over runs)"
            + (f" and {near.plant} the least ({near.pos_error_end_m * 1e3:.1f} mm)." if near is not far else "."),
            furthest=far.plant,
            furthest_m=far.pos_error_end_m,
            nearest=near.plant,
            nearest_m=near.pos_error_end_m,
        )
    own = {p: v for p in koopman if p in plants and (v := value(koopman[p], p)) is not None and v > 0}
    if own:
        best, worst = min(own, key=own.__getitem__), max(own, key=own.__getitem__)
        say(
            "own_plant",
            f"On the plant it was identified on, each Koopman model tracks to a position MSE of "
            f"{own[best]:.1e} ({best}) to {own[worst]:.1e} m² ({worst}), {_rms_mm(own[best])} to "
            f"{_rms_mm(own[worst])} mm RMS.",
            best=best,
            best_mse=own[best],
            worst=worst,
            worst_mse=own[worst],
        )
    # Against the driven plant's own model (the column's diagonal): the plants differ in how hard they are to
    # track, so a ratio to the row's diagonal would mostly measure the plant, not the model.
    columns = {q: {p: v for p in koopman if (v := value(koopman[p], q)) is not None} for q in own}
    if len(columns) > 1 and all(len(c) > 1 for c in columns.values()):
        best_on = {q: min(c.values()) for q, c in columns.items()}
        spreads = [max(c.values()) / min(c.values()) for c in columns.values()]
        easy, hard = min(best_on, key=best_on.__getitem__), max(best_on, key=best_on.__getitem__)
        plant_ratio, model_ratio = best_on[hard] / best_on[easy], float(np.median(spreads))
        plant_matters = plant_ratio > model_ratio
        lead = (
            "The driven plant matters more than where the model was identified"
            if plant_matters
            else "Where the model was identified matters more than the driven plant"
        )
        say(
            "plant_or_model",
            f"{lead}: the best Koopman model on each plant tracks to "
            f"{best_on[easy]:.1e} m² ({easy}) to {best_on[hard]:.1e} m² ({hard}), {_times(plant_ratio)}, "
            f"while on one plant the Koopman models differ by {_times(model_ratio)} "
            f"(median over the plants; at most {_times(max(spreads))}).",
            plant_matters_more=plant_matters,
            easiest=easy,
            hardest=hard,
            plant_ratio=plant_ratio,
            model_ratio=model_ratio,
            model_ratio_max=max(spreads),
        )
    off = [(v / own[q], p, q) for q in own for p, v in columns[q].items() if p != q]
    if off:
        ratios = [r for r, _, _ in off]
        say(
            "off_diagonal",
            f"Against the driven plant's own model, a Koopman model identified on another plant tracks to "
            f"{_times(float(np.median(ratios)))} its position MSE (median over the {len(off)} off-diagonal cells; "
            f"{_times(min(ratios))} to {_times(max(ratios))}).",
            cells=len(off),
            median_ratio=float(np.median(ratios)),
            min_ratio=min(ratios),
            max_ratio=max(ratios),
        )
    mine = {q: v for q in plants if q != reference_plant and (v := value(koopman.get(reference_plant, ""), q))}
    if mine and reference_plant in own:
        base, low, high = own[reference_plant], min(mine.values()), max(mine.values())
        where = f"{low:.1e} m² on {next(iter(mine))}" if len(mine) == 1 else f"{low:.1e} to {high:.1e} m² on the others"
        times = _times(low / base) if len(mine) == 1 else f"{_times(low / base)} to {_times(high / base)}"
        against = {q: v / own[q] for q, v in mine.items() if q in own}
        span = ", ".join(f"{_times(r)} on {q}" for q, r in against.items())
        say(
            "reference_model",
            f"koopman@{reference_plant} tracks to {base:.1e} m² on {reference_plant} and to {where} ({times} its "
            f"value on {reference_plant}); against each plant's own model that is {span}.",
            on_own=base,
            on_others=mine,
            against_own_models=against,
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
            say(
                f"largest_gap_{key}",
                f"The largest sim-to-sim gap in {label}: koopman@{p} driving {q} tracks to {v:.1e} {unit}, "
                f"{_times(r)} the {base:.1e} {unit} of {q}'s own model.",
                model_of=p,
                driving=q,
                value=v,
                own_model_value=base,
                ratio=r,
            )
    for nmpc in nmpcs:
        mpc = {q: v for q in plants if (v := value(nmpc, q)) is not None}
        if not mpc:
            continue
        beaten = [q for q in mpc if q in own and mpc[q] < own[q]]
        compared = [q for q in mpc if q in own]
        say(
            "nmpc",
            f"The bicycle NMPC ({nmpc}) tracks to {min(mpc.values()):.1e} to {max(mpc.values()):.1e} m²; it beats the "
            f"driven plant's own Koopman model on {len(beaten)} of {len(compared)} plants"
            + (f" ({', '.join(beaten)})." if beaten else "."),
            controller=nmpc,
            low=min(mpc.values()),
            high=max(mpc.values()),
            beats_own_koopman_on=beaten,
            compared=compared,
        )
    if spread and (rest := {p: s for p, s in spread.items() if p != reference_plant}):
        p = max(rest, key=rest.__getitem__)
        say(
            "nmpc_identification",
            f"The NMPC is identified once, on {reference_plant}'s training straight runs: the tau -> v maps "
            f"identified on the other plants differ from it by at most {rest[p] * 100:.2g} % ({p}).",
            largest_spread=rest[p],
            plant=p,
        )
    if reference_plant in koopman:
        model = koopman[reference_plant]
        common = [d for d in others if value(model, d.plant) is not None]
        if len(common) >= 3:
            loss = [value(model, d.plant) for d in common]
            rho = float(scipy.stats.spearmanr([d.pos_error_end_m for d in common], loss).statistic)
            verdict = "agree" if rho >= 0.7 else "partly agree" if rho >= 0.3 else "do not agree"
            drift = max(common, key=_end)
            lost_most = common[int(np.argmax(loss))]
            say(
                "rank_agreement",
                f"Open-loop divergence and closed-loop loss {verdict} on how the {len(common)} other plants rank "
                f"(Spearman rho = {rho:.2f} between the end position error and {model}'s position MSE): the plant "
                f"that drifts furthest open loop ({drift.plant}, {drift.pos_error_end_m * 1e3:.0f} mm) is "
                f"{'also' if drift is lost_most else 'not'} where the loop loses most ({lost_most.plant}); there "
                f"feedback holds the error to {_rms_mm(value(model, drift.plant))} mm RMS.",
                rho=rho,
                plants=len(common),
                drifts_furthest=drift.plant,
                loses_most=lost_most.plant,
            )
    every = list(overall.values())
    failed, lost = sum(r["failed"] for r in every), sum(r["lost"] for r in every)
    runs = sum(r["n_references"] for r in every)
    if failed or lost:
        bad = [f"{r['controller']} on {r['plant']}" for r in every if r["failed"] or r["lost"]]
        say(
            "failures",
            f"{failed} of {runs} tracking runs failed, counted and not scored ({lost} of them lost the car, more "
            f"than {LOST_M} m off the reference): {', '.join(bad)}.",
            runs=runs,
            failed=failed,
            lost=lost,
            where=bad,
        )
    elif every:
        largest = max(r["max_pos_error_m"] for r in every if r["max_pos_error_m"] is not None)
        fallbacks = sum(r["fallbacks"] for r in every)
        say(
            "failures",
            f"None of the {runs} tracking runs failed or lost the car (the largest distance from a reference was "
            f"{largest * 1e3:.1f} mm); {fallbacks} steps in all fell back to the previous plan.",
            runs=runs,
            failed=0,
            lost=0,
            where=[],
            largest_distance_m=largest,
            fallbacks=fallbacks,
        )
    return found


def _end(d: Divergence) -> float:
    return d.pos_error_end_m


def _rms_mm(mse: float | None) -> str:
    return "-" if mse is None else f"{math.sqrt(mse) * 1e3:.2g}"


def _times(ratio: float) -> str:
    return f"×{ratio:.0f}" if ratio >= 10 else f"×{ratio:.2g}"

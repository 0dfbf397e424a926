"""``regime.md``: the regime map's summary, every sentence generated from the cells of ``regime.json``.

The task, the trivial baseline and the spread are stated first; then, per maneuver, a table of (mu, speed)
with each controller's position MSE (lost runs counted apart); how each controller was tuned (budget, references,
objective) and what it chose; and the answers to the paper's question: where
the Koopman LTV-MPC beats the kinematic NMPC, where the dynamic NMPC is best, and where every controller loses
the car; then every cell's actuator effort (the runs that kept the car), and the dynamic bicycle of each floor.
"""

from __future__ import annotations

from typing import Any

from testbed.studies.table2 import EFFORT_HEADERS, effort_cells

CONTROLLERS = ("koopman", "koopman-lateral", "bicycle", "dynamic-bicycle")
"""The map's controllers: the LTV-MPC on the paper's Koopman model (``lie``, bilinear inputs, planning in the
world frame), the LTV-MPC on the Koopman model at speed (the same dictionary with the lateral features
omega, vy, vy cos(theta), vy sin(theta), planning in the car's frame), the kinematic-bicycle NMPC (the paper's
baseline) and the dynamic-bicycle NMPC."""
LABELS = {
    "koopman": "Koopman LTV-MPC",
    "koopman-lateral": "Koopman LTV-MPC, lateral",
    "bicycle": "kinematic NMPC",
    "dynamic-bicycle": "dynamic NMPC",
}


def _fmt(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "-"
    if cell["pos_mse"] is None:
        return f"lost {cell['n_runs']}/{cell['n_runs']}"
    text = f"{cell['pos_mse']:.2e}"
    lost = round(cell["lost_fraction"] * cell["n_runs"])
    return text + (f" (lost {lost}/{cell['n_runs']})" if lost else "")


def _ok(cell: dict[str, Any] | None) -> bool:
    return cell is not None and cell["pos_mse"] is not None and cell["lost_fraction"] == 0


def summarize(report: dict[str, Any]) -> str:
    """The markdown summary of a regime report (module docstring)."""
    cells = {(c["mu"], c["speed_mps"], c["maneuver"], c["controller"]): c for c in report["cells"]}
    controllers = report["controllers"]
    mus, speeds = report["mus"], report["speeds_mps"]
    maneuvers = sorted({c["maneuver"] for c in report["cells"]})
    n_refs = {(c["mu"], c["speed_mps"], c["maneuver"]): len(c["references"]) for c in report["cells"]}
    lines = [
        f"# Regime map: {report['plant']} under `{report['realism']}`",
        "",
        "Task: track held-out runs of the fast car (skidpads and slaloms at the map's speeds, steering amplitude "
        f"{report.get('steer_rad', 0.15):g} rad, both directions, driven by the scripted driver on the same floor) "
        "from their first state, with each controller's model fitted or identified on that floor's runs at other "
        "speeds, and one setting per controller for the whole map ("
        + ("tuned on training runs" if (report.get("tune") or {}).get("budget") else "as given, untuned")
        + ", see Tuning). Score: position MSE "
        "(m^2) of the runs that kept the car; a run is lost (failed: counted, never scored) when the car was ever "
        f"more than {report['lost_m']} m from the reference, most steps fell back, or the plant diverged. "
        f"{max(n_refs.values()) if n_refs else 0} reference(s) per cell x {report['seeds']} seed(s); "
        "`pos_mse_ci95` in regime.json is the bootstrap interval over them. Trivial baselines: replaying the "
        "reference's recorded inputs scores 0 under `ideal` (the plant is deterministic), holding still loses "
        "every moving reference.",
        "",
    ]
    for maneuver in maneuvers:
        lines += [
            f"## {maneuver}",
            "",
            "| mu | speed m/s | " + " | ".join(LABELS.get(c, c) for c in controllers) + " |",
        ]
        lines.append("|---|---|" + "---|" * len(controllers))
        for mu in mus:
            for speed in speeds:
                row = [_fmt(cells.get((mu, speed, maneuver, c))) for c in controllers]
                sliding = max(
                    (
                        cells[(mu, speed, maneuver, c)]["references_sliding"]
                        for c in controllers
                        if (mu, speed, maneuver, c) in cells
                    ),
                    default=0,
                )
                mark = " *" if sliding else ""
                lines.append(f"| {mu:g} | {speed:g}{mark} | " + " | ".join(row) + " |")
        lines += ["", "\\* a reference there slid beyond 0.3 rad of sideslip: its own car was past the grip.", ""]
    lines += _tuning(report)
    lines += ["## Answers", ""]
    lines += _answers(cells, mus, speeds, maneuvers, controllers)
    lines += ["", "## Actuator effort", ""]
    lines += [
        "Mean over each cell's runs that kept the car (`testbed.control.effort`): the steering command's "
        "step-to-step change, the true steering angle's rate, the share of steps at the servo's slew limit, and "
        "the drive input's (throttle) step-to-step change.",
        "",
        "| maneuver | mu | speed m/s | controller | " + " | ".join(EFFORT_HEADERS) + " |",
        "|---|---|---|---|" + "---|" * len(EFFORT_HEADERS),
    ]
    for maneuver in maneuvers:
        for mu in mus:
            for speed in speeds:
                for c in controllers:
                    cell = cells.get((mu, speed, maneuver, c))
                    if cell is not None:
                        lines.append(f"| {maneuver} | {mu:g} | {speed:g} | {LABELS.get(c, c)} | {effort_cells(cell)} |")
    lines += ["", "## The dynamic bicycle identified on each floor", ""]
    lines += [
        "Fitted to that floor's training runs (`identify_dynamic_bicycle`): the Fiala tire's cornering stiffness "
        "C = C_0 + C_1 |v_x| per axle (the speed term C_1 only where it lowers the axle's residual by more than "
        "10 %; a tire's stiffness does not grow with speed), mu from the undriven front axle's force plateau, the "
        "fit's residual RMS.",
        "",
        "| mu (floor) | C_0 front N/rad | C_0 rear | C_1 front N/rad per m/s | C_1 rear | mu fitted | RMS front N | "
        "RMS rear N | samples |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mu, model in report.get("models", {}).items():
        car, fit = model["dynamic_bicycle"], model["tire_fit"]
        lines.append(
            f"| {mu} | {car['front_stiffness_nprad']:.1f} | {car['rear_stiffness_nprad']:.1f} | "
            f"{car['front_stiffness_per_mps']:.0f} | {car['rear_stiffness_per_mps']:.0f} | {car['tire_mu']:.3f} | "
            f"{fit['rms_front_n']:.2f} | {fit['rms_rear_n']:.2f} | {fit['samples']} |"
        )
    return "\n".join(lines) + "\n"


def _tuning(report: dict[str, Any]) -> list[str]:
    """How each controller was tuned (budget, references, objective) and what it chose, or that it ran untuned."""
    tune, tuning = report.get("tune") or {}, report.get("tuning") or {}
    lines = ["## Tuning", ""]
    searches = {m: t["search"] for m, t in tuning.items() if t.get("search")}
    if not tune.get("budget") or not searches:
        lines += [
            "Off (`--no-tune`): each controller ran its settings as given (`--controller-settings`, "
            "`--controller-set` over the defaults, the delay the profile puts in the loop compensated; each Koopman "
            "method plans in its own frame).",
            "",
            "| controller | q_xy | q_theta | q_v | rate drive | rate steer | horizon | estimator |",
            "|---|---|---|---|---|---|---|---|",
        ]
        return (
            lines
            + [
                f"| {LABELS.get(m, m)} | {_settings_cells(t['settings'])} | {t.get('estimator', '-')} |"
                for m, t in tuning.items()
            ]
            + [""]
        )
    objective = next(iter(searches.values()))["objective"]
    runs = sum(len(refs) for refs in tune["references"].values())
    lines += [
        "Each controller's weights on the x, y, heading and speed errors (`q`, x and y sharing one), its input-rate "
        "weights (the LTV-MPC's `p`, the NMPCs' `r`) and its horizon were searched with Optuna's TPE sampler "
        f"(`testbed.tuning`), {tune['budget']} trials per controller, the first its settings as given, under "
        f"`{report['realism']}`, on {runs} training runs: the skidpads and slaloms at "
        f"{', '.join(f'{v:g}' for v in tune['speeds_mps'])} m/s (training speeds, never a map speed) with the map's "
        f"steering amplitude on mu {', '.join(f'{m:g}' for m in tune['mus'])}, each floor's runs with the models "
        "fitted on that floor. Objective: the mean over those runs of pos_mse + "
        f"{objective['effort_weight']:g} x (steer_step_rms^2 + drive_step_rms^2) + min("
        f"{objective.get('limit_penalty', 0):g} x (over(steer_step_rms, {objective.get('steer_step_limit', 0):g})^2 + "
        f"over(drive_step_rms, {objective.get('drive_step_limit', 0):g})^2), {objective.get('penalty_cap', 'inf')}), "
        "over(x, limit) = max(0, x / limit - 1) "
        f"(objective v{objective.get('version', 1)}), a run that lost the car scoring "
        f"{objective['failed_score']:g} m^2. The best trial's settings serve the whole map (every field in "
        "regime.json `tuning`; the studies in `tuning/studies.db`, each choice as `tuning/<controller>.toml`).",
        "",
        "| controller | objective as given | best (trial) | lost runs as given -> best | q_xy | q_theta | q_v | "
        "rate drive | rate steer | horizon | estimator |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method, t in tuning.items():
        found = t.get("search")
        if found is None:
            continue
        lines.append(
            f"| {LABELS.get(method, method)} | {_number(found['baseline_objective'])} | "
            f"{_number(found['best_objective'])} ({found['best_trial']} of {found['trials']}) | "
            f"{found['baseline_failed_runs']}/{found['runs']} -> {found['best_failed_runs']}/{found['runs']} | "
            f"{_settings_cells(t['settings'])} | {t.get('estimator', '-')} |"
        )
    return [*lines, ""]


def _settings_cells(settings: dict[str, Any]) -> str:
    q = settings["q"]
    rates = settings["p"] if "p" in settings else settings["r"]
    return " | ".join([*(_number(v) for v in (q[0], q[2], q[3], rates[0], rates[1])), str(settings["horizon"])])


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def _answers(cells: dict, mus: list, speeds: list, maneuvers: list, controllers: list) -> list[str]:
    out = []
    grid = [(mu, s, m) for m in maneuvers for mu in mus for s in speeds]

    def where(test) -> str:
        hits = [f"{m} mu={mu:g} {s:g} m/s" for mu, s, m in grid if test(mu, s, m)]
        return ", ".join(hits) if hits else "nowhere"

    def cell(mu, s, m, c):
        return cells.get((mu, s, m, c))

    def better(a: str, b: str):
        def test(mu, s, m) -> bool:
            x, y = cell(mu, s, m, a), cell(mu, s, m, b)
            if not _ok(x):
                return False
            return not _ok(y) or x["pos_mse"] < y["pos_mse"]

        return test

    for koopman in [c for c in controllers if c.startswith("koopman")] if "bicycle" in controllers else []:
        label = LABELS.get(koopman, koopman)
        out.append(
            f"- The {label} beats the kinematic NMPC (keeps the car with a lower MSE, or keeps it where the NMPC "
            f"loses it) at: {where(better(koopman, 'bicycle'))}."
        )
        out.append(f"- The kinematic NMPC beats the {label} at: {where(better('bicycle', koopman))}.")
    if {"koopman", "koopman-lateral"} <= set(controllers):
        out.append(
            "- The lateral Koopman model beats the paper's Koopman model at: "
            f"{where(better('koopman-lateral', 'koopman'))}; the paper's beats it at: "
            f"{where(better('koopman', 'koopman-lateral'))}."
        )
    if "dynamic-bicycle" in controllers:

        def best_dynamic(mu, s, m) -> bool:
            d = cell(mu, s, m, "dynamic-bicycle")
            if not _ok(d):
                return False
            others = [cell(mu, s, m, c) for c in controllers if c != "dynamic-bicycle"]
            return all(not _ok(o) or d["pos_mse"] < o["pos_mse"] for o in others)

        out.append(f"- The dynamic NMPC is the best of all at: {where(best_dynamic)}.")

    def all_lost(mu, s, m) -> bool:
        present = [cell(mu, s, m, c) for c in controllers if cell(mu, s, m, c) is not None]
        return bool(present) and all(c["lost_fraction"] == 1 for c in present)

    out.append(f"- Every controller loses the car at: {where(all_lost)}.")
    if "bicycle" in controllers:
        for m in maneuvers:
            for mu in mus:
                series = [cell(mu, s, m, "bicycle") for s in speeds]
                values = [f"{c['pos_mse']:.1e}" if _ok(c) else "lost" for c in series if c is not None]
                out.append(
                    f"- Kinematic NMPC, {m}, mu={mu:g}, by speed {', '.join(f'{s:g}' for s in speeds)}: "
                    f"{', '.join(values)}."
                )
    return out

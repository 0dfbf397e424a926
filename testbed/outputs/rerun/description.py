"""What the recordings' descriptions say (the markdown of their "about this recording" view).

``describe_run`` writes a run recording's: one paragraph of the run (its id, maneuver or controller and reference,
plant, vehicle, realism profile, scores, and when it lost the car) and one of what each panel of
``testbed.outputs.rerun.layout``'s blueprint shows. ``describe`` writes an overlay recording's
(``testbed.outputs.rerun.overlay``): what its panels show and a table of every path's distances from the reference.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from testbed.car import vehicle
from testbed.control.closed_loop import LOST_M
from testbed.outputs.rerun.layout import TRAIL_STEPS

_SCORES = (  # a closed loop's metrics (ClosedLoopResult.metrics) in its description
    ("x_mse", "x-MSE {:.2e} m²"),
    ("y_mse", "y-MSE {:.2e} m²"),
    ("theta_mse", "theta-MSE {:.2e} rad²"),
    ("max_pos_error_m", "max position error {:.3f} m"),
    ("failures", "{} fallbacks"),
    ("solve_median", "median step time {:.2f} ms"),
)


def describe_run(
    run_id: str,
    facts: Mapping[str, Any],
    *,
    steps: int,
    t_end_s: float,
    closed_loop: bool,
    stopped: bool,
    errors: bool = False,
) -> str:
    """The recording's description (markdown, one paragraph of panels after one of the run): what each panel
    shows, and the run's id, maneuver or controller and reference, plant, vehicle, realism profile and scores
    where ``facts`` (a run's metadata, plus ``metrics`` for a closed loop) has them; with ``errors``, the error
    plots and, where ``facts`` has ``lost_at_s``, when the car was first more than ``LOST_M`` off."""
    realism = facts.get("realism") if isinstance(facts.get("realism"), Mapping) else None
    profile = (realism or {}).get("profile", {}).get("name", "?") if realism else "ideal"
    car = facts.get("vehicle")
    run = [f"**{run_id}**:"]
    if "campaign" in facts:
        run.append(f"campaign `{facts['campaign']}`,")
    if "controller" in facts:
        run.append(f"controller `{facts['controller']}` tracking reference `{facts.get('reference', '?')}`")
        run.append(f"(maneuver {facts.get('maneuver', 'unknown')}),")
    elif "maneuver" in facts:
        params = _pairs(facts.get("params"))
        run.append(f"maneuver `{facts['maneuver']}`" + (f" ({params})," if params else ","))
    variant = _pairs(facts.get("variant"))
    run.append(f"plant `{facts.get('plant', 'unknown')}`" + (f" ({variant})," if variant else ","))
    run.append(f"vehicle {car.get('name', '?') if isinstance(car, Mapping) else vehicle.NIGEL.name},")
    run.append(f"realism `{profile}`" + (f" (seed {realism.get('seed')})," if realism else ","))
    run.append(f"{steps} steps over {t_end_s:.2f} s" + (" (stopped early by an error)." if stopped else "."))
    metrics = facts.get("metrics")
    if isinstance(metrics, Mapping):
        numbers = {**metrics, **{f"solve_{k}": v for k, v in (metrics.get("solve_ms") or {}).items()}}
        scores = [
            template.format(numbers[key])
            for key, template in _SCORES
            if isinstance(numbers.get(key), int | float) and not isinstance(numbers.get(key), bool)
        ]
        if scores:
            run.append("Scores (true state): " + ", ".join(scores) + ".")
        if metrics.get("failed"):
            run.append(f"Failed: {metrics.get('failure')}.")
    if isinstance(facts.get("lost_at_s"), float):
        run.append(f"Lost: more than {LOST_M} m from the reference from t = {facts['lost_at_s']:.2f} s.")
    panels = [
        "**map**: the car (blue; arrow: heading) at the time cursor, the path driven up to it (orange)"
        + (", the reference (grey)" if closed_loop else ", the track (grey) if any")
        + (", the measured (magenta) and estimated (green) positions" if realism else "")
    ]
    if closed_loop:
        panels.append(
            "**follow**: around the car in its body frame (forward to the right, left up): the predicted path "
            f"(red), the reference window the controller saw (grey dots), the last {TRAIL_STEPS} steps driven "
            "(orange)" + (", measured and estimated positions" if realism else "")
        )
    if errors:
        panels.append(
            "**errors** (middle column): speed against the reference's, the position error in the reference's frame "
            "(along-track > 0: ahead of it, cross-track > 0: left of it; mm) and the wrapped heading error (mrad), at "
            "the same times; their axes span at least ±5 mm and ±5 mrad"
        )
    panels.append(
        ("**plots**: " if not errors else "**inputs**: ")
        + ("speed, " if not errors else "")
        + "yaw rate, steering angle and command, throttle"
        + (", controller time" if closed_loop else "")
        + " over the whole run; the maps' faint grid is in metres"
    )
    return " ".join(run) + "\n\n" + "; ".join(panels) + "."


def _pairs(values: Any) -> str:
    """``"k1 v1, k2 v2"`` of a mapping ("" for anything else)."""
    return ", ".join(f"{k} {v}" for k, v in values.items()) if isinstance(values, Mapping) else ""


def describe(
    distances: Mapping[str, np.ndarray],
    *,
    t_end_s: float,
    reference_label: str,
    title: str,
    what: str,
    magnified: float = 1.0,
    floor_mm: float,
) -> str:
    """An overlay's description (markdown): a paragraph on what each panel shows (``magnified``: the magnified
    view's factor; ``floor_mm``: the plots' least y span, mm) and the closest and furthest paths, then each path's
    RMS (``rms_after_start``) and largest distance from the reference, mm."""
    panels = panels_of(distances)
    nested = any(panels)
    last = list(dict.fromkeys(name.split("/")[-1] for name in distances))
    rms = {name: rms_after_start(d) for name, d in distances.items()}
    best, worst = min(rms, key=rms.__getitem__), max(rms, key=rms.__getitem__)
    plots = (
        f"one plot per driven plant ({', '.join(panels)}), one line per controller ({', '.join(last)})"
        if nested
        else f"one line per plant ({', '.join(last)})"
    )
    paragraph = (
        f"**{title}** ({t_end_s:.1f} s). {what} **Map**: the {reference_label} in black and each path in its "
        "colour (the plots' legends name them), solid up to the time cursor and faint (grey for the reference) "
        "beyond it, with a dot where it is at the cursor (hover for its name); a faint grid in metres. "
        f"**Deviation ×{magnified:g}**: each path drawn at the {reference_label}'s point plus {magnified:g} times its "
        f"deviation from it at the same time, so that paths on top of each other at true scale come apart. "
        f"**Plots**: each path's distance from the {reference_label} at the same time, mm, {plots}; a y axis spans "
        f"at least {floor_mm:g} mm. Drag the time cursor to replay. Closest: {_named(best)} "
        f"(RMS {rms[best]:.3g} mm over the steps after the start); furthest: {_named(worst)} "
        f"(RMS {rms[worst]:.3g} mm)."
    )
    if nested:
        header = "| RMS (max) [mm] | " + " | ".join(panels) + " |"
        lines = [header, "|---" * (len(panels) + 1) + "|"]
        for name in last:
            cells = [_score(distances.get(f"{panel}/{name}")) for panel in panels]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    else:
        lines = ["| path | RMS [mm] | max [mm] | at the end [mm] |", "|---|---|---|---|"]
        lines += [f"| {n} | {rms[n]:.3g} | {np.max(d):.3g} | {d[-1]:.3g} |" for n, d in distances.items()]
    return paragraph + "\n\n" + "\n".join(lines) + "\n"


def rms_after_start(distance: np.ndarray) -> float:
    """The RMS of a distance series over the steps after the first (the shared start), as the tracking MSEs
    (``ClosedLoopResult.errors``) are; a single step's own value."""
    tail = distance[1:] if len(distance) > 1 else distance
    return float(np.sqrt(np.mean(np.square(tail))))


def panels_of(distances: Mapping[str, np.ndarray]) -> dict[str, list[str]]:
    """panel -> the names in it, in order; a single panel ``""`` when the names do not nest."""
    panels: dict[str, list[str]] = {}
    for name in distances:
        panels.setdefault(name.split("/")[0] if "/" in name else "", []).append(name)
    return panels


def _named(name: str) -> str:
    panel, _, last = name.rpartition("/")
    return f"{last} on {panel}" if panel else name


def _score(distance: np.ndarray | None) -> str:
    """``RMS (max)`` of a distance series, mm; a dash where the path is missing (its run diverged)."""
    if distance is None:
        return "–"
    return f"{rms_after_start(distance):.3g} ({np.max(distance):.3g})"

"""The paper end to end on our plant: campaign -> Koopman fit -> tracking of held-out runs -> Table 2.

Stages, each reused when its output is already there (so an interrupted reproduction resumes):

1. the campaign (``table1``, or ``quick``) into ``OUT/campaign`` (the campaign runner's own resume);
2. the split by run (seeded, stratified by maneuver) and two Koopman EDMDc fits of the derived ``lie``
   dictionary on the training runs: with bilinear inputs (``OUT/models/koopman.npz``, the LMPC then
   linearizes the input map about its previous plan: an LTV-MPC) and with the paper's linear inputs
   (``OUT/models/koopman-linear.npz``, eq. 18 as printed); the kinematic bicycle's tau -> v map and
   speed lag from the training runs' straight runs;
3. tracking: ``references_per_maneuver`` held-out skidpad, slalom and eight runs, each tracked on the
   MuJoCo plant by both Koopman LMPCs and by the bicycle NMPC, ``OUT/tracking/<controller>/<run>.parquet``
   with a ``.json`` of its metrics and an ``.rrd`` recording;
4. Table 2 (mean MSE over the references per maneuver and controller, beside the paper's numbers) as
   ``OUT/table2.json``, ``table2.md``, ``table2.csv``, and the Figure-2-style ``OUT/figure2.png``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.control.closed_loop import check_offset
from testbed.control.registry import CONTROLLERS, controller_settings, make_controller, track
from testbed.data.dataset import load_dataset
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import load_spec
from testbed.errors import ConfigError
from testbed.files import write_text_atomic
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.figures import tracking_figure
from testbed.outputs.recording import recording
from testbed.plants.kinematic import BicycleSettings, identify_bicycle
from testbed.realism.profile import RealismProfile
from testbed.studies.common import TRACKED, fit_or_reuse, held_out_references, tracking_key

PAPER_TABLE2 = {
    ("skidpad", "koopman"): (1.7e-4, 1.9e-3, 1.09e-6),
    ("skidpad", "bicycle"): (4.9e-4, 2.8e-4, 0.08),
    ("slalom", "koopman"): (1.8e-5, 5.8e-5, 3.4e-5),
    ("slalom", "bicycle"): (1.4e-4, 0.010, 0.0015),
    ("eight", "koopman"): (0.0024, 0.0093, 0.039),
    ("eight", "bicycle"): (1e-4, 9.0e-4, 1e-4),
}
for _maneuver in ("skidpad", "slalom", "eight"):
    PAPER_TABLE2[(_maneuver, "koopman-linear")] = PAPER_TABLE2[(_maneuver, "koopman")]
"""Table 2 of the paper: (x-MSE m², y-MSE m², theta-MSE rad²) per (maneuver, controller)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReproduceSettings:
    """What ``reproduce`` does.

    Attributes:
        out: output folder.
        quick: the small ``quick`` campaign and one reference per maneuver (for tests; under 2 minutes).
        lifting: the Koopman model's dictionary (linear inputs: what the linear MPC takes).
        references_per_maneuver: held-out runs tracked per maneuver (>= 1).
        seed: seed of the split.
        workers: campaign worker processes.
        rrd: write a Rerun recording of every tracking run.
        controller_set: ``--controller-set`` pairs (``KEY`` or ``NAME.KEY`` -> value) applied to the
            controllers' settings (``testbed.control.registry.controller_settings``).
        realism: the realism profile of the campaign (what the datasets record) and of the tracking runs.
        start_offset: (forward, leftward, heading) offset of each tracking run's start from its reference's first
            pose, [m, m, rad].
    """

    out: Path = Path("runs/reproduce")
    quick: bool = False
    lifting: str = "lie"
    references_per_maneuver: int = 3
    seed: int = 0
    workers: int = 2
    rrd: bool = True
    controller_set: Mapping[str, str] = dataclasses.field(default_factory=dict)
    realism: RealismProfile = dataclasses.field(default_factory=RealismProfile)
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "controller_set", dict(self.controller_set))
        check_offset(self.start_offset)
        self.controllers()
        if not (isinstance(self.references_per_maneuver, int) and self.references_per_maneuver >= 1):
            raise ConfigError(f"'references_per_maneuver' must be an integer >= 1, got {self.references_per_maneuver}")
        if not (isinstance(self.workers, int) and self.workers >= 1):
            raise ConfigError(f"'workers' must be an integer >= 1, got {self.workers}")

    def controllers(self) -> dict[str, Any]:
        """Each Table 2 controller's settings with ``controller_set`` applied (the delay they compensate from the
        realism profile, unless set)."""
        return controller_settings(self.controller_set, CONTROLLERS, realism=self.realism)


Progress = Callable[[str], None]


def reproduce(settings: ReproduceSettings, *, progress: Progress | None = None) -> dict[str, Any]:
    """Run (or resume) every stage; returns ``{"table2": rows, "outputs": {name: path}}``."""
    say = progress or (lambda message: None)
    out = Path(settings.out)
    campaign_name = "quick" if settings.quick else "table1"
    per_maneuver = 1 if settings.quick else settings.references_per_maneuver

    say(f"[1/4] campaign {campaign_name} -> {out / 'campaign'}")
    spec = load_spec(campaign_name).with_realism(None if settings.realism.is_ideal else settings.realism)
    result = run_campaign(spec, out / "campaign", workers=settings.workers)
    if result.failed:
        raise RuntimeError(f"campaign {campaign_name}: {result.failed} runs failed; see {out / 'campaign'}")
    dataset = load_dataset(out / "campaign")
    train, test = dataset.split(test_fraction=0.2, seed=settings.seed)

    say(f"[2/4] Koopman fits ({settings.lifting}, bilinear and linear inputs) on {len(train)} runs -> {out / 'models'}")
    models = {
        "koopman": fit_or_reuse(out / "models" / "koopman.npz", settings.lifting, "bilinear", train, settings.seed),
        "koopman-linear": fit_or_reuse(
            out / "models" / "koopman-linear.npz", settings.lifting, "linear", train, settings.seed
        ),
    }
    bicycle = identify_bicycle(train)
    controller_config = settings.controllers()

    references = held_out_references(test, per_maneuver)
    say(f"[3/4] tracking {len(references)} held-out references with {' and '.join(CONTROLLERS)}")
    results: dict[tuple[str, str], list[tuple[str, dict]]] = {}
    examples: dict[str, dict[str, pd.DataFrame]] = {}
    for i, reference in enumerate(references):
        maneuver = reference.meta["maneuver"]
        for controller_name in CONTROLLERS:
            path = out / "tracking" / controller_name / f"{reference.run_id}.parquet"
            model = models.get(controller_name)
            config = controller_config[controller_name]
            metrics = _track_or_reuse(path, controller_name, model, bicycle, config, reference, settings)
            results.setdefault((maneuver, controller_name), []).append((reference.run_id, metrics))
            if controller_name not in examples.setdefault(maneuver, {}):  # the first reference of each maneuver
                examples[maneuver][controller_name] = pd.read_parquet(path)
            say(
                f"      {i + 1}/{len(references)} {controller_name:8s} {reference.run_id}: "
                f"x {metrics['x_mse']:.2e} y {metrics['y_mse']:.2e} theta {metrics['theta_mse']:.2e} "
                f"({metrics['failures']} fallbacks, median {metrics['solve_ms']['median']:.2f} ms)"
            )

    say(f"[4/4] Table 2 and Figure 2 -> {out}")
    rows = table2_rows(results, realism=settings.realism.name)
    write_text_atomic(out / "table2.json", json.dumps(rows, indent=1))
    write_text_atomic(out / "table2.md", table2_markdown(rows))
    write_text_atomic(out / "table2.csv", table2_csv(rows))
    figure = tracking_figure(examples, out / "figure2.png")
    return {
        "table2": rows,
        "outputs": {
            "campaign": str(out / "campaign"),
            "models": str(out / "models"),
            "tracking": str(out / "tracking"),
            "table2": str(out / "table2.md"),
            "figure2": str(figure),
        },
    }


def _track_or_reuse(
    path: Path,
    controller_name: str,
    model: KoopmanEDMDc | None,
    bicycle: BicycleSettings,
    config: Any,
    reference: Trajectory,
    settings: ReproduceSettings,
) -> dict[str, Any]:
    """The tracking run's metrics, from ``path``'s ``.json`` if an earlier reproduction wrote it with the
    same inputs (``tracking_key``: controller settings, model, reference, plant and its settings, realism, seed
    and start offset); else tracked anew (and recorded to ``path``'s ``.rrd`` with ``settings.rrd``)."""
    summary = path.with_suffix(".json")
    how = {"realism": settings.realism, "seed": settings.seed, "start_offset": settings.start_offset}
    key = tracking_key(make_controller(controller_name, model, bicycle, config), model, reference, "nigel", **how)
    if summary.exists() and path.exists() and (not settings.rrd or path.with_suffix(".rrd").exists()):
        metrics = json.loads(summary.read_text())
        if metrics.get("key") == key:
            return metrics
    run_id = f"{controller_name}-{reference.run_id}"
    if settings.rrd:
        with recording(path.with_suffix(".rrd"), run_id=run_id, reference_xy=reference.states[:, :2]) as recorder:
            closed = track(controller_name, model, bicycle, reference, settings=config, recorder=recorder, **how)
    else:
        closed = track(controller_name, model, bicycle, reference, settings=config, **how)
    closed.to_parquet(path)
    metrics = {**closed.metrics(), "key": key}
    write_text_atomic(summary, json.dumps(metrics))
    return metrics


def table2_rows(
    results: dict[tuple[str, str], list[tuple[str, dict]]], *, realism: str = "ideal"
) -> list[dict[str, Any]]:
    """Mean MSEs per (maneuver, controller) over the references whose runs did not fail (None if all failed),
    with the paper's numbers beside them, the failed runs, the controller's settings and the profile's name."""
    rows = []
    for maneuver in TRACKED:
        for controller in CONTROLLERS:
            entries = results.get((maneuver, controller), [])
            if not entries:
                continue
            scored = [m for _, m in entries if not m.get("failed")]
            mean = {
                k: float(np.mean([m[k] for m in scored])) if scored else None
                for k in ("x_mse", "y_mse", "theta_mse", "v_mse")
            }
            paper = PAPER_TABLE2[(maneuver, controller)]
            rows.append(
                {
                    "maneuver": maneuver,
                    "controller": controller,
                    **mean,
                    "n_references": len(entries),
                    "n_failed": len(entries) - len(scored),
                    "references": [r for r, _ in entries],
                    "realism": realism,
                    "failures": int(sum(m["failures"] for _, m in entries)),
                    "solve_ms_median": float(np.median([m["solve_ms"]["median"] for _, m in entries])),
                    "controller_settings": entries[0][1].get("controller_settings"),
                    "paper_x_mse": paper[0],
                    "paper_y_mse": paper[1],
                    "paper_theta_mse": paper[2],
                }
            )
    return rows


def table2_markdown(rows: list[dict[str, Any]]) -> str:
    """Table 2 as Markdown: mean MSEs with the paper's numbers in brackets, references, fallbacks, step time."""
    names = {
        "koopman": "Koopman model (bilinear inputs) + LTV-MPC",
        "koopman-linear": "Koopman model (linear inputs, eq. 18) + linear MPC",
        "bicycle": "Kinematic model + NMPC",
    }
    lines = [
        "| maneuver | controller | x-MSE [m²] (paper) | y-MSE [m²] (paper) | θ-MSE [rad²] (paper) | refs | fallbacks |"
        " median step [ms] |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def cell(value: float | None) -> str:
        return "failed" if value is None else f"{value:.2e}"

    for r in rows:
        refs = f"{r['n_references']}" + (f" ({r['n_failed']} failed)" if r.get("n_failed") else "")
        lines.append(
            f"| {r['maneuver']} | {names[r['controller']]} | {cell(r['x_mse'])} ({r['paper_x_mse']:.2g}) | "
            f"{cell(r['y_mse'])} ({r['paper_y_mse']:.2g}) | {cell(r['theta_mse'])} ({r['paper_theta_mse']:.3g}) | "
            f"{refs} | {r['failures']} | {r['solve_ms_median']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def table2_csv(rows: list[dict[str, Any]]) -> str:
    """The rows' numbers as CSV (one row per maneuver and controller)."""
    columns = [
        "maneuver",
        "controller",
        "x_mse",
        "y_mse",
        "theta_mse",
        "v_mse",
        "n_references",
        "failures",
        "solve_ms_median",
        "paper_x_mse",
        "paper_y_mse",
        "paper_theta_mse",
    ]
    return pd.DataFrame(rows, columns=columns).to_csv(index=False, lineterminator="\n")

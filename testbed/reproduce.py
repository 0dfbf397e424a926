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
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.campaign import load_spec, run_campaign
from testbed.closed_loop import ClosedLoopResult, run_closed_loop
from testbed.dataset import Dataset, load_dataset
from testbed.edmd import KoopmanEDMDc
from testbed.errors import ConfigError
from testbed.evaluate import identify_bicycle
from testbed.lifting import make_dictionary
from testbed.plant import make_plant, parse_settings
from testbed.trajectory import Trajectory, write_atomic

TRACKED = ("skidpad", "slalom", "eight")
CONTROLLERS = ("koopman", "koopman-linear", "bicycle")
"""Table 2's controllers: LMPC on the bilinear-input Koopman model, LMPC on the paper's linear-input one,
and the kinematic-bicycle NMPC."""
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
    """

    out: Path = Path("runs/reproduce")
    quick: bool = False
    lifting: str = "lie"
    references_per_maneuver: int = 3
    seed: int = 0
    workers: int = 2
    rrd: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.references_per_maneuver, int) and self.references_per_maneuver >= 1):
            raise ConfigError(f"'references_per_maneuver' must be an integer >= 1, got {self.references_per_maneuver}")
        if not (isinstance(self.workers, int) and self.workers >= 1):
            raise ConfigError(f"'workers' must be an integer >= 1, got {self.workers}")


Progress = Callable[[str], None]


def reproduce(settings: ReproduceSettings, *, progress: Progress | None = None) -> dict[str, Any]:
    """Run (or resume) every stage; returns ``{"table2": rows, "outputs": {name: path}}``."""
    say = progress or (lambda message: None)
    out = Path(settings.out)
    campaign_name = "quick" if settings.quick else "table1"
    per_maneuver = 1 if settings.quick else settings.references_per_maneuver

    say(f"[1/4] campaign {campaign_name} -> {out / 'campaign'}")
    result = run_campaign(load_spec(campaign_name), out / "campaign", workers=settings.workers)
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

    references = held_out_references(test, per_maneuver)
    say(f"[3/4] tracking {len(references)} held-out references with {' and '.join(CONTROLLERS)}")
    results: dict[tuple[str, str], list[tuple[str, dict]]] = {}
    examples: dict[str, dict[str, pd.DataFrame]] = {}
    for i, reference in enumerate(references):
        maneuver = reference.meta["maneuver"]
        for controller_name in CONTROLLERS:
            path = out / "tracking" / controller_name / f"{reference.run_id}.parquet"
            model = models.get(controller_name)
            metrics = _track_or_reuse(path, controller_name, model, bicycle, reference, settings.rrd)
            results.setdefault((maneuver, controller_name), []).append((reference.run_id, metrics))
            if controller_name not in examples.setdefault(maneuver, {}):  # the first reference of each maneuver
                examples[maneuver][controller_name] = pd.read_parquet(path)
            say(
                f"      {i + 1}/{len(references)} {controller_name:8s} {reference.run_id}: "
                f"x {metrics['x_mse']:.2e} y {metrics['y_mse']:.2e} theta {metrics['theta_mse']:.2e} "
                f"({metrics['failures']} fallbacks, median {metrics['solve_ms']['median']:.2f} ms)"
            )

    say(f"[4/4] Table 2 and Figure 2 -> {out}")
    rows = table2_rows(results)
    write_atomic(out / "table2.json", lambda tmp: Path(tmp).write_text(json.dumps(rows, indent=1)))
    write_atomic(out / "table2.md", lambda tmp: Path(tmp).write_text(table2_markdown(rows)))
    write_atomic(out / "table2.csv", lambda tmp: Path(tmp).write_text(table2_csv(rows)))
    from testbed.figures import tracking_figure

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


def fit_or_reuse(path: Path, lifting: str, inputs: str, train: Dataset, seed: int) -> KoopmanEDMDc:
    """The model at ``path`` if it has this dictionary and inputs and was fit on exactly ``train``'s runs;
    else a new fit (ridge by cross-validation, ``seed``), saved to ``path``."""
    if path.exists():
        model = KoopmanEDMDc.load(path)
        same = model.meta()["dictionary"]["name"] == lifting and model.inputs == inputs
        if same and sorted(model.train_runs_) == sorted(train.run_ids):
            return model
    model = KoopmanEDMDc(make_dictionary(lifting), ridge="cv", seed=seed, inputs=inputs).fit(train)
    model.save(path)
    return model


def held_out_references(test: Dataset, per_maneuver: int) -> list[Trajectory]:
    """Up to ``per_maneuver`` runs of each tracked maneuver (``TRACKED``), spread evenly over the run ids.

    Raises:
        ConfigError: a tracked maneuver has no run in ``test``.
    """
    chosen = []
    for maneuver in TRACKED:
        runs = sorted(test.select(maneuvers=maneuver), key=lambda r: r.run_id)
        if not runs:
            raise ConfigError(f"no held-out {maneuver} run to track; the campaign needs more {maneuver} runs")
        picks = np.linspace(0, len(runs) - 1, min(per_maneuver, len(runs))).round().astype(int)
        chosen += [runs[i] for i in sorted(set(picks))]
    return chosen


def make_controller(name: str, model: KoopmanEDMDc | None, bicycle: Any) -> Any:
    """The tracking controller ``name`` ("koopman": LMPC on ``model``; "bicycle": NMPC on ``bicycle``
    settings (``BicycleSettings`` with the identified map)).

    Raises:
        ConfigError: unknown controller, or "koopman" without a model.
    """
    if name in ("koopman", "koopman-linear"):
        if model is None:
            raise ConfigError(f"--controller {name} needs --model MODEL.npz")
        from testbed.mpc import KoopmanLMPC

        return KoopmanLMPC(model)
    if name == "bicycle":
        from testbed.nmpc import BicycleNMPC, NMPCSettings

        return BicycleNMPC(
            NMPCSettings(
                dt=1.0 / bicycle.control_rate_hz,
                wheelbase=bicycle.wheelbase_m,
                speed_map_tau=tuple(bicycle.speed_map_tau),
                speed_map_mps=tuple(bicycle.speed_map_mps),
                speed_lag_s=bicycle.speed_lag_s,
            )
        )
    raise ConfigError(f"unknown controller {name!r}; valid controllers: {', '.join(CONTROLLERS)}")


def _track_or_reuse(
    path: Path, controller_name: str, model: KoopmanEDMDc, bicycle: Any, reference: Trajectory, rrd: bool
) -> dict[str, Any]:
    """The tracking run's metrics, from ``path``'s ``.json`` if an earlier reproduction wrote it with the
    same inputs (``tracking_key``: controller settings, model, reference, plant and its settings); else tracked
    anew."""
    summary = path.with_suffix(".json")
    key = tracking_key(make_controller(controller_name, model, bicycle), model, reference, "nigel")
    if summary.exists() and path.exists() and (not rrd or path.with_suffix(".rrd").exists()):
        metrics = json.loads(summary.read_text())
        if metrics.get("key") == key:
            return metrics
    closed = track(controller_name, model, bicycle, reference, rrd_path=path.with_suffix(".rrd") if rrd else None)
    closed.to_parquet(path)
    metrics = {**closed.metrics(), "key": key}
    write_atomic(summary, lambda tmp: Path(tmp).write_text(json.dumps(metrics)))
    return metrics


def tracking_key(controller: Any, model: KoopmanEDMDc | None, reference: Trajectory, plant: str) -> str:
    """SHA-256 of what a tracking run depends on: ``run_key(controller_key(controller, model), reference,
    plant)``; a stored result with another key is stale."""
    return run_key(controller_key(controller, model), reference, plant)


def controller_key(controller: Any, model: KoopmanEDMDc | None) -> str:
    """SHA-256 of a controller's type and settings and its model's matrices (if any)."""
    digest = hashlib.sha256()
    settings = dataclasses.asdict(controller.settings)
    digest.update(json.dumps([type(controller).__name__, settings], sort_keys=True, default=str).encode())
    if model is not None:
        for array in (model.A_, model.B_, model.C_):
            digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return digest.hexdigest()


def run_key(controller: str, reference: Trajectory, plant: str) -> str:
    """SHA-256 of a ``controller_key``, the plant's name and settings and the reference's samples."""
    digest = hashlib.sha256()
    settings = dataclasses.asdict(parse_settings(plant, {}))
    digest.update(json.dumps([controller, plant, settings], sort_keys=True, default=str).encode())
    for array in (reference.t, reference.states, reference.inputs):
        digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return digest.hexdigest()


def track(
    controller_name: str,
    model: KoopmanEDMDc | None,
    bicycle: Any,
    reference: Trajectory,
    *,
    plant_name: str = "nigel",
    plant_settings: dict[str, Any] | None = None,
    rrd_path: Path | None = None,
) -> ClosedLoopResult:
    """Track ``reference`` with controller ``controller_name`` on a plant; optionally record it."""
    controller = make_controller(controller_name, model, bicycle)
    plant = make_plant(plant_name, plant_settings)
    if rrd_path is None:
        return run_closed_loop(plant, controller, reference)
    from testbed.recording import RunRecorder

    partial = rrd_path.with_name(rrd_path.stem + ".partial.rrd")
    run_id = f"{controller_name}-{reference.run_id}"
    with RunRecorder(partial, run_id=run_id, reference_xy=reference.states[:, :2]) as recorder:
        closed = run_closed_loop(plant, controller, reference, recorder=recorder)
    partial.replace(rrd_path)
    return closed


def table2_rows(results: dict[tuple[str, str], list[tuple[str, dict]]]) -> list[dict[str, Any]]:
    """Mean MSEs per (maneuver, controller) with the paper's numbers beside them."""
    rows = []
    for maneuver in TRACKED:
        for controller in CONTROLLERS:
            entries = results.get((maneuver, controller), [])
            if not entries:
                continue
            mean = {k: float(np.mean([m[k] for _, m in entries])) for k in ("x_mse", "y_mse", "theta_mse", "v_mse")}
            paper = PAPER_TABLE2[(maneuver, controller)]
            rows.append(
                {
                    "maneuver": maneuver,
                    "controller": controller,
                    **mean,
                    "n_references": len(entries),
                    "references": [r for r, _ in entries],
                    "failures": int(sum(m["failures"] for _, m in entries)),
                    "solve_ms_median": float(np.median([m["solve_ms"]["median"] for _, m in entries])),
                    "paper_x_mse": paper[0],
                    "paper_y_mse": paper[1],
                    "paper_theta_mse": paper[2],
                }
            )
    return rows


def table2_markdown(rows: list[dict[str, Any]]) -> str:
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
    for r in rows:
        lines.append(
            f"| {r['maneuver']} | {names[r['controller']]} | {r['x_mse']:.2e} ({r['paper_x_mse']:.2g}) | "
            f"{r['y_mse']:.2e} ({r['paper_y_mse']:.2g}) | {r['theta_mse']:.2e} ({r['paper_theta_mse']:.3g}) | "
            f"{r['n_references']} | {r['failures']} | {r['solve_ms_median']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def table2_csv(rows: list[dict[str, Any]]) -> str:
    keys = (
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
    )
    lines = [",".join(keys)] + [",".join(f"{r[k]}" for k in keys) for r in rows]
    return "\n".join(lines) + "\n"

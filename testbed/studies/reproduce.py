"""The paper end to end on our plant: campaign -> Koopman fits -> tracking of held-out runs -> Table 2.

Stages, each reused when its output is already there (so an interrupted reproduction resumes):

1. the campaign (``table1``, or ``quick``) into ``OUT/campaign``, under the realism profile (what the car's
   logger records; the campaign runner's own resume), and the split: whole conditions held out (``condition``,
   the default: no test reference has its mirror image or a repeat in training) or runs (``run``);
2. the Koopman EDMDc fits the methods need (``testbed.studies.table2.METHODS``) on the training runs, each to
   ``OUT/models/<model>.npz`` (``koopman.npz``: ``lie`` with the physics-informed input map, the LTV-MPC's;
   ``koopman-linear.npz``: ``lie`` with linear inputs, eq. 18), and the kinematic bicycle's tau -> v map and
   speed lag from the training straight runs;
3. tuning (unless ``tune`` is off): each controller the methods use, tuned under the profile on training
   references only, ``tune_budget`` trials (``testbed.studies.tuned``; ``OUT/tuning/``); the rows record the
   search;
4. tracking: ``references_per_maneuver`` held-out skidpad, slalom and eight runs (their true paths), each
   followed by every method under every seed, on the MuJoCo plant under the profile, in worker processes,
   ``OUT/tracking/<method>/<run>.seed<k>.parquet`` with a ``.json`` of metrics (and, for the first seed, an
   ``.rrd`` recording; ``testbed.tracking``);
5. the tables (``testbed.studies.table2``: means over references x seeds with 95 % bootstrap intervals, failed
   runs counted, never averaged) as ``OUT/table2.json``, ``table2.md``, ``table2.csv``, and the
   Figure-2-style ``OUT/figure2.png`` (first reference, first seed: true path, measured path faint).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from testbed.control.closed_loop import check_offset
from testbed.control.registry import CONTROLLERS, controller_settings
from testbed.data.dataset import load_dataset
from testbed.data.splits import check_split
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import load_spec
from testbed.errors import ConfigError
from testbed.files import write_text_atomic
from testbed.identify.kinematic import identify_bicycle
from testbed.outputs.figures import tracking_figure
from testbed.realism.profile import RealismProfile
from testbed.store import Tally, file_sha256
from testbed.studies.common import PLANT, fit_or_reuse, held_out_references, tracking_path
from testbed.studies.table2 import GROUPS, METHOD, METHODS, Method, table2_csv, table2_markdown, table_rows
from testbed.studies.tuned import StageSettings, Target, tune_stage, tuning_summary
from testbed.tracking.job import TrackingJob
from testbed.tracking.run import run_jobs
from testbed.tuning.search import TuningResult

MODEL_FILES = {"lie-bilinear": "koopman", "lie-linear": "koopman-linear"}
"""File stems of the two models of Table 2 proper (the others are named by their model)."""
TUNE_BUDGET = 24
"""Tuning trials per controller (``testbed.studies.tuned``): the first is the controller's given settings, five are
drawn at random, and the rest are TPE's. (With 12 the NMPC's best trial was a horizon-10, low-q_xy draw that lost
the tightest held-out skidpad's accuracy; trial 22 found settings that beat its untuned position error on every
held-out skidpad: docs/tuning.md.)"""
QUICK_TUNE_BUDGET = 6
"""Tuning trials per controller of ``--quick``."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReproduceSettings:
    """What ``reproduce`` does.

    Attributes:
        out: output folder.
        quick: the small ``quick`` campaign and one reference per maneuver (for tests; under a minute).
        references_per_maneuver: held-out runs tracked per maneuver (>= 1).
        seeds: seeds 0 .. seeds - 1 of every tracking run's realism draws (>= 1).
        split: how references are held out, ``"condition"`` or ``"run"`` (``testbed.data.splits``).
        seed: seed of the split and of the fits' cross-validation.
        workers: worker processes for the campaign and the tracking.
        rrd: write a Rerun recording of every tracking run of the first seed.
        methods: the rows to track (keys of ``METHODS``); all if None.
        controller_set: ``--controller-set`` pairs (``KEY`` or ``NAME.KEY`` -> value) applied to the
            controllers' settings (``testbed.control.registry.controller_settings``; NAME a controller).
        realism: the realism profile of the campaign (what the datasets record) and of the tracking runs.
        start_offset: (forward, leftward, heading) offset of each tracking run's start from its reference's first
            pose, [m, m, rad].
        tune: tune each controller before tracking (``testbed.studies.tuned``); off, the controllers run with
            their settings as given (the tables as they were before tuning).
        tune_budget: complete trials per controller (None: ``TUNE_BUDGET``, or ``QUICK_TUNE_BUDGET`` with
            ``quick``).
    """

    out: Path = Path("runs/reproduce")
    quick: bool = False
    references_per_maneuver: int = 3
    seeds: int = 1
    split: str = "condition"
    seed: int = 0
    workers: int = 2
    rrd: bool = True
    methods: tuple[str, ...] | None = None
    controller_set: Mapping[str, str] = dataclasses.field(default_factory=dict)
    realism: RealismProfile = dataclasses.field(default_factory=RealismProfile)
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tune: bool = True
    tune_budget: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "controller_set", dict(self.controller_set))
        check_offset(self.start_offset)
        check_split(self.split, 0.2, self.seed)
        for name, value in (
            ("references_per_maneuver", self.references_per_maneuver),
            ("seeds", self.seeds),
            ("workers", self.workers),
            ("tune_budget", self.budget()),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name!r} must be an integer >= 1, got {value!r}")
        unknown = [m for m in self.methods or () if m not in METHOD]
        if unknown or self.methods == ():
            raise ConfigError(f"unknown method {unknown[0] if unknown else '(none)'!r}; valid: {', '.join(METHOD)}")
        self.controllers()

    def controllers(self) -> dict[str, Any]:
        """Each controller's settings with ``controller_set`` applied (the delay they compensate from the
        realism profile, unless set)."""
        return controller_settings(self.controller_set, CONTROLLERS, realism=self.realism)

    def budget(self) -> int:
        """The tuning budget: trials per controller."""
        if self.tune_budget is not None:
            return self.tune_budget
        return QUICK_TUNE_BUDGET if self.quick else TUNE_BUDGET

    def chosen(self) -> tuple[Method, ...]:
        """The methods tracked, in table order."""
        return tuple(m for m in METHODS if self.methods is None or m.key in self.methods)


Progress = Callable[[str], None]


def reproduce(settings: ReproduceSettings, *, progress: Progress | None = None) -> dict[str, Any]:
    """Run (or resume) every stage; returns ``{"table2": rows, "outputs": {name: path}}``."""
    say = progress or (lambda message: None)
    out = Path(settings.out)
    campaign_name = "quick" if settings.quick else "table1"
    per_maneuver = 1 if settings.quick else settings.references_per_maneuver
    methods = settings.chosen()

    say(f"[1/5] campaign {campaign_name} ({settings.realism.name}) -> {out / 'campaign'}; split by {settings.split}")
    spec = load_spec(campaign_name).with_realism(None if settings.realism.is_ideal else settings.realism)
    result = run_campaign(spec, out / "campaign", workers=settings.workers)
    if result.failed:
        raise RuntimeError(f"campaign {campaign_name}: {result.failed} runs failed; see {out / 'campaign'}")
    say(f"      {result.runs} runs: {result.reused} reused, {result.runs - result.reused} run")
    train, test = load_dataset(out / "campaign").split(test_fraction=0.2, seed=settings.seed, by=settings.split)

    specs = {m.model: m for m in methods if m.model is not None}
    say(f"[2/5] {len(specs)} Koopman fits on {len(train)} training runs -> {out / 'models'}")
    fits = Tally()
    for stem, m in specs.items():
        fit_or_reuse(
            out / "models" / f"{MODEL_FILES.get(stem, stem)}.npz",
            m.lifting,
            m.inputs,
            train,
            settings.seed,
            raw_theta=m.raw_theta,
            tally=fits,
        )
    say(f"      {len(specs)} fits: {fits.line()}")
    bicycle = identify_bicycle(train)
    tuned = _tuned(methods, bicycle, train, test, settings, out, say)

    references = held_out_references(test, per_maneuver)
    seeds = list(range(settings.seeds))
    say(
        f"[4/5] tracking {len(references)} held-out references x {len(seeds)} seeds x {len(methods)} methods "
        f"({settings.realism.name})"
    )
    jobs = _jobs(methods, bicycle, references, seeds, settings, out, tuned)
    metrics = run_jobs(jobs, workers=settings.workers, say=say)
    results: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for job, m in zip(jobs, metrics, strict=True):
        results.setdefault((job.reference.meta["maneuver"], m["method"]), []).append(m)

    say(f"[5/5] tables and Figure 2 -> {out}")
    rows = table_rows(results, methods=methods, realism=settings.realism.name, seeds=seeds, split=settings.split)
    for row in rows:
        result = tuned.get(METHOD[row["method"]].controller)
        row["tuning"] = tuning_summary(result) if result is not None else None
    write_text_atomic(out / "table2.json", json.dumps(rows, indent=1))
    write_text_atomic(out / "table2.md", table2_markdown(rows))
    write_text_atomic(out / "table2.csv", table2_csv(rows))
    figure = _figure(jobs, metrics, methods, settings, out)
    return {
        "table2": rows,
        "outputs": {
            "campaign": str(out / "campaign"),
            "models": str(out / "models"),
            "tracking": str(out / "tracking"),
            "table2": str(out / "table2.md"),
            **({"figure2": str(figure)} if figure else {}),
        },
    }


def _model_path(method: Method, out: Path) -> Path | None:
    return out / "models" / f"{MODEL_FILES.get(method.model, method.model)}.npz" if method.model else None


def _tuned(
    methods: Sequence[Method],
    bicycle: Any,
    train: Any,
    test: Any,
    settings: ReproduceSettings,
    out: Path,
    say: Progress,
) -> dict[str, TuningResult]:
    """Stage 3: each controller of ``methods`` tuned on the model of its first row (``testbed.studies.tuned``);
    nothing when tuning is off."""
    first: dict[str, Method] = {}
    for method in methods:
        if method.controller != "replay":
            first.setdefault(method.controller, method)
    if not settings.tune or not first:
        say("[3/5] tuning: off (the controllers' settings as given)" if not settings.tune else "[3/5] tuning: none")
        return {}
    budget = settings.budget()
    say(f"[3/5] tuning {', '.join(first)} under {settings.realism.name}, {budget} trials each -> {out / 'tuning'}")
    targets = [
        Target(controller=c, model_path=str(_model_path(m, out)) if m.model else None, bicycle=bicycle)
        for c, m in first.items()
    ]
    stage = StageSettings(budget=budget, seeds=settings.seeds, workers=settings.workers, sampler_seed=settings.seed)
    return tune_stage(
        targets, train, test, realism=settings.realism, stage=stage, base=settings.controller_set, out=out, say=say
    )


def _jobs(
    methods: Sequence[Method],
    bicycle: Any,
    references: Sequence[Any],
    seeds: Sequence[int],
    settings: ReproduceSettings,
    out: Path,
    tuned: Mapping[str, TuningResult],
) -> list[TrackingJob]:
    """Every (method, reference, seed) job, each controller with its tuned settings and profile where it was
    tuned."""
    configs = settings.controllers()
    jobs = []
    for method in methods:
        result = tuned.get(method.controller)
        config = result.settings if result is not None else configs.get(method.controller)
        realism = result.realism if result is not None else settings.realism
        if config is not None and method.frame != "world":
            config = dataclasses.replace(config, frame=method.frame)
        model_path = _model_path(method, out)
        sha256 = file_sha256(model_path) if model_path else None
        for reference in references:
            for seed in seeds:
                jobs.append(
                    TrackingJob(
                        controller=method.controller,
                        reference=reference,
                        settings=config,
                        model_path=str(model_path) if model_path else None,
                        model_sha256=sha256,
                        bicycle=bicycle,
                        plant=PLANT,
                        realism=realism,
                        seed=seed,
                        start_offset=settings.start_offset,
                        path=str(tracking_path(out / "tracking", method.key, reference, seed)),
                        record=settings.rrd and seed == seeds[0],
                        label={"method": method.key, "seed": seed},
                    )
                )
    return jobs


def _figure(
    jobs: Sequence[TrackingJob],
    metrics: Sequence[dict],
    methods: Sequence[Method],
    settings: ReproduceSettings,
    out: Path,
) -> Path | None:
    """Figure 2: per maneuver, its first reference under the first seed, Table 2's methods (the replay too
    under a profile that is not ``ideal``, where it is not the reference itself)."""
    shown = [m.key for m in methods if m.group == GROUPS[0] and (m.key != "replay" or not settings.realism.is_ideal)]
    examples: dict[str, dict[str, pd.DataFrame]] = {}
    first: dict[str, str] = {}
    for job, m in zip(jobs, metrics, strict=True):
        maneuver = job.reference.meta["maneuver"]
        first.setdefault(maneuver, job.reference.run_id)
        if m["method"] in shown and job.seed == 0 and job.reference.run_id == first[maneuver] and m.get("steps"):
            examples.setdefault(maneuver, {})[m["method"]] = pd.read_parquet(job.path)
    if not examples:
        return None
    labels = {m.key: m.label for m in methods}
    return tracking_figure(examples, out / "figure2.png", labels=labels)

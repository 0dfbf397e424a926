"""``testbed evaluate``: models' multi-step prediction errors on runs they were not fitted on, against the
kinematic bicycle, to a table (Markdown, CSV, JSON) and a figure.

The runs scored are the ones asked for (``--test-runs``, the test list of ``--split-file``), else every run of
DATA that no model was fitted on. A run was in a model's training when the model file lists its id with the same
samples (``testbed.koopman.fit.run_digest``): a new file that reuses a training run's id is scored, and a
training run asked for is refused in one line. (A model saved before the file recorded the samples is checked by
id alone.) The bicycle's tau -> v map is the one identified on the first model's training runs, recorded in its
file, or identified from ``--bicycle-data``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from testbed.cli.progress import say_unless_json
from testbed.cli.selection import expand_runs, read_split_file
from testbed.data.dataset import Dataset, load_dataset
from testbed.errors import ConfigError
from testbed.files import write_text_atomic
from testbed.identify.kinematic import identify_bicycle
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.evaluate import check_horizons, evaluate_models, example_predictions
from testbed.koopman.fit import run_digest, training_bicycle
from testbed.outputs.figures import prediction_figure
from testbed.plants.kinematic import BicycleSettings


def _trained_on(model: KoopmanEDMDc, path: str, data: Dataset) -> dict[str, str]:
    """The runs of ``data`` that ``model`` was fitted on: {run id: why}."""
    digests = model.training_.get("runs")
    seen = {}
    for run in data:
        if run.run_id not in model.train_runs_:
            continue
        if not isinstance(digests, dict) or run.run_id not in digests:
            seen[run.run_id] = f"model {path} was fitted on a run of that id"
        elif digests[run.run_id] == run_digest(run):
            seen[run.run_id] = f"model {path} was fitted on it (same id and samples)"
    return seen


def _test_runs(args: argparse.Namespace, data: Dataset, seen: dict[str, str]) -> tuple[list[str], str]:
    """The ids to score and how they were chosen (module docstring)."""
    if args.split_file is not None and args.test_runs is not None:
        raise ConfigError("--split-file lists the test runs; give it or --test-runs, not both")
    if args.split_file is not None:
        asked, how = read_split_file(args.split_file)[1], f"the test runs of split file {args.split_file}"
    elif args.test_runs is not None:
        asked, how = expand_runs(args.test_runs, data.run_ids, "--test-runs"), f"the runs --test-runs {args.test_runs}"
    else:
        chosen = [r for r in data.run_ids if r not in seen]
        if not chosen:
            first = next(iter(seen))
            raise ConfigError(f"no held-out runs: every run of DATA was in training (run {first!r}: {seen[first]})")
        return chosen, f"test runs: every run of DATA that no model was fitted on ({len(chosen)} of {len(data)})"
    if not asked:
        raise ConfigError(f"{how} are none")
    missing = [r for r in asked if r not in data.run_ids]
    if missing:
        raise ConfigError(f"run {missing[0]!r} of {how} is not in DATA ({len(data)} runs)")
    trained = [r for r in asked if r in seen]
    if trained:
        raise ConfigError(f"run {trained[0]!r} of {how} was in training: {seen[trained[0]]}")
    return asked, f"test runs: {how} ({len(asked)})"


def _bicycle(
    args: argparse.Namespace, models: list[tuple[KoopmanEDMDc, str]], data: Dataset
) -> tuple[BicycleSettings, str]:
    """The baseline bicycle's settings and where its map came from."""
    if args.bicycle_data:
        return identify_bicycle(
            load_dataset(*args.bicycle_data)
        ), f"bicycle: identified on {' '.join(args.bicycle_data)}"
    model, path = models[0]
    recorded = training_bicycle(model)
    if recorded is not None:
        return recorded, f"bicycle: identified on the training runs of {path} (recorded in the file)"
    training = data.select(run_ids=[r for r in data.run_ids if r in model.train_runs_])
    if len(training) == 0:
        raise ConfigError(
            f"model {path} does not record its training bicycle (an older file) and DATA holds none of its training "
            "runs: pass --bicycle-data DIR"
        )
    return identify_bicycle(training), f"bicycle: identified on the {len(training)} training runs of {path} in DATA"


def run(args: argparse.Namespace) -> int:
    *model_paths, data_path = args.paths
    if not model_paths:
        raise ConfigError("evaluate needs MODEL [MODEL...] DATA")
    say = say_unless_json(args) or (lambda message: None)
    models = [(KoopmanEDMDc.load(p), p) for p in model_paths]
    data = load_dataset(data_path)
    seen: dict[str, str] = {}
    for model, path in models:
        seen = {**_trained_on(model, path, data), **seen}
    test_ids, chosen = _test_runs(args, data, seen)
    bicycle, source = _bicycle(args, models, data)
    test = data.select(run_ids=test_ids)
    horizons = args.horizon or [0.5, 1.0, 3.0]
    check_horizons(horizons, test)  # refused before any progress line
    say(f"evaluate: {chosen}; {source}")
    named = [
        (model.meta()["dictionary"]["name"] + ("" if model.inputs == "linear" else f"+{model.inputs}"), path, model)
        for model, path in models
    ]
    at = ", ".join(map(str, horizons))
    say(f"evaluate: {len(named)} models and the bicycle on {len(test)} runs at horizons {at} s")
    evaluation = evaluate_models(
        named, test, bicycle, horizons_s=horizons, stride=args.stride, seed=args.seed, selection=f"{chosen}; {source}"
    )
    out = Path(args.out) if args.out else Path(model_paths[0]).parent
    write_text_atomic(out / "evaluation.md", evaluation.to_markdown())
    write_text_atomic(out / "evaluation.csv", evaluation.to_csv())
    write_text_atomic(out / "evaluation.json", json.dumps(evaluation.to_dict()))
    examples = []
    for maneuver in sorted(set(test.maneuvers)):
        examples += list(test.select(maneuvers=maneuver))[:2]
    figure = None
    if examples:
        say("evaluate: drawing example predictions")
        shown = evaluation.figure_models()
        predictors: dict[str, Any] = {name: model for name, _, model in named if name in shown}
        predictors["kinematic bicycle"] = evaluation.bicycle_predictor
        horizon = max(horizons)
        predictions = example_predictions(predictors, examples, horizon_s=horizon)
        figure = prediction_figure(examples, predictions, out / "prediction.png", horizon_s=horizon)
    if args.json:
        print(json.dumps(evaluation.to_dict()))
    else:
        print(evaluation.to_markdown(), end="")
        written = [out / "evaluation.md", out / "evaluation.csv", out / "evaluation.json"]
        print("wrote " + ", ".join(map(str, [*written, *([figure] if figure else [])])))
    return 0

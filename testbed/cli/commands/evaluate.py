"""``testbed evaluate``: models' multi-step prediction errors on a dataset's held-out runs, against the kinematic
bicycle, to a table (Markdown, CSV, JSON) and a figure."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError
from testbed.files import write_text_atomic
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.evaluate import evaluate_models, example_predictions
from testbed.outputs.figures import prediction_figure


def run(args: argparse.Namespace) -> int:
    *model_paths, data = args.paths
    if not model_paths:
        raise ConfigError("evaluate needs MODEL [MODEL...] DATA")
    models = [(KoopmanEDMDc.load(p), p) for p in model_paths]
    runs = load_dataset(data)
    train_runs = sorted({r for model, _ in models for r in model.train_runs_})
    _, test = runs.split(test_fraction=args.test_fraction, seed=args.seed, by=args.split)
    for model, path in models:
        seen = sorted(set(model.train_runs_) & set(test.run_ids))
        if seen:
            raise ConfigError(
                f"model {path} was fit on {len(seen)} runs that the {args.split} split holds out (e.g. {seen[0]}); "
                f"fit it with --split {args.split} --seed {args.seed}, or evaluate with the split it was fit with"
            )
    horizons = args.horizon or [0.5, 1.0, 3.0]
    named = [
        (model.meta()["dictionary"]["name"] + ("" if model.inputs == "linear" else f"+{model.inputs}"), path, model)
        for model, path in models
    ]
    evaluation = evaluate_models(
        named, runs, train_runs, horizons_s=horizons, stride=args.stride, test_runs=test.run_ids
    )
    out = Path(args.out) if args.out else Path(model_paths[0]).parent
    write_text_atomic(out / "evaluation.md", evaluation.to_markdown())
    write_text_atomic(out / "evaluation.csv", evaluation.to_csv())
    write_text_atomic(out / "evaluation.json", json.dumps(evaluation.to_dict()))
    test = runs.select(run_ids=evaluation.test_runs)
    examples = []
    for maneuver in sorted(set(test.maneuvers)):
        examples += list(test.select(maneuvers=maneuver))[:2]
    figure = None
    if examples:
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

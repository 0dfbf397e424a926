"""``testbed predict``: a model's open-loop predictions over windows of logged runs, beside the logged states, to a
Parquet file, a figure and a recording per run (``testbed.koopman.predict``).

Everything is read and predicted before anything is written: a bad model, run, horizon or spacing writes nothing.
Rerun is imported only when a recording is written (not with ``--no-rrd``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError, DataError
from testbed.files import json_ready
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.predict import RunPrediction, check_seconds, predict_run
from testbed.outputs.predicted_windows import predicted_windows_figure
from testbed.store import file_sha256

MEANING = (
    "position error at the horizon: the distance between the predicted and the logged rear-axle positions at each "
    "window's last step, open loop from the logged state under the logged inputs"
)


def run(args: argparse.Namespace) -> int:
    """Predict with ``args.model`` over ``args.runs`` (``args.horizon``, ``args.every``: s; ``args.out``: the folder;
    ``args.no_rrd``, ``args.json``); write ``<run_id>.prediction.parquet``, ``.png`` and (unless ``no_rrd``)
    ``.rrd`` per run in ``args.out``; returns 0.

    Raises:
        ConfigError: a horizon or spacing that is not a positive number of seconds, no runs, a run shorter than
            the horizon.
        DataError: a missing or malformed model or run file, a run at another sample period than the model's.
    """
    horizon = check_seconds(args.horizon, "--horizon")
    every = None if args.every is None else check_seconds(args.every, "--every")
    if not args.runs:
        raise ConfigError("predict needs MODEL RUN [RUN...]: no RUN given")
    model_path = Path(args.model)
    model = KoopmanEDMDc.load(model_path)
    runs = load_dataset(*args.runs)
    for one in runs:
        name = one.run_id
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise DataError(
                f"run {name!r} (from {args.runs}): its id cannot name an output file; give it a plain run_id"
            )
    predictions = [
        (one, source, predict_run(model, one, horizon_s=horizon, every_s=every))
        for one, source in zip(runs, runs.sources, strict=True)
    ]
    label = f"{model.lifting}" + ("" if model.inputs == "linear" else f"+{model.inputs}") + f" ({model_path.name})"
    meta = {"model": str(model_path), "model_sha256": file_sha256(model_path), "lifting": model.lifting}
    meta["inputs"] = model.inputs
    out = Path(args.out)
    record = None
    if not args.no_rrd:
        from testbed.outputs.rerun.predicted_windows import record_predicted_windows as record  # Rerun only here
    reports = []
    for one, source, prediction in predictions:
        stem = f"{prediction.run_id}.prediction"
        files = [prediction.to_parquet(out / f"{stem}.parquet", meta={**meta, "run_file": source})]
        files.append(predicted_windows_figure(one, prediction, out / f"{stem}.png", model_label=label))
        if record is not None:
            files.append(record(one, prediction, out / f"{stem}.rrd", model_label=label))
        reports.append({**prediction.summary(), "files": [str(f) for f in files]})
    report: dict[str, Any] = {
        "model": str(model_path),
        "horizon_s": horizon,
        "every_s": horizon if every is None else every,
        "runs": reports,
        "files": [f for r in reports for f in r["files"]],
    }
    if args.json:
        print(json.dumps(json_ready(report), allow_nan=False))
        return 0
    for (_, _, prediction), entry in zip(predictions, reports, strict=True):
        print(_line(prediction, entry))
    print(f"({MEANING})")
    print("wrote " + ", ".join(report["files"]))
    return 0


def _line(prediction: RunPrediction, entry: dict[str, Any]) -> str:
    """One run's report line: its windows and the position error at the horizon, mean and max, mm."""
    error = entry["position_error_at_horizon_m"]
    head = (
        f"{prediction.run_id}: {prediction.windows} windows of {prediction.horizon_s:g} s ({prediction.steps} steps) "
        f"every {prediction.every_s:g} s: position error at the horizon "
    )
    if error["mean"] is None or error["max"] is None:
        return head + f"not finite: the prediction diverged in {entry['diverged_windows']} windows"
    return head + f"mean {1e3 * error['mean']:.3g} mm, max {1e3 * error['max']:.3g} mm"

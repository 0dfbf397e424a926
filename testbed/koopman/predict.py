"""A model's open-loop predictions over windows of a logged run, beside the logged states (``testbed predict``).

A run is cut into windows of H steps (the horizon), one starting every S steps (default S = H: the windows tile
the run, each one's last step the next one's first). Each window starts from the logged state at its first step
(``run_state``: ``lift_state`` of the logged row, with the yaw rate and lateral velocity for a lateral model) and
is driven by the logged inputs of its steps; nothing of the logged states after the start enters the prediction.
Row k of a window is the state k steps after its start, k = 0 ... H (row 0: C psi(x0), the logged state itself
when C is a selection). The position error is the distance between the predicted and the logged rear-axle
positions at the same step, m; the error at the horizon is that of a window's last step.

The logged states are the run file's ``x, y, theta, v, delta`` as logged: under realism, what the car measured.
``RunPrediction.to_parquet`` writes one row per (window, step) with a unit on every column.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError, DataError, NotFittedError
from testbed.files import json_ready, write_atomic
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.base import STATE_NAMES, STATE_UNITS
from testbed.koopman.snapshots import run_state

DEFAULT_HORIZON_S = 1.0
"""The windows' length when none is given, s."""
METADATA_KEY = b"testbed"
"""The schema metadata key of a prediction file's JSON (how it was made)."""
LOGGED_SUFFIX = "_logged"
"""The logged state's columns are the predicted ones' names with this suffix (``x_logged``)."""
_DT_RTOL = 1e-6
"""Sample periods that differ by less than this fraction are the same."""


@dataclasses.dataclass(frozen=True)
class RunPrediction:
    """A model's open-loop predictions over the windows of one run (module docstring).

    Attributes:
        run_id: the run's id. maneuver: its maneuver.
        dt: the sample period, s. steps: steps per window, H. stride: steps between window starts, S.
        start: each window's first row in the run, shape ``(W,)``.
        t: the logged times of each window's steps, shape ``(W, H + 1)``, s.
        predicted: predicted (x, y, theta, v, delta), shape ``(W, H + 1, 5)``, ``[m, m, rad, m/s, rad]``.
        logged: the logged states at the same steps, the same shape and units.
    """

    run_id: str
    maneuver: str
    dt: float
    steps: int
    stride: int
    start: np.ndarray
    t: np.ndarray
    predicted: np.ndarray
    logged: np.ndarray

    @property
    def horizon_s(self) -> float:
        """The windows' length, s: ``steps * dt``."""
        return self.steps * self.dt

    @property
    def every_s(self) -> float:
        """The time between window starts, s: ``stride * dt``."""
        return self.stride * self.dt

    @property
    def windows(self) -> int:
        """The number of windows, W."""
        return len(self.start)

    def position_error(self) -> np.ndarray:
        """The distance between predicted and logged positions at each step, shape ``(W, H + 1)``, m (inf or NaN
        where the prediction diverged)."""
        return np.hypot(*(self.predicted[..., :2] - self.logged[..., :2]).transpose(2, 0, 1))

    def horizon_error(self) -> np.ndarray:
        """The position error at each window's last step (the horizon), shape ``(W,)``, m."""
        return self.position_error()[:, -1]

    def diverged(self) -> int:
        """The number of windows whose prediction is not finite somewhere (the model diverged)."""
        return int(np.sum(~np.isfinite(self.predicted).all(axis=(1, 2))))

    def summary(self) -> dict[str, Any]:
        """JSON-ready: run id, windows, horizon and spacing (s, steps), the windows whose prediction diverged and
        the position error at the horizon, mean and max over windows, m (null if a window diverged)."""
        with np.errstate(over="ignore", invalid="ignore"):
            error = self.horizon_error()
        return json_ready(
            {
                "run_id": self.run_id,
                "maneuver": self.maneuver,
                "windows": self.windows,
                "horizon_s": self.horizon_s,
                "horizon_steps": self.steps,
                "every_s": self.every_s,
                "every_steps": self.stride,
                "diverged_windows": self.diverged(),
                "position_error_at_horizon_m": {"mean": float(np.mean(error)), "max": float(np.max(error))},
            }
        )

    def to_pandas(self) -> pd.DataFrame:
        """One row per (window, step), window by window: ``window``, ``step``, ``t``, the predicted ``x, y, theta,
        v, delta``, the logged ones as ``x_logged`` ..., and ``position_error`` (columns: ``columns()``)."""
        w, h1 = self.t.shape
        frame = {"window": np.repeat(np.arange(w, dtype=np.int64), h1), "step": np.tile(np.arange(h1), w)}
        frame["t"] = self.t.ravel()
        for i, name in enumerate(STATE_NAMES):
            frame[name] = self.predicted[..., i].ravel()
        for i, name in enumerate(STATE_NAMES):
            frame[name + LOGGED_SUFFIX] = self.logged[..., i].ravel()
        frame["position_error"] = self.position_error().ravel()
        return pd.DataFrame(frame)

    def to_parquet(self, path: str | Path, *, meta: dict[str, Any] | None = None) -> Path:
        """Write ``to_pandas()`` atomically as Parquet, each column's Arrow field metadata holding its ``unit``
        (``columns()``) and ``description``, and under the schema's ``METADATA_KEY`` a JSON object: the
        ``summary()`` and ``dt``, then ``meta`` (e.g. the model file); returns the path."""
        path = Path(path)
        table = pa.Table.from_pandas(self.to_pandas(), preserve_index=False)
        described = columns()
        fields = [
            field.with_metadata({b"unit": described[field.name][0].encode(), b"description": described[field.name][1]})
            for field in table.schema
        ]
        about = {**self.summary(), "dt": self.dt, **(meta or {})}
        schema = pa.schema(fields, metadata={METADATA_KEY: json.dumps(json_ready(about), sort_keys=True).encode()})
        table = pa.Table.from_arrays(table.columns, schema=schema)
        write_atomic(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))
        return path


def columns() -> dict[str, tuple[str, bytes]]:
    """A prediction file's columns, in order: name -> (unit, description); unit ``1``: a count or index."""
    out = {
        "window": ("1", b"the window's index in the run, from 0"),
        "step": ("1", b"steps since the window's start (0: the logged state it starts from)"),
        "t": ("s", b"the logged time of the step"),
    }
    for name, unit in zip(STATE_NAMES, STATE_UNITS, strict=True):
        out[name] = (unit, f"predicted {name}, open loop from the window's start".encode())
    for name, unit in zip(STATE_NAMES, STATE_UNITS, strict=True):
        out[name + LOGGED_SUFFIX] = (unit, f"logged {name} at the same step".encode())
    out["position_error"] = ("m", b"distance between the predicted and the logged rear-axle positions")
    return out


def check_seconds(seconds: object, option: str) -> float:
    """``seconds`` as a float, checked to be a finite positive number of seconds.

    Raises:
        ConfigError: anything else; the message names ``option`` (e.g. ``--horizon``).
    """
    if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not math.isfinite(seconds) or seconds <= 0:
        raise ConfigError(f"{option} must be a positive number of seconds, got {seconds!r}")
    return float(seconds)


def steps_of(seconds: float, dt: float, option: str) -> int:
    """``seconds`` (``check_seconds``) as a whole number of sample periods ``dt``, rounded.

    Raises:
        ConfigError: as ``check_seconds``, or ``seconds`` shorter than half a sample period (``option`` named).
    """
    steps = round(check_seconds(seconds, option) / dt)
    if steps < 1:
        raise ConfigError(f"{option} {seconds:g} s is shorter than one sample period ({dt:.6g} s); pass at least that")
    return steps


def predict_run(
    model: KoopmanEDMDc, run: Trajectory, *, horizon_s: float = DEFAULT_HORIZON_S, every_s: float | None = None
) -> RunPrediction:
    """Open-loop predictions of ``model`` over the windows of ``run`` (module docstring).

    Args:
        model: a fitted or loaded model.
        run: a logged run at the model's sample period.
        horizon_s: each window's length, s (rounded to whole sample periods).
        every_s: the time between window starts, s (rounded likewise); None: ``horizon_s``.

    Returns:
        The windows' predictions and logged states; windows start at rows 0, S, 2S, ... while a whole window fits.

    Raises:
        ConfigError: a horizon or spacing that is not a positive number of seconds, or is shorter than one sample
            period; a run shorter than the horizon (``--horizon`` named).
        DataError: a run whose sample period is not the model's; a lateral model and a run without ``vy``.
        NotFittedError: a model neither fitted nor loaded.
    """
    if not hasattr(model, "A_"):
        raise NotFittedError("predict_run: the model is not fitted; fit it or load it from a model file first")
    name = run.run_id or "(no id)"
    dt = run.dt
    if not (math.isfinite(dt) and dt > 0):
        raise DataError(f"run {name!r}: fewer than 2 samples; a prediction needs a run longer than the horizon")
    model_dt = float(model.dt_)
    if not math.isclose(dt, model_dt, rel_tol=_DT_RTOL):
        raise DataError(
            f"run {name!r} has sample period {dt:.6g} s ({1 / dt:.4g} Hz) but the model was fitted at {model_dt:.6g} s "
            f"({1 / model_dt:.4g} Hz); predict with a model fitted on runs at the run's rate"
        )
    steps = steps_of(horizon_s, dt, "--horizon")
    stride = steps if every_s is None else steps_of(every_s, dt, "--every")
    n = len(run.t)
    if n < steps + 1:
        raise ConfigError(
            f"--horizon {horizon_s:g} s ({steps} steps) is longer than run {name!r} ({(n - 1) * dt:.4g} s, {n} "
            "samples); pass a shorter --horizon"
        )
    start = np.arange(0, n - steps, stride)
    rows = start[:, None] + np.arange(steps + 1)
    x = run_state(run, model.lateral)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging model's windows are inf or NaN: reported so
        predicted = model.predict_batch(x[start], np.asarray(run.inputs, dtype=np.float64)[rows[:, :-1]])
    return RunPrediction(
        run_id=run.run_id,
        maneuver=str(run.meta.get("maneuver") or "unknown"),
        dt=dt,
        steps=steps,
        stride=stride,
        start=start,
        t=np.asarray(run.t, dtype=np.float64)[rows],
        predicted=predicted,
        logged=x[rows][..., : len(STATE_NAMES)],
    )

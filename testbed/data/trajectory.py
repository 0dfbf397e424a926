"""One run's logged data, ``Trajectory``, and its Parquet file format (docs/design.md §5).

A run file has one row per control step with columns ``t, x, y, theta, v, omega, delta, tau,
delta_cmd`` (float64, SI units): row k holds the state at t_k and the inputs applied over
[t_k, t_k+1); ``tau`` is the throttle applied after saturation (a speed-commanded vehicle's files have
``speed_cmd``, m/s, in its place: ``drive_column``), ``delta_cmd`` the steering command
(clipped to the range) before the slew limit, ``delta`` the actual angle. The run's metadata (run id,
maneuver and parameters, seed, plant and variant, model hash, package version) is JSON in the Parquet
schema metadata under the key ``testbed``.

Under a realism profile other than ``ideal`` (docs/design.md §10) the standard columns hold what the car's logger
records: ``t`` the control instant's time stamp, the states as measured, the inputs as commanded; the ground
truth is in ``true_t, true_x, ..., true_delta`` (``TRUE_COLUMNS``) and, when an estimator runs, its estimate in
``est_x, ..., est_delta`` (``ESTIMATE_COLUMNS``). With timing jitter the time step varies within the
profile's range; the metadata's ``nominal_period_s`` is the plant's control period.

The lateral velocity of the rear-axle point in the body frame (the sideslip follows from it and v) is logged
as ``vy`` (``true_vy`` under realism: the profiles model no lateral-velocity sensor, so it is the truth). Files
written before it was logged load with ``vy`` None; the stages that need it say so.

A file is self-describing: every row also carries the run's ``run_id`` and ``maneuver`` (``IDENTITY_COLUMNS``,
constant strings, last), so the rows of a campaign's ``data/`` folder read with pandas tell the runs apart, and
each column's Arrow field metadata holds its ``unit`` and ``description`` (``FIELDS``). Files written before
either was added load alike (the readers take the run's identity from the metadata).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from testbed.errors import DataError, first_line
from testbed.files import write_atomic

COLUMNS = ("t", "x", "y", "theta", "v", "omega", "delta", "tau", "delta_cmd")
"""Columns of a run file, in order."""
STATE_COLUMNS = COLUMNS[1:7]
INPUT_COLUMNS = COLUMNS[7:]
TRUE_COLUMNS = ("true_t", *(f"true_{c}" for c in STATE_COLUMNS))
"""The ground truth of a run under realism: the true time and state at each row."""
ESTIMATE_COLUMNS = tuple(f"est_{c}" for c in STATE_COLUMNS)
"""The estimator's state at each row of a run under realism."""
VY_COLUMN = "vy"
"""The lateral velocity, m/s (``TRUE_VY_COLUMN`` under realism)."""
TRUE_VY_COLUMN = "true_vy"
METADATA_KEY = b"testbed"
SPEED_COMMAND_COLUMN = "speed_cmd"
"""A speed-commanded vehicle's drive input (m/s): its run files carry it where a throttle car's carry ``tau``."""
IDENTITY_COLUMNS = ("run_id", "maneuver")
"""The run's id and maneuver, repeated on every row of its file and its frame (strings)."""
PARAM_PREFIX = "param_"
"""``to_pandas`` names the column of the maneuver's parameter ``p`` ``param_p`` (``tau`` is the applied throttle)."""
UNKNOWN_MANEUVER = "unknown"
"""The maneuver of a run whose metadata names none."""

_STATE_FIELDS = {
    "x": ("m", "position of the rear-axle centre, world frame"),
    "y": ("m", "position of the rear-axle centre, world frame"),
    "theta": ("rad", "yaw, counter-clockwise positive, unwrapped"),
    "v": ("m/s", "forward speed of the rear-axle centre, body frame"),
    "omega": ("rad/s", "yaw rate"),
    "delta": ("rad", "actual bicycle-equivalent steering angle, > 0 turns left"),
    "vy": ("m/s", "lateral velocity of the rear-axle centre, body frame, > 0 to the left"),
}
_FIELDS: dict[str, tuple[str | None, str]] = {
    "t": ("s", "time of the control step (under realism: the logger's time stamp)"),
    **_STATE_FIELDS,
    "tau": ("1", "normalized throttle applied over [t_k, t_k+1), after saturation"),
    SPEED_COMMAND_COLUMN: ("m/s", "speed command applied over [t_k, t_k+1), after saturation"),
    "delta_cmd": ("rad", "steering command over [t_k, t_k+1), clipped to the range, before the slew limit"),
    "true_t": ("s", "true time of the control step"),
    **{f"true_{name}": (unit, f"true {text}") for name, (unit, text) in _STATE_FIELDS.items()},
    **{f"est_{name}": (unit, f"estimate: {text}") for name, (unit, text) in _STATE_FIELDS.items() if name != "vy"},
    "run_id": (None, "the run's id (its metadata's run_id), the same on every row"),
    "maneuver": (None, "the run's maneuver (its metadata's maneuver), the same on every row"),
}
FIELDS: Mapping[str, Mapping[bytes, bytes]] = MappingProxyType(
    {
        name: MappingProxyType({**({b"unit": unit.encode()} if unit else {}), b"description": text.encode()})
        for name, (unit, text) in _FIELDS.items()
    }
)
"""Arrow field metadata of the columns a run file can have: ``unit`` (SI; ``1``: dimensionless; none for the
strings) and ``description``, e.g. ``pq.read_schema(path).field("x").metadata == {b"unit": b"m", ...}``."""


def drive_column(meta: Any) -> str:
    """The drive input's column for a run with metadata ``meta``: ``speed_cmd`` when its ``vehicle`` is
    speed-commanded, else ``tau``."""
    vehicle = meta.get("vehicle") if isinstance(meta, dict) else None
    return SPEED_COMMAND_COLUMN if isinstance(vehicle, dict) and vehicle.get("actuation") == "speed" else "tau"


def columns_for(meta: Any) -> tuple[str, ...]:
    """``COLUMNS`` with the drive input named for the run's vehicle (``drive_column``)."""
    drive = drive_column(meta)
    return COLUMNS if drive == "tau" else tuple(drive if c == "tau" else c for c in COLUMNS)


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """A logged run.

    Attributes:
        t: times, shape ``(n,)``, s, strictly increasing (with a constant step, but under timing jitter).
        states: (x, y, theta, v, omega, delta), shape ``(n, 6)``, ``[m, m, rad, m/s, rad/s, rad]``.
        inputs: (tau, delta_cmd), shape ``(n, 2)``, ``[-, rad]``; row k applied over [t_k, t_k+1).
        meta: run metadata (JSON-serializable).
        truth: under realism, the true (t, x, y, theta, v, omega, delta), shape ``(n, 7)``; else None.
        estimates: under realism with an estimator, its (x, y, theta, v, omega, delta), shape ``(n, 6)``.
        vy: the true lateral velocity of the rear-axle point in the body frame, m/s, shape ``(n,)``; None in
            files written before it was logged.
    """

    t: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    truth: np.ndarray | None = None
    estimates: np.ndarray | None = None
    vy: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.t.shape != (n,) or self.states.shape != (n, 6) or self.inputs.shape != (n, 2):
            raise DataError(
                f"trajectory: shapes must be t (n,), states (n, 6), inputs (n, 2); got "
                f"{self.t.shape}, {self.states.shape}, {self.inputs.shape}"
            )
        for name, width in (("truth", 7), ("estimates", 6)):
            value = getattr(self, name)
            if value is not None and value.shape != (n, width):
                raise DataError(f"trajectory: {name} must have shape ({n}, {width}), got {value.shape}")
        if self.vy is not None and self.vy.shape != (n,):
            raise DataError(f"trajectory: vy must have shape ({n},), got {self.vy.shape}")

    @property
    def true_states(self) -> np.ndarray:
        """The true (x, y, theta, v, omega, delta), shape ``(n, 6)``: ``truth``'s, or ``states`` for a run
        without realism (its states are true)."""
        return self.states if self.truth is None else self.truth[:, 1:]

    @property
    def true_t(self) -> np.ndarray:
        """The true times, shape ``(n,)``: ``truth``'s, or ``t``."""
        return self.t if self.truth is None else self.truth[:, 0]

    @classmethod
    def from_rows(cls, rows: np.ndarray, meta: dict[str, Any] | None = None) -> Trajectory:
        """A trajectory from run rows, shape ``(n, 9)``, columns ``COLUMNS`` (the arrays are copied)."""
        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != len(COLUMNS):
            raise DataError(f"trajectory: rows must have shape (n, {len(COLUMNS)}), got {rows.shape}")
        return cls(rows[:, 0].copy(), rows[:, 1:7].copy(), rows[:, 7:9].copy(), {} if meta is None else meta)

    def rows(self) -> np.ndarray:
        """The run's rows, shape ``(n, 9)``, columns ``COLUMNS`` (a new array)."""
        return np.column_stack([self.t, self.states, self.inputs])

    @property
    def run_id(self) -> str:
        """The run's id from its metadata ("" if none)."""
        return str(self.meta.get("run_id", ""))

    @property
    def maneuver(self) -> str:
        """The run's maneuver from its metadata (``UNKNOWN_MANEUVER`` if none)."""
        return str(self.meta.get("maneuver") or UNKNOWN_MANEUVER)

    @property
    def dt(self) -> float:
        """Sample period, s: the metadata's ``nominal_period_s`` (a run under timing jitter), else t_1 - t_0."""
        nominal = self.meta.get("nominal_period_s")
        if isinstance(nominal, int | float) and not isinstance(nominal, bool):
            return float(nominal)
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else float("nan")

    def to_pandas(self) -> pd.DataFrame:
        """One row per control step: the logged columns, ``COLUMNS`` (then ``vy``, or ``TRUE_COLUMNS`` and
        ``true_vy``, and ``ESTIMATE_COLUMNS`` where the run has them), float64; then the same on every row,
        ``run_id``, ``maneuver`` and each of the maneuver's parameters as ``param_<name>`` (``param_tau``,
        ``param_delta``, ``param_direction``: a number, string or flag as it is, anything else as its JSON).
        The frames of several runs concatenate (``pd.concat``) into one that tells them apart. The metadata is
        in ``DataFrame.attrs['testbed']``."""
        frame = self._logged_frame()
        frame["run_id"], frame["maneuver"] = self.run_id, self.maneuver
        params = self.meta.get("params")
        for name, value in params.items() if isinstance(params, dict) else ():
            scalar = value is None or isinstance(value, str | bool | int | float)
            frame[f"{PARAM_PREFIX}{name}"] = value if scalar else json.dumps(value, sort_keys=True)
        frame.attrs["testbed"] = self.meta
        return frame

    def _logged_frame(self) -> pd.DataFrame:
        """``to_pandas``'s logged columns only."""
        frame = pd.DataFrame(self.rows(), columns=list(columns_for(self.meta)))
        if self.vy is not None and self.truth is None:
            frame[VY_COLUMN] = self.vy
        if self.truth is not None:
            frame[list(TRUE_COLUMNS)] = self.truth
            if self.vy is not None:
                frame[TRUE_VY_COLUMN] = self.vy
        if self.estimates is not None:
            frame[list(ESTIMATE_COLUMNS)] = self.estimates
        return frame

    def to_parquet(self, path: str | Path) -> Path:
        """Write the run file atomically (temporary file in the same folder, then rename): the logged columns, then
        ``run_id`` and ``maneuver`` (``write_parquet``); the parameters stay in the metadata (as columns they would
        differ from maneuver to maneuver, and a folder's files would not read as one table)."""
        return write_parquet(path, self._logged_frame(), self.meta)

    @classmethod
    def from_parquet(cls, path: str | Path) -> Trajectory:
        """Read and validate a run file.

        Raises:
            DataError: naming the file, the column and the problem (missing column, wrong dtype, NaN,
                non-increasing time, inconsistent sample rate, unreadable file).
        """
        path = Path(path)
        try:
            with pq.ParquetFile(path) as file:  # half of read_table's time on a run file (no dataset layer)
                table = file.read(use_threads=False)
        except FileNotFoundError:
            raise DataError(f"{path}: no such file") from None
        except (OSError, pa.ArrowException) as error:
            raise DataError(f"{path}: not a readable Parquet file ({first_line(error)})") from None
        raw = (table.schema.metadata or {}).get(METADATA_KEY)
        try:
            meta = json.loads(raw) if raw else {}
        except json.JSONDecodeError:
            raise DataError(f"{path}: metadata key 'testbed' is not valid JSON") from None
        jitter, columns, names = _period_range(meta), columns_for(meta), set(table.column_names)
        groups = [(columns, jitter)]  # the column groups a run file has, and the sample periods each allows
        groups += [(group, jitter) for group in (TRUE_COLUMNS, ESTIMATE_COLUMNS) if group[0] in names]
        vy_columns = [column for column in (VY_COLUMN, TRUE_VY_COLUMN) if column in names]
        groups += [((column,), None) for column in vy_columns]
        wanted = [name for group, _ in groups for name in group]
        if all(name in names and table.schema.field(name).type == pa.float64() for name in wanted):
            arrays = {name: table.column(name).to_numpy() for name in wanted}  # read-only views: copied below
            for group, period in groups:
                _check_values(arrays, str(path), group, period)
        else:  # a column missing or not float64: validate_frame names it
            frame = table.to_pandas()
            for group, period in groups:
                validate_frame(frame, str(path), columns=group, period_range=period)
            arrays = {name: frame[name].to_numpy(dtype=float) for name in wanted}
        truth, estimates = (
            np.column_stack([arrays[name] for name in group]) if group[0] in names else None
            for group in (TRUE_COLUMNS, ESTIMATE_COLUMNS)
        )
        vy = arrays[vy_columns[-1]].copy() if vy_columns else None  # the true vy where the file has both
        run = cls.from_rows(np.column_stack([arrays[name] for name in columns]), meta)
        return dataclasses.replace(run, truth=truth, estimates=estimates, vy=vy)


def write_parquet(
    path: str | Path, frame: pd.DataFrame, meta: dict[str, Any], *, fields: Mapping[str, Mapping[bytes, bytes]] = FIELDS
) -> Path:
    """Write ``frame`` (without its index) atomically as a zstd-compressed Parquet file with ``meta`` as JSON
    in the schema metadata under ``METADATA_KEY``; returns the path.

    The file's last columns are ``IDENTITY_COLUMNS`` from ``meta`` (``run_id``, or the file's name without
    ``.parquet`` where it has none, as ``load_dataset`` names such a run; ``maneuver``, or ``UNKNOWN_MANEUVER``),
    replacing any ``frame`` has. A column named in ``fields`` gets that Arrow field metadata (unit, description).
    """
    path = Path(path)
    table = pa.Table.from_pandas(frame.drop(columns=[c for c in IDENTITY_COLUMNS if c in frame]), preserve_index=False)
    identity = (str(meta.get("run_id") or path.stem), str(meta.get("maneuver") or UNKNOWN_MANEUVER))
    for name, value in zip(IDENTITY_COLUMNS, identity, strict=True):
        table = table.append_column(name, pa.repeat(pa.scalar(value, pa.string()), table.num_rows))
    metadata = dict(table.schema.metadata or {})
    metadata.pop(b"pandas", None)
    metadata[METADATA_KEY] = json.dumps(meta, sort_keys=True).encode()
    schema = pa.schema([f.with_metadata(dict(fields[f.name])) if f.name in fields else f for f in table.schema])
    table = pa.Table.from_arrays(table.columns, schema=schema.with_metadata(metadata))
    write_atomic(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))
    return path


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``METADATA_KEY`` JSON of a Parquet file written by ``write_parquet`` ({} if it has none).

    Raises:
        DataError: the file is missing or unreadable, or its metadata is not a JSON object.
    """
    path = Path(path)
    try:
        schema = pq.read_schema(path)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (OSError, pa.ArrowException) as error:
        raise DataError(f"{path}: not a readable Parquet file ({first_line(error)})") from None
    raw = (schema.metadata or {}).get(METADATA_KEY)
    try:
        meta = json.loads(raw) if raw else {}
    except json.JSONDecodeError:
        raise DataError(f"{path}: metadata key 'testbed' is not valid JSON") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path}: metadata key 'testbed' must be a JSON object, got {type(meta).__name__}")
    return meta


def _period_range(meta: Any) -> tuple[float, float] | None:
    """The (shortest, longest) control period a run's realism profile allows, s; None for a fixed rate."""
    if not isinstance(meta, dict):
        return None
    realism = meta.get("realism")
    rates = realism.get("profile", {}).get("timing", {}).get("rate_hz_range") if isinstance(realism, dict) else None
    if isinstance(rates, list) and len(rates) == 2 and all(isinstance(r, int | float) and r > 0 for r in rates):
        return 1.0 / max(rates), 1.0 / min(rates)
    return None


def validate_frame(
    frame: pd.DataFrame,
    source: str,
    *,
    columns: tuple[str, ...] = COLUMNS,
    period_range: tuple[float, float] | None = None,
) -> None:
    """Check a run table's schema and values: ``columns`` present, float64, finite; the time column (the first
    of ``columns`` when it is a time) strictly increasing with a constant step, or, with ``period_range``, with
    every step within it.

    Raises:
        DataError: ``"<source>: column '<c>': <problem>"`` for the first problem found.
    """
    for column in columns:
        if column not in frame.columns:
            raise DataError(f"{source}: column {column!r}: missing (expected columns {', '.join(columns)})")
        if frame[column].dtype != np.float64:
            raise DataError(f"{source}: column {column!r}: dtype {frame[column].dtype}, expected float64")
    _check_values({column: frame[column].to_numpy() for column in columns}, source, columns, period_range)


def _check_values(
    arrays: dict[str, np.ndarray], source: str, columns: tuple[str, ...], period_range: tuple[float, float] | None
) -> None:
    """``validate_frame``'s checks of the values of ``columns`` (float64 arrays in ``arrays``, each there)."""
    for column in columns:
        values = arrays[column]
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(f"{source}: column {column!r}: non-finite value {values[row]} at row {row}")
    time = columns[0]
    if time not in ("t", "true_t"):
        return
    if len(arrays[time]) < 2:
        raise DataError(f"{source}: column {time!r}: {len(arrays[time])} rows, expected at least 2")
    steps = np.diff(arrays[time])
    if not np.all(steps > 0):
        row = int(np.argmax(steps <= 0)) + 1
        raise DataError(f"{source}: column {time!r}: not strictly increasing at row {row}")
    if period_range is not None:
        low, high = period_range
        outside = (steps < low * (1 - 1e-6)) | (steps > high * (1 + 1e-6))
        if outside.any():
            row = int(np.argmax(outside)) + 1
            raise DataError(
                f"{source}: column {time!r}: step {steps[row - 1]:.6g} s at row {row} is outside the profile's "
                f"[{low:.6g}, {high:.6g}] s"
            )
        return
    if np.abs(steps - steps[0]).max() > 1e-6 * steps[0]:
        row = int(np.argmax(np.abs(steps - steps[0]) > 1e-6 * steps[0])) + 1
        raise DataError(
            f"{source}: column {time!r}: inconsistent sample rate at row {row} "
            f"(step {steps[row - 1]:.6g} s, expected {steps[0]:.6g} s)"
        )

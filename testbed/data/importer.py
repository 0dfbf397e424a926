"""Recorded logs into a dataset directory: ``testbed import MAPPING.toml --out DIR``.

A mapping (TOML) names, per file of a run, which column is which canonical signal::

    vehicle = "nigel"                         # the vehicle (name or spec file): its inputs are what the logs hold
                                              # (nigel: tau, delta_cmd; f1tenth: speed_cmd, delta_cmd)
    rate_hz = 30.0                            # the sample rate (files without a time column; the resampled grid)
    [[files]]
    glob = "measurement_*/trajectory.csv"     # one run per matched parent directory
    header = false                            # headerless: ``columns`` lists the signals by position
    columns = ["x", "y", "theta", "v"]        # "_" skips a column
    [[files]]
    glob = "measurement_*/input.csv"
    header = true                             # with a header: ``columns`` maps signal -> column name
    columns = { t = "stamp", tau = "throttle", delta_cmd = "steer" }
    units = { t = "ms", delta_cmd = "deg" }   # optional: m, mm, cm, rad, deg, s, ms, us, ns, m/s, km/h, mm/s

CSV (any delimiter, sniffed) and Parquet are read. Canonical signals: ``SIGNALS``; x, y, theta, v and the inputs
are required. The importer unwraps theta; where a run's files have time columns it resamples them onto one
fixed-rate grid over the span they share (states interpolated, commands held); where they have none it aligns
them by index, and files that differ in length by one sample (states often include the final one) are cut to
the shorter. It derives omega from theta where it is missing, takes delta as the held command where it is
missing, and writes every such choice into the run's metadata (``import``). Nothing is written until every run
of the mapping has been read and checked: a bad mapping or file exits with one line naming the file and field.

ROS 2 bags are read too: an entry with ``topic = "/odom"`` maps signals to field paths of that topic's messages
(``testbed.data.rosbag``), its glob matches bags, and each bag is one run made of all the topics mapped from it.
"""

from __future__ import annotations

import csv
import hashlib
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.car.spec import VehicleSpec, load_vehicle
from testbed.car.vehicle import NIGEL
from testbed.data.manifest import MANIFEST_FORMAT, MANIFEST_NAME, write_manifest
from testbed.data.rosbag import STAMPS, is_bag, read_topic
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError, DataError, first_line

SIGNALS = ("t", "x", "y", "theta", "v", "omega", "delta", "vy", "tau", "speed_cmd", "delta_cmd")
"""The canonical signals a mapping may name (``tau`` for a throttle car, ``speed_cmd`` for a speed car)."""
REQUIRED_STATES = ("x", "y", "theta", "v")
"""The states every run must have; with the vehicle's inputs (``VehicleSpec.input_names``), all it must have."""
STATE_SIGNALS = ("x", "y", "theta", "v", "omega", "delta", "vy")
INPUT_SIGNALS = ("tau", "speed_cmd", "delta_cmd")
UNITS = {
    "m": 1.0,
    "mm": 1e-3,
    "cm": 1e-2,
    "rad": 1.0,
    "deg": math.pi / 180,
    "s": 1.0,
    "ms": 1e-3,
    "us": 1e-6,
    "ns": 1e-9,
    "m/s": 1.0,
    "km/h": 1 / 3.6,
    "mm/s": 1e-3,
    "rad/s": 1.0,
    "deg/s": math.pi / 180,
    "1": 1.0,
}
"""Unit names and their factor to the canonical unit (m, rad, s, m/s, rad/s; tau is unitless)."""
_FILE_KEYS = {"glob", "header", "columns", "units", "delimiter", "topic", "stamp"}
_TOP_KEYS = {"vehicle", "rate_hz", "files"}


def _check_mapping(document: Mapping[str, Any], where: str) -> tuple[float | None, list[dict[str, Any]]]:
    """(rate_hz or None, the file entries) of a mapping, checked; ``ConfigError`` names the field."""
    unknown = set(document) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r}; valid keys: {', '.join(sorted(_TOP_KEYS))}")
    rate = document.get("rate_hz")
    if rate is not None and not (isinstance(rate, int | float) and not isinstance(rate, bool) and rate > 0):
        raise ConfigError(f"{where}: 'rate_hz' must be a positive number, got {rate!r}")
    files = document.get("files")
    if not isinstance(files, list) or not files or not all(isinstance(f, dict) for f in files):
        raise ConfigError(f"{where}: 'files' must be a non-empty array of tables ([[files]])")
    for k, entry in enumerate(files):
        field = f"{where}: files[{k}]"
        bad = set(entry) - _FILE_KEYS
        if bad:
            raise ConfigError(f"{field}: unknown key {sorted(bad)[0]!r}; valid keys: {', '.join(sorted(_FILE_KEYS))}")
        if not isinstance(entry.get("glob"), str) or not entry["glob"]:
            raise ConfigError(f"{field}: 'glob' must be a non-empty string")
        if "topic" in entry or "stamp" in entry:  # a ROS 2 bag's topic (testbed.data.rosbag)
            columns = entry.get("columns")
            if not isinstance(entry.get("topic"), str) or not entry["topic"]:
                raise ConfigError(f"{field}: 'topic' must be a non-empty string (the bag's topic, e.g. \"/odom\")")
            if entry.get("stamp", "header") not in STAMPS:
                raise ConfigError(f"{field}: 'stamp' must be one of {', '.join(STAMPS)}, got {entry['stamp']!r}")
            if "header" in entry or "delimiter" in entry:
                raise ConfigError(f"{field}: 'header' and 'delimiter' are for tables, not for a topic")
            if not isinstance(columns, dict) or not columns or not all(isinstance(c, str) for c in columns.values()):
                raise ConfigError(f"{field}: 'columns' must be a table signal -> field path (a topic's fields)")
            if "t" in columns or "t" in (entry.get("units") or {}):
                raise ConfigError(f"{field}: a topic's time is its stamp (s); leave 't' out of columns and units")
        header = entry.get("header", True)
        if not isinstance(header, bool):
            raise ConfigError(f"{field}: 'header' must be true or false, got {header!r}")
        columns = entry.get("columns")
        names = columns if isinstance(columns, list) else list(columns) if isinstance(columns, dict) else None
        if not names or (isinstance(columns, list) and header) or (isinstance(columns, dict) and not header):
            kind = "a table signal -> column name" if header else "an array of signals by position"
            raise ConfigError(f"{field}: 'columns' must be {kind} (header = {str(header).lower()})")
        for name in names:
            if name != "_" and name not in SIGNALS:
                raise ConfigError(f"{field}.columns: unknown signal {name!r}; valid signals: {', '.join(SIGNALS)}")
        for signal, unit in (entry.get("units") or {}).items():
            if signal not in SIGNALS or unit not in UNITS:
                raise ConfigError(
                    f"{field}.units: {signal!r} = {unit!r}: a signal of {', '.join(SIGNALS)} and a unit of "
                    f"{', '.join(UNITS)}"
                )
    return (float(rate) if rate is not None else None), files


def _read_file(path: Path, entry: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The signals of one file, in canonical units (``DataError`` naming the file and the column)."""
    if "topic" in entry:
        scale = {signal: UNITS[unit] for signal, unit in (entry.get("units") or {}).items()}
        return read_topic(path, entry["topic"], entry["columns"], stamp=entry.get("stamp"), scale=scale)
    header = entry.get("header", True)
    columns = entry["columns"]
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            frame = pd.read_parquet(path)
        else:
            delimiter = entry.get("delimiter")
            if delimiter is None:
                with path.open(newline="") as f:
                    sample = f.read(4096)
                delimiter = csv.Sniffer().sniff(sample, delimiters=",;\t |").delimiter if sample.strip() else ","
            frame = pd.read_csv(path, sep=delimiter, header=0 if header else None, skipinitialspace=True)
    except (OSError, ValueError, csv.Error, pd.errors.ParserError, UnicodeDecodeError) as error:
        raise DataError(f"{path}: cannot read it as a table ({first_line(error)})") from None
    out: dict[str, np.ndarray] = {}
    pairs = columns.items() if isinstance(columns, dict) else ((s, i) for i, s in enumerate(columns) if s != "_")
    for signal, column in pairs:
        if isinstance(columns, dict):
            if column not in frame.columns:
                raise DataError(
                    f"{path}: field {signal!r}: no column {column!r} (columns: {', '.join(map(str, frame.columns))})"
                )
            values = frame[column]
        else:
            if column >= frame.shape[1]:
                raise DataError(f"{path}: field {signal!r}: column {column} of {frame.shape[1]}")
            values = frame.iloc[:, column]
        numeric = pd.to_numeric(values, errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(numeric)
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(
                f"{path}: field {signal!r}: non-numeric or non-finite value {values.iloc[row]!r} at row {row}"
            )
        out[signal] = numeric * UNITS[(entry.get("units") or {}).get(signal, "1")]
    return out


def _runs(mapping: Path, files: list[dict[str, Any]]) -> dict[str, list[tuple[Path, dict[str, np.ndarray]]]]:
    """Each run's files (one run per parent directory of a match; a topic's, one per bag, "<bag>:<topic>"), read."""
    runs: dict[str, list[tuple[Path, dict[str, np.ndarray]]]] = {}
    bags: dict[str, Path] = {}
    for k, entry in enumerate(files):
        topic = entry.get("topic")
        matches = sorted(p for p in mapping.parent.glob(entry["glob"]) if (is_bag(p) if topic else p.is_file()))
        if not matches:
            kind = "ROS 2 bag (a directory with metadata.yaml or a .mcap file)" if topic else "file"
            raise DataError(f"{mapping}: files[{k}]: glob {entry['glob']!r} matches no {kind} under {mapping.parent}")
        for path in matches:
            if topic:  # one run per bag: the directory's name or the .mcap file's stem
                run_id = path.name if path.is_dir() else path.stem
            else:
                parent = path.parent.relative_to(mapping.parent)
                run_id = "_".join(parent.parts) if parent.parts else path.stem
            run_id = "".join(c if c.isalnum() or c in "-._" else "-" for c in run_id)
            if topic and bags.setdefault(run_id, path) != path:
                raise DataError(f"{mapping}: files[{k}]: bags {bags[run_id]} and {path} are both run {run_id!r}")
            label = Path(f"{path}:{topic}") if topic else path
            runs.setdefault(run_id, []).append((label, _read_file(path, entry)))
    return runs


def _vehicle(document: Mapping[str, Any], mapping: Path, where: str) -> VehicleSpec:
    """The mapping's vehicle: a built-in name or a spec file (relative to the mapping's folder)."""
    name = document.get("vehicle", "nigel")
    if not isinstance(name, str):
        raise ConfigError(f"{where}: 'vehicle' must be a vehicle name or spec file, got {name!r}")
    beside = mapping.parent / name
    try:
        return load_vehicle(beside if Path(name).suffix and beside.is_file() else name)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None


def _check_inputs(files: list[dict[str, Any]], car: VehicleSpec, where: str) -> None:
    """A mapping may name only its vehicle's drive input (``ConfigError`` naming the file entry)."""
    other = "tau" if car.drive_input == "speed_cmd" else "speed_cmd"
    for k, entry in enumerate(files):
        columns = entry["columns"]
        if other in (columns if isinstance(columns, list) else list(columns)):
            raise ConfigError(
                f"{where}: files[{k}].columns: vehicle {car.name} is {car.actuation}-commanded: its drive input is "
                f"{car.drive_input!r}, not {other!r}"
            )


def _assemble(
    run_id: str, parts: list[tuple[Path, dict[str, np.ndarray]]], rate: float | None, car: VehicleSpec
) -> Trajectory:
    """One run's trajectory from its files (module docstring), its import choices in ``meta["import"]``."""
    names = {s for _, signals in parts for s in signals if s != "t"}
    required = (*REQUIRED_STATES, *car.input_names)
    missing = [s for s in required if s not in names]
    if missing:
        files = ", ".join(str(p) for p, _ in parts)
        raise DataError(
            f"run {run_id!r} ({files}): no {missing[0]!r} signal in its files (required: {', '.join(required)})"
        )
    choices: dict[str, Any] = {"files": [str(p) for p, _ in parts]}
    timed = [signals for _, signals in parts if "t" in signals]
    if timed and len(timed) != len(parts):
        raise DataError(f"run {run_id!r}: some of its files have a time column and some not; map 't' in all or none")
    if timed:
        for path, signals in parts:
            if not (np.diff(signals["t"]) > 0).all():
                raise DataError(f"{path}: field 't': time stamps must increase strictly")
        start = max(float(s["t"][0]) for s in timed)
        end = min(float(s["t"][-1]) for s in timed)
        dt = 1.0 / rate if rate else float(np.median(np.diff(timed[0]["t"])))
        grid = start + np.arange(math.floor((end - start) / dt + 1e-9) + 1) * dt
        if len(grid) < 2:
            raise DataError(f"run {run_id!r}: its files share less than two samples of time")
        jitter = max(float(np.std(np.diff(s["t"]))) for s in timed)
        choices["resampled"] = {"rate_hz": 1.0 / dt, "start_s": start, "end_s": end, "stamp_jitter_s": jitter}
        merged = {}
        for _, signals in parts:
            t = signals["t"]
            for name, values in signals.items():
                if name == "t":
                    continue
                if name in INPUT_SIGNALS:  # commands are held: the last one sent at or before each instant
                    index = np.clip(np.searchsorted(t, grid + 1e-12, side="right") - 1, 0, len(t) - 1)
                    merged[name] = values[index]
                else:
                    series = np.unwrap(values) if name == "theta" else values
                    if name == "theta" and not np.array_equal(series, values):
                        choices["theta"] = "unwrapped"
                    merged[name] = np.interp(grid, t, series)
        t = grid - grid[0]
    else:
        if rate is None:
            raise DataError(f"run {run_id!r}: its files have no time column; give 'rate_hz' in the mapping")
        lengths = [len(next(iter(signals.values()))) for _, signals in parts]
        n = min(lengths)
        if max(lengths) - n > 1:
            raise DataError(
                f"run {run_id!r}: its files have {', '.join(map(str, lengths))} rows; without time columns they must "
                "agree to within one sample"
            )
        dropped = {str(p): len(next(iter(s.values()))) - n for p, s in parts if len(next(iter(s.values()))) > n}
        if dropped:
            choices["dropped_final_samples"] = dropped
        merged = {name: values[:n] for _, signals in parts for name, values in signals.items()}
        t = np.arange(n) / rate
    theta = np.unwrap(merged["theta"])
    if not np.array_equal(theta, merged["theta"]):
        choices["theta"] = "unwrapped"
    if "omega" not in merged:
        merged["omega"] = np.gradient(theta, t)
        choices["omega"] = "derived from theta (central differences)"
    if "delta" not in merged:
        merged["delta"] = merged["delta_cmd"].copy()
        choices["delta"] = "the held steering command (no measured steering angle)"
    states = np.column_stack([merged["x"], merged["y"], theta, merged["v"], merged["omega"], merged["delta"]])
    inputs = np.column_stack([merged[car.drive_input], merged["delta_cmd"]])
    meta: dict[str, Any] = {"run_id": run_id, "maneuver": "log", "import": choices}
    if car != NIGEL:  # a Nigel log reads as Nigel's runs do
        meta["vehicle"] = car.to_dict()
    return Trajectory(t=t, states=states, inputs=inputs, meta=meta, vy=merged.get("vy"))


def import_logs(mapping: str | Path, out: str | Path) -> list[Trajectory]:
    """Read the mapping and its files, build every run, then write ``out/data/<run>.parquet`` and
    ``out/manifest.json`` (a dataset directory ``load_dataset`` reads). Nothing is written if anything fails.

    Raises:
        ConfigError: the mapping is not valid TOML or has a wrong field. DataError: a file or run is unusable.
    """
    mapping = Path(mapping)
    try:
        document = tomllib.loads(mapping.read_text())
    except FileNotFoundError:
        raise ConfigError(f"mapping {mapping}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"mapping {mapping}: invalid TOML ({first_line(error)})") from None
    rate, files = _check_mapping(document, f"mapping {mapping}")
    car = _vehicle(document, mapping, f"mapping {mapping}")
    _check_inputs(files, car, f"mapping {mapping}")
    runs = [_assemble(run_id, parts, rate, car) for run_id, parts in sorted(_runs(mapping, files).items())]
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    entries = {}
    for run in runs:
        path = run.to_parquet(out / "data" / f"{run.run_id}.parquet")
        with Path(path).open("rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
        entries[run.run_id] = {
            "run_id": run.run_id,
            "maneuver": "log",
            "status": "done",
            "file": f"data/{run.run_id}.parquet",
            "sha256": digest,
            "rows": len(run.t),
        }
    manifest = {"format": MANIFEST_FORMAT, "name": mapping.stem, "spec": {"import": str(mapping)}, "runs": entries}
    write_manifest(out / MANIFEST_NAME, manifest)
    return runs

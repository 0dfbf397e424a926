"""Recorded logs into a dataset directory: ``testbed import MAPPING.toml --out DIR``.

A mapping (TOML; its format and checks: ``testbed.data.mapping``) names, per file of a run, which column is which
canonical signal::

    vehicle = "nigel"                         # the vehicle (name or spec file): its inputs are what the logs hold
                                              # (nigel: tau, delta_cmd; f1tenth: speed_cmd, delta_cmd)
    rate_hz = 30.0                            # the sample rate (files without a time column; the resampled grid)
    [[files]]
    glob = "measurement_*/trajectory.csv"     # one run per matched parent directory (absolute patterns too)
    header = false                            # headerless: ``columns`` lists the signals by position
    columns = ["x", "y", "theta", "v"]        # "_" skips a column
    [[files]]
    glob = "measurement_*/input.csv"
    header = true                             # with a header: ``columns`` maps signal -> column name
    columns = { t = "stamp", tau = "throttle", delta_cmd = "steer" }
    units = { t = "ms", delta_cmd = "deg" }   # optional: m, mm, cm, rad, deg, s, ms, us, ns, m/s, km/h, mm/s

CSV (any delimiter: sniffed, or ``delimiter``, one character or several) and Parquet are read. x, y, theta, v and
the inputs are required. The importer unwraps theta; where a run's files have time columns it resamples them onto
one fixed-rate grid over the span they share (states interpolated, commands held; a gap in a file of states longer
than ``MAX_GAP_S`` or ten periods is refused, and a grid may hold ``MAX_ROWS``); where they have none it aligns
them by index, and files that differ in length by one sample (states often include the final one) are cut to
the shorter. It derives omega from theta where it is missing, takes delta as the held command where it is
missing, and writes every such choice into the run's metadata (``import``). Every value must be finite and within
the vehicle's ``signal_limits``. Nothing is written until every run of the mapping has been read and checked: a
bad mapping or file exits with one line naming the file and field, and leaves ``--out`` as it was.

ROS bags are read too: an entry with ``topic = "/odom"`` maps signals to field paths of that topic's messages
(``testbed.data.rosbag``), its glob matches bags (ROS 2 and ROS 1), and each bag is one run made of all the topics
mapped from it.

An existing ``--out`` may be empty or hold an earlier import of the same mapping: the runs read again replace
theirs, the others stay listed. A folder holding anything else's dataset (a campaign, another mapping's import, run
files without a manifest) is refused. The run files and the manifest are written to a staging folder first and
then renamed into place, so a failure while writing leaves the earlier dataset as it was.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import math
import os
import re
import shutil
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.car.spec import VehicleSpec, load_vehicle
from testbed.car.vehicle import NIGEL
from testbed.data.manifest import MANIFEST_FORMAT, MANIFEST_NAME, read_manifest, write_manifest
from testbed.data.mapping import (
    INPUT_SIGNALS,
    MAX_GAP_S,
    MAX_ROWS,
    REQUIRED_STATES,
    STATE_SIGNALS,
    UNITS,
    check_mapping,
    signal_limits,
)
from testbed.data.rosbag import STAMPS, is_bag, read_topic
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError, DataError, first_line

STAGING = ".import-staging"
"""The folder inside ``--out`` where an import writes its files before renaming them into place."""
_WILDCARDS = re.compile(r"[*?\[]")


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
            # several characters are a literal separator (pandas would read them as a regular expression and warn
            # that it falls back to its python engine); one is the C engine's, its columns typed in one pass
            options: dict[str, Any] = {"sep": delimiter, "low_memory": False}
            if len(delimiter) > 1:
                options = {"sep": re.escape(delimiter), "engine": "python"}
            frame = pd.read_csv(path, header=0 if header else None, skipinitialspace=True, **options)
    except (OSError, ValueError, csv.Error, pd.errors.ParserError, UnicodeDecodeError) as error:
        raise DataError(f"{path}: cannot read it as a table ({first_line(error)})") from None
    if len(frame) < 2:
        raise DataError(f"{path}: {len(frame)} data rows; a run's file needs at least two samples")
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


def _glob(folder: Path, pattern: str, where: str) -> tuple[Path, list[Path]]:
    """(the folder run ids are counted from, the paths ``pattern`` matches, sorted). A relative pattern is the
    mapping's folder's; an absolute one is matched from its root, and its runs are named from the mapping's folder
    where its fixed part (before the first wildcard) lies in it, else from that fixed part."""
    path = Path(pattern)
    try:
        if not path.is_absolute():
            return folder, sorted(folder.glob(pattern))
        matches = sorted(Path(path.anchor).glob(str(path.relative_to(path.anchor))))
    except (ValueError, NotImplementedError) as error:
        problem = first_line(error)
        raise ConfigError(f"{where}: 'glob' {pattern!r} is not a pattern pathlib can match ({problem})") from None
    fixed = Path(path.anchor)
    for part in path.parent.parts[1:]:
        if _WILDCARDS.search(part):
            break
        fixed /= part
    return (folder if fixed.is_relative_to(folder.absolute()) else fixed), matches


def _runs(
    mapping: Path, files: list[dict[str, Any]], car: VehicleSpec
) -> dict[str, list[tuple[Path, dict[str, np.ndarray]]]]:
    """Each run's files (one run per parent directory of a match; a topic's, one per bag, "<bag>:<topic>"), read
    and checked (``_check_values``)."""
    runs: dict[str, list[tuple[Path, dict[str, np.ndarray]]]] = {}
    bags: dict[str, Path] = {}
    limits = signal_limits(car)
    for k, entry in enumerate(files):
        topic, where = entry.get("topic"), f"{mapping}: files[{k}]"
        base, found = _glob(mapping.parent, entry["glob"], where)
        if topic:
            for path in found:
                if path.is_dir() and not is_bag(path):
                    raise DataError(
                        f"{where}: {path} is a folder but no ROS 2 bag (it holds no metadata.yaml); a topic's glob "
                        "must match bag folders, .mcap and .bag files only"
                    )
        matches = [p for p in found if (is_bag(p) if topic else p.is_file())]
        if not matches:
            kind = "bag (a folder with metadata.yaml, a .mcap or a ROS 1 .bag file)" if topic else "file"
            raise DataError(f"{where}: glob {entry['glob']!r} matches no {kind} under {base}")
        for path in matches:
            if topic:  # one run per bag: the directory's name or the file's stem
                run_id = path.name if path.is_dir() else path.stem
            else:
                parent = path.parent.relative_to(base) if path.is_relative_to(base) else path.parent
                run_id = "_".join(p for p in parent.parts if p not in ("..", parent.anchor)) or path.stem
            run_id = "".join(c if c.isalnum() or c in "-._" else "-" for c in run_id)
            if topic and bags.setdefault(run_id, path) != path:
                raise DataError(f"{where}: bags {bags[run_id]} and {path} are both run {run_id!r}")
            label = Path(f"{path}:{topic}") if topic else path
            signals = _read_file(path, entry)
            _check_values(label, signals, limits, "message" if topic else "row")
            runs.setdefault(run_id, []).append((label, signals))
    return runs


def _check_values(label: Path, signals: dict[str, np.ndarray], limits: dict[str, tuple[float, str]], row: str) -> None:
    """At least two samples; every value within its ``signal_limits``; a file of states stamped without a gap
    longer than ``MAX_GAP_S`` or ten median periods (``DataError`` naming the file, the field and the row)."""
    n = len(next(iter(signals.values())))
    if n < 2:
        raise DataError(f"{label}: {n} {row}s of data; a run's file needs at least two samples")
    for signal, values in signals.items():
        if signal in limits:
            limit, why = limits[signal]
            over = np.abs(values) > limit
            if over.any():
                k = int(np.argmax(over))
                raise DataError(
                    f"{label}: field {signal!r}: {values[k]:.6g} at {row} {k} is outside ±{limit:.6g} ({why})"
                )
    if "t" not in signals:
        return
    steps = np.diff(signals["t"])
    if not (steps > 0).all():
        k = int(np.argmax(steps <= 0))
        raise DataError(f"{label}: field 't': time stamps must increase strictly ({row} {k + 1} is not after {k})")
    if not any(s in STATE_SIGNALS for s in signals):
        return  # commands alone may pause: each is held until the next
    longest = max(MAX_GAP_S, 10 * float(np.median(steps)))
    if (steps > longest).any():
        k = int(np.argmax(steps > longest))
        raise DataError(
            f"{label}: field 't': a gap of {steps[k]:.6g} s between {row}s {k} and {k + 1} (at most {longest:.3g} s "
            "is interpolated over); cut the log there, or split it into two runs"
        )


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
    names: dict[str, Path] = {}
    for path, signals in parts:
        for signal in signals:
            if signal != "t" and names.setdefault(signal, path) != path:
                raise DataError(f"run {run_id!r}: signal {signal!r} is in two of its files, {names[signal]} and {path}")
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
    if timed:  # (each file's stamps increase: _check_values)
        start = max(float(s["t"][0]) for s in timed)
        end = min(float(s["t"][-1]) for s in timed)
        dt = 1.0 / rate if rate else float(np.median(np.diff(timed[0]["t"])))
        rows = math.floor((end - start) / dt + 1e-9) + 1 if end > start else 0
        if rows > MAX_ROWS:
            raise DataError(
                f"run {run_id!r}: {end - start:.6g} s at {1 / dt:.6g} Hz is {rows} rows, more than {MAX_ROWS}; "
                "lower 'rate_hz', or split the log into runs"
            )
        grid = start + np.arange(rows) * dt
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
    ``out/manifest.json`` (a dataset directory ``load_dataset`` reads). Nothing is written if anything fails, and an
    earlier import of the same mapping in ``out`` is kept where this one does not replace it (module docstring).

    Raises:
        ConfigError: the mapping is not valid TOML or has a wrong field; ``out`` holds another dataset.
        DataError: a file or run is unusable.
    """
    mapping = Path(mapping)
    try:
        document = tomllib.loads(mapping.read_text())
    except FileNotFoundError:
        raise ConfigError(f"mapping {mapping}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"mapping {mapping}: invalid TOML ({first_line(error)})") from None
    rate, files = check_mapping(document, f"mapping {mapping}", STAMPS)
    car = _vehicle(document, mapping, f"mapping {mapping}")
    _check_inputs(files, car, f"mapping {mapping}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    kept = _earlier_import(out, mapping)
    runs = [_assemble(run_id, parts, rate, car) for run_id, parts in sorted(_runs(mapping, files, car).items())]
    _write(out, mapping, runs, kept)
    return runs


def _earlier_import(out: Path, mapping: Path) -> dict[str, dict[str, Any]]:
    """The run entries of an earlier import of ``mapping`` in ``out`` (none for a folder without a dataset).

    Raises:
        ConfigError: ``out`` holds a campaign, another mapping's import, or run files without a manifest.
        DataError: its manifest cannot be read (``testbed.data.manifest.read_manifest``).
    """
    manifest = out / MANIFEST_NAME
    if not manifest.is_file():
        if any((out / "data").glob("*.parquet")):
            raise ConfigError(
                f"--out {out}: holds run files (data/*.parquet) but no {MANIFEST_NAME}; import into another folder"
            )
        return {}
    document = read_manifest(manifest)
    made_by = document["spec"].get("import")
    if not isinstance(made_by, str):
        raise ConfigError(
            f"--out {out}: holds the dataset of campaign {document.get('name')!r}; an import would replace its "
            "manifest: pass another --out"
        )
    if Path(made_by).resolve() != mapping.resolve():
        raise ConfigError(f"--out {out}: holds the import of mapping {made_by}, not {mapping}: pass another --out")
    return {entry["run_id"]: entry for entry in document["runs"]}


def _write(out: Path, mapping: Path, runs: list[Trajectory], kept: dict[str, dict[str, Any]]) -> None:
    """Write ``runs`` and the manifest listing them (after the ``kept`` entries of an earlier import) into a
    staging folder, then rename them into ``out``: an error while writing leaves ``out`` as it was."""
    staging = out / STAGING
    shutil.rmtree(staging, ignore_errors=True)  # what a killed import left
    entries = dict(kept)
    try:
        for run in runs:
            path = run.to_parquet(staging / "data" / f"{run.run_id}.parquet")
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
        spec = {"import": str(mapping.resolve())}
        manifest = {"format": MANIFEST_FORMAT, "name": mapping.stem, "spec": spec, "runs": entries}
        write_manifest(staging / MANIFEST_NAME, manifest)
        (out / "data").mkdir(parents=True, exist_ok=True)
        for run in runs:  # renames within one file system: they cannot run out of space
            os.replace(staging / "data" / f"{run.run_id}.parquet", out / "data" / f"{run.run_id}.parquet")
        os.replace(staging / MANIFEST_NAME, out / MANIFEST_NAME)
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(staging)

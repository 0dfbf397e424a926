"""Datasets: the runs of one or more campaigns, loaded, checked and split by run (docs/design.md §5).

``load_dataset`` reads campaign directories (``manifest.json`` plus ``data/<run_id>.parquet``), folders of
run files, or single run files into a ``Dataset``: an immutable, ordered collection of ``Trajectory``
objects with one sample period. Every file goes through ``Trajectory.from_parquet``, so a damaged file
fails with a one-line ``DataError`` naming the file, the column and the problem; a campaign's manifest is
checked too (each "done" run's file exists and matches its recorded sha256 and row count).

``split`` divides a dataset into train and test sets (never inside a run), holding out whole conditions or
runs (``testbed.data.splits``), reproducible from a seed, or by lists of run ids; its ``DatasetSplit`` says in
one line what it held out and why.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.angles import wrap_angle
from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.data.manifest import MANIFEST_NAME, read_manifest_runs
from testbed.data.splits import hold_out, listed
from testbed.data.trajectory import COLUMNS, IDENTITY_COLUMNS, PARAM_PREFIX, Trajectory
from testbed.errors import ConfigError, DataError

TEST_FRACTION = 0.2
"""The share of the runs (or of the throttle levels) ``split`` holds out unless told otherwise."""
_DT_RTOL = 1e-6  # the relative tolerance validate_frame allows within a run


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """An immutable, ordered collection of runs that share one sample period.

    Iterating yields the ``Trajectory`` objects; indexing takes a run id. The trajectories' arrays are
    shared, not copied: treat them as read-only.

    Attributes:
        runs: the runs, in load order; each run's ``meta["run_id"]`` is unique and non-empty.
        sources: where each run came from (its file, or ``"<memory>"``), same length as ``runs``; used
            in error messages.

    Raises:
        DataError: a run without a run id, two runs with the same id, or two runs with different sample
            periods (the message names both runs, their sources and periods).
    """

    runs: tuple[Trajectory, ...]
    sources: tuple[str, ...] = dataclasses.field(default=(), kw_only=True)
    _index: Mapping[str, int] = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        runs = tuple(self.runs)
        sources = tuple(str(s) for s in self.sources) or ("<memory>",) * len(runs)
        if len(sources) != len(runs):
            raise DataError(f"dataset: {len(sources)} sources for {len(runs)} runs; pass one source per run")
        index: dict[str, int] = {}
        for k, (run, source) in enumerate(zip(runs, sources, strict=True)):
            if not isinstance(run, Trajectory):
                raise DataError(f"dataset: run {k} is a {type(run).__name__}, expected a Trajectory")
            if not run.run_id:
                raise DataError(f"{source}: run {k} has no 'run_id' in its metadata")
            if run.run_id in index:
                first = sources[index[run.run_id]]
                where = f"{source} (given twice)" if first == source else f"{first} and in {source}"
                raise DataError(f"duplicate run id {run.run_id!r}: in {where}")
            index[run.run_id] = k
        object.__setattr__(self, "runs", runs)
        object.__setattr__(self, "sources", sources)
        object.__setattr__(self, "_index", index)
        _check_common_dt(runs, sources)

    def __len__(self) -> int:
        return len(self.runs)

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self.runs)

    def __contains__(self, run_id: object) -> bool:
        return isinstance(run_id, str) and run_id in self._index

    def __getitem__(self, run_id: str) -> Trajectory:
        """The run with this id.

        Raises:
            KeyError: no run has this id.
        """
        try:
            return self.runs[self._index[run_id]]
        except (KeyError, TypeError):
            raise KeyError(f"no run {run_id!r} in the dataset ({len(self)} runs)") from None

    def __repr__(self) -> str:
        counts = ", ".join(f"{name}: {n}" for name, n in self.maneuver_counts().items())
        return f"Dataset({len(self)} runs, dt={self.dt:.6g} s, {{{counts}}})"

    def vehicle(self) -> VehicleSpec:
        """The vehicle the runs were driven with (their metadata's ``vehicle``; Nigel's runs have none).

        Raises:
            DataError: runs of different vehicles (naming two), or a malformed ``vehicle``.
        """
        found: dict[str, tuple[VehicleSpec, str]] = {}
        for run, source in zip(self.runs, self.sources, strict=True):
            raw = run.meta.get("vehicle")
            try:
                car = NIGEL if raw is None else VehicleSpec.from_dict(raw, f"{source}: metadata 'vehicle'")
            except ConfigError as error:
                raise DataError(str(error)) from None
            found.setdefault(car.name, (car, run.run_id))
            if found[car.name][0] != car or len(found) > 1:
                (a, (_, ra)), (b, (_, rb)) = next(iter(found.items())), (car.name, (car, run.run_id))
                raise DataError(f"dataset: runs of different vehicles: {ra!r} ({a}) and {rb!r} ({b})")
        return next(iter(found.values()))[0] if found else NIGEL

    @property
    def run_ids(self) -> tuple[str, ...]:
        """Each run's id, in order."""
        return tuple(run.run_id for run in self.runs)

    @property
    def maneuvers(self) -> tuple[str, ...]:
        """Each run's maneuver (``meta["maneuver"]``, ``"unknown"`` if absent), in order."""
        return tuple(run.maneuver for run in self.runs)

    @property
    def dt(self) -> float:
        """The common sample period, s (NaN for an empty dataset)."""
        return self.runs[0].dt if self.runs else math.nan

    def maneuver_counts(self) -> dict[str, int]:
        """Number of runs per maneuver, maneuvers sorted by name."""
        return dict(sorted(Counter(self.maneuvers).items()))

    def select(
        self, *, maneuvers: str | Iterable[str] | None = None, run_ids: str | Iterable[str] | None = None
    ) -> Dataset:
        """The runs whose maneuver is in ``maneuvers`` and whose id is in ``run_ids`` (None: no filter).

        Order is kept; names that match no run are allowed (the result may be empty).
        """
        wanted_maneuvers = _name_set(maneuvers)
        wanted_ids = _name_set(run_ids)
        keep = [
            k
            for k, run in enumerate(self.runs)
            if (wanted_maneuvers is None or run.maneuver in wanted_maneuvers)
            and (wanted_ids is None or run.run_id in wanted_ids)
        ]
        return self._subset(keep)

    def split(
        self,
        *,
        test_fraction: float | None = None,
        seed: int | None = None,
        by: str | None = None,
        train_runs: str | Iterable[str] | None = None,
        test_runs: str | Iterable[str] | None = None,
    ) -> DatasetSplit:
        """(train, test) with what was held out and why: whole conditions (the default) or runs held out, or the
        runs listed; see ``split``."""
        return split(self, test_fraction=test_fraction, seed=seed, by=by, train_runs=train_runs, test_runs=test_runs)

    def summary(self) -> dict[str, Any]:
        """Runs, rows, the sample period and, per maneuver, runs and simulated seconds; JSON-ready."""
        counts = self.maneuver_counts()
        seconds = dict.fromkeys(counts, 0.0)
        for run, maneuver in zip(self.runs, self.maneuvers, strict=True):
            seconds[maneuver] += len(run.t) * run.dt
        summary: dict[str, Any] = {
            "runs": len(self),
            "rows": int(sum(len(run.t) for run in self.runs)),
            "dt_s": self.dt,
            "maneuvers": {m: {"runs": counts[m], "simulated_s": seconds[m]} for m in sorted(counts)},
        }
        measured = [run for run in self.runs if run.truth is not None]
        if measured:  # under realism: how far what the car logged is from the truth (RMS over every row)
            errors = np.concatenate([run.states - run.true_states for run in measured])
            summary["measured_rmse"] = _rmse(errors)
            estimated = [run for run in measured if run.estimates is not None]
            if estimated:
                summary["estimate_rmse"] = _rmse(np.concatenate([run.estimates - run.true_states for run in estimated]))
        return summary

    def to_pandas(self) -> pd.DataFrame:
        """All runs in one long frame, one row per step, in the runs' order: columns ``run_id, maneuver``, then
        every logged column of the runs (``COLUMNS``, ``vy``, ...), then their maneuvers' parameters
        (``param_tau``, ...), each as ``Trajectory.to_pandas`` gives it. A run without a column has NaN there
        (None in a column of strings)."""
        if not self.runs:
            empty = {c: pd.Series(dtype=object) for c in IDENTITY_COLUMNS}
            return pd.DataFrame(empty | {c: pd.Series(dtype=float) for c in COLUMNS})
        frames = [run.to_pandas() for run in self.runs]
        names = list(dict.fromkeys(c for frame in frames for c in frame.columns if c not in IDENTITY_COLUMNS))
        names.sort(key=lambda c: c.startswith(PARAM_PREFIX))  # stable: the logged columns, then the parameters
        lengths = [len(frame) for frame in frames]
        columns = {
            name: _concatenated([frame[name].to_numpy() if name in frame else None for frame in frames], lengths)
            for name in (*IDENTITY_COLUMNS, *names)
        }
        return pd.DataFrame(columns)

    def _subset(self, keep: Iterable[int]) -> Dataset:
        keep = list(keep)
        return Dataset(tuple(self.runs[k] for k in keep), sources=tuple(self.sources[k] for k in keep))


def load_dataset(*sources: str | Path) -> Dataset:
    """Load runs from campaign directories, folders of run files, or run files.

    Args:
        *sources: each one of
            - a campaign directory (holding ``manifest.json``) or its ``manifest.json``: the runs whose
              status is ``"done"``, in manifest order, each checked against its manifest entry;
            - a folder of ``.parquet`` run files (not recursive), in file-name order;
            - a run file.

    Returns:
        The runs of all sources, in order. A run whose metadata lacks ``run_id`` (or ``maneuver``) gets
        it from its manifest entry, else ``run_id`` from the file name.

    Raises:
        DataError: a missing source; a damaged run file (``"<file>: column '<c>': <problem>"``); a
            malformed manifest (naming the field); a "done" run whose file is missing or whose sha256 or
            row count differs from the manifest; duplicate run ids; different sample periods; no runs.
            Messages are one line.
    """
    if not sources:
        raise DataError("load_dataset: no sources given; pass campaign directories, folders or .parquet files")
    runs: list[Trajectory] = []
    files: list[str] = []
    for source in sources:
        for run, path in _load_source(Path(source)):
            runs.append(run)
            files.append(str(path))
    if not runs:
        names = ", ".join(str(s) for s in sources)
        raise DataError(f"no runs to load from {names} (no 'done' runs in the manifests, no .parquet files)")
    return Dataset(tuple(runs), sources=tuple(files))


@dataclasses.dataclass(frozen=True, eq=False)
class DatasetSplit:
    """A dataset's runs split into training and test sets, and what was held out and why.

    Unpacks and indexes as the pair ``(train, test)``: ``train, test = dataset.split(seed=0)``.

    Attributes:
        train: the training runs, in the dataset's order.
        test: the held-out runs, in the dataset's order (empty for ``test_fraction=0``).
        description: one line for a command to print, e.g. ``"held out 11 of 25 runs: the whole throttle level
            tau=0.8, every maneuver and direction (split by condition, test_fraction 0.2, seed 0)"``.
    """

    train: Dataset
    test: Dataset
    description: str

    def __iter__(self) -> Iterator[Dataset]:
        return iter((self.train, self.test))

    def __len__(self) -> int:
        return 2

    def __getitem__(self, index: int) -> Dataset:
        return (self.train, self.test)[index]


def split(
    dataset: Dataset,
    *,
    test_fraction: float | None = None,
    seed: int | None = None,
    by: str | None = None,
    train_runs: str | Iterable[str] | None = None,
    test_runs: str | Iterable[str] | None = None,
) -> DatasetSplit:
    """Split a dataset into train and test sets: by condition, by run (``testbed.data.splits``), or as listed.

    ``"condition"`` (the default) holds out whole throttle levels, so that no test run has its mirror image or a
    repeat in the training set; ``"run"`` draws runs per maneuver (round(test_fraction * k) of a maneuver's k
    runs, at least 1 and at most k - 1; a maneuver with one run trains). Either depends only on the seed and
    the runs' ids, maneuvers and parameters, not on load order. With ``train_runs`` or ``test_runs`` the lists
    decide instead (``testbed.data.splits.listed``).

    Args:
        dataset: the runs to split.
        test_fraction: share of the runs (or of the throttle levels) to hold out, in [0, 1) (default
            ``TEST_FRACTION``); 0 holds out nothing (every run trains).
        seed: non-negative integer seed; required unless the runs are listed (then unused).
        by: ``"condition"`` (default) or ``"run"``.
        train_runs: ids of the runs to train on (a string: one id); the others are held out unless
            ``test_runs`` is given too.
        test_runs: ids of the runs to hold out; the others train unless ``train_runs`` is given too.

    Returns:
        (train, test) and its description: disjoint, each in the dataset's order; together all runs, except the
        runs in neither list when both lists are given.

    Raises:
        ConfigError: an unknown ``by``, ``test_fraction`` outside [0, 1), ``seed`` missing or not a non-negative
            integer, (by condition) maneuvers that share no throttle level; lists given with ``by`` or
            ``test_fraction``, a listed id that is no run of the dataset, an id in both lists, or lists that
            leave no run to train on. One line, naming the argument (and the id).
    """
    if train_runs is not None or test_runs is not None:
        given = [
            f"{name}={value!r}" for name, value in (("by", by), ("test_fraction", test_fraction)) if value is not None
        ]
        if given:
            raise ConfigError(f"split: train_runs/test_runs replace by and test_fraction; got {', '.join(given)} too")
        held = listed(dataset.run_ids, train_runs=train_runs, test_runs=test_runs)
    else:
        if seed is None:
            raise ConfigError("split: seed must be given (a non-negative integer), or the runs listed (test_runs=...)")
        params = [run.meta.get("params") or {} for run in dataset.runs]
        fraction = TEST_FRACTION if test_fraction is None else test_fraction
        held = hold_out(
            dataset.run_ids,
            dataset.maneuvers,
            params,
            by="condition" if by is None else by,
            test_fraction=fraction,
            seed=seed,
        )
    train = [k for k, run_id in enumerate(dataset.run_ids) if run_id in held.train]
    test = [k for k, run_id in enumerate(dataset.run_ids) if run_id in held.test]
    return DatasetSplit(dataset._subset(train), dataset._subset(test), held.description)


def _load_source(source: Path) -> list[tuple[Trajectory, Path]]:
    if source.is_dir() and (source / MANIFEST_NAME).is_file():
        return _load_campaign(source / MANIFEST_NAME)
    if source.is_file() and source.suffix == ".json":
        return _load_campaign(source)
    if source.is_dir():
        files = sorted(p for p in source.glob("*.parquet") if p.is_file() and not p.name.startswith("."))
        if not files:
            raise DataError(f"{source}: no {MANIFEST_NAME} and no .parquet files in this folder")
        return [(_read_run(path), path) for path in files]
    if source.is_file():
        return [(_read_run(source), source)]
    raise DataError(f"{source}: no such file or directory")


def _load_campaign(manifest: Path) -> list[tuple[Trajectory, Path]]:
    entries = read_manifest_runs(manifest)
    loaded = []
    for k, entry in enumerate(entries):
        if entry["status"] != "done":
            continue
        field = f"runs[{k}]"
        run_id = entry["run_id"]
        path = manifest.parent / entry["file"]
        if not path.is_file():
            raise DataError(f"{manifest}: run {run_id!r} is done but its file {path} is missing")
        expected = entry.get("sha256")
        if expected is not None:
            with path.open("rb") as f:
                actual = hashlib.file_digest(f, "sha256").hexdigest()
            if actual != expected.lower():
                raise DataError(
                    f"{manifest}: run {run_id!r}: file {path} has sha256 {actual[:16]}…, the manifest says "
                    f"{expected[:16]}… (the file changed after the campaign wrote it; re-run the run)"
                )
        run = _read_run(path, defaults={"run_id": run_id, "maneuver": entry.get("maneuver")})
        if run.run_id != run_id:
            raise DataError(f"{manifest}: field '{field}.run_id' is {run_id!r} but {path} holds run {run.run_id!r}")
        rows = entry.get("rows")
        if rows is not None and rows != len(run.t):
            raise DataError(f"{manifest}: field '{field}.rows' is {rows} but {path} has {len(run.t)} rows")
        loaded.append((run, path))
    return loaded


def _read_run(path: Path, *, defaults: Mapping[str, Any] | None = None) -> Trajectory:
    """``Trajectory.from_parquet``, with a metadata check; fills missing ``run_id`` and ``maneuver``."""
    run = Trajectory.from_parquet(path)
    if not isinstance(run.meta, dict):
        raise DataError(f"{path}: metadata key 'testbed' must be a JSON object, got {type(run.meta).__name__}")
    fill = {"run_id": path.stem, **{k: v for k, v in (defaults or {}).items() if v is not None}}
    missing = {k: v for k, v in fill.items() if not run.meta.get(k)}
    if missing:
        run = dataclasses.replace(run, meta={**run.meta, **missing})
    return run


def _concatenated(parts: list[np.ndarray | None], lengths: list[int]) -> np.ndarray:
    """The runs' values of one column, end to end; a run without it (None) gets NaN, or None among strings."""
    numeric = all(part is None or part.dtype.kind in "fiub" for part in parts)
    fill, dtype = (np.nan, float) if numeric else (None, object)
    return np.concatenate([np.full(n, fill, dtype) if p is None else p for p, n in zip(parts, lengths, strict=True)])


def _rmse(errors: np.ndarray) -> dict[str, float]:
    """RMS of (x, y, theta, v, omega, delta) errors ``(n, 6)``: ``position_m`` (Euclidean), ``theta_rad`` (wrapped),
    ``v_mps``, ``omega_radps``, ``delta_rad``."""
    theta = wrap_angle(errors[:, 2])
    return {
        "position_m": float(np.sqrt(np.mean(errors[:, 0] ** 2 + errors[:, 1] ** 2))),
        "theta_rad": float(np.sqrt(np.mean(theta**2))),
        "v_mps": float(np.sqrt(np.mean(errors[:, 3] ** 2))),
        "omega_radps": float(np.sqrt(np.mean(errors[:, 4] ** 2))),
        "delta_rad": float(np.sqrt(np.mean(errors[:, 5] ** 2))),
    }


def _name_set(names: str | Iterable[str] | None) -> set[str] | None:
    if names is None:
        return None
    return {names} if isinstance(names, str) else set(names)


def _check_common_dt(runs: tuple[Trajectory, ...], sources: tuple[str, ...]) -> None:
    if not runs:
        return
    dt0 = runs[0].dt
    for run, source in zip(runs[1:], sources[1:], strict=True):
        if not abs(run.dt - dt0) <= _DT_RTOL * dt0:
            raise DataError(
                f"sample periods differ: run {runs[0].run_id!r} ({sources[0]}) has dt {dt0:.6g} s, run "
                f"{run.run_id!r} ({source}) has dt {run.dt:.6g} s; all runs of a dataset must share one "
                "period (load them separately or resample)"
            )

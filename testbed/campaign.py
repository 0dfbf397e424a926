"""Maneuver campaigns: a TOML spec expanded into runs, executed on any ``concurrent.futures.Executor``.

A spec names a plant and variant, a root seed and groups of maneuvers with parameter grids::

    name = "demo"
    root_seed = 7
    plant = "nigel"                 # optional, default nigel
    [variant]                       # optional plant settings
    mu = 0.4
    [[maneuvers]]
    maneuver = "skidpad"
    grid = { tau = [0.2, 0.6], delta = [0.1047, 0.5236], direction = ["ccw", "cw"] }
    params = { }                    # optional fixed parameters
    duration_s = "auto"             # or seconds; auto: the maneuver's own default
    repeats = 1                     # runs per grid point (different seeds)

Everything is validated before anything runs. Each run's seed derives from the root seed and its run
id. Outputs (DESIGN.md §5): ``manifest.json``, ``data/<run_id>.parquet``, ``rrd/<run_id>.rrd``,
``overview.png``. Writes are atomic; re-running finishes only what is missing and verifies (SHA-256)
what is there; a failed run is recorded with its error and the campaign goes on.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import itertools
import json
import math
import multiprocessing
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from testbed import __version__
from testbed.errors import ConfigError, DataError, InputError, PhysicsDivergenceError
from testbed.maneuvers import MANEUVERS, make_maneuver
from testbed.plant import make_plant, parse_settings
from testbed.trajectory import Trajectory, cleanup_temporaries, write_atomic

BUILTIN_DIR = Path(__file__).resolve().parent / "campaigns"
MANIFEST_FORMAT = "testbed-campaign/1"
_TOP_KEYS = {"name", "root_seed", "plant", "variant", "maneuvers"}
_GROUP_KEYS = {"maneuver", "grid", "params", "duration_s", "repeats"}


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: what to drive, for how long, with which seed."""

    run_id: str
    maneuver: str
    params: dict[str, Any]
    seed: int
    duration_s: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True, kw_only=True)
class CampaignSpec:
    """A validated campaign: plant, variant, root seed and the expanded runs."""

    name: str
    root_seed: int
    plant: str
    variant: dict[str, Any]
    maneuvers: tuple[dict[str, Any], ...]
    runs: tuple[RunSpec, ...]

    def to_dict(self) -> dict[str, Any]:
        """The spec as written (plant, variant, groups), JSON-ready; runs are listed in the manifest."""
        return {
            "name": self.name,
            "root_seed": self.root_seed,
            "plant": self.plant,
            "variant": self.variant,
            "maneuvers": list(self.maneuvers),
        }


def derive_seed(root_seed: int, run_id: str) -> int:
    """A run's seed from the root seed and its id (stable across processes and machines), < 2**63."""
    state = np.random.SeedSequence(entropy=root_seed, spawn_key=tuple(run_id.encode())).generate_state(2)
    return int((int(state[0]) << 31) ^ int(state[1]))


def builtin_names() -> list[str]:
    """Names of the built-in campaign specs."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def load_spec(source: str | Path) -> CampaignSpec:
    """A campaign spec from a TOML file or a built-in name (``builtin_names()``).

    Raises:
        ConfigError: a one-line message naming the file, the entry and the field that is wrong.
    """
    text_source = str(source)
    path = Path(text_source)
    if not path.suffix and not path.exists() and (BUILTIN_DIR / f"{text_source}.toml").exists():
        path = BUILTIN_DIR / f"{text_source}.toml"
    if not path.is_file():
        raise ConfigError(
            f"campaign {text_source!r}: no such file, and not a built-in campaign ({', '.join(builtin_names())})"
        )
    try:
        document = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"campaign file {path}: invalid TOML: {error}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"campaign file {path}: not a text file") from None
    try:
        return parse_spec(document, default_name=path.stem)
    except ConfigError as error:
        raise ConfigError(f"campaign file {path}: {error}") from None


def parse_spec(document: Mapping[str, Any], *, default_name: str = "campaign") -> CampaignSpec:
    """Validate a campaign document (the parsed TOML) and expand its runs.

    Raises:
        ConfigError: unknown key, wrong type, out-of-range value, unknown maneuver, duplicate run.
    """
    unknown = set(document) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"unknown key {sorted(unknown)[0]!r}; valid keys: {', '.join(sorted(_TOP_KEYS))}")
    name = document.get("name", default_name)
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_." for c in name):
        raise ConfigError(f"'name' must be a non-empty string of letters, digits, '-', '_', '.', got {name!r}")
    root_seed = document.get("root_seed", 0)
    if not isinstance(root_seed, int) or isinstance(root_seed, bool) or root_seed < 0:
        raise ConfigError(f"'root_seed' must be an integer >= 0, got {root_seed!r}")
    plant = document.get("plant", "nigel")
    if not isinstance(plant, str):
        raise ConfigError(f"'plant' must be a string, got {plant!r}")
    variant = document.get("variant", {})
    if not isinstance(variant, dict):
        raise ConfigError(f"'variant' must be a table of plant settings, got {variant!r}")
    parse_settings(plant, variant)
    groups = document.get("maneuvers")
    if not isinstance(groups, list) or not groups or not all(isinstance(g, dict) for g in groups):
        raise ConfigError("'maneuvers' must be a non-empty array of tables ([[maneuvers]])")

    runs: list[RunSpec] = []
    seen: set[str] = set()
    for index, group in enumerate(groups):
        where = f"maneuvers[{index}]"
        for spec in _expand_group(group, where):
            run_id = spec[0]
            if run_id in seen:
                raise ConfigError(f"{where}: run {run_id!r} appears twice; change a grid value or use 'repeats'")
            seen.add(run_id)
            runs.append(RunSpec(run_id, spec[1], spec[2], derive_seed(root_seed, run_id), spec[3]))
    return CampaignSpec(
        name=name, root_seed=root_seed, plant=plant, variant=dict(variant), maneuvers=tuple(groups), runs=tuple(runs)
    )


def _expand_group(group: Mapping[str, Any], where: str) -> Iterator[tuple[str, str, dict[str, Any], float]]:
    unknown = set(group) - _GROUP_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r}; valid keys: {', '.join(sorted(_GROUP_KEYS))}")
    name = group.get("maneuver")
    if not isinstance(name, str):
        raise ConfigError(f"{where}: 'maneuver' must be one of {', '.join(MANEUVERS)}, got {name!r}")
    if name not in MANEUVERS:
        raise ConfigError(f"{where}: unknown maneuver {name!r}; valid maneuvers: {', '.join(MANEUVERS)}")
    where = f"{where} ({name})"
    grid = group.get("grid", {})
    params = group.get("params", {})
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ConfigError(f"{where}: 'grid' must be a table of non-empty arrays, got {grid!r}")
    if not isinstance(params, dict):
        raise ConfigError(f"{where}: 'params' must be a table, got {params!r}")
    both = set(grid) & set(params)
    if both:
        raise ConfigError(f"{where}: {sorted(both)[0]!r} is in both 'grid' and 'params'")
    duration = group.get("duration_s", "auto")
    if duration != "auto" and not (
        isinstance(duration, (int, float))
        and not isinstance(duration, bool)
        and math.isfinite(duration)
        and duration > 0
    ):
        raise ConfigError(f"{where}: 'duration_s' must be a positive number of seconds or \"auto\", got {duration!r}")
    repeats = group.get("repeats", 1)
    if not isinstance(repeats, int) or isinstance(repeats, bool) or not 1 <= repeats <= 10000:
        raise ConfigError(f"{where}: 'repeats' must be an integer in [1, 10000], got {repeats!r}")

    keys = list(grid)
    for values in itertools.product(*(grid[k] for k in keys)):
        point = dict(zip(keys, values, strict=True))
        try:
            maneuver = make_maneuver(name, {**params, **point})
        except (ConfigError, InputError) as error:
            raise ConfigError(f"{where}: {error}") from None
        seconds = maneuver.default_duration() if duration == "auto" else float(duration)
        label = "_".join([name, *(_label(k, v) for k, v in point.items())])
        for r in range(repeats):
            run_id = label if repeats == 1 else f"{label}_r{r}"
            yield run_id, name, maneuver.to_dict(), seconds


def _label(key: str, value: Any) -> str:
    """A file-name-safe piece of a run id: ``tau0.2`` for numbers, the value itself for strings."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"{key}{value:g}"
    text = Path(str(value)).stem or "x"
    return "".join(c if c.isalnum() or c in "-." else "-" for c in text)


@dataclasses.dataclass(frozen=True)
class CampaignResult:
    """What a campaign run did; ``to_dict`` has the keys of DESIGN.md §8."""

    out: Path
    runs: int
    succeeded: int
    failed: int
    wall_s: float
    simulated_s: float
    overview: Path | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "runs": self.runs,
            "succeeded": self.succeeded,
            "failed": self.failed,
            "wall_s": self.wall_s,
            "simulated_s": self.simulated_s,
            "overview": str(self.overview) if self.overview else None,
        }


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def execute_run(run: dict[str, Any], plant: str, variant: dict[str, Any], out: str, rrd: bool, campaign: str) -> dict:
    """Worker: simulate one run, write its Parquet file (and .rrd), report its status.

    Runs in a worker process; returns a manifest entry update. Divergence and bad inputs are reported as
    a failed run, not raised, so the campaign goes on.
    """
    from testbed.simulate import simulate

    start = time.perf_counter()
    out_dir = Path(out)
    spec = RunSpec(**run)
    data_path = out_dir / "data" / f"{spec.run_id}.parquet"
    rrd_path = out_dir / "rrd" / f"{spec.run_id}.rrd"
    try:
        the_plant = make_plant(plant, variant)
        maneuver = make_maneuver(spec.maneuver, spec.params)
        meta = {"campaign": campaign}
        with _recorder(rrd_path, spec.run_id, maneuver) if rrd else _nothing() as sink:
            trajectory = simulate(
                the_plant,
                maneuver,
                duration_s=spec.duration_s,
                seed=spec.seed,
                run_id=spec.run_id,
                sink=sink,
                meta=meta,
            )
        trajectory.to_parquet(data_path)
    except (PhysicsDivergenceError, InputError, ConfigError) as error:
        return {
            "run_id": spec.run_id,
            "status": "failed",
            "error": str(error).splitlines()[0],
            "wall_s": time.perf_counter() - start,
        }
    return {
        "run_id": spec.run_id,
        "status": "done",
        "error": None,
        "file": f"data/{spec.run_id}.parquet",
        "sha256": file_sha256(data_path),
        "rows": len(trajectory.t),
        "rrd": f"rrd/{spec.run_id}.rrd" if rrd else None,
        "wall_s": time.perf_counter() - start,
    }


@contextmanager
def _nothing() -> Iterator[None]:
    yield None


@contextmanager
def _recorder(path: Path, run_id: str, maneuver: Any) -> Iterator[Any]:
    """A Rerun recorder streaming to a partial file, renamed onto ``path`` when the run completes."""
    from testbed.recording import RunRecorder

    partial = path.with_name(path.stem + ".partial.rrd")
    track = maneuver.track().xy if hasattr(maneuver, "track") else None
    path.parent.mkdir(parents=True, exist_ok=True)
    with RunRecorder(partial, run_id=run_id, track_xy=track) as recorder:
        yield recorder
    partial.replace(path)


ProgressFn = Callable[[int, int, int, float], None]
"""progress(done, total, failed, elapsed_s)."""


def run_campaign(
    spec: CampaignSpec,
    out: str | Path,
    *,
    executor: concurrent.futures.Executor | None = None,
    workers: int = 1,
    rrd: bool = False,
    progress: ProgressFn | None = None,
    overview: bool = True,
) -> CampaignResult:
    """Run every run of ``spec`` that ``out`` does not already hold, verified.

    Args:
        spec: the campaign.
        out: campaign directory (created).
        executor: where runs execute; a process pool of ``workers`` if None.
        workers: size of the default process pool.
        rrd: also stream a Rerun recording of each run.
        progress: called after each finished run.
        overview: write ``overview.png`` at the end.

    Raises:
        ConfigError: ``out`` holds a different campaign (its manifest's spec differs).
    """
    start = time.perf_counter()
    out = Path(out)
    manifest = _open_manifest(spec, out, rrd)
    todo = [r for r in spec.runs if manifest["runs"][r.run_id]["status"] != "done"]
    todo.sort(key=lambda r: -r.duration_s)  # longest first: the pool's tail stays short
    done = len(spec.runs) - len(todo)
    failed = 0
    if progress:
        progress(done, len(spec.runs), failed, 0.0)
    own = executor is None and todo
    pool = _process_pool(workers) if own else executor
    try:
        futures = {
            pool.submit(execute_run, r.to_dict(), spec.plant, spec.variant, str(out), rrd, spec.name): r for r in todo
        }
        for future in concurrent.futures.as_completed(futures):
            entry = manifest["runs"][futures[future].run_id]
            try:
                entry.update(future.result())
            except Exception as error:  # a worker that died (killed, out of memory): record, go on
                entry.update(status="failed", error=f"worker failed: {type(error).__name__}: {error}".splitlines()[0])
            failed += entry["status"] == "failed"
            done += 1
            _write_manifest(out, manifest)
            if progress:
                progress(done, len(spec.runs), failed, time.perf_counter() - start)
    finally:
        if own:
            pool.shutdown(wait=True, cancel_futures=True)
    statuses = [manifest["runs"][r.run_id]["status"] for r in spec.runs]
    figure = None
    if overview and "done" in statuses:
        from testbed.dataset import load_dataset
        from testbed.figures import campaign_overview

        figure = campaign_overview(load_dataset(out), out / "overview.png")
    return CampaignResult(
        out=out,
        runs=len(spec.runs),
        succeeded=statuses.count("done"),
        failed=statuses.count("failed"),
        wall_s=time.perf_counter() - start,
        simulated_s=sum(r.duration_s for r in spec.runs),
        overview=figure,
    )


def _process_pool(workers: int) -> concurrent.futures.Executor:
    if workers < 1:
        raise ConfigError(f"'workers' must be >= 1, got {workers}")
    return concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def _open_manifest(spec: CampaignSpec, out: Path, rrd: bool) -> dict[str, Any]:
    """The manifest of ``out`` with every run's status checked against the files there.

    A run counts as done only if its file exists and its SHA-256 matches the manifest (or, for a file
    written by a run that was killed before the manifest was updated, if the file reads back as that
    run). Stray temporary and partial files of killed writers are removed.
    """
    path = out / "manifest.json"
    for folder in (out, out / "data", out / "rrd"):
        cleanup_temporaries(folder)
    for partial in (out / "rrd").glob("*.partial.rrd") if (out / "rrd").is_dir() else ():
        partial.unlink()
    old: dict[str, Any] = {}
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise DataError(f"{path}: not valid JSON; move it away to start the campaign afresh") from None
        if old.get("spec") != spec.to_dict():
            raise ConfigError(
                f"{out} holds a different campaign ({old.get('spec', {}).get('name')!r}); use another --out"
            )
    old_runs = {r["run_id"]: r for r in old.get("runs", []) if isinstance(r, dict) and "run_id" in r}
    runs: dict[str, dict[str, Any]] = {}
    for run in spec.runs:
        entry = {
            **run.to_dict(),
            "status": "pending",
            "file": f"data/{run.run_id}.parquet",
            "sha256": None,
            "rows": None,
            "error": None,
            "rrd": None,
            "wall_s": None,
        }
        previous = old_runs.get(run.run_id, {})
        data = out / entry["file"]
        if data.exists():
            if previous.get("status") == "done" and previous.get("sha256") == file_sha256(data):
                entry.update({k: previous.get(k) for k in ("status", "sha256", "rows", "rrd", "wall_s")})
            elif (rows := _rows_if_written_by(data, run)) is not None:
                entry.update(status="done", sha256=file_sha256(data), rows=rows)
            else:
                data.unlink()
        if entry["status"] == "done" and rrd and not (out / "rrd" / f"{run.run_id}.rrd").exists():
            entry["status"] = "pending"
        runs[run.run_id] = entry
    manifest = {
        "format": MANIFEST_FORMAT,
        "name": spec.name,
        "package_version": __version__,
        "spec": spec.to_dict(),
        "runs": runs,
    }
    out.mkdir(parents=True, exist_ok=True)
    _write_manifest(out, manifest)
    return manifest


def _rows_if_written_by(path: Path, run: RunSpec) -> int | None:
    """The row count of ``path`` if it is a valid run file of ``run`` (a run killed before the
    manifest was updated leaves such a file), else None."""
    try:
        trajectory = Trajectory.from_parquet(path)
    except DataError:
        return None
    meta = trajectory.meta
    same = meta.get("run_id") == run.run_id and meta.get("seed") == run.seed and meta.get("params") == run.params
    return len(trajectory.t) if same else None


def _write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    listed = {**manifest, "runs": list(manifest["runs"].values())}
    text = json.dumps(listed, indent=1, sort_keys=False)
    write_atomic(out / "manifest.json", lambda tmp: Path(tmp).write_text(text))

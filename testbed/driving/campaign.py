"""Maneuver campaigns: the runs of a ``CampaignSpec`` executed on any ``concurrent.futures.Executor``.

Outputs (docs/design.md §5): ``manifest.json``, ``data/<run_id>.parquet`` and, with a recorder,
``rrd/<run_id>.rrd``. Writes are atomic; re-running finishes only what is missing and verifies (SHA-256)
what is there; a failed run is recorded with its error and the campaign goes on.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import multiprocessing
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from testbed._version import __version__
from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.data.manifest import MANIFEST_FORMAT, MANIFEST_NAME, read_manifest, write_manifest
from testbed.data.trajectory import Trajectory, read_metadata
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import StepSink, simulate
from testbed.driving.spec import CampaignSpec, RunSpec
from testbed.errors import SIMULATION_FAILURES, ConfigError, DataError, Interrupted, first_line
from testbed.files import cleanup_temporaries, json_ready
from testbed.locks import FolderLock
from testbed.plants.registry import make_plant
from testbed.realism.profile import RealismProfile
from testbed.signals import ignore_interrupts, spawning
from testbed.store import NUMERICS_VERSION, file_sha256


class Recorder(Protocol):
    """Opens a recording of one run (``testbed.outputs.rerun.recording.RunRecorder`` is one): called with the file
    to write, the run's id and the track its maneuver follows (shape ``(m, 2)``, m; or None), it returns a
    context manager whose value receives the run's rows."""

    def __call__(self, path: Path, *, run_id: str, track_xy: np.ndarray | None) -> AbstractContextManager[StepSink]: ...


@dataclasses.dataclass(frozen=True)
class CampaignResult:
    """What a campaign run did; ``to_dict`` has the keys of docs/design.md §8."""

    out: Path
    runs: int
    succeeded: int
    failed: int
    wall_s: float
    simulated_s: float
    reused: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "runs": self.runs,
            "succeeded": self.succeeded,
            "failed": self.failed,
            "wall_s": self.wall_s,
            "simulated_s": self.simulated_s,
            "reused": self.reused,
        }


def execute_run(
    run: dict[str, Any],
    plant: str,
    variant: dict[str, Any],
    out: str,
    recorder: Recorder | None,
    campaign: str,
    realism: RealismProfile | None = None,
    vehicle: VehicleSpec | None = None,
    fingerprint: dict[str, Any] | None = None,
) -> dict:
    """Worker: simulate one run, write its Parquet file (and, with ``recorder``, its .rrd), report its status;
    ``fingerprint`` (``run_fingerprint``) goes into the file's metadata.

    Runs in a worker process; returns a manifest entry update. Divergence and bad inputs are reported as
    a failed run, not raised, so the campaign goes on.
    """
    start = time.perf_counter()
    out_dir = Path(out)
    spec = RunSpec(**run)
    data_path = out_dir / "data" / f"{spec.run_id}.parquet"
    rrd_path = out_dir / "rrd" / f"{spec.run_id}.rrd"
    try:
        the_plant = make_plant(plant, {**variant, **spec.variant}, vehicle)
        maneuver = make_maneuver(spec.maneuver, spec.params)
        meta: dict[str, Any] = {"campaign": campaign, **({"variant": spec.variant} if spec.variant else {})}
        if fingerprint is not None:
            meta["fingerprint"] = fingerprint
        with _recording(recorder, rrd_path, spec.run_id, maneuver) as sink:
            trajectory = simulate(
                the_plant,
                maneuver,
                duration_s=spec.duration_s,
                seed=spec.seed,
                run_id=spec.run_id,
                sink=sink,
                meta=meta,
                realism=realism,
            )
        trajectory.to_parquet(data_path)
    except (*SIMULATION_FAILURES, ConfigError) as error:
        return {
            "run_id": spec.run_id,
            "status": "failed",
            "error": first_line(error),
            "wall_s": time.perf_counter() - start,
        }
    return {
        "run_id": spec.run_id,
        "status": "done",
        "error": None,
        "file": f"data/{spec.run_id}.parquet",
        "sha256": file_sha256(data_path),
        "rows": len(trajectory.t),
        "rrd": f"rrd/{spec.run_id}.rrd" if recorder else None,
        "wall_s": time.perf_counter() - start,
    }


def run_fingerprint(spec: CampaignSpec, run: RunSpec) -> dict[str, Any]:
    """What a run file is made of, stored in its metadata (``fingerprint``): the plant and its settings, the
    vehicle, the realism profile, the maneuver and all its parameters, the duration, the seed and the package
    version. A file is adopted into a campaign only when its fingerprint is the run's."""
    return json_ready(
        {
            "plant": spec.plant,
            "settings": {**spec.variant, **run.variant},
            "vehicle": spec.vehicle.name if spec.vehicle == NIGEL else spec.vehicle.to_dict(),
            "realism": None if spec.realism is None or spec.realism.is_ideal else spec.realism.to_dict(),
            "maneuver": run.maneuver,
            "params": run.params,
            "duration_s": run.duration_s,
            "seed": run.seed,
            "package_version": __version__,
        }
    )


def first_difference(found: Any, wanted: Any, where: str = "") -> tuple[str, Any, Any] | None:
    """The first field (dotted path) where ``found`` differs from ``wanted``, with both values; None if equal."""
    if isinstance(found, dict) and isinstance(wanted, dict):
        for key in sorted(set(found) | set(wanted)):
            path = f"{where}.{key}" if where else key
            if key not in found or key not in wanted:
                return path, found.get(key), wanted.get(key)
            if (difference := first_difference(found[key], wanted[key], path)) is not None:
                return difference
        return None
    return None if found == wanted else (where or "fingerprint", found, wanted)


def partial_path(path: Path) -> Path:
    """Where a recording is written until its run completes: ``<stem>.partial.rrd`` beside ``path``."""
    return path.with_name(path.stem + ".partial.rrd")


@contextlib.contextmanager
def _recording(recorder: Recorder | None, path: Path, run_id: str, maneuver: Any) -> Any:
    """No sink without a recorder; else a recording to the partial file, renamed onto ``path`` when the run
    completes."""
    if recorder is None:
        yield None
        return
    track = maneuver.track().xy if hasattr(maneuver, "track") else None
    path.parent.mkdir(parents=True, exist_ok=True)
    with recorder(partial_path(path), run_id=run_id, track_xy=track) as sink:
        yield sink
    partial_path(path).replace(path)


ProgressFn = Callable[[int, int, int, float], None]
"""progress(done, total, failed, elapsed_s)."""


def run_campaign(
    spec: CampaignSpec,
    out: str | Path,
    *,
    executor: concurrent.futures.Executor | None = None,
    workers: int = 1,
    recorder: Recorder | None = None,
    progress: ProgressFn | None = None,
    overwrite: bool = False,
) -> CampaignResult:
    """Run every run of ``spec`` that ``out`` does not already hold, verified (a run file is held only when its
    fingerprint is the run's; ``overwrite`` replaces the files made otherwise instead of refusing them).

    Args:
        spec: the campaign.
        out: campaign directory (created).
        executor: where runs execute; a process pool of ``workers`` if None.
        workers: size of the default process pool.
        recorder: also record each run to ``rrd/<run_id>.rrd`` with it (picklable, e.g. the class
            ``testbed.outputs.rerun.recording.RunRecorder``); None records nothing.
        progress: called after each finished run.

    Raises:
        ConfigError: ``out`` holds a different campaign (its manifest's spec differs), or a run file made for
            another run (without ``overwrite``).
        FolderLockedError: another live process holds ``out`` (``testbed.locks.FolderLock``).
    """
    start = time.perf_counter()
    out = Path(out)
    with FolderLock(out, f"run_campaign {spec.name}"):
        return _run_locked(spec, out, executor, workers, recorder, progress, overwrite, start)


def _run_locked(
    spec: CampaignSpec,
    out: Path,
    executor: concurrent.futures.Executor | None,
    workers: int,
    recorder: Recorder | None,
    progress: ProgressFn | None,
    overwrite: bool,
    start: float,
) -> CampaignResult:
    """``run_campaign``'s work, in the folder it holds."""
    manifest = _open_manifest(spec, out, recording=recorder is not None, overwrite=overwrite)
    todo = [r for r in spec.runs if manifest["runs"][r.run_id]["status"] != "done"]
    todo.sort(key=lambda r: -r.duration_s)  # longest first: the pool's tail stays short
    done = reused = len(spec.runs) - len(todo)
    failed = 0
    if progress:
        progress(done, len(spec.runs), failed, 0.0)
    own = executor is None and todo
    pool = process_pool(workers) if own else executor
    try:
        with spawning():  # the workers start on the first submissions
            futures = {
                pool.submit(
                    execute_run,
                    r.to_dict(),
                    spec.plant,
                    spec.variant,
                    str(out),
                    recorder,
                    spec.name,
                    spec.realism,
                    spec.vehicle,
                    run_fingerprint(spec, r),
                ): r
                for r in todo
            }
        for future in concurrent.futures.as_completed(futures):
            entry = manifest["runs"][futures[future].run_id]
            try:
                entry.update(future.result())
            except Exception as error:  # a worker that died (killed, out of memory): record, go on
                entry.update(status="failed", error=f"worker failed: {type(error).__name__}: {first_line(error)}")
            failed += entry["status"] == "failed"
            done += 1
            write_manifest(out / MANIFEST_NAME, manifest)
            if progress:
                progress(done, len(spec.runs), failed, time.perf_counter() - start)
    except Interrupted as stop:
        if own:
            pool.shutdown(wait=False, cancel_futures=True)
        finished = sum(entry["status"] == "done" for entry in manifest["runs"].values())
        progress_text = f"{finished} of {len(spec.runs)} runs of campaign {spec.name} finished, kept in {out}"
        raise Interrupted(stop.signal_name, stop.status, progress_text) from None
    finally:
        if own:
            pool.shutdown(wait=True, cancel_futures=True)
    statuses = [manifest["runs"][r.run_id]["status"] for r in spec.runs]
    return CampaignResult(
        out=out,
        runs=len(spec.runs),
        succeeded=statuses.count("done"),
        failed=statuses.count("failed"),
        wall_s=time.perf_counter() - start,
        simulated_s=sum(r.duration_s for r in spec.runs),
        reused=reused,
    )


def process_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of ``workers`` spawned worker processes (a script that starts one needs an
    ``if __name__ == "__main__":`` guard).

    Raises:
        ConfigError: ``workers`` < 1.
    """
    if workers < 1:
        raise ConfigError(f"'workers' must be >= 1, got {workers}")
    return concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=ignore_interrupts
    )


def _open_manifest(spec: CampaignSpec, out: Path, *, recording: bool, overwrite: bool = False) -> dict[str, Any]:
    """The manifest of ``out`` with every run's status checked against the files there.

    A run file is adopted only when its metadata's fingerprint is the run's (``run_fingerprint``); it counts as
    done when its SHA-256 matches the manifest or, for a file written by a run that was killed before the
    manifest was updated, when it reads back as a run file (``recovered`` in its entry). A file whose
    fingerprint differs (another spec's, or an older testbed's without one) stops the campaign, naming the file
    and the first differing field, unless ``overwrite`` (then it is replaced). The manifest records the
    campaign stage's ``testbed.store.NUMERICS_VERSION`` (a manifest without one: version 1); after a change of
    it the runs the manifest lists are stale and run again. Stray temporary and partial files
    of killed writers are removed: the caller holds the folder's lock (``testbed.locks``), so no live writer
    owns them.

    Raises:
        ConfigError: a manifest of another campaign, or a run file made for another run (without ``overwrite``).
    """
    path = out / MANIFEST_NAME
    for folder in (out, out / "data", out / "rrd"):
        cleanup_temporaries(folder)
    for partial in (out / "rrd").glob("*.partial.rrd") if (out / "rrd").is_dir() else ():
        partial.unlink()
    old: dict[str, Any] = {}
    if path.exists():
        old = read_manifest(path)
        if old.get("spec") != spec.to_dict():
            raise ConfigError(
                f"{out} holds a different campaign ({old.get('spec', {}).get('name')!r}); use another --out"
            )
    stale = old.get("numerics", 1) != NUMERICS_VERSION["campaign"]
    old_runs = {} if stale else {r["run_id"]: r for r in old.get("runs", []) if isinstance(r, dict) and "run_id" in r}
    if stale:
        for entry in old.get("runs", []):
            for name in (entry.get("file"), entry.get("rrd")) if isinstance(entry, dict) else ():
                if isinstance(name, str) and "/" in name and ".." not in name:
                    (out / name).unlink(missing_ok=True)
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
        own = previous.get("file") == entry["file"]  # this campaign's manifest lists the run
        if data.exists() and _adoptable(data, run_fingerprint(spec, run), overwrite or own):
            rrd = out / "rrd" / f"{run.run_id}.rrd"
            if previous.get("status") == "done" and previous.get("sha256") == file_sha256(data):
                entry.update({k: previous.get(k) for k in ("status", "sha256", "rows", "rrd", "wall_s")})
            elif (rows := _rows_if_written_by(data, run)) is not None:  # its manifest update was lost
                entry.update(status="done", sha256=file_sha256(data), rows=rows, recovered=True)
                entry["rrd"] = f"rrd/{run.run_id}.rrd" if rrd.exists() else None
            else:
                data.unlink()
        if entry["status"] == "done" and recording and not (out / "rrd" / f"{run.run_id}.rrd").exists():
            entry["status"] = "pending"
        runs[run.run_id] = entry
    manifest = {
        "format": MANIFEST_FORMAT,
        "name": spec.name,
        "package_version": __version__,
        "numerics": NUMERICS_VERSION["campaign"],
        "spec": spec.to_dict(),
        "runs": runs,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(path, manifest)
    return manifest


def _adoptable(path: Path, fingerprint: dict[str, Any], replace: bool) -> bool:
    """Whether run file ``path`` was made by the run of ``fingerprint``; a file made otherwise is removed with
    ``replace`` (returning False: ``--overwrite``, or a damaged or outdated file the campaign's own manifest
    lists, which it repairs), else refused.

    Raises:
        ConfigError: naming the file and its first field that differs from the run's.
    """
    try:
        found = read_metadata(path).get("fingerprint")
    except DataError:
        found = "unreadable"
    difference = first_difference(found, fingerprint) if isinstance(found, dict) else None
    if isinstance(found, dict) and difference is None:
        return True
    if replace:
        path.unlink()
        return False
    if not isinstance(found, dict):
        why = "it is not a readable run file" if found == "unreadable" else "it has no fingerprint (an older testbed's)"
    else:
        field, old, new = difference
        why = f"its {field} is {old!r}, the spec's is {new!r}"
    raise ConfigError(
        f"{path} was not made by this campaign's run: {why}; pass --overwrite to replace such files, or use another "
        "--out"
    )


def _rows_if_written_by(path: Path, run: RunSpec) -> int | None:
    """The row count of ``path`` if it is a valid run file of ``run`` (a run killed before the
    manifest was updated leaves such a file), else None."""
    try:
        trajectory = Trajectory.from_parquet(path)
    except DataError:
        return None
    meta = trajectory.meta
    same = (
        meta.get("run_id") == run.run_id
        and meta.get("seed") == run.seed
        and meta.get("params") == run.params
        and meta.get("variant", {}) == run.variant
    )
    return len(trajectory.t) if same else None

"""Datasets: loading campaigns, folders and files; the documented one-line errors; the split; the overview.

Runs are synthetic (straight lines and circles at 30 Hz), written with ``Trajectory.to_parquet`` into a
temporary campaign directory with a hand-written manifest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from matplotlib import image

from testbed.data.dataset import Dataset, load_dataset, split
from testbed.data.splits import condition, hold_out
from testbed.data.trajectory import COLUMNS, Trajectory
from testbed.driving.spec import load_spec
from testbed.errors import ConfigError, DataError
from testbed.outputs.figures import campaign_overview

RATE_HZ = 30.0


def synthetic(
    run_id: str, maneuver: str | None, *, v: float = 1.0, radius: float | None = None, tau: float = 0.2, **options
) -> Trajectory:
    """A straight line (``radius=None``) or a left circle at speed ``v``, 2 s at ``rate_hz`` (default 30 Hz)."""
    rate_hz, seconds = options.get("rate_hz", RATE_HZ), options.get("seconds", 2.0)
    t = np.arange(round(seconds * rate_hz)) / rate_hz
    if radius is None:
        x, y, theta, omega, delta = v * t, 0 * t, 0 * t, 0 * t, 0 * t
    else:
        theta = v * t / radius
        x, y = radius * np.sin(theta), radius * (1 - np.cos(theta))
        omega, delta = np.full_like(t, v / radius), np.full_like(t, np.arctan(0.2 / radius))
    states = np.column_stack([x, y, theta, np.full_like(t, v), omega, delta])
    inputs = np.column_stack([np.full_like(t, tau), delta])
    meta = {"run_id": run_id, "seed": 7, "params": {"tau": tau}, "plant": "synthetic"}
    if maneuver is not None:
        meta["maneuver"] = maneuver
    return Trajectory(t, states, inputs, meta)


RUNS = {
    "straight-0": dict(maneuver="straight", v=1.0, tau=0.1),
    "straight-1": dict(maneuver="straight", v=2.0, tau=0.3),
    "skidpad-0": dict(maneuver="skidpad", radius=1.0, tau=0.2),
    "skidpad-1": dict(maneuver="skidpad", radius=2.0, v=1.5, tau=0.4),
    "slalom-0": dict(maneuver="slalom", radius=3.0, v=0.5, tau=0.15),
}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_manifest(directory: Path, runs: list[dict]) -> Path:
    document = {"format": "testbed-campaign/1", "name": directory.name, "spec": {}, "runs": runs}
    path = directory / "manifest.json"
    path.write_text(json.dumps(document, indent=2))
    return path


@pytest.fixture
def campaign(tmp_path: Path) -> Path:
    """A campaign directory: five done runs, one failed and one pending (neither has a file)."""
    directory = tmp_path / "campaign"
    entries = []
    for run_id, settings in RUNS.items():
        file = synthetic(run_id, **settings).to_parquet(directory / "data" / f"{run_id}.parquet")
        entries.append(entry(run_id, settings["maneuver"], sha=sha256(file), rows=60))
    entries.append(entry("eight-0", "eight", status="failed", error="PhysicsDivergenceError: boom"))
    entries.append(entry("eight-1", "eight", status="pending"))
    write_manifest(directory, entries)
    return directory


def entry(run_id: str, maneuver: str, *, status: str = "done", sha: str | None = None, rows: int | None = None, **more):
    return {
        "run_id": run_id,
        "maneuver": maneuver,
        "params": {},
        "seed": 1,
        "duration_s": 2.0,
        "status": status,
        "file": f"data/{run_id}.parquet",
        "sha256": sha,
        "rows": rows,
        "error": None,
        "rrd": None,
        "wall_s": 0.1 if status == "done" else None,
        **more,
    }


def load_manifest(directory: Path) -> dict:
    return json.loads((directory / "manifest.json").read_text())


def raises_one_line(*sources: Path, needles: tuple[str, ...]) -> str:
    """Load ``sources``; assert a DataError whose message is one line and contains every needle."""
    with pytest.raises(DataError) as caught:
        load_dataset(*sources)
    message = str(caught.value)
    assert "\n" not in message and "\r" not in message, message
    for needle in needles:
        assert needle in message, f"{needle!r} not in {message!r}"
    return message


# Loading.


def test_load_campaign_reads_the_done_runs_in_manifest_order(campaign: Path) -> None:
    dataset = load_dataset(campaign)
    assert dataset.run_ids == tuple(RUNS)
    assert dataset.maneuvers == ("straight", "straight", "skidpad", "skidpad", "slalom")
    assert dataset.dt == pytest.approx(1 / RATE_HZ)
    assert len(dataset) == 5 and [run.run_id for run in dataset] == list(RUNS)
    expected = synthetic("skidpad-1", **RUNS["skidpad-1"])
    np.testing.assert_array_equal(dataset["skidpad-1"].states, expected.states)
    np.testing.assert_array_equal(dataset["skidpad-1"].inputs, expected.inputs)
    assert dataset.sources[2] == str(campaign / "data" / "skidpad-0.parquet")
    assert dataset.maneuver_counts() == {"skidpad": 2, "slalom": 1, "straight": 2}
    assert "eight-0" not in dataset and "straight-0" in dataset


def test_load_manifest_file_folder_and_files_agree(campaign: Path) -> None:
    data = campaign / "data"
    by_manifest = load_dataset(campaign / "manifest.json")
    by_folder = load_dataset(data)
    by_files = load_dataset(*(data / f"{run_id}.parquet" for run_id in RUNS))
    assert by_manifest.run_ids == tuple(RUNS)
    assert by_folder.run_ids == tuple(sorted(RUNS))  # a folder loads in file-name order
    assert by_files.run_ids == tuple(RUNS)
    for run_id in RUNS:
        np.testing.assert_array_equal(by_folder[run_id].states, by_files[run_id].states)


def test_several_sources_concatenate_and_duplicate_ids_raise(campaign: Path, tmp_path: Path) -> None:
    extra = synthetic("replay-0", "replay", radius=4.0).to_parquet(tmp_path / "more" / "replay-0.parquet")
    assert load_dataset(campaign, extra).run_ids == (*RUNS, "replay-0")
    duplicate = campaign / "data" / "slalom-0.parquet"
    raises_one_line(campaign, duplicate, needles=("duplicate run id 'slalom-0'", str(duplicate), "given twice"))
    copy = tmp_path / "copy" / "slalom-0.parquet"
    copy.parent.mkdir()
    copy.write_bytes(duplicate.read_bytes())
    raises_one_line(campaign, copy.parent, needles=("duplicate run id 'slalom-0'", str(duplicate), str(copy)))


def test_a_run_without_run_id_or_maneuver_gets_them_from_its_file_or_manifest(tmp_path: Path) -> None:
    run = synthetic("x", None)
    anonymous = dataclasses.replace(run, meta={"seed": 1}).to_parquet(tmp_path / "loose" / "mystery.parquet")
    dataset = load_dataset(anonymous)
    assert dataset.run_ids == ("mystery",) and dataset.maneuvers == ("unknown",)
    directory = tmp_path / "camp"
    file = dataclasses.replace(run, meta={}).to_parquet(directory / "data" / "r1.parquet")
    write_manifest(directory, [entry("r1", "fishhook", sha=sha256(file))])
    assert load_dataset(directory).maneuvers == ("fishhook",)


def test_no_runs_at_all_raise(campaign: Path, tmp_path: Path) -> None:
    manifest = load_manifest(campaign)
    write_manifest(campaign, [e for e in manifest["runs"] if e["status"] != "done"])
    raises_one_line(campaign, needles=("no runs to load", str(campaign)))
    (tmp_path / "empty").mkdir()
    raises_one_line(tmp_path / "empty", needles=(str(tmp_path / "empty"), "no .parquet files"))
    raises_one_line(tmp_path / "nowhere", needles=(str(tmp_path / "nowhere"), "no such file"))
    raises_one_line(needles=("no sources",))


# Damaged run files: "<file>: column '<c>': <problem>", one line.


def write_frame(path: Path, frame: pd.DataFrame) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), path)
    return path


def drop_omega(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(columns="omega")


def nan_speed(frame: pd.DataFrame) -> pd.DataFrame:
    frame.loc[5, "v"] = np.nan
    return frame


def int_throttle(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.assign(tau=np.arange(len(frame), dtype=np.int64))


def string_x(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.assign(x=frame["x"].astype(str))


def repeated_time(frame: pd.DataFrame) -> pd.DataFrame:
    frame.loc[10, "t"] = frame.loc[9, "t"]
    return frame


def jittered_rate(frame: pd.DataFrame) -> pd.DataFrame:
    frame.loc[20:, "t"] += 0.01
    return frame


def one_row(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.iloc[:1]


@pytest.mark.parametrize(
    ("damage", "column", "problem"),
    [
        (drop_omega, "omega", "missing"),
        (nan_speed, "v", "non-finite value nan at row 5"),
        (int_throttle, "tau", "dtype int64"),
        (string_x, "x", "dtype"),
        (repeated_time, "t", "not strictly increasing at row 10"),
        (jittered_rate, "t", "inconsistent sample rate at row 20"),
        (one_row, "t", "1 rows"),
    ],
)
def test_damaged_columns_raise_naming_file_and_column(
    campaign: Path, damage: Callable[[pd.DataFrame], pd.DataFrame], column: str, problem: str
) -> None:
    frame = synthetic("bad", "straight").to_pandas()
    bad = write_frame(campaign / "data" / "bad.parquet", damage(frame))
    raises_one_line(campaign / "data", needles=(f"{bad}: column {column!r}: ", problem))
    raises_one_line(bad, needles=(f"{bad}: column {column!r}: ", problem))


@pytest.mark.parametrize(
    "damage",
    [
        pytest.param(lambda data: data[: len(data) // 2], id="truncated"),
        pytest.param(lambda data: np.random.default_rng(0).bytes(len(data)), id="garbage"),
        pytest.param(lambda data: b"PAR1" + bytes(200) + b"PAR1", id="fake-magic"),
        pytest.param(lambda data: b"", id="empty"),
    ],
)
def test_unreadable_bytes_raise_naming_the_file(campaign: Path, damage: Callable[[bytes], bytes]) -> None:
    file = campaign / "data" / "skidpad-1.parquet"
    file.write_bytes(damage(file.read_bytes()))
    raises_one_line(file, needles=(str(file), "not a readable Parquet file"))
    raises_one_line(campaign / "data", needles=(str(file),))
    manifest = load_manifest(campaign)  # a campaign whose manifest matches the damaged bytes still fails
    manifest["runs"][3]["sha256"] = sha256(file)
    write_manifest(campaign, manifest["runs"])
    raises_one_line(campaign, needles=(str(file), "not a readable Parquet file"))


def test_damaged_metadata_raises(tmp_path: Path) -> None:
    table = pa.Table.from_pandas(synthetic("m", "straight").to_pandas(), preserve_index=False)
    for raw, problem in [(b"{oops", "not valid JSON"), (b"[1, 2]", "must be a JSON object")]:
        path = tmp_path / f"meta-{len(raw)}.parquet"
        pq.write_table(table.replace_schema_metadata({b"testbed": raw}), path)
        raises_one_line(path, needles=(str(path), "metadata key 'testbed'", problem))


def test_inconsistent_sample_rates_across_runs_raise_naming_both(tmp_path: Path) -> None:
    slow = synthetic("slow", "straight").to_parquet(tmp_path / "runs" / "a-slow.parquet")
    fast = synthetic("fast", "straight", rate_hz=50.0).to_parquet(tmp_path / "runs" / "b-fast.parquet")
    raises_one_line(tmp_path / "runs", needles=("'slow'", str(slow), "0.0333333 s", "'fast'", str(fast), "0.02 s"))
    with pytest.raises(DataError, match="sample periods differ"):
        Dataset((synthetic("slow", "straight"), synthetic("fast", "straight", rate_hz=50.0)))


# Manifest checks.


def test_done_run_with_missing_file_raises(campaign: Path) -> None:
    file = campaign / "data" / "straight-1.parquet"
    file.unlink()
    raises_one_line(campaign, needles=(str(campaign / "manifest.json"), "'straight-1'", str(file), "missing"))


def test_sha256_mismatch_raises(campaign: Path) -> None:
    file = campaign / "data" / "slalom-0.parquet"
    synthetic("slalom-0", "slalom", radius=3.0, v=0.6).to_parquet(file)  # a valid file, but not the one recorded
    raises_one_line(campaign, needles=("'slalom-0'", str(file), "sha256"))


def manifest_text(text: str) -> Callable[[dict], str]:
    return lambda manifest: text


def edit(change: Callable[[dict], object]) -> Callable[[dict], str]:
    def apply(manifest: dict) -> str:
        change(manifest)
        return json.dumps(manifest)

    return apply


@pytest.mark.parametrize(
    ("rewrite", "field"),
    [
        pytest.param(manifest_text("{not json"), "not valid JSON", id="not-json"),
        pytest.param(manifest_text("[]"), "expected a JSON object", id="not-object"),
        pytest.param(edit(lambda m: m.update(format="testbed-campaign/9")), "field 'format'", id="format"),
        pytest.param(edit(lambda m: m.pop("format")), "field 'format'", id="no-format"),
        pytest.param(edit(lambda m: m.update(runs={"a": 1})), "field 'runs'", id="runs-not-list"),
        pytest.param(edit(lambda m: m.pop("runs")), "field 'runs'", id="no-runs"),
        pytest.param(edit(lambda m: m["runs"].__setitem__(1, "x")), "field 'runs[1]'", id="entry-not-object"),
        pytest.param(edit(lambda m: m["runs"][0].pop("run_id")), "field 'runs[0].run_id'", id="no-run-id"),
        pytest.param(edit(lambda m: m["runs"][2].pop("status")), "field 'runs[2].status'", id="no-status"),
        pytest.param(edit(lambda m: m["runs"][2].update(status="ok")), "field 'runs[2].status'", id="bad-status"),
        pytest.param(edit(lambda m: m["runs"][0].update(file=None)), "field 'runs[0].file'", id="no-file"),
        pytest.param(edit(lambda m: m["runs"][0].update(file="/etc/x")), "field 'runs[0].file'", id="absolute"),
        pytest.param(edit(lambda m: m["runs"][0].update(file="../x.parquet")), "field 'runs[0].file'", id="escapes"),
        pytest.param(edit(lambda m: m["runs"][1].update(sha256=5)), "field 'runs[1].sha256'", id="sha-type"),
        pytest.param(edit(lambda m: m["runs"][1].update(rows="60")), "field 'runs[1].rows'", id="rows-type"),
        pytest.param(edit(lambda m: m["runs"][1].update(rows=61)), "field 'runs[1].rows'", id="rows-differ"),
        pytest.param(edit(lambda m: m["runs"][4].update(run_id="straight-0")), "field 'runs[4].run_id'", id="dup"),
        pytest.param(edit(lambda m: m["runs"][3].update(run_id="other")), "field 'runs[3].run_id'", id="id-differs"),
    ],
)
def test_malformed_manifest_raises_naming_the_field(campaign: Path, rewrite: Callable[[dict], str], field: str) -> None:
    manifest = campaign / "manifest.json"
    manifest.write_text(rewrite(json.loads(manifest.read_text())))
    raises_one_line(campaign, needles=(str(manifest), field))


def test_pending_and_failed_entries_need_no_file(campaign: Path) -> None:
    manifest = load_manifest(campaign)
    manifest["runs"][5].update(file=None, sha256=None)
    write_manifest(campaign, manifest["runs"])
    assert len(load_dataset(campaign)) == 5


# The Dataset object.


def small_dataset(counts: dict[str, int]) -> Dataset:
    """``counts[m]`` tiny in-memory runs of each maneuver ``m``, ids ``<m>-<k>``, tau rising with k."""
    runs = [synthetic(f"{m}-{k:02d}", m, tau=0.1 + 0.01 * k, seconds=0.1) for m, n in counts.items() for k in range(n)]
    return Dataset(tuple(runs))


def test_dataset_is_immutable_and_checks_ids() -> None:
    dataset = small_dataset({"straight": 2})
    with pytest.raises(dataclasses.FrozenInstanceError):
        dataset.runs = ()  # type: ignore[misc]
    assert isinstance(dataset.runs, tuple) and isinstance(dataset.sources, tuple)
    with pytest.raises(KeyError, match="no run 'nope'"):
        dataset["nope"]
    run = dataset["straight-00"]
    with pytest.raises(DataError, match="duplicate run id 'straight-00'"):
        Dataset((run, run))
    with pytest.raises(DataError, match="no 'run_id'"):
        Dataset((dataclasses.replace(run, meta={}),))
    with pytest.raises(DataError, match="2 sources for 1 runs"):
        Dataset((run,), sources=("a", "b"))
    assert "2 runs" in repr(dataset) and "straight: 2" in repr(dataset)


def test_select_by_maneuver_and_run_id() -> None:
    dataset = small_dataset({"straight": 3, "skidpad": 2, "slalom": 1})
    assert dataset.select(maneuvers="skidpad").run_ids == ("skidpad-00", "skidpad-01")
    assert dataset.select(maneuvers=["slalom", "straight"]).maneuvers == ("straight",) * 3 + ("slalom",)
    assert dataset.select(maneuvers="straight", run_ids=["straight-02", "skidpad-00"]).run_ids == ("straight-02",)
    assert len(dataset.select(maneuvers="eight")) == 0 and np.isnan(dataset.select(maneuvers=[]).dt)
    assert dataset.select().run_ids == dataset.run_ids


def test_to_pandas_is_one_long_frame(campaign: Path) -> None:
    dataset = load_dataset(campaign)
    frame = dataset.to_pandas()
    assert list(frame.columns) == ["run_id", "maneuver", *COLUMNS, "param_tau"]  # COLUMNS keep their places
    assert frame.shape == (5 * 60, 3 + len(COLUMNS))
    assert frame["run_id"].tolist() == [run_id for run_id in RUNS for _ in range(60)]
    assert frame.groupby("maneuver").size().to_dict() == {"skidpad": 120, "slalom": 60, "straight": 120}
    skidpad = frame[frame["run_id"] == "skidpad-0"]
    np.testing.assert_array_equal(skidpad[list(COLUMNS[1:7])].to_numpy(), dataset["skidpad-0"].states)
    assert all(frame[c].dtype == np.float64 for c in COLUMNS)
    assert list(dataset.select(maneuvers="eight").to_pandas().columns) == ["run_id", "maneuver", *COLUMNS]


# The split.

COUNTS = {"straight": 10, "skidpad": 5, "slalom": 2, "replay": 1}


def test_split_is_by_run_disjoint_complete_and_stratified() -> None:
    dataset = small_dataset(COUNTS)
    train, test = split(dataset, test_fraction=0.2, seed=3, by="run")
    assert set(train.run_ids).isdisjoint(test.run_ids)
    assert sorted(train.run_ids + test.run_ids) == sorted(dataset.run_ids)
    assert test.maneuver_counts() == {"skidpad": 1, "slalom": 1, "straight": 2}
    assert train.maneuver_counts() == {"replay": 1, "skidpad": 4, "slalom": 1, "straight": 8}
    assert list(train.run_ids) == [r for r in dataset.run_ids if r in train]  # order kept
    big_train, big_test = split(dataset, test_fraction=0.9, seed=3, by="run")  # at least one run stays in train
    assert big_test.maneuver_counts() == {"skidpad": 4, "slalom": 1, "straight": 9}
    assert big_train.maneuver_counts() == {"replay": 1, "skidpad": 1, "slalom": 1, "straight": 1}


def test_split_is_deterministic_per_seed_and_varies_with_it() -> None:
    dataset = small_dataset(COUNTS)
    first = dataset.split(seed=11, by="run")[1].run_ids
    assert first == split(dataset, seed=11, by="run")[1].run_ids
    assert any(split(dataset, seed=seed, by="run")[1].run_ids != first for seed in (12, 13))
    assert len({split(dataset, seed=seed, by="run")[1].run_ids for seed in range(20)}) > 10


def test_split_of_a_maneuver_ignores_load_order_and_other_maneuvers() -> None:
    dataset = small_dataset(COUNTS)
    test_ids = set(split(dataset, seed=5, by="run")[1].run_ids)
    reversed_ = Dataset(tuple(reversed(dataset.runs)))
    assert set(split(reversed_, seed=5, by="run")[1].run_ids) == test_ids
    alone = dataset.select(maneuvers="straight")
    assert set(split(alone, seed=5, by="run")[1].run_ids) == {r for r in test_ids if r.startswith("straight")}


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"test_fraction": 1.0}, "test_fraction"),
        ({"test_fraction": -0.1}, "test_fraction"),
        ({"seed": -1}, "seed"),
        ({"seed": None}, "seed"),
        ({"by": "maneuver"}, "by"),
    ],
)
def test_split_rejects_bad_options(options: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        split(small_dataset(COUNTS), **{"seed": 0, **options})


def _table1_split(by: str, seed: int = 0) -> tuple[list, list]:
    """(train, test) conditions of the ``table1`` spec's runs (a split needs ids, maneuvers and params only)."""
    runs = load_spec("table1").runs
    ids, maneuvers, params = [r.run_id for r in runs], [r.maneuver for r in runs], [r.params for r in runs]
    test = hold_out(ids, maneuvers, params, by=by, test_fraction=0.2, seed=seed).test
    train_c = [condition(r.maneuver, r.params) for r in runs if r.run_id not in test]
    test_c = [condition(r.maneuver, r.params) for r in runs if r.run_id in test]
    return train_c, test_c


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_condition_split_holds_out_whole_conditions(seed: int) -> None:
    """No test run of ``table1`` has a training run with the same (maneuver, tau, |delta|): its mirror image and
    its repeats are on its side. By run, most test runs have one (the split this replaces)."""
    train, test = _table1_split("condition", seed)
    assert not set(test) & set(train)
    levels = {c[1] for c in test}
    assert len(levels) == 1 and levels < {0.4, 0.6, 0.8}  # one throttle level, inside every maneuver's range
    assert {c[0] for c in test} == {"straight", "skidpad", "slalom", "eight", "fishhook", "ramp-steer"}
    assert 0.15 < len(test) / (len(test) + len(train)) < 0.25
    run_train, run_test = _table1_split("run", seed)
    assert sum(c in set(run_train) for c in run_test) > len(run_test) / 2


def test_a_dataset_splits_by_condition_by_default_and_keeps_loose_runs_by_run() -> None:
    skidpads = [synthetic(f"skid{k}", "skidpad", radius=1.0) for k in range(6)]
    tagged = tuple(
        dataclasses.replace(r, meta={**r.meta, "params": {"tau": 0.2 * (1 + k // 2), "delta": 0.3}})
        for k, r in enumerate(skidpads)
    )
    loose = tuple(  # runs without a throttle parameter (imported logs, replays)
        dataclasses.replace(r, meta={k: v for k, v in r.meta.items() if k != "params"})
        for r in small_dataset({"replay": 5}).runs
    )
    train, test = Dataset(tagged + loose).split(seed=0)
    assert len(train) + len(test) == 11
    assert {r.meta["params"]["tau"] for r in test if "params" in r.meta} == {0.4}  # the one level inside 0.2 .. 0.6
    assert sum(r.run_id.startswith("replay") for r in test) == 1  # round(0.2 * 5), split by run


# The overview figure.


def test_campaign_overview_writes_a_png_atomically(campaign: Path, tmp_path: Path) -> None:
    dataset = load_dataset(campaign)
    out = campaign_overview(dataset, tmp_path / "figs" / "overview.png")
    assert out == tmp_path / "figs" / "overview.png"
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and 30_000 < len(data) < 2_000_000
    height, width, _ = image.imread(out).shape
    assert (width, height) == (1650, round((3 * 3.4 + 0.6) * 110))  # 3 maneuvers, 15 in wide, 110 dpi
    assert [p.name for p in out.parent.iterdir()] == ["overview.png"]


def test_campaign_overview_with_many_runs_and_one_throttle(tmp_path: Path) -> None:
    many = small_dataset({"straight": 40, "skidpad": 30, "eight": 1, "replay": 3})
    assert campaign_overview(many, tmp_path / "many.png", dpi=60).stat().st_size > 10_000
    flat = Dataset(tuple(synthetic(f"r{k}", "skidpad", radius=1.0 + k) for k in range(3)))
    assert campaign_overview(flat, tmp_path / "flat.png", dpi=60).stat().st_size > 10_000
    with pytest.raises(DataError, match="no runs"):
        campaign_overview(many.select(maneuvers=[]), tmp_path / "empty.png")
    assert not (tmp_path / "empty.png").exists()


def test_campaign_overview_leaves_no_pyplot_state(tmp_path: Path) -> None:
    script = (
        "import sys; import numpy as np; from testbed.outputs.figures import campaign_overview; "
        "from testbed.data.dataset import Dataset; from testbed.data.trajectory import Trajectory; "
        "t = np.arange(30) / 30; run = Trajectory(t, np.outer(t, np.ones(6)), np.zeros((30, 2)), {'run_id': 'a'}); "
        f"campaign_overview(Dataset((run,)), {str(tmp_path / 'a.png')!r}); "
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'"
    )
    subprocess.run([sys.executable, "-W", "error", "-c", script], check=True, timeout=60)
    assert (tmp_path / "a.png").stat().st_size > 10_000


def test_run_files_carry_vy_and_files_without_it_still_load(tmp_path: Path) -> None:
    run = synthetic("vy", "skidpad", radius=1.0)
    with_vy = dataclasses.replace(run, vy=np.linspace(-0.01, 0.01, len(run.t)))
    loaded = Trajectory.from_parquet(with_vy.to_parquet(tmp_path / "vy.parquet"))
    np.testing.assert_array_equal(loaded.vy, with_vy.vy)
    assert "vy" in pd.read_parquet(tmp_path / "vy.parquet").columns
    old = Trajectory.from_parquet(run.to_parquet(tmp_path / "old.parquet"))  # as written before vy was logged
    assert old.vy is None and list(pd.read_parquet(tmp_path / "old.parquet").columns)[:-2] == list(COLUMNS)
    truth = np.column_stack([run.t, run.states])
    real = dataclasses.replace(with_vy, truth=truth)
    frame = real.to_pandas()
    assert "true_vy" in frame.columns and "vy" not in frame.columns  # the truth: the loop has no vy sensor
    with pytest.raises(DataError, match="vy must have shape"):
        dataclasses.replace(run, vy=np.zeros(3))


@pytest.mark.parametrize("extras", ["none", "vy", "truth", "truth+estimates"])
def test_run_files_load_as_pandas_reads_them(tmp_path: Path, extras: str) -> None:
    """``from_parquet`` takes the columns from Arrow to NumPy without pandas: every array (states, inputs, truth,
    estimates, vy) equals what pandas reads from the file, is writeable and is the run's own; a column of another
    dtype still gets ``validate_frame``'s message through pandas."""
    run = synthetic("load", "skidpad", radius=1.0)
    rng = np.random.default_rng(4)
    if extras != "none":
        run = dataclasses.replace(run, vy=rng.normal(size=len(run.t)))
    if extras.startswith("truth"):
        run = dataclasses.replace(run, truth=np.column_stack([run.t + 1e-3, run.states + 1e-4]))
    if extras.endswith("estimates"):
        run = dataclasses.replace(run, estimates=run.states + rng.normal(scale=1e-3, size=run.states.shape))
    path = run.to_parquet(tmp_path / "run.parquet")
    loaded, frame = Trajectory.from_parquet(path), pd.read_parquet(path)
    np.testing.assert_array_equal(loaded.rows(), frame[list(COLUMNS)].to_numpy())
    for name, columns in (("truth", [c for c in frame.columns if c.startswith("true_") and c != "true_vy"]),
                          ("estimates", [c for c in frame.columns if c.startswith("est_")]),
                          ("vy", [c for c in ("vy", "true_vy") if c in frame.columns])):  # fmt: skip
        array = getattr(loaded, name)
        assert (array is None) == (not columns), name
        if columns:
            np.testing.assert_array_equal(array, frame[columns].to_numpy().squeeze(), err_msg=name)
            assert array.flags.writeable, name
    assert loaded.states.flags.writeable and loaded.inputs.flags.writeable
    table = pq.read_table(path)
    table = table.set_column(table.column_names.index("x"), "x", table.column("x").cast(pa.float32()))
    pq.write_table(table, tmp_path / "float32.parquet")
    with pytest.raises(DataError, match="column 'x': dtype float32, expected float64"):
        Trajectory.from_parquet(tmp_path / "float32.parquet")

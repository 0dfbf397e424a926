"""The result store: a record is reused only while its key matches and the files it needs exist; a key follows
what made the result, the package version and the stage's numerics version; the tally says why each result was
or was not reused."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from testbed import store


def test_a_record_is_reused_only_with_its_key_and_its_files(tmp_path: Path) -> None:
    record, data = tmp_path / "run.json", tmp_path / "run.parquet"
    assert store.get(record, "k") is None
    data.write_bytes(b"rows")
    written = store.put(record, "k", {"x_mse": 1.5})
    assert written == {"x_mse": 1.5, "key": "k"} == json.loads(record.read_text())
    assert store.get(record, "k", [data]) == written
    assert store.get(record, "other") is None, "another key: stale"
    assert store.get(record, "k", [tmp_path / "missing.rrd"]) is None, "a file it needs is gone: incomplete"
    assert store.get(record, "k", lambda stored: [data] if stored["x_mse"] else []) == written
    record.write_text("{not json")
    assert store.get(record, "k") is None


def test_the_tally_counts_why(tmp_path: Path) -> None:
    tally = store.Tally()
    store.put(tmp_path / "a.json", "k", {})
    store.put(tmp_path / "b.json", "old", {})
    (tmp_path / "c.json").write_text("[1]")
    for name in ("a", "b", "c", "d"):
        tally.lookup(tmp_path / f"{name}.json", "k")
    assert (tally.reused, tally.stale, tally.incomplete, tally.new, tally.recomputed) == (1, 1, 1, 1, 3)
    assert tally.line() == "1 reused, 3 to compute (1 stale, 1 incomplete)"
    assert store.Tally(reused=4).line() == "4 reused, 0 to compute"
    tally.add(store.Tally(reused=2, new=1))  # a worker's tally, counted in
    assert (tally.reused, tally.stale, tally.incomplete, tally.new) == (3, 1, 1, 2)


def test_a_key_follows_its_inputs_the_version_and_the_stage_numerics(monkeypatch: pytest.MonkeyPatch) -> None:
    samples = np.arange(6.0)
    base = store.result_key("tracking", {"controller": "bicycle"}, samples)
    assert store.result_key("tracking", {"controller": "bicycle"}, samples.copy()) == base
    assert store.result_key("tracking", {"controller": "koopman"}, samples) != base
    assert store.result_key("tracking", {"controller": "bicycle"}, samples + 1e-12) != base
    assert store.result_key("fit", {"controller": "bicycle"}, samples) != base
    fit = store.result_key("fit", {}, samples)
    monkeypatch.setattr(store, "NUMERICS_VERSION", {**store.NUMERICS_VERSION, "tracking": 99})
    assert store.result_key("tracking", {"controller": "bicycle"}, samples) != base
    assert store.result_key("fit", {}, samples) == fit, "another stage's bump leaves a stage's keys alone"
    monkeypatch.setattr(store, "__version__", "9.9.9")
    assert store.result_key("fit", {}, samples) != fit
    with pytest.raises(KeyError):
        store.result_key("no-such-stage", {})


def test_digest_is_sha256_of_sorted_json_then_float64_samples() -> None:
    expected = hashlib.sha256(json.dumps({"b": 1, "a": [2]}, sort_keys=True).encode())
    expected.update(np.array([1, 2, 3], dtype=np.float64).tobytes())
    assert store.digest({"a": [2], "b": 1}, [1, 2, 3]) == expected.hexdigest()

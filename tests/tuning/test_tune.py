"""``testbed tune`` end to end on the quick campaign driven on the kinematic-bicycle plant, with the kinematic NMPC
(the cheapest pair: about 0.5 s a run): the same seed and budget give the same settings, a study resumes without
computing anything, the references are training runs that no held-out run mirrors or repeats, and the settings
file it writes is read back equal and runs under ``track --controller-settings``."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import pytest

from testbed.control.registry import load_settings_file
from testbed.data.dataset import load_dataset
from testbed.data.splits import condition
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import load_spec, parse_spec
from testbed.errors import ConfigError
from testbed.identify.kinematic import identify_bicycle
from testbed.realism.profile import load_profile
from testbed.studies.common import TRACKED
from testbed.tuning.references import training_references
from testbed.tuning.search import TuningSettings, tune
from tests.support.cli import run_json

pytestmark = pytest.mark.integration

BUDGET = 3


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quick campaign (ideal) on the kinematic-bicycle plant."""
    document = {**load_spec("quick").to_dict(), "plant": "kinematic-bicycle", "name": "quick-kinematic"}
    out = tmp_path_factory.mktemp("tune") / "campaign"
    assert not run_campaign(parse_spec(document), out, workers=1).failed
    return out


@pytest.fixture(scope="module")
def tuned(campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """``tune`` of the kinematic NMPC on the campaign (``BUDGET`` trials): its ``--out`` and its record; read only."""
    out = tmp_path_factory.mktemp("tuned") / "bicycle.toml"
    return out, _tune(campaign, out)


def _tune(campaign: Path, out: Path, *extra: object) -> dict:
    argv = ["tune", "--controller", "bicycle", "--data", campaign, "--plant", "kinematic-bicycle"]
    return run_json([*argv, "--per-maneuver", "1", "--budget", BUDGET, "--out", out, *extra])


def _trials(record: dict) -> list[tuple[dict, float]]:
    return [(t["params"], t["objective"]) for t in record["trials"]]


def test_the_same_seed_and_budget_give_the_same_settings(
    campaign: Path, tuned: tuple[Path, dict], tmp_path: Path
) -> None:
    path, first = tuned
    again = _tune(campaign, tmp_path / "b" / "bicycle.toml")  # its own storage and runs: everything computed anew
    assert again["new_trials"] == first["new_trials"] == BUDGET
    assert _trials(again) == _trials(first) and again["settings"] == first["settings"]
    assert path.read_text() == (tmp_path / "b" / "bicycle.toml").read_text()
    other = _tune(campaign, tmp_path / "c" / "bicycle.toml", "--sampler-seed", 1)
    assert [p for p, _ in _trials(other)][1:] != [p for p, _ in _trials(first)][1:], "the seed draws the trials"
    assert _trials(other)[0] == _trials(first)[0], "trial 0 is the base settings under any seed"
    assert first["baseline"]["params"] == {
        "q_xy": 1e4, "q_theta": 100.0, "q_v": 10.0, "rate_drive": 1e-2, "rate_steer": 1e-3, "horizon": 20
    }  # fmt: skip
    assert first["best"]["objective"] == min(o for _, o in _trials(first)) <= first["baseline"]["objective"]


def test_a_study_resumes_computing_nothing_and_a_larger_budget_adds_the_rest(
    campaign: Path, tuned: tuple[Path, dict], tmp_path: Path
) -> None:
    given, first = tuned
    out = tmp_path / "bicycle.toml"
    for name in ("bicycle.toml", "bicycle.json", "bicycle.optuna.db", "bicycle.runs"):  # a copy: the fixture stays
        (shutil.copytree if name.endswith(".runs") else shutil.copy2)(given.with_name(name), out.with_name(name))
    runs = {p: p.stat().st_mtime_ns for p in out.with_name("bicycle.runs").rglob("*") if p.is_file()}
    assert len(runs) == 2 * BUDGET * len(first["references"])  # a .parquet and a .json per run
    again = _tune(campaign, out)
    assert again["new_trials"] == 0 and _trials(again) == _trials(first)
    assert {p: p.stat().st_mtime_ns for p in runs} == runs, "no run was tracked again"
    more = _tune(campaign, out, "--budget", BUDGET + 1)  # the later --budget wins
    assert more["new_trials"] == 1 and _trials(more)[:BUDGET] == _trials(first)
    fresh = _tune(campaign, tmp_path / "fresh" / "bicycle.toml", "--budget", BUDGET + 1)
    assert _trials(fresh) == _trials(more), "a resumed study draws what an uninterrupted one does"
    journal = tmp_path / "j" / "study.log"
    alone = _tune(campaign, tmp_path / "j" / "bicycle.toml", "--budget", 1, "--storage", f"journal:{journal}")
    assert _trials(alone) == _trials(first)[:1] and journal.is_file()


def test_the_references_are_training_runs_no_held_out_run_mirrors(campaign: Path, tuned: tuple[Path, dict]) -> None:
    record = tuned[1]
    train, test = load_dataset(campaign).split(test_fraction=0.2, seed=0, by="condition")
    held = {condition(r.maneuver, r.meta["params"]) for r in test}
    tuned = [(r["run_id"], condition(r["maneuver"], r["params"])) for r in record["references"]]
    assert {m for m in TRACKED} == {r["maneuver"] for r in record["references"]}
    assert all(run_id in train.run_ids and run_id not in test.run_ids for run_id, _ in tuned)
    assert not {c for _, c in tuned} & held, "a reference shares a held-out run's condition (its mirror, a repeat)"
    # a split by run leaves held-out runs' mirrors in training: they are not tuned on
    by_run = load_dataset(campaign).split(test_fraction=0.2, seed=0, by="run")
    mirrored = {condition(r.maneuver, r.meta["params"]) for r in by_run.test}
    assert any(condition(r.maneuver, r.meta["params"]) in mirrored for r in by_run.train), "the case is exercised"
    chosen = training_references(by_run.train, by_run.test, TRACKED, per_maneuver=10)
    assert chosen and not {condition(r.maneuver, r.meta["params"]) for r in chosen} & mirrored


def test_a_held_out_reference_is_refused(campaign: Path, tmp_path: Path) -> None:
    train, test = load_dataset(campaign).split(test_fraction=0.2, seed=0)
    mirror = next(r for r in test if r.maneuver == "skidpad")
    with pytest.raises(ConfigError, match=f"reference {mirror.run_id} is held out"):
        tune(
            [*training_references(train, test, TRACKED, per_maneuver=1), mirror],
            "bicycle",
            realism=load_profile("ideal"),
            settings=TuningSettings(budget=1),
            storage=f"sqlite:///{tmp_path / 'x.db'}",
            folder=tmp_path / "runs",
            held_out=list(test),
            bicycle=identify_bicycle(train),
            plant="kinematic-bicycle",
        )
    assert not (tmp_path / "runs").exists() and not (tmp_path / "x.db").exists()


def test_the_settings_file_reads_back_and_drives_track(
    campaign: Path, tuned: tuple[Path, dict], tmp_path: Path
) -> None:
    out, record = tuned
    settings = load_settings_file(out)["bicycle"]
    assert record["settings"] == {k: list(v) if isinstance(v, tuple) else v for k, v in vars(settings).items()}
    assert tomllib.loads(out.read_text()).keys() == {"bicycle"}
    assert settings.horizon == record["best"]["params"]["horizon"]
    assert settings.r == (record["best"]["params"]["rate_drive"], record["best"]["params"]["rate_steer"])
    reference = next(Path(campaign).rglob("skidpad_tau0.8_delta0.2094_ccw.parquet"))  # a held-out run
    argv = ["track", "--controller", "bicycle", "--plant", "kinematic-bicycle", "--reference", reference]
    metrics = run_json([*argv, "--controller-settings", out, "--controller-set", "horizon=10", "--out", tmp_path])
    assert metrics["controller_settings"]["r"] == list(settings.r) and metrics["controller_settings"]["horizon"] == 10

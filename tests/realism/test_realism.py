"""Realism profiles: `ideal` is the plain plant bit for bit; noise, latency and jitter are what the profile says;
the EKF beats the raw pose sensor; a real car's loop costs a controller orders of magnitude and delay
compensation wins some of it back; failed runs fail; bad profiles exit 2 naming the file and key."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from testbed import (
    KoopmanEDMDc,
    Trajectory,
    make_maneuver,
    make_plant,
    simulate,
)
from testbed.cli import main as cli
from testbed.control.closed_loop import neutral_input, run_closed_loop
from testbed.control.lmpc import KoopmanLMPC
from testbed.driving.spec import load_spec
from testbed.realism.loop import RealismLoop
from testbed.realism.profile import RealismProfile, load_profile
from testbed.tracking.job import TrackingJob
from tests.support.paths import GOLDENS

GOLDEN = GOLDENS / "quick_sha256.json"
GOLDEN_DATA = GOLDENS / "quick_data_sha256.json"
"""The quick campaign's numbers (columns and values, no metadata) as the code wrote them before fingerprints."""
"""SHA-256 of every Parquet file of `testbed campaign quick`, written by the code before realism profiles existed
and regenerated when run files gained their ``vy`` column (every other column was checked equal), when the
vehicle spec gained its tire and drivetrain fields (metadata only: ``GOLDEN_DATA``, the numbers, held) and when
run files gained their ``run_id`` and ``maneuver`` columns and units (the numbers held)."""


def _json(argv: list) -> tuple[int, dict]:
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        status = cli.main([*map(str, argv), "--json"])
    return status, json.loads(stdout.getvalue())


def _profile(tmp_path: Path, text: str, name: str = "custom.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture
def quick(quick_campaign: Path) -> Path:
    return quick_campaign


@pytest.mark.integration
def test_ideal_writes_exactly_what_the_code_wrote_before_profiles(quick: Path, tmp_path: Path) -> None:
    manifest = json.loads((quick / "manifest.json").read_text())
    golden, written = json.loads(GOLDEN.read_text()), {r["run_id"]: r["sha256"] for r in manifest["runs"]}
    assert len(golden) == 25 and {run_id: written[run_id] for run_id in golden} == golden
    assert len(written) == 35, "and the 10 runs added since (skidpads and slaloms at tau 1, eights at tau 0.4)"
    # the numbers alone, whatever the metadata (the files changed when run fingerprints were added; these not)
    data = {}
    for path in sorted((quick / "data").glob("*.parquet")):
        frame = pd.read_parquet(path).drop(columns=["run_id", "maneuver"])
        digest = hashlib.sha256(",".join(frame.columns).encode())
        digest.update(np.ascontiguousarray(frame.to_numpy(dtype=float)).tobytes())
        data[path.stem] = digest.hexdigest()
    golden_data = json.loads(GOLDEN_DATA.read_text())
    assert {run_id: data[run_id] for run_id in golden_data} == golden_data
    status, _ = _json(["campaign", "quick", "--realism", "ideal", "--out", tmp_path / "ideal"])
    assert status == 0
    again = json.loads((tmp_path / "ideal" / "manifest.json").read_text())
    assert [r["sha256"] for r in again["runs"]] == [r["sha256"] for r in manifest["runs"]]


def test_sensor_noise_has_the_profile_std_and_the_same_seed_repeats_it(tmp_path: Path) -> None:
    profile = load_profile(_profile(tmp_path, "[sensors]\nnoise_std = { x = 0.005 }\n"))
    skidpad = make_maneuver("skidpad", {"tau": 0.6, "delta": 0.3})
    run = simulate(make_plant("nigel"), skidpad, duration_s=60.0, seed=4, realism=profile)
    error = run.states - run.true_states
    assert np.std(error[:, 0]) == pytest.approx(0.005, rel=0.1)
    assert np.array_equal(error[:, 1:], np.zeros_like(error[:, 1:])), "the other channels are exact"
    again = simulate(make_plant("nigel"), skidpad, duration_s=60.0, seed=4, realism=profile)
    np.testing.assert_array_equal(again.states, run.states)
    other = simulate(make_plant("nigel"), skidpad, duration_s=60.0, seed=5, realism=profile)
    assert not np.array_equal(other.states, run.states)
    np.testing.assert_array_equal(other.true_states, run.true_states), "noise does not touch the physics"


def test_actuation_latency_delays_the_steering_by_exactly_its_length(tmp_path: Path) -> None:
    inputs = tmp_path / "step.csv"
    t = np.arange(90) / 30.0
    pd.DataFrame({"t": t, "tau": 0.5, "delta_cmd": np.where(t >= 1.0, 0.3, 0.0)}).to_csv(inputs, index=False)
    step = make_maneuver("replay", {"path": str(inputs)})
    for plant in ("nigel", "kinematic-bicycle"):
        for latency in (0.0, 0.1, 0.047):
            profile = RealismProfile(name="late", latency=load_profile({"latency": {"actuation_s": latency}}).latency)
            run = simulate(make_plant(plant), step, duration_s=3.0, realism=profile)
            moving = run.true_t[np.argmax(np.abs(run.true_states[:, 5]) > 1e-6)]
            # the first row that shows the wheels turning: within one control step after 1 s + latency
            assert 1.0 + latency < moving <= 1.0 + latency + run.dt + 1e-9, (plant, latency, moving)


def test_jittered_periods_lie_in_the_profiles_range_and_the_plant_integrates_them(tmp_path: Path) -> None:
    profile = load_profile(_profile(tmp_path, "[timing]\nrate_hz_range = [23.0, 26.0]\n"))
    run = simulate(make_plant("nigel"), make_maneuver("slalom", {"tau": 0.6}), duration_s=20.0, realism=profile)
    periods = np.diff(run.t)
    assert periods.min() >= 1 / 26 - 1e-12 and periods.max() <= 1 / 23 + 1e-12
    assert periods.std() > 1e-3 and run.t[-1] < 20.0 <= run.t[-1] + 1 / 23
    np.testing.assert_allclose(run.true_t, run.t)  # the car's clock is exact
    run.to_parquet(tmp_path / "jitter.parquet")
    back = Trajectory.from_parquet(tmp_path / "jitter.parquet")
    np.testing.assert_array_equal(back.truth, run.truth)
    assert back.dt == pytest.approx(1 / 30)


def test_the_ekf_beats_the_raw_pose_sensor_on_harsh() -> None:
    run = simulate(
        make_plant("nigel"),
        make_maneuver("eight", {"tau": 0.8}),
        duration_s=40.0,
        seed=1,
        realism=load_profile("harsh"),
    )
    raw = np.sqrt(np.mean(np.sum((run.states[:, :2] - run.true_states[:, :2]) ** 2, axis=1)))
    estimated = np.sqrt(np.mean(np.sum((run.estimates[:, :2] - run.true_states[:, :2]) ** 2, axis=1)))
    assert estimated < 0.6 * raw, (estimated, raw)


def test_the_loop_is_the_plain_plant_under_ideal() -> None:
    plant, loop_plant = make_plant("kinematic-bicycle"), make_plant("kinematic-bicycle")
    loop = RealismLoop(loop_plant, RealismProfile(), seed=3)
    observation = loop.reset(v=0.1)
    plant.reset(v=0.1)
    for k in range(30):
        state = plant.step(0.6, 0.2 * np.sin(k))
        observation = loop.step(0.6, 0.2 * np.sin(k))
        assert observation.truth == state and np.array_equal(observation.seen, state.as_array())


@pytest.fixture
def model(quick_model: Path) -> Path:
    return quick_model


@pytest.mark.integration
def test_a_real_loop_costs_both_controllers_and_delay_compensation_wins_back(
    quick: Path, model: Path, tmp_path: Path
) -> None:
    reference = next((quick / "data").glob("skidpad_tau0.8_delta0.2094_ccw*.parquet"))
    scores = {}
    for controller in ("koopman", "bicycle"):
        common = ["track", "--controller", controller, "--reference", reference, "--bicycle-data", quick]
        common += ["--model", model] if controller == "koopman" else []
        for how, extra in (
            ("ideal", []),
            ("paper", ["--realism", "paper"]),
            ("paper, not compensated", ["--realism", "paper", "--controller-set", "compensate_delay=false"]),
        ):
            status, metrics = _json([*common, "--out", tmp_path / controller / how, *extra])
            assert status == 0 and not metrics["failed"], (controller, how, metrics)
            scores[controller, how] = metrics["x_mse"] + metrics["y_mse"]
        assert metrics["controller_settings"]["delay_s"] == pytest.approx(0.033)
        assert scores[controller, "paper"] >= 10 * scores[controller, "ideal"], scores
        assert scores[controller, "paper"] < scores[controller, "paper, not compensated"], scores


@pytest.mark.integration
def test_the_controller_starts_from_a_neutral_input_not_the_references(quick: Path, model: Path) -> None:
    reference = Trajectory.from_parquet(sorted((quick / "data").glob("slalom*.parquet"))[0])
    controller = KoopmanLMPC(KoopmanEDMDc.load(model))
    recorded = []
    original = controller.reset
    controller.reset = lambda x0, u0: (recorded.append(u0), original(x0, u0))[1]  # type: ignore[method-assign]
    run_closed_loop(make_plant("nigel"), controller, reference)
    np.testing.assert_allclose(recorded[0], neutral_input(reference.states[0, 3]))
    assert recorded[0][1] == 0.0 and not np.allclose(recorded[0], reference.inputs[0])


@pytest.mark.integration
def test_a_run_that_only_falls_back_fails_and_track_exits_1(quick: Path, model: Path, tmp_path: Path) -> None:
    """One OSQP iteration per solve: no step is solved, every step holds the previous plan (which, on a
    constant-input skidpad, would reproduce the reference: the score would be perfect)."""
    reference = sorted((quick / "data").glob("skidpad*.parquet"))[0]
    argv = ["track", "--controller", "koopman", "--model", model, "--reference", reference, "--out", tmp_path / "o"]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert cli.main([*map(str, argv), "--controller-set", "max_iter=1", "--json"]) == 1
    metrics = json.loads(stdout.getvalue())
    assert metrics["failed"] and metrics["failures"] == metrics["steps"]
    assert "fell back" in metrics["failure"]


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[sensors]\nnoise_sd = { x = 0.1 }\n", "unknown key 'sensors.noise_sd'"),
        ("[sensors]\nnoise_std = { z = 0.1 }\n", "unknown key 'sensors.noise_std.z'"),
        ("[sensors]\nnoise_std = { x = -0.1 }\n", "'sensors.noise_std.x' must be a finite number >= 0"),
        ("[latency]\nactuation_s = -0.01\n", "'latency.actuation_s' must be a finite number >= 0"),
        ("[timing]\nrate_hz_range = [26.0, 23.0]\n", "'timing.rate_hz_range' must have lowest <= highest"),
        ('[estimator]\nkind = "ukf"\n', "'estimator.kind' must be one of none, ekf"),
        ("[wind]\nspeed = 1\n", "unknown key 'wind'"),
        ("[latency\n", "invalid TOML"),
    ],
)
def test_bad_profiles_exit_2_naming_the_file_and_key(text: str, needle: str, tmp_path: Path, exits_2) -> None:
    path = _profile(tmp_path, text, "bad.toml")
    exits_2(
        ["simulate", "--maneuver", "straight", "--realism", path, "--out", tmp_path / "x.parquet"], needle, str(path)
    )
    assert not (tmp_path / "x.parquet").exists()
    exits_2(["simulate", "--maneuver", "straight", "--realism", "nope", "--out", tmp_path / "x.parquet"], "'nope'")


@pytest.mark.integration
def test_track_starts_off_the_reference_and_comes_back(quick: Path, model: Path, tmp_path: Path, exits_2) -> None:
    """--start-offset 0,0.1,0.1: the car starts 10 cm left of the reference's first pose, turned 0.1 rad, and the
    controller brings it back (the last second within 2 cm); the offset is part of the result's identity."""
    path = sorted((quick / "data").glob("slalom*.parquet"))[0]  # slalom_tau0.4_delta0.2094_ccw
    reference = Trajectory.from_parquet(path)
    argv = ["track", "--controller", "koopman", "--model", model, "--reference", path, "--out", tmp_path / "o"]
    status, metrics = _json([*argv, "--start-offset", "0,0.1,0.1"])
    assert status == 0 and not metrics["failed"] and metrics["start_offset"] == [0.0, 0.1, 0.1]
    run = Trajectory.from_parquet(tmp_path / "o" / f"{metrics['name']}.parquet")
    x0, y0, theta0 = reference.states[0, :3]
    np.testing.assert_allclose(
        run.states[0, :3], [x0 - 0.1 * np.sin(theta0), y0 + 0.1 * np.cos(theta0), theta0 + 0.1], atol=1e-9
    )
    error = np.hypot(*(run.states[:, :2] - reference.states[: len(run.t), :2]).T)
    assert error[0] == pytest.approx(0.1) and error[-30:].max() < 0.02

    def key(**how: Any) -> str:
        return TrackingJob(controller="bicycle", reference=reference, **how).key()

    keys = {
        key(start_offset=offset, realism=profile, seed=seed)
        for offset, profile, seed in [
            ((0.0, 0.0, 0.0), load_profile("ideal"), 0),
            ((0.0, 0.1, 0.1), load_profile("ideal"), 0),
            ((0.0, 0.0, 0.0), load_profile("paper"), 0),
            ((0.0, 0.0, 0.0), load_profile("paper"), 1),
        ]
    }
    assert len(keys) == 4
    assert key(realism=load_profile("ideal"), seed=5) == key(), "the seed draws nothing under ideal"
    exits_2([*argv, "--start-offset", "0.1,0"], "--start-offset expects DX,DY,DTHETA", "'0.1,0'")


def test_a_campaign_spec_names_or_inlines_its_realism(tmp_path: Path, exits_2) -> None:
    base = '[[maneuvers]]\nmaneuver = "straight"\ngrid = { tau = [0.5] }\nduration_s = 2\n'
    named = load_spec(_profile(tmp_path, f'name = "a"\nrealism = "paper"\n{base}', "a.toml"))
    assert named.realism == load_profile("paper")
    inline = load_spec(
        _profile(tmp_path, f'name = "b"\n{base}[realism]\n[realism.latency]\nactuation_s = 0.1\n', "b.toml")
    )
    assert inline.realism.latency.actuation_s == 0.1 and inline.realism.sensors == RealismProfile().sensors
    bad = _profile(tmp_path, f'name = "c"\n{base}[realism]\n[realism.latency]\nactuation = 0.1\n', "c.toml")
    exits_2(["campaign", bad, "--out", tmp_path / "c"], "latency.actuation", str(bad))
    assert not (tmp_path / "c").exists()

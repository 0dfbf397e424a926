"""Maneuvers and drivers: registry contract, profiles against their formulas, mirror symmetry, the
eight's driver on its track, replay, and refused parameters."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from testbed import ConfigError, InputError, KinematicBicyclePlant, MujocoPlant
from testbed.car import vehicle
from testbed.driving.maneuvers import MANEUVERS, Eight, make_maneuver
from testbed.driving.simulate import simulate

TABLE1_TAU = (0.2, 0.4, 0.6, 0.8, 1.0)


def _examples(tmp_path_factory: pytest.TempPathFactory) -> list:
    csv = tmp_path_factory.mktemp("inputs") / "inputs.csv"
    t = np.arange(90) / 30
    pd.DataFrame({"t": t, "tau": 0.5 + 0.5 * np.sin(t), "delta_cmd": 0.5236 * np.cos(3 * t)}).to_csv(csv, index=False)
    examples = {name: {} for name in MANEUVERS}
    examples["replay"] = {"path": str(csv)}
    examples["skidpad"] = {"tau": 1.0, "delta": 0.5236, "direction": "cw"}
    examples["slalom"] = {"tau": -0.4, "delta": 0.5236}
    examples["fishhook"] = {"tau": 1.0, "steer_rate_radps": 20.0}
    return [make_maneuver(name, params) for name, params in examples.items()]


def test_registry_lists_every_maneuver() -> None:
    assert set(MANEUVERS) == {
        "straight",
        "skidpad",
        "slalom",
        "ramp-steer",
        "fishhook",
        "eight",
        "lane-change",
        "replay",
    }


def test_every_maneuvers_inputs_stay_within_the_actuator_limits(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The drivers' own commands, before any plant saturation, over each maneuver's whole default run."""
    plant = KinematicBicyclePlant()
    for maneuver in _examples(tmp_path_factory):
        driver = maneuver.driver(seed=5, control_period=plant.control_period)
        state = plant.reset(
            *(), x=maneuver.initial_pose()[0], y=maneuver.initial_pose()[1], theta=maneuver.initial_pose()[2]
        )
        commands = []
        for k in range(round(min(maneuver.default_duration(), 120.0) * 30)):
            tau, delta = driver.command(k, state)
            commands.append((tau, delta))
            state = plant.step(tau, delta)
        commands = np.array(commands)
        assert np.abs(commands[:, 0]).max() <= vehicle.THROTTLE_MAX, maneuver.name
        assert np.abs(commands[:, 1]).max() <= vehicle.STEER_MAX_RAD, maneuver.name


def test_slalom_is_the_papers_profile() -> None:
    trajectory = simulate(
        KinematicBicyclePlant(), make_maneuver("slalom", {"tau": 0.6, "delta": 0.3142}), duration_s=10.0
    )
    np.testing.assert_allclose(trajectory.inputs[:, 1], 0.3142 * np.sin(math.pi / 2 + trajectory.t), atol=1e-12)
    assert np.all(trajectory.inputs[:, 0] == 0.6)


def test_ramp_steer_and_fishhook_shapes() -> None:
    plant = KinematicBicyclePlant()
    ramp = simulate(plant, make_maneuver("ramp-steer", {"tau": 0.4, "direction": "cw", "rate_radps": 0.05}))
    expected = -np.minimum(0.5236, 0.05 * np.maximum(0.0, ramp.t - 2.0))
    np.testing.assert_allclose(ramp.inputs[:, 1], expected, atol=1e-12)
    hook = simulate(plant, make_maneuver("fishhook", {"tau": 0.8, "delta": 0.3}))
    d = hook.inputs[:, 1]
    assert d.max() == pytest.approx(0.3) and d[-1] == pytest.approx(-0.3)
    assert np.argmax(d) < np.argmin(d)
    assert hook.t[-1] + 1 / 30 == pytest.approx(
        make_maneuver("fishhook", {"delta": 0.3}).default_duration(), abs=1 / 30
    )


def test_cw_and_ccw_skidpads_mirror_each_other() -> None:
    plant = MujocoPlant()
    runs = [
        simulate(plant, make_maneuver("skidpad", {"tau": 0.8, "delta": 0.4189, "direction": d}), duration_s=15.0)
        for d in ("ccw", "cw")
    ]
    mirror = np.array([1.0, -1.0, -1.0, 1.0, -1.0, -1.0])
    np.testing.assert_allclose(runs[1].states, runs[0].states * mirror, atol=1e-7)
    np.testing.assert_allclose(runs[1].inputs, runs[0].inputs * [1.0, -1.0], atol=0)
    assert runs[0].states[-1, 4] > 0 > runs[1].states[-1, 4]


@pytest.mark.slow
@pytest.mark.parametrize("tau", TABLE1_TAU)
def test_eight_driver_stays_within_10_cm_of_the_track_for_a_lap(tau: float) -> None:
    eight = Eight(tau=tau)  # the campaign default: 1.1 laps at table speed
    trajectory = simulate(MujocoPlant(), eight, seed=11)
    track = eight.track()
    travelled = np.hypot(*np.diff(trajectory.states[:, :2], axis=0).T).sum()
    assert travelled > track.length, "the run must cover a lap (the car is slower than the table in turns)"
    assert track.distance(trajectory.states[:, :2]).max() < 0.10
    # both lobes visited: along the lobes' axis the car reaches 90 % of the lobe length on each side
    centred = trajectory.states[:, :2] - track.xy[0]
    axis = np.linalg.svd(track.xy - track.xy.mean(axis=0), full_matrices=False)[2][0]
    along = centred @ axis
    assert along.max() > 0.9 * eight.lobe_m and along.min() < -0.9 * eight.lobe_m


def test_two_seeds_give_different_laps_and_one_seed_the_same() -> None:
    eight = Eight(tau=1.0, direction="cw")
    plant = MujocoPlant()
    a, b, c = (simulate(plant, eight, seed=s, duration_s=15.0) for s in (1, 2, 1))
    np.testing.assert_array_equal(a.states, c.states)
    gap = np.hypot(*(a.states[:, :2] - b.states[:, :2]).T).max()
    assert 0.005 < gap < 0.10, "seeds must differ slightly, both staying on the track"


def test_eight_starts_at_table1_pose_and_its_mirror_turns_right_first() -> None:
    ccw, cw = Eight(direction="ccw"), Eight(direction="cw")
    assert ccw.initial_pose() == (1.327, 0.711, 5.498)
    for eight, sign in ((ccw, 1.0), (cw, -1.0)):
        track = eight.track()
        np.testing.assert_allclose(track.xy[0], [1.327, 0.711], atol=1e-12)
        assert math.remainder(track.heading[0] - 5.498, math.tau) == pytest.approx(0.0, abs=2e-3)
        assert np.sign(track.curvature[100]) == sign
        assert track.length == pytest.approx(5.2441 * eight.lobe_m, rel=1e-3)
        assert 1 / np.abs(track.curvature).max() == pytest.approx(eight.lobe_m / 3, rel=1e-2)


def test_replay_reproduces_a_run(tmp_path) -> None:
    plant = MujocoPlant()
    original = simulate(plant, make_maneuver("slalom", {"tau": 0.7, "delta": 0.4}), duration_s=8.0)
    csv = tmp_path / "inputs.csv"
    pd.DataFrame({"t": original.t, "tau": original.inputs[:, 0], "delta_cmd": original.inputs[:, 1]}).to_csv(
        csv, index=False, float_format="%.17g"
    )
    replayed = simulate(plant, make_maneuver("replay", {"path": str(csv)}))
    np.testing.assert_array_equal(replayed.t, original.t)
    np.testing.assert_array_equal(replayed.states, original.states)


@pytest.mark.parametrize(
    ("name", "params", "needle"),
    [
        ("skidpad", {"tau": 3.0}, "'tau' must be in [-1.0, 1.0], got 3.0"),
        ("skidpad", {"delta": 0.7}, "'delta' must be in [0.0, 0.5236]"),
        ("skidpad", {"direction": "left"}, "'direction' must be one of ccw, cw"),
        ("slalom", {"speed": 1.0}, "unknown key 'speed'"),
        ("eight", {"tau": "fast"}, "'tau' must be a float"),
        ("eight", {"tau": 0.0}, "'tau' must be in (0.0, 1.0]"),
        ("fishhook", {"dwell_s": -1.0}, "'dwell_s' must be in [0.0, 600.0]"),
        ("donut", {}, "unknown maneuver 'donut'"),
    ],
)
def test_bad_parameters_are_refused_by_name(name: str, params: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as error:
        make_maneuver(name, params)
    assert needle in str(error.value)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (None, "no such file"),
        ("t,tau\n0,0.5\n", "column 'delta_cmd': missing"),
        ("t,tau,delta_cmd\n0,0.5,0.1\n0.1,nan,0.1\n", "column 'tau': non-numeric or non-finite value at row 1"),
        ("t,tau,delta_cmd\n0,0.5,0.1\n0,0.5,0.1\n", "column 't': must start at >= 0 and increase strictly"),
    ],
)
def test_bad_inputs_files_are_refused(tmp_path, content: str | None, needle: str) -> None:
    path = tmp_path / "inputs.csv"
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError) as error:
        make_maneuver("replay", {"path": str(path)})
    assert needle in str(error.value) and str(path) in str(error.value)


def test_speed_hold_holds_the_asked_speed_on_the_fast_car() -> None:
    for speed in (0.5, 2.0):
        maneuver = make_maneuver("skidpad", {"speed_mps": speed, "delta": 0.15})
        run = simulate(_fast(), maneuver, duration_s=6.0)
        np.testing.assert_allclose(run.states[-60:, 3], speed, rtol=0.02)
        assert "speed_mps" in maneuver.to_dict()
    assert "speed_mps" not in make_maneuver("skidpad", {"tau": 0.4}).to_dict(), "older runs keep their parameters"


def _fast():
    from testbed.plants.registry import make_plant

    return make_plant("nigel-fast")


def test_lane_change_is_iso_3888_1_at_one_fourteenth_and_the_driver_follows_it_at_speed() -> None:
    from testbed.driving import tracks

    course = tracks.lane_change()
    assert sum(tracks.ISO_3888_1_M) / 14.0 < course.length < 1.01 * sum(tracks.ISO_3888_1_M) / 14.0
    assert course.xy[-1, 0] == pytest.approx(110.0 / 14.0, abs=1e-3)
    assert course.xy[:, 1].max() == pytest.approx(3.5 / 14.0, abs=1e-9) and not course.closed
    mirrored = tracks.lane_change(mirror=True)
    np.testing.assert_allclose(mirrored.xy[:, 1], -course.xy[:, 1])
    maneuver = make_maneuver("lane-change", {"speed_mps": 1.5})
    run = simulate(_fast(), maneuver, duration_s=maneuver.default_duration(), seed=3)
    on_course = run.states[:, 0] < course.xy[-1, 0]
    assert course.distance(run.states[on_course, :2]).max() < 0.2
    assert run.states[-1, 0] > course.xy[-1, 0], "the car drives the whole course"


def test_the_eights_driver_at_speed_stays_on_its_track() -> None:
    maneuver = make_maneuver("eight", {"speed_mps": 1.25, "lobe_m": 2.0, "laps": 1.0})
    run = simulate(_fast(), maneuver, duration_s=maneuver.default_duration(), seed=2)
    assert maneuver.track().distance(run.states[:, :2]).max() < 0.2

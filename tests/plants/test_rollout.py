"""Batched open-loop physics (``testbed.plants.rollout``) is the plant loop, bit for bit: the Parquet file of a
replay run through ``mujoco.rollout`` has the SHA-256 of the one from ``MujocoPlant.step``, on maneuvers, on
steering commands beyond the slew limit and on variants; the servo targets it precomputes are MuJoCo's; what it
cannot batch is stepped and fails as the plant fails; and the fidelity study reuses its stored replays."""

from __future__ import annotations

from pathlib import Path

import mujoco.rollout
import numpy as np
import pytest

from testbed import InputError, MujocoPlant, NigelVariant, PhysicsDivergenceError, make_maneuver, simulate, store
from testbed.car import vehicle
from testbed.data.dataset import load_dataset
from testbed.data.trajectory import Trajectory
from testbed.plants.base import Plant
from testbed.plants.registry import make_plant
from testbed.plants.rollout import OpenLoopPath, OpenLoopRun, rollout_open_loop, step_open_loop
from testbed.store import file_sha256
from testbed.studies.fidelity import replays
from testbed.studies.fidelity.open_loop import open_loop_study
from testbed.studies.fidelity.replays import open_loop_run, replay_key, replay_trajectory, run_digest

LOCK = vehicle.STEER_MAX_RAD


def _bang_bang(seconds: float = 4.0) -> np.ndarray:
    """Full-lock steering flipped every 4 to 9 periods (far beyond the 5.51 rad/s slew limit: the servo target
    ramps, then holds), commands past the range and throttles past [-1, 1] (both clipped), a reverse spell."""
    n = round(seconds * 30)
    rng = np.random.default_rng(7)
    flips = np.cumsum(rng.integers(4, 10, n)) < np.arange(n)[:, None]
    steer = np.where(flips.sum(axis=1) % 2, -1.0, 1.0) * np.where(np.arange(n) % 23 == 0, 0.9, LOCK)
    tau = np.where(np.arange(n) < n // 2, 1.3, 0.6)
    tau[n - 15 : n - 5] = -0.4
    return np.column_stack([tau, steer])


def _run(inputs: np.ndarray, start: tuple[float, ...], run_id: str) -> Trajectory:
    """A run whose first row is ``start`` (x, y, theta, v, omega, delta) with ``inputs``: what a replay reads."""
    n = len(inputs)
    states = np.tile(np.asarray(start, dtype=float), (n, 1))
    return Trajectory(t=np.arange(n) / 30.0, states=states, inputs=inputs, meta={"run_id": run_id})


def _maneuver(name: str, params: dict, seconds: float) -> Trajectory:
    return simulate(MujocoPlant(), make_maneuver(name, params), duration_s=seconds, run_id=name)


CASES = {
    "fishhook": lambda: _maneuver("fishhook", {"tau": 0.8}, 6.0),
    "slalom": lambda: _maneuver("slalom", {"tau": 0.6}, 5.0),
    "bang-bang": lambda: _run(_bang_bang(), (0.3, -0.2, 3.1, 0.15, 0.0, -0.3), "bang-bang"),
}
VARIANTS = {
    "nigel": {},
    "mu0.2": {"mu": 0.2},
    "mu0.6-dt1.25ms": {"mu": 0.6, "timestep": 0.00125},
    "dt5ms": {"timestep": 0.005},
    "contact": {"tire_model": "contact"},  # mujoco.rollout itself (the slip tires run the plant's calls)
    "contact-mu0.2": {"tire_model": "contact", "mu": 0.2},
}


def _sha_of(tmp_path: Path, name: str, run: Trajectory, path: OpenLoopPath, plant: Plant) -> str:
    """SHA-256 of the replay's run file as the fidelity study writes it."""
    key = replay_key(run_digest(run, "<memory>"), plant)
    return file_sha256(replay_trajectory(run, path, plant, key).to_parquet(tmp_path / f"{name}.parquet"))


@pytest.mark.parametrize(
    ("case", "variant"),
    [
        *((c, "nigel") for c in CASES),
        *((c, "contact") for c in CASES),
        ("bang-bang", "mu0.2"),
        ("bang-bang", "contact-mu0.2"),
        ("bang-bang", "mu0.6-dt1.25ms"),
        ("slalom", "dt5ms"),
    ],
)
def test_batched_replay_writes_the_plant_loops_parquet_byte_for_byte(tmp_path: Path, case: str, variant: str) -> None:
    run = CASES[case]()
    plant = make_plant("nigel", VARIANTS[variant])
    stepped = step_open_loop(plant, open_loop_run(run))
    (batched,) = rollout_open_loop([(plant, open_loop_run(run))], threads=2)
    assert batched.batched and not stepped.batched
    assert _sha_of(tmp_path, "batched", run, batched, plant) == _sha_of(tmp_path, "stepped", run, stepped, plant)
    if variant == "nigel" and case != "bang-bang":
        np.testing.assert_array_equal(batched.states, run.states)  # and it is the recorded run
    assert np.ptp(stepped.states[:, 5]) > 0.1, "the steering must actually move"


def test_steering_schedule_is_the_servo_target_mujoco_integrates() -> None:
    plant = make_plant("nigel", {"timestep": 0.00125})
    commands = np.clip(_bang_bang(2.0)[:, 1], -LOCK, LOCK).tolist()
    plant.reset(delta=0.1)
    rig = plant.rig
    rates, targets = rig.steering_schedule(commands, 0.1, plant.control_period, plant.substeps, plant.timestep)
    seen_rates, seen_targets = [], [float(plant.data.act[rig.steer_act])]
    for command in commands:
        plant.step(0.5, command)
        seen_rates.append(float(plant.data.ctrl[rig.steer_ctrl]))
        seen_targets.append(float(plant.data.act[rig.steer_act]))
    assert rates == seen_rates and targets == seen_targets
    assert max(abs(r) for r in rates) > 5.51, "commands beyond the slew limit (MuJoCo clamps the rate)"
    assert sum(abs(t) == LOCK for t in targets) > 5, "and targets held at the range's end"


def test_many_runs_on_many_plants_in_threads_equal_the_plant_loop() -> None:
    plants = [make_plant(name) for name in ("nigel", "nigel-contact", "nigel-suspended", "kinematic-bicycle")]
    runs = [OpenLoopRun(inputs=_bang_bang(s), theta=s, v=0.05 * s) for s in (1.0, 2.0, 0.5)]
    jobs = [(p, r) for p in plants for r in runs]
    expected = [step_open_loop(p, r) for p, r in jobs]
    for threads in (1, 2):
        got = rollout_open_loop(jobs, threads=threads)
        assert [g.batched for g in got] == [isinstance(p, MujocoPlant) for p, _ in jobs]
        for a, b in zip(got, expected, strict=True):
            for field in ("t", "states", "vy", "applied"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_what_the_batch_cannot_run_fails_as_the_plant_loop_fails() -> None:
    inputs = _bang_bang(1.0)
    inputs[12, 0] = np.nan
    with pytest.raises(InputError, match="inputs must be finite") as batched:
        rollout_open_loop([(make_plant("nigel"), OpenLoopRun(inputs=inputs))])
    with pytest.raises(InputError) as stepped:
        step_open_loop(make_plant("nigel"), OpenLoopRun(inputs=inputs))
    assert str(batched.value) == str(stepped.value)
    blown = MujocoPlant(NigelVariant(motor_gain=1e6))  # diverges within a step: rollout stops at MuJoCo's warning
    with pytest.raises(PhysicsDivergenceError, match="diverged"):
        rollout_open_loop([(blown, OpenLoopRun(inputs=np.tile([1.0, 0.0], (10, 1))))])
    late = make_plant(
        "nigel", vehicle=vehicle.NIGEL.replace(steer_latency_s=0.045, drive_latency_s=0.02)
    )  # its inputs arrive mid-period
    run = OpenLoopRun(inputs=_bang_bang(1.0))
    (path,) = rollout_open_loop([(late, run)])
    assert not path.batched
    np.testing.assert_array_equal(path.states, step_open_loop(late, run).states)


def test_an_error_while_runs_are_queued_stops_the_batch_without_running_them(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    rollout = mujoco.rollout.rollout

    def counted(*args: object, **kwargs: object) -> object:
        calls.append(1)
        return rollout(*args, **kwargs)

    monkeypatch.setattr(mujoco.rollout, "rollout", counted)
    plant = make_plant("nigel")
    jobs = [(plant, OpenLoopRun(inputs=np.tile([0.5, 0.2], (60, 1)))) for _ in range(40)]
    jobs.append((plant, OpenLoopRun(inputs=np.zeros((1, 2)), delta=1.0)))  # beyond the steering range: reset refuses
    with pytest.raises(InputError, match="delta must be within"):
        rollout_open_loop(jobs, threads=2)
    assert len(calls) < 40, "the queued runs are cancelled, only those already running finish"


def test_fidelity_replays_are_stored_and_reused_until_the_run_file_changes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name, params in (("fishhook", {"tau": 0.6}), ("skidpad", {"tau": 0.4, "delta": 0.3})):
        _maneuver(name, params, 2.0).to_parquet(tmp_path / "runs" / f"{name}.parquet")
    runs, cache = load_dataset(tmp_path / "runs"), tmp_path / "cache"
    plants = ("nigel", "nigel-mu0.2", "kinematic-bicycle")
    table, paths = open_loop_study(runs, plants=plants, cache=cache)
    assert len(list(cache.glob("*/*.parquet"))) == 6

    def fail(*args: object, **kwargs: object) -> None:
        raise AssertionError("a stored replay was replayed")

    with monkeypatch.context() as patch:
        for name in ("rollout_open_loop", "step_open_loop", "_step_replays"):
            patch.setattr(replays, name, fail)
        again, paths_again = open_loop_study(runs, plants=plants, cache=cache)
    assert again == table
    for run_id in paths:
        for plant in plants:
            np.testing.assert_array_equal(paths_again[run_id][plant], paths[run_id][plant])

    replayed: list[int] = []
    rollout = replays.rollout_open_loop

    def counted(jobs: list, **options: object) -> list:
        replayed.append(len(jobs))
        return rollout(jobs, **options)

    monkeypatch.setattr(replays, "rollout_open_loop", counted)
    _maneuver("skidpad", {"tau": 0.4, "delta": 0.2}, 2.0).to_parquet(tmp_path / "runs" / "skidpad.parquet")
    open_loop_study(load_dataset(tmp_path / "runs"), plants=plants, cache=cache)
    assert replayed == [2], "the changed run on the two MuJoCo plants, nothing else"
    monkeypatch.setattr(store, "NUMERICS_VERSION", {**store.NUMERICS_VERSION, "replay": 2})
    open_loop_study(load_dataset(tmp_path / "runs"), plants=plants, cache=cache)
    assert replayed == [2, 4], "another numerics version of the replays replays everything"
    monkeypatch.setattr(store, "__version__", "0.0.0-other")
    open_loop_study(load_dataset(tmp_path / "runs"), plants=plants, cache=cache)
    assert replayed == [2, 4, 4], "another package version replays everything"

"""`testbed fidelity --quick`: the open-loop study writes its table, figure and overlay recordings, and its
numbers mean what they say."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from testbed import cli, make_maneuver, simulate
from testbed.fidelity import divergence, replay
from testbed.plant import MujocoPlant
from testbed.recording import read_recording


def test_fidelity_quick_writes_table_figure_and_recordings(tmp_path: Path, capsys) -> None:
    assert cli.main(["fidelity", "--quick", "--out", str(tmp_path), "--json"]) == 0
    rows = {r["plant"]: r for r in json.loads(capsys.readouterr().out)["open_loop"]}
    assert rows["nigel"]["pos_error_end_m"] == 0.0, "the reference plant replays the recorded runs exactly"
    assert rows["nigel-dt1ms"]["pos_error_end_m"] < rows["kinematic-bicycle"]["pos_error_end_m"]
    assert rows["nigel-mu0.2"]["pos_error_end_m"] > rows["nigel-mu1.0"]["pos_error_end_m"]
    assert (tmp_path / "fidelity.md").read_text().count("\n| ") == len(rows) + 1
    assert (tmp_path / "fidelity.png").stat().st_size > 50_000
    recordings = sorted((tmp_path / "rrd").glob("*.rrd"))
    assert recordings
    paths = set(read_recording(recordings[0]))
    assert {f"map/plants/{p}" for p in rows} <= paths


def test_replay_on_the_recording_plant_is_exact_and_divergence_is_zero() -> None:
    run = simulate(MujocoPlant(), make_maneuver("slalom", {"tau": 0.5}), duration_s=6.0)
    states = replay("nigel", run)
    np.testing.assert_array_equal(states, run.states)
    assert all(v == 0.0 for v in divergence(states, states, run.dt).values() if not np.isnan(v))
    shifted = states.copy()
    shifted[:, 0] += 0.01
    assert np.isclose(divergence(states, shifted, run.dt)["pos_error_1s_m"], 0.01)

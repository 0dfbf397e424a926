"""Sim-to-real fidelity (``testbed fidelity --logs``): Nigel's own runs, exported as a car logs them and
imported back, replay on the nigel plant with no divergence at all; the bicycles diverge by millimetres; a
speed car's logs replay on its own plants; a vehicle of the wrong kind is refused in one line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed.cli import main as cli
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.plants.registry import make_plant

pytestmark = pytest.mark.integration

MANEUVERS = [("skidpad", {"tau": 0.6, "delta": 0.3}), ("slalom", {"tau": 0.8}), ("eight", {"tau": 0.8})]


def export(root: Path, vehicle: str, drive: str) -> Path:
    """Three runs of ``vehicle`` on MuJoCo as headerless CSV logs (x, y, wrapped theta, v; drive, delta_cmd),
    imported with ``testbed import``; returns the dataset directory."""
    for k, (name, params) in enumerate(MANEUVERS):
        run = simulate(make_plant("nigel", vehicle=vehicle), make_maneuver(name, params), duration_s=5.0, seed=k)
        folder = root / f"{name}_{k}"
        folder.mkdir(parents=True)
        s = run.states
        wrapped = np.remainder(s[:, 2] + math.pi, math.tau) - math.pi
        pd.DataFrame(np.column_stack([s[:, 0], s[:, 1], wrapped, s[:, 3]])).to_csv(
            folder / "state.csv", header=False, index=False
        )
        pd.DataFrame(run.inputs).to_csv(folder / "command.csv", header=False, index=False)
    (root / "mapping.toml").write_text(
        f'vehicle = "{vehicle}"\nrate_hz = 30.0\n[[files]]\nglob = "*/state.csv"\nheader = false\n'
        f'columns = ["x", "y", "theta", "v"]\n[[files]]\nglob = "*/command.csv"\nheader = false\n'
        f'columns = ["{drive}", "delta_cmd"]\n'
    )
    data = root / "dataset"
    assert cli.main(["import", str(root / "mapping.toml"), "--out", str(data)]) == 0
    return data


def test_nigel_round_trip_has_no_divergence(tmp_path: Path, capsys) -> None:
    data = export(tmp_path / "logs", "nigel", "tau")
    capsys.readouterr()
    out = tmp_path / "fidelity"
    assert cli.main(["fidelity", "--logs", str(data), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert summary["nigel"]["failed"] == 0 and summary["nigel"]["logs"] == 3
    for metric in ("pos_error_1s_m", "pos_error_end_m", "theta_rmse_rad", "v_rmse_mps"):
        assert summary["nigel"][metric] < 1e-9
    for plant in ("kinematic-bicycle", "dynamic-bicycle"):  # other models of the car: close, not equal
        assert 1e-5 < summary[plant]["pos_error_end_m"] < 0.1
    assert summary["hold-still"]["pos_error_end_m"] > 10 * summary["kinematic-bicycle"]["pos_error_end_m"]
    assert (out / "sim_to_real.md").read_text().startswith("Sim-to-real, open loop: 3 logs")
    assert sorted(p.name for p in (out / "rrd").glob("*.rrd")) == ["eight_2.rrd", "skidpad_0.rrd", "slalom_1.rrd"]
    assert (out / "sim_to_real.png").stat().st_size > 10_000


def test_speed_car_logs_replay_on_its_plants_and_refuse_a_throttle_car(tmp_path: Path, capsys) -> None:
    data = export(tmp_path / "logs", "f1tenth", "speed_cmd")
    capsys.readouterr()
    out = tmp_path / "fidelity"
    assert cli.main(["fidelity", "--logs", str(data), "--out", str(out), "--json", "--no-rrd"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["summary"]["nigel"]["pos_error_end_m"] < 1e-9  # the f1tenth MuJoCo car, read from the logs
    assert json.loads((out / "sim_to_real.json").read_text())["vehicle"]["name"] == "f1tenth"
    table = (out / "sim_to_real.md").read_text()
    rows = {
        line.split(" | ")[0].lstrip("| "): line.split(" | ") for line in table.splitlines() if line.startswith("| ")
    }
    assert {"mujoco (f1tenth)", "kinematic-bicycle (f1tenth)", "dynamic-bicycle (f1tenth)", "hold-still"} <= set(rows)
    assert all(row[4] == "—" for name, row in rows.items() if name != "plant"), "5 s logs have no 5 s error"
    assert cli.main(["fidelity", "--logs", str(data), "--vehicle", "nigel", "--out", str(tmp_path / "x")]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1 and "throttle-commanded" in message and "speed_cmd" in message
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("plants", ["nigel,tank", ""])
def test_unknown_plant_is_refused(tmp_path: Path, capsys, plants: str) -> None:
    data = export(tmp_path / "logs", "nigel", "tau")
    args = ["fidelity", "--logs", str(data), "--plants", plants, "--out", str(tmp_path / "x")]
    assert cli.main(args) == 2
    assert "--plants" in capsys.readouterr().err

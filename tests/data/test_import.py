"""Log import: logs the project writes itself (split state and input files, headerless CSV, jittered time
stamps, wrapped headings, Parquet) come back as a dataset that fits; bad mappings exit 2 in one line and write
nothing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed.cli import main as cli
from testbed.data.dataset import load_dataset
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.plants.registry import make_plant


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    """Four Nigel runs exported as a real car would log them: per run a headerless trajectory.csv (x, y,
    theta wrapped, v; one sample more than the inputs) and input.csv (tau, delta_cmd)."""
    root = tmp_path_factory.mktemp("logs")
    runs = []
    for k, (name, params) in enumerate(
        [
            ("skidpad", {"tau": 0.6, "delta": 0.3}),
            ("slalom", {"tau": 0.8}),
            ("straight", {"tau": 0.5}),
            ("skidpad", {"tau": 0.4, "delta": 0.2, "direction": "cw"}),
        ]
    ):
        run = simulate(make_plant("kinematic-bicycle"), make_maneuver(name, params), duration_s=6.0, seed=k)
        folder = root / f"measurement_{k}"
        folder.mkdir()
        wrapped = np.remainder(run.states[:, 2] + math.pi, math.tau) - math.pi
        states = np.column_stack([run.states[:, 0], run.states[:, 1], wrapped, run.states[:, 3]])
        pd.DataFrame(np.vstack([states, states[-1:]])).to_csv(folder / "trajectory.csv", header=False, index=False)
        pd.DataFrame(run.inputs).to_csv(folder / "input.csv", header=False, index=False)
        runs.append(run)
    (root / "mapping.toml").write_text(
        'vehicle = "nigel"\nrate_hz = 30.0\n[[files]]\nglob = "measurement_*/trajectory.csv"\nheader = false\n'
        'columns = ["x", "y", "theta", "v"]\n[[files]]\nglob = "measurement_*/input.csv"\nheader = false\n'
        'columns = ["tau", "delta_cmd"]\n'
    )
    return root, runs


def test_split_headerless_files_import_aligned_unwrapped_and_fit(logs, tmp_path: Path, capsys) -> None:
    root, runs = logs
    assert cli.main(["import", str(root / "mapping.toml"), "--out", str(tmp_path / "data")]) == 0
    data = load_dataset(tmp_path / "data")
    assert len(data) == 4
    for k, original in enumerate(runs):
        run = data[f"measurement_{k}"]
        np.testing.assert_allclose(run.states[:, :4], original.states[:, :4], atol=1e-12)  # theta unwrapped back
        np.testing.assert_allclose(run.inputs, original.inputs, atol=1e-12)
        choices = run.meta["import"]
        assert choices["dropped_final_samples"] == {str(root / f"measurement_{k}" / "trajectory.csv"): 1}
        assert "derived from theta" in choices["omega"] and "command" in choices["delta"]
        interior = slice(5, -5)
        np.testing.assert_allclose(run.states[interior, 4], original.states[interior, 4], atol=0.05)
    model = tmp_path / "model.npz"
    assert cli.main(["fit", str(tmp_path / "data"), "--lifting", "lie", "--split", "run", "--out", str(model)]) == 0
    assert model.is_file()


def test_jittered_stamped_logs_with_units_are_resampled_to_the_rate(tmp_path: Path) -> None:
    run = simulate(make_plant("kinematic-bicycle"), make_maneuver("slalom", {"tau": 0.7}), duration_s=5.0)
    rng = np.random.default_rng(1)
    stamps = run.t + rng.uniform(-0.004, 0.004, len(run.t))
    stamps[0] = 0.0
    folder = tmp_path / "logs" / "drive_a"
    folder.mkdir(parents=True)
    states = pd.DataFrame(
        {
            "stamp_ms": stamps * 1e3,
            "px": run.states[:, 0],
            "py": run.states[:, 1],
            "yaw": np.degrees(run.states[:, 2]),
            "speed": run.states[:, 3],
        }
    )
    states.to_csv(folder / "odom.csv", sep=";", index=False)
    pd.DataFrame({"time": stamps, "throttle": run.inputs[:, 0], "steer": run.inputs[:, 1]}).to_parquet(
        folder / "cmd.parquet"
    )
    mapping = tmp_path / "logs" / "mapping.toml"
    mapping.write_text(
        'rate_hz = 30.0\n[[files]]\nglob = "*/odom.csv"\n'
        'columns = { t = "stamp_ms", x = "px", y = "py", theta = "yaw", v = "speed" }\n'
        'units = { t = "ms", theta = "deg" }\n[[files]]\nglob = "*/cmd.parquet"\n'
        'columns = { t = "time", tau = "throttle", delta_cmd = "steer" }\n'
    )
    assert cli.main(["import", str(mapping), "--out", str(tmp_path / "data")]) == 0
    imported = load_dataset(tmp_path / "data")["drive_a"]
    assert imported.dt == pytest.approx(1 / 30)
    resampled = imported.meta["import"]["resampled"]
    assert resampled["rate_hz"] == pytest.approx(30.0) and resampled["stamp_jitter_s"] > 1e-3
    truth = np.interp(imported.t + resampled["start_s"], run.t, run.states[:, 0])
    np.testing.assert_allclose(imported.states[:, 0], truth, atol=3e-3)


BAD = [
    (
        'rate_hz = 30.0\n[[files]]\nglob = "nothing_*/x.csv"\nheader = false\ncolumns = ["x"]\n',
        "matches no file",
        "files[0]",
    ),
    (
        'rate_hz = 30.0\n[[files]]\nglob = "m/s.csv"\nheader = false\ncolumns = ["x", "speed"]\n',
        "unknown signal 'speed'",
        "files[0].columns",
    ),
    (
        'rate_hz = 30.0\n[[files]]\nglob = "m/s.csv"\nheader = false\n'
        'columns = ["y", "theta", "v", "tau", "delta_cmd"]\n',
        "no 'x' signal",
        "m",
    ),
    (
        'rate_hz = 30.0\n[[files]]\nglob = "m/bad.csv"\nheader = false\n'
        'columns = ["x", "y", "theta", "v", "tau", "delta_cmd"]\n',
        "non-numeric",
        "field 'y'",
    ),
    (
        'vehicle = "tank"\n[[files]]\nglob = "m/s.csv"\ncolumns = { x = "a" }\n',
        "vehicle 'tank': no such file, and not a built-in vehicle",
        "mapping",
    ),
]


@pytest.mark.parametrize(("text", "needle", "names"), BAD)
def test_bad_mappings_exit_2_in_one_line_and_write_nothing(
    tmp_path: Path, text: str, needle: str, names: str, capsys
) -> None:
    (tmp_path / "m").mkdir()
    pd.DataFrame(np.ones((5, 6))).to_csv(tmp_path / "m" / "s.csv", header=False, index=False)
    bad = pd.DataFrame(np.ones((5, 6)).astype(object))
    bad.iloc[2, 1] = "n/a"
    bad.to_csv(tmp_path / "m" / "bad.csv", header=False, index=False)
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(text)
    assert cli.main(["import", str(mapping), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and names in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_import_json_reports_runs(logs, tmp_path: Path, capsys) -> None:
    root, _ = logs
    assert cli.main(["import", str(root / "mapping.toml"), "--out", str(tmp_path / "d"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["runs"] == 4

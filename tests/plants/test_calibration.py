"""`testbed calibrate`: the acceptance figures, the JSON keys of docs/design.md §8, and bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from testbed.car import vehicle
from testbed.cli import main as cli


@pytest.fixture(scope="module")
def report() -> dict:
    """`testbed calibrate --json` on the default MuJoCo plant, parsed."""
    out = subprocess.run([sys.executable, "-m", "testbed.cli", "calibrate", "--json"], capture_output=True, text=True)
    parsed = json.loads(out.stdout)
    # the slip-tire car meets every target, the cornering stiffness at every speed included
    assert out.returncode == (0 if all(parsed["checks"].values()) else 1) == 0, out.stderr
    return parsed


@pytest.mark.integration
def test_json_has_the_documented_keys(report: dict) -> None:
    assert {"v_ss", "rise_time_s", "slew_rate_radps", "ackermann_max_error_rad", "skidpad"} <= report.keys()
    assert [set(r) >= {"tau", "measured_mps", "target_mps"} for r in report["v_ss"]] == [True] * 10
    assert [set(r) >= {"tau", "delta", "radius_m", "kinematic_radius_m"} for r in report["skidpad"]] == [True] * 3


@pytest.mark.integration
def test_every_steady_state_speed_within_3_percent(report: dict) -> None:
    assert [r["tau"] for r in report["v_ss"]] == pytest.approx(list(vehicle.SPEED_TABLE_TAU))
    for row in report["v_ss"]:
        assert row["measured_mps"] == pytest.approx(row["target_mps"], rel=0.03)


@pytest.mark.integration
def test_rise_time_slew_rate_and_ackermann_within_targets(report: dict) -> None:
    assert 0.05 <= report["rise_time_s"] <= 0.25
    assert report["slew_rate_radps"] == pytest.approx(vehicle.STEER_SLEW_RADPS, rel=0.02)
    assert 0.0 < report["ackermann_max_error_rad"] <= 1e-3


@pytest.mark.integration
def test_skidpad_radius_within_3_percent_of_kinematic(report: dict) -> None:
    assert [r["delta"] for r in report["skidpad"]] == [0.1047, 0.3142, 0.5236]
    for row in report["skidpad"]:
        assert row["tau"] == 0.2
        assert row["radius_m"] == pytest.approx(vehicle.WHEELBASE_M / math.tan(row["delta"]), rel=0.03)


@pytest.mark.integration
def test_calibrate_runs_on_other_plants_and_variants(capsys: pytest.CaptureFixture[str]) -> None:
    status = cli.main(["calibrate", "--plant", "kinematic-bicycle", "--json"])
    bicycle = json.loads(capsys.readouterr().out)
    assert status == (0 if all(bicycle["checks"].values()) else 1)
    assert bicycle["ackermann_max_error_rad"] is None
    assert bicycle["plant"]["plant"] == "kinematic-bicycle"
    contact = ["calibrate", "--plant", "nigel-contact", "--set", "tire=sphere", "--set", "mu=1.0"]
    assert cli.main([*contact, "--json"]) == 1  # the contact car's cornering: OUT
    sphere = json.loads(capsys.readouterr().out)
    assert sphere["checks"]["cornering_speeds"] is False
    assert sphere["plant"]["settings"]["tire"] == "sphere" and sphere["plant"]["settings"]["mu"] == 1.0
    assert cli.main(contact) == 1
    text = capsys.readouterr().out  # the table prints every measured speed the JSON holds
    assert all(f"{row['measured_mps']:.5f}" in text for row in sphere["v_ss"])


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["calibrate", "--set", "foo=1"], "unknown key 'foo'"),
        (["calibrate", "--set", "mu=abc"], "'mu' must be a float"),
        (["calibrate", "--set", "mu=-0.4"], "'mu' must be a positive number"),
        (["calibrate", "--set", "mu"], "--set expects KEY=VALUE"),
        (["calibrate", "--set", "tire=square"], "'tire' must be one of"),
        (["calibrate", "--plant", "unicycle"], "unknown plant 'unicycle'"),
        (["calibrate", "--bogus"], "unrecognized arguments: --bogus"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv: list[str], needle: str, exits_2) -> None:
    exits_2(argv, needle)


@pytest.mark.integration
def test_cornering_stiffness_is_identified_and_checked_against_autodrives(report: dict, capsys) -> None:
    """The ramp-steer recovers the dynamic bicycle's 22.48 N/rad on both axles (within 10 %: the check passes),
    and the slip-tire car's at 0.3, 1 and 2 m/s; the contact car's friction gives over one and a half times that
    at Nigel's top speed, and the check says so."""
    assert report["cornering_target_npr"] == vehicle.CORNERING_STIFFNESS_NPRAD == 22.48
    mujoco_c = report["cornering_stiffness_npr"]
    assert set(mujoco_c) == {"front", "rear"} and report["checks"]["cornering"] is True
    assert mujoco_c == pytest.approx({"front": 22.48, "rear": 22.48}, rel=0.1)
    assert report["checks"]["cornering_speeds"] is True and report["checks"]["cornering_speed_ratio"] is True
    assert cli.main(["calibrate", "--plant", "nigel-contact", "--json"]) == 1
    contact = json.loads(capsys.readouterr().out)
    assert contact["checks"]["cornering"] is False
    assert all(c > 1.5 * 22.48 for c in contact["cornering_stiffness_npr"].values())
    status = cli.main(["calibrate", "--plant", "dynamic-bicycle", "--json"])
    bicycle = json.loads(capsys.readouterr().out)
    assert status == (0 if all(bicycle["checks"].values()) else 1)
    assert bicycle["cornering_stiffness_npr"] == pytest.approx({"front": 22.48, "rear": 22.48}, rel=0.05)
    assert bicycle["checks"]["cornering"] is True and bicycle["cornering"]["samples"] > 300
    assert (
        cli.main(
            [
                "calibrate",
                "--plant",
                "dynamic-bicycle",
                "--set",
                "front_stiffness_nprad=40",
                "--set",
                "rear_stiffness_nprad=40",
            ]
        )
        == 1
    )
    assert "OUT" in capsys.readouterr().out.split("cornering stiffness")[1].splitlines()[1]

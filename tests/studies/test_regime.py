"""The regime map: ``regime --quick`` tunes each controller, writes its cells, summary and heatmaps from one run,
resumes without tuning or tracking again, and counts a lost run as lost."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from testbed.cli import main as cli
from testbed.control.closed_loop import LOST_M
from testbed.control.effort import EFFORT_KEYS
from testbed.studies.regime import lost

pytestmark = pytest.mark.integration

KEYS = {
    "plant",
    "mu",
    "speed_mps",
    "maneuver",
    "controller",
    "pos_mse",
    "theta_mse",
    "pos_mse_ci95",
    "lost_fraction",
    "n_runs",
    *EFFORT_KEYS,
}


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("regime") / "out"
    assert cli.main(["regime", "--quick", "--no-rrd", "--out", str(out)]) == 0
    return out


def test_quick_regime_writes_every_cell_its_summary_and_a_heatmap_per_controller(quick: Path) -> None:
    report = json.loads((quick / "regime.json").read_text())
    cells = report["cells"]
    assert {(c["maneuver"], c["controller"]) for c in cells} == {
        (m, c) for m in ("skidpad", "slalom") for c in ("koopman", "koopman-lateral", "bicycle", "dynamic-bicycle")
    }
    for cell in cells:
        assert KEYS <= set(cell) and cell["plant"] == "nigel-fast" and cell["mu"] == 0.4
        assert cell["speed_mps"] == 1.5 and cell["n_runs"] == 1
        assert (cell["pos_mse"] is None) == (cell["lost_fraction"] == 1.0)
    for controller, tuned in report["tuning"].items():  # each tuned on training runs, its search recorded
        search = tuned["search"]
        assert search["trials"] == 3 and search["best_objective"] <= search["baseline_objective"]
        assert tuned["controller"] == ("koopman" if controller.startswith("koopman") else controller)
        assert (quick / "tuning" / f"{controller}.toml").is_file()
    assert report["tuning"]["koopman-lateral"]["settings"]["frame"] == "car"
    assert all(r.startswith(("skidpad", "slalom")) for r in report["tune"]["references"]["0.4"])
    summary = (quick / "regime.md").read_text()
    assert "## Tuning" in summary and "## Answers" in summary and "Every controller loses the car at:" in summary
    effort = summary.split("## Actuator effort")[1].split("## ")[0]
    assert effort.count("\n| skidpad | 0.4 | 1.5 | ") == effort.count("\n| slalom | 0.4 | 1.5 | ") == 4
    for cell in cells:  # one run per cell: its effort is that run's, unless it lost the car
        (reference,) = cell["references"]
        run = json.loads((quick / "runs" / "mu0.4" / cell["controller"] / f"{reference}.seed0.json").read_text())
        assert {k: cell[k] for k in EFFORT_KEYS} == {k: None if lost(run) else run[k] for k in EFFORT_KEYS}
    for controller in ("koopman", "koopman-lateral", "bicycle", "dynamic-bicycle"):
        assert (quick / f"regime_{controller}.png").stat().st_size > 5000
    # the dynamic NMPC's identified tires are in the report
    assert report["models"]["0.4"]["dynamic_bicycle"]["tire_mu"] == pytest.approx(0.4, rel=0.2)


def test_quick_regime_resumes_without_tracking_again(quick: Path, capsys) -> None:
    before = (quick / "regime.json").read_text()
    assert cli.main(["regime", "--quick", "--no-rrd", "--out", str(quick)]) == 0
    err = capsys.readouterr().err
    assert err.count("; 0 new trials") == 4, "every controller's tuning study is reused whole"
    assert "8 tracking runs: 8 reused, 0 to compute" in err
    assert json.loads(before)["cells"] == json.loads((quick / "regime.json").read_text())["cells"]


def test_a_run_lost_is_a_run_failed_by_the_closed_loops_rule_or_never_started() -> None:
    fine = {"steps": 240, "max_pos_error_m": 0.1, "max_theta_error_rad": 0.2, "failed": False, "failure": None}
    assert not lost(fine)
    assert lost(fine | {"max_pos_error_m": LOST_M + 0.01, "failed": True, "failure": "lost the car: ..."})
    assert lost(fine | {"steps": 0, "max_pos_error_m": None})
    assert lost(fine | {"failed": True, "failure": "200 of 240 steps fell back to the previous plan"})


def test_the_regime_map_loses_a_car_where_the_closed_loop_does(quick: Path) -> None:
    report = json.loads((quick / "regime.json").read_text())
    assert report["lost_m"] == LOST_M == 0.3
    assert f"more than {LOST_M} m from the reference" in (quick / "regime.md").read_text()


def test_quick_regime_under_a_realism_profile_logs_and_tracks_through_the_loop(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    assert cli.main(["regime", "--quick", "--no-rrd", "--realism", "paper", "--out", str(out)]) == 0
    report = json.loads((out / "regime.json").read_text())
    assert report["realism"] == "paper"
    manifest = json.loads((out / "campaign" / "manifest.json").read_text())
    assert manifest["spec"]["realism"]["name"] == "paper", "the models are fitted on data logged through the loop"
    dynamic = [c for c in report["cells"] if c["controller"] == "dynamic-bicycle"]
    assert dynamic and all(c["n_runs"] == 1 for c in dynamic)
    # vy is not measured under the profile: the dynamic NMPC runs on its own prediction of it and keeps the car
    assert all(c["lost_fraction"] == 0 and c["pos_mse"] < 1e-2 for c in dynamic)

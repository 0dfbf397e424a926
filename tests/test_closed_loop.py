"""Closed loop and the paper's reproduction: `reproduce --quick` writes every output it promises,
`track` on a half-friction plant completes and reports, the reference continuation is exact on an arc,
and bad input to `track` exits 2 with one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed import KinematicBicyclePlant, Trajectory, make_maneuver, simulate
from testbed.cli import main as cli
from testbed.control.closed_loop import extrapolate
from testbed.control.lmpc import KoopmanLMPC, LMPCSettings
from testbed.control.registry import CONTROLLERS
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.outputs.rrd_files import read_recording, verify_rrd
from testbed.studies.common import tracking_key


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reproduce") / "quick"
    assert cli.main(["reproduce", "--quick", "--out", str(out), "--json"]) == 0
    return out


def test_reproduce_quick_writes_every_output(quick: Path) -> None:
    rows = json.loads((quick / "table2.json").read_text())
    assert {(r["maneuver"], r["controller"]) for r in rows} == {
        (m, c) for m in ("skidpad", "slalom", "eight") for c in CONTROLLERS
    }
    for row in rows:
        assert {"maneuver", "controller", "x_mse", "y_mse", "theta_mse", "n_references"} <= row.keys()
        assert row["n_references"] == 1 and all(np.isfinite(row[k]) for k in ("x_mse", "y_mse", "theta_mse"))
    assert "| skidpad | Kinematic model + NMPC |" in (quick / "table2.md").read_text()
    assert len((quick / "table2.csv").read_text().splitlines()) == len(rows) + 1
    assert (quick / "figure2.png").stat().st_size > 50_000
    assert {p.name for p in (quick / "models").iterdir()} == {"koopman.npz", "koopman-linear.npz"}
    assert (quick / "campaign" / "manifest.json").exists()
    for controller in CONTROLLERS:
        runs = sorted((quick / "tracking" / controller).glob("*.parquet"))
        assert len(runs) == 3
        for run in runs:
            frame = pd.read_parquet(run)
            assert {"x", "ref_x", "solve_ms", "fallback", "status"} <= set(frame.columns)
            recording = run.with_suffix(".rrd")
            verify_rrd(recording)
            counts = read_recording(recording)
            assert counts["plan/predicted"] == counts["signals/v"] == counts["signals/solve_ms"] == len(frame)
            assert json.loads(run.with_suffix(".json").read_text())["steps"] == len(frame)


def test_the_koopman_ltv_mpc_and_the_nmpc_track_closely(quick: Path) -> None:
    """On the quick campaign's held-out runs: both within 1 mm RMS of the reference (MSE < 1e-6 m²)."""
    rows = json.loads((quick / "table2.json").read_text())
    for row in rows:
        if row["controller"] in ("koopman", "bicycle"):
            assert row["x_mse"] < 1e-6 and row["y_mse"] < 1e-6, row


def test_reproduce_reuses_what_is_done_and_redoes_what_is_stale(quick: Path) -> None:
    before = {p: p.stat().st_mtime_ns for p in (quick / "tracking").rglob("*.json")}
    assert cli.main(["reproduce", "--quick", "--out", str(quick), "--json"]) == 0
    assert {p: p.stat().st_mtime_ns for p in (quick / "tracking").rglob("*.json")} == before
    stale = sorted(before)[0]  # as if tracked with other settings (or another model or reference)
    metrics = json.loads(stale.read_text())
    stale.write_text(json.dumps({**metrics, "key": "0" * 64}))
    assert cli.main(["reproduce", "--quick", "--out", str(quick), "--json"]) == 0
    after = {p: p.stat().st_mtime_ns for p in (quick / "tracking").rglob("*.json")}
    assert [p for p in before if after[p] != before[p]] == [stale]
    assert json.loads(stale.read_text()) == metrics | {"solve_ms": json.loads(stale.read_text())["solve_ms"]}


def test_tracking_key_follows_settings_model_reference_and_plant(quick: Path) -> None:
    model = KoopmanEDMDc.load(quick / "models" / "koopman.npz")
    reference = Trajectory.from_parquet(_reference(quick, "slalom"))
    base = tracking_key(KoopmanLMPC(model), model, reference, "nigel")
    assert tracking_key(KoopmanLMPC(model), model, reference, "nigel") == base
    assert tracking_key(KoopmanLMPC(model, LMPCSettings(horizon=19)), model, reference, "nigel") != base
    assert tracking_key(KoopmanLMPC(model), model, reference, "nigel-mu0.2") != base
    other = KoopmanEDMDc.load(quick / "models" / "koopman.npz")
    other.A_[0, 0] += 1e-12
    assert tracking_key(KoopmanLMPC(other), other, reference, "nigel") != base
    shorter = Trajectory(reference.t[:30], reference.states[:30], reference.inputs[:30], reference.meta)
    assert tracking_key(KoopmanLMPC(model), model, shorter, "nigel") != base


def _reference(quick: Path, maneuver: str) -> Path:
    return next((quick / "campaign" / "data").glob(f"{maneuver}_*.parquet"))


def test_half_friction_closed_loop_completes_and_reports(quick: Path, tmp_path: Path, capsys) -> None:
    status = cli.main(
        [
            "track",
            "--controller",
            "koopman",
            "--model",
            str(quick / "models" / "koopman.npz"),
            "--reference",
            str(_reference(quick, "eight")),
            "--out",
            str(tmp_path),
            "--set",
            "mu=0.2",
            "--rrd",
            "--json",
        ]
    )
    assert status == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["controller"] == "koopman" and metrics["steps"] > 100
    assert {"x_mse", "y_mse", "theta_mse", "v_mse", "failures", "solve_ms"} <= metrics.keys()
    assert {"median", "p95", "p99", "max"} == set(metrics["solve_ms"])
    assert metrics["failures"] >= 0 and list(tmp_path.glob("*.rrd"))


def test_reference_continuation_is_the_arc_a_bicycle_drives() -> None:
    plant = KinematicBicyclePlant()
    run = simulate(plant, make_maneuver("skidpad", {"tau": 0.6, "delta": 0.3}), duration_s=6.0)
    head, tail = Trajectory(run.t[:120], run.states[:120], run.inputs[:120]), run.states[120:150]
    np.testing.assert_allclose(extrapolate(head.states[-1], head.dt, 30), tail[:, :4], atol=1e-9)
    straight = extrapolate(np.array([1.0, 2.0, 0.5, 0.2, 0.0, 0.0]), 0.1, 3)
    np.testing.assert_allclose(straight[:, 0], 1.0 + 0.2 * 0.1 * np.arange(1, 4) * np.cos(0.5))


def _one_line_error(argv: list[str], needle: str) -> None:
    out = subprocess.run([sys.executable, "-m", "testbed.cli", *argv], capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    assert needle in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def test_bad_track_input_exits_2(quick: Path, tmp_path: Path) -> None:
    model = str(quick / "models" / "koopman.npz")
    good = _reference(quick, "slalom")
    frame = pd.read_parquet(good)
    frame.drop(columns=["theta"]).to_parquet(tmp_path / "missing.parquet")
    frame.assign(v=frame["v"].where(frame.index != 5, np.nan)).to_parquet(tmp_path / "nan.parquet")
    base = ["track", "--out", str(tmp_path / "out")]
    _one_line_error(
        [*base, "--controller", "koopman", "--model", model, "--reference", str(tmp_path / "missing.parquet")],
        "column 'theta': missing",
    )
    _one_line_error(
        [*base, "--controller", "koopman", "--model", model, "--reference", str(tmp_path / "nan.parquet")],
        "column 'v': non-finite value nan at row 5",
    )
    _one_line_error([*base, "--controller", "pid", "--reference", str(good)], "unknown controller 'pid'")
    _one_line_error(
        [*base, "--controller", "bicycle", "--reference", str(good), "--set", "control_rate_hz=60"],
        "sample period 0.0333333 s, the controller runs at 0.0166667 s",
    )
    _one_line_error([*base, "--controller", "koopman", "--reference", str(good)], "needs --model")
    arrays = dict(np.load(model, allow_pickle=False))
    meta = json.loads(str(arrays["meta"]))
    meta["state_names"] = ["x", "y", "psi", "v", "delta"]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "renamed.npz", **arrays)
    _one_line_error(
        [*base, "--controller", "koopman", "--model", str(tmp_path / "renamed.npz"), "--reference", str(good)],
        "state names",
    )

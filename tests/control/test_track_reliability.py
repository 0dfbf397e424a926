"""Nothing lost, nothing faked: a tracking run the solver did not drive, or that lost the car, fails (exit 1, one
line) and is counted as failed by every report; a fallback holds the controller's own previous plan, never an input
of the reference; `track` names its files by everything that made the run and records it; a model file whose B
does not fit its input lifting, or whose period is not the plant's, is refused in one line (exit 2)."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from testbed import KoopmanEDMDc, Trajectory, make_plant
from testbed.cli.main import main
from testbed.control import plan, qp_backends
from testbed.control.closed_loop import MOSTLY, neutral_input, run_closed_loop
from testbed.control.effort import EFFORT_KEYS
from testbed.control.lmpc import KoopmanLMPC, LMPCSettings
from testbed.control.nmpc import BicycleNMPC, NMPCSettings
from testbed.data.trajectory import read_metadata
from testbed.errors import ConfigError
from testbed.studies.fidelity.cells import Cell, matrix_rows
from testbed.studies.regime import lost
from testbed.studies.table2 import METHODS, table_rows

SPEC = """name = "tiny"
root_seed = 7
plant = "nigel"
[[maneuvers]]
maneuver = "straight"
grid = { tau = [0.2, 0.6, 1.0] }
duration_s = 3
[[maneuvers]]
maneuver = "skidpad"
grid = { tau = [0.4, 0.8], delta = [0.2094, 0.4189], direction = ["ccw", "cw"] }
duration_s = 4
[[maneuvers]]
maneuver = "slalom"
grid = { tau = [0.6], delta = [0.3142], direction = ["ccw", "cw"] }
duration_s = 4
"""


def _cli(argv: list) -> tuple[int, str, str]:
    """``testbed ARGV`` in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main([str(a) for a in argv])
    return status, out.getvalue(), err.getvalue()


def _edited(source: Path, target: Path, *, scale_a: float = 1.0, **meta_changes: object) -> Path:
    """A copy of a model file with A scaled and top-level meta keys (or ``settings_inputs``) changed."""
    arrays = dict(np.load(source, allow_pickle=False))
    meta = json.loads(str(arrays["meta"]))
    if "settings_inputs" in meta_changes:
        meta["settings"]["inputs"] = meta_changes.pop("settings_inputs")
    meta |= meta_changes
    arrays["A"], arrays["meta"] = arrays["A"] * scale_a, np.array(json.dumps(meta, sort_keys=True))
    np.savez(target, **arrays)
    return target


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 13-run campaign, a bilinear and a linear `lie` model fitted on it, and its 4 s skidpad (120 steps)."""
    root = tmp_path_factory.mktemp("tiny")
    (root / "tiny.toml").write_text(SPEC)
    assert _cli(["campaign", root / "tiny.toml", "--out", root / "campaign"])[0] == 0
    paths = {"root": root, "reference": root / "campaign" / "data" / "skidpad_tau0.4_delta0.2094_ccw.parquet"}
    for inputs in ("bilinear", "linear"):
        paths[inputs] = root / f"{inputs}.npz"
        fit = [
            "fit",
            root / "campaign",
            "--lifting",
            "lie",
            "--inputs",
            inputs,
            "--ridge",
            "1e-6",
            "--split",
            "run",
            "--out",
        ]
        assert _cli([*fit, paths[inputs]])[0] == 0
    return paths


def _track(tiny: dict[str, Path], out: Path, *extra: object, model: str = "bilinear") -> list:
    controller = "koopman" if model == "bilinear" else "koopman-linear"
    argv = ["track", "--controller", controller, "--model", tiny[model], "--reference", tiny["reference"]]
    return [*argv, "--out", out, *extra]


def _failed_in_one_line(status: int, err: str) -> str:
    assert status == 1, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("testbed track: failed: "), err
    return err


@pytest.mark.integration
def test_an_unstable_model_fails_with_exit_1_and_is_never_scored_perfect(tiny: dict[str, Path], tmp_path) -> None:
    unstable = _edited(tiny["bilinear"], tmp_path / "unstable.npz", scale_a=1.5)
    status, out, err = _cli([*_track(tiny, tmp_path / "o", "--json"), "--model", unstable])
    _failed_in_one_line(status, err)
    metrics = json.loads(out)
    assert metrics["failed"] and metrics["failure"] in err
    assert metrics["x_mse"] + metrics["y_mse"] > 1e-4, "a run that failed scores its real error, not 0"
    (stored,) = (tmp_path / "o").glob("*.json")
    assert json.loads(stored.read_text())["failed"] is True


@pytest.mark.integration
def test_a_run_the_solver_never_drove_fails_though_its_fallbacks_would_hold_a_circle(
    tiny: dict[str, Path], tmp_path
) -> None:
    """One OSQP iteration per solve: every step falls back. The reference is a constant-input skidpad; had the
    fallback held its first input, the car would drive the reference exactly (MSE 0)."""
    status, out, err = _cli(_track(tiny, tmp_path / "o", "--controller-set", "max_iter=1", "--json"))
    assert "fell back" in _failed_in_one_line(status, err)
    metrics = json.loads(out)
    assert metrics["failures"] == metrics["steps"] == 120 and metrics["x_mse"] + metrics["y_mse"] > 1e-3


def _solve_failing(every: int, start: int = 0):
    """An ``osqp_solve`` whose ``k``-th call fails (status ``"forced"``) when k >= start and k % every == 0."""
    real, calls = plan.osqp_solve, [0]

    def solve(solver):
        k, calls[0] = calls[0], calls[0] + 1
        if k >= start and k % every == 0:
            return "forced", 0, None, None
        return real(solver)

    return solve


@pytest.mark.integration
def test_a_fallback_holds_the_neutral_input_then_the_previous_plan_never_the_references(
    tiny: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    model, reference = KoopmanEDMDc.load(tiny["bilinear"]), Trajectory.from_parquet(tiny["reference"])
    neutral = neutral_input(reference.states[0, 3])
    monkeypatch.setattr(qp_backends, "osqp_solve", _solve_failing(every=1))
    never = run_closed_loop(make_plant("nigel"), KoopmanLMPC(model), reference)
    assert never.fallback.all() and never.failure() is not None
    np.testing.assert_array_equal(never.trajectory.inputs[: len(never.status)], np.tile(neutral, (120, 1)))
    assert not np.isclose(never.trajectory.inputs[:, 1], reference.inputs[0, 1]).any()

    monkeypatch.setattr(qp_backends, "osqp_solve", _solve_failing(every=7, start=5))
    mixed = run_closed_loop(make_plant("nigel"), KoopmanLMPC(model), reference)
    fell = np.flatnonzero(mixed.fallback)
    assert len(fell) > 10 and fell[0] == 7
    for k in fell:
        expected = mixed.plan_inputs[k - 1][1]  # the previous step's plan, shifted by one step
        np.testing.assert_array_equal(mixed.trajectory.inputs[k], expected)
        np.testing.assert_array_equal(mixed.plan_inputs[k][:-1], mixed.plan_inputs[k - 1][1:])

    nmpc = BicycleNMPC(None, NMPCSettings(osqp_max_iter=1, check_termination=0))
    held = run_closed_loop(make_plant("nigel"), nmpc, reference)
    assert held.fallback.all()
    np.testing.assert_allclose(held.trajectory.inputs, np.tile(neutral, (120, 1)), atol=1e-9)


@pytest.mark.integration
def test_the_fallback_share_is_a_setting_of_the_loop_and_of_track(
    tiny: dict[str, Path], tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every third solve fails (a third of the steps fall back, each holding the previous plan): the car is kept,
    the run passes at the default 50 % and fails at 25 %."""
    model, reference = KoopmanEDMDc.load(tiny["bilinear"]), Trajectory.from_parquet(tiny["reference"])
    monkeypatch.setattr(qp_backends, "osqp_solve", _solve_failing(every=3))
    default = run_closed_loop(make_plant("nigel"), KoopmanLMPC(model), reference)
    assert default.fallback.sum() == 40 and default.failure() is None and MOSTLY == 0.5
    strict = run_closed_loop(make_plant("nigel"), KoopmanLMPC(model), reference, max_fallback_share=0.25)
    assert "40 of 120 steps fell back" in strict.failure() and strict.metrics()["max_fallback_share"] == 0.25
    np.testing.assert_array_equal(strict.trajectory.states, default.trajectory.states)
    with pytest.raises(ConfigError, match="max_fallback_share"):
        run_closed_loop(make_plant("nigel"), KoopmanLMPC(model), reference, max_fallback_share=1.5)

    monkeypatch.setattr(qp_backends, "osqp_solve", _solve_failing(every=3))
    assert _cli(_track(tiny, tmp_path / "a"))[0] == 0
    monkeypatch.setattr(qp_backends, "osqp_solve", _solve_failing(every=3))
    status, out, err = _cli(_track(tiny, tmp_path / "b", "--max-fallback-share", "0.25", "--json"))
    assert "40 of 120 steps fell back" in _failed_in_one_line(status, err)
    assert json.loads(out)["max_fallback_share"] == 0.25


@pytest.mark.integration
def test_track_outputs_are_keyed_by_what_made_them_and_say_it(tiny: dict[str, Path], tmp_path) -> None:
    out = tmp_path / "o"
    runs = {
        "base": _track(tiny, out),
        "mu": _track(tiny, out, "--set", "mu=0.6"),
        "plant": _track(tiny, out, "--plant", "kinematic-bicycle"),
        "settings": _track(tiny, out, "--controller-set", "horizon=12"),
        "linear": _track(tiny, out, model="linear"),
    }
    made = {}
    for label, argv in runs.items():
        status, stdout, err = _cli([*argv, "--json"])
        assert status == 0 and "Traceback" not in err, (label, err)
        made[label] = json.loads(stdout)
    names = {m["name"] for m in made.values()}
    assert len(names) == len(runs), "no run replaced another"
    assert {p.stem for p in out.glob("*.json")} == {p.stem for p in out.glob("*.parquet")} == names
    for label, metrics in made.items():
        stored = json.loads((out / f"{metrics['name']}.json").read_text())
        assert stored == metrics
        model = tiny["linear" if label == "linear" else "bilinear"]
        assert metrics["model_path"] == str(model)
        assert metrics["model_sha256"] == hashlib.sha256(model.read_bytes()).hexdigest()
        assert metrics["vehicle"] == "nigel" and metrics["realism"] == "ideal" and "seed" in metrics
        assert metrics["reference"] == "skidpad_tau0.4_delta0.2094_ccw"
        meta = read_metadata(out / f"{metrics['name']}.parquet")
        assert meta["run_id"] == metrics["name"] and meta["track"]["model_sha256"] == metrics["model_sha256"]
    assert made["base"]["plant"] == "nigel" and made["plant"]["plant"] == "kinematic-bicycle"
    assert made["mu"]["plant_set"] == {"mu": "0.6"} and made["mu"]["plant_settings"]["mu"] == 0.6
    assert made["base"]["plant_settings"]["mu"] != 0.6
    assert made["settings"]["controller_settings"]["horizon"] == 12
    assert made["base"]["controller_settings"]["horizon"] == LMPCSettings().horizon
    assert made["linear"]["controller"] == "koopman-linear" and made["base"]["controller"] == "koopman"
    linear_meta = read_metadata(out / f"{made['linear']['name']}.parquet")
    assert linear_meta["controller"] == "koopman-linear" and made["linear"]["name"].startswith("koopman-linear-")

    again = json.loads(_cli([*runs["base"], "--json"])[1])
    assert again["name"] == made["base"]["name"] and len(list(out.glob("*.json"))) == len(runs)
    named = json.loads(_cli([*runs["mu"], "--name", "low-friction", "--json"])[1])
    assert named["name"] == "low-friction" and (out / "low-friction.parquet").exists()
    assert json.loads((out / "low-friction.json").read_text())["plant_settings"]["mu"] == 0.6


@pytest.mark.integration
def test_a_relabelled_model_file_is_refused_in_one_line(tiny: dict[str, Path], tmp_path, exits_2) -> None:
    relabelled = _edited(tiny["bilinear"], tmp_path / "relabelled.npz", settings_inputs="linear")
    needles = (str(relabelled), "B has 7 input columns", "'linear' lifts the inputs to 2")
    exits_2(["evaluate", relabelled, tiny["root"] / "campaign", "--out", tmp_path / "ev"], *needles)
    exits_2(_track(tiny, tmp_path / "o", "--model", relabelled), *needles)
    assert not (tmp_path / "o").exists()


@pytest.mark.integration
def test_a_model_at_another_period_than_the_plants_is_refused_naming_both(
    tiny: dict[str, Path], tmp_path, exits_2
) -> None:
    slow = _edited(tiny["linear"], tmp_path / "slow.npz", dt=0.1)
    line = exits_2(_track(tiny, tmp_path / "o", "--model", slow, "--rrd", model="linear"), str(slow))
    assert "0.1 s" in line and "0.0333333 s" in line
    assert not (tmp_path / "o").exists(), "nothing written"
    model = KoopmanEDMDc.load(slow)
    with pytest.raises(ConfigError, match=r"0\.1 s .*0\.0333333 s"):
        run_closed_loop(make_plant("nigel"), KoopmanLMPC(model), Trajectory.from_parquet(tiny["reference"]))
    exits_2(_track(tiny, tmp_path / "o", "--max-fallback-share", "2"), "--max-fallback-share", "[0, 1]")
    exits_2(_track(tiny, tmp_path / "o", "--name", "a/b"), "--name")


def _metrics(reference: str, *, failed: bool, x: float = 1e-6, failure: str | None = None) -> dict:
    return {
        "reference": reference,
        "seed": 0,
        "x_mse": x,
        "y_mse": x,
        "theta_mse": x,
        "v_mse": x,
        "failed": failed,
        "failure": failure if failed else None,
        "failures": 120 if failed else 0,
        "steps": 120,
        "max_pos_error_m": 0.01,
        "max_theta_error_rad": 0.01,
        "solve_ms": {"median": 0.1},
        **dict.fromkeys(EFFORT_KEYS, 1.0 if failed else x),
    }


def test_every_report_flags_and_counts_a_failed_run_and_keeps_the_others_numbers() -> None:
    """A run that fell back on every step, though it scored 0, is left out of Table 2's mean, the fidelity matrix
    and the regime map, and counted in each; its actuator effort is left out with its score."""
    fell_back = "120 of 120 steps fell back to the previous plan (more than 50% of them)"
    ok = [_metrics("a", failed=False, x=1e-6), _metrics("b", failed=False, x=3e-6)]
    faked = _metrics("c", failed=True, x=0.0, failure=fell_back)
    method = METHODS[0]
    (row,) = table_rows({("skidpad", method.key): [*ok, faked]}, methods=[method])
    (clean,) = table_rows({("skidpad", method.key): ok}, methods=[method])
    assert row["n_failed"] == 1 and row["n_runs"] == 3 and fell_back in row["failures"][0]
    assert row["x_mse"] == clean["x_mse"] == pytest.approx(2e-6) and row["fallbacks"] == 120
    assert all(row[k] == clean[k] == pytest.approx(2e-6) for k in EFFORT_KEYS)

    def cell(reference: str, metrics: dict) -> Cell:
        values = {k: metrics[k] for k in ("x_mse", "y_mse", "theta_mse", "v_mse", "steps", "max_pos_error_m")}
        values |= {k: metrics[k] for k in EFFORT_KEYS}
        status = "failed" if metrics["failed"] else "ok"
        return Cell(
            controller="k",
            plant="p",
            reference=reference,
            maneuver="skidpad",
            status=status,
            **values,
            error=metrics["failure"],
            fallbacks=metrics["failures"],
            solve_ms_median=0.1,
            fingerprint="",
        )

    cells = [cell(m["reference"], m) for m in (*ok, faked)]
    rows = {r["maneuver"]: r for r in matrix_rows(cells, fit_plants={"k": "p"}, plants=["p"])}
    assert rows["skidpad"]["failed"] == 1 and rows["skidpad"]["x_mse"] == pytest.approx(2e-6)
    assert all(rows["skidpad"][k] == pytest.approx(2e-6) for k in EFFORT_KEYS)
    assert lost(faked) and not any(lost(m) for m in ok)
    assert math.isclose(faked["x_mse"], 0.0), "the failed run's own score was perfect"

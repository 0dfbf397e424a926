"""`testbed fit`, `testbed evaluate` and `testbed lifting` end to end on a small campaign, and their bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from testbed import load_spec, run_campaign
from testbed.cli import main as cli
from testbed.koopman.edmd import KoopmanEDMDc

SPEC = """
name = "koopman-small"
root_seed = 5
[[maneuvers]]
maneuver = "straight"
grid = { tau = [0.2, 0.5, 0.8, 1.0] }
duration_s = 4
[[maneuvers]]
maneuver = "skidpad"
grid = { tau = [0.4, 0.8], delta = [0.2094, 0.4189], direction = ["ccw", "cw"] }
duration_s = 6
[[maneuvers]]
maneuver = "slalom"
grid = { tau = [0.4, 0.8], delta = [0.2094, 0.4189] }
duration_s = 6
"""


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("koopman")
    (root / "spec.toml").write_text(SPEC)
    run_campaign(load_spec(root / "spec.toml"), root / "data", workers=2)
    return root / "data"


@pytest.mark.integration
def test_fit_then_evaluate_writes_model_table_and_figure(campaign: Path, tmp_path: Path, capsys) -> None:
    model = tmp_path / "lie.npz"
    assert cli.main(["fit", str(campaign), "--lifting", "lie", "--out", str(model), "--json"]) == 0
    fitted = json.loads(capsys.readouterr().out)
    assert fitted["lifting"] == "lie" and fitted["n_observables"] == 14
    assert fitted["train_runs"] + fitted["test_runs"] == 16 and fitted["test_runs"] >= 3
    assert {"out", "ridge", "spectral_radius"} <= fitted.keys()

    other = tmp_path / "dubins.npz"
    assert cli.main(["fit", str(campaign), "--lifting", "dubins", "--ridge", "1e-6", "--out", str(other)]) == 0
    capsys.readouterr()
    status = cli.main(
        [
            "evaluate",
            str(model),
            str(other),
            str(campaign),
            "--horizon",
            "0.5",
            "--horizon",
            "1",
            "--out",
            str(tmp_path / "eval"),
            "--json",
        ]
    )
    assert status == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["horizons"]) == set(report["bicycle"]) == {"0.5", "1.0"}
    for block in (report["horizons"]["1.0"], report["bicycle"]["1.0"]):
        assert {"pos_rmse_m", "theta_rmse_rad", "v_rmse_mps"} <= block.keys()
        assert all(np.isfinite(block[k]) and block[k] >= 0 for k in ("pos_rmse_m", "theta_rmse_rad", "v_rmse_mps"))
    assert [m["name"] for m in report["models"]] == ["lie", "dubins"]
    held_out = set(report["test_runs"])
    assert held_out.isdisjoint(KoopmanEDMDc.load(model).train_runs_)
    for name in ("evaluation.md", "evaluation.csv", "evaluation.json", "prediction.png"):
        assert (tmp_path / "eval" / name).stat().st_size > 100
    table = (tmp_path / "eval" / "evaluation.md").read_text()
    assert "| kinematic bicycle |" in table and "| lie |" in table


@pytest.mark.integration
def test_errors_grow_with_the_horizon(campaign: Path, tmp_path: Path, capsys) -> None:
    # lie, not lie-tower: on this 9-run campaign of the slip-tire car lie-tower (17 observables) fits badly
    # (0.35 m at 0.5 s, 0.19 m at 1 s, 6.9 m at 3 s), which is the model, not the evaluation, failing
    model = tmp_path / "lie.npz"
    assert cli.main(["fit", str(campaign), "--lifting", "lie", "--out", str(model)]) == 0
    assert cli.main(["evaluate", str(model), str(campaign), "--out", str(tmp_path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.splitlines()[-1])
    for block in (report["horizons"], report["bicycle"]):
        assert block["0.5"]["pos_rmse_m"] < block["1.0"]["pos_rmse_m"] < block["3.0"]["pos_rmse_m"]


def test_lifting_lists_and_derives(capsys) -> None:
    assert cli.main(["lifting", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    names = [d["name"] for d in listed["dictionaries"]]
    assert names == ["identity", "lie", "lie-paper", "lie-tower", "dubins", "poly", "rbf"]
    assert [w["name"] for w in listed["wrappers"]] == ["no-raw-theta", "lateral"]
    assert cli.main(["lifting"]) == 0
    assert "+no-raw-theta  (lie+no-raw-theta: N=13)" in capsys.readouterr().out
    assert cli.main(["lifting", "--derive"]) == 0
    text = capsys.readouterr().out
    assert "g3 = [g1, g2] = (0, 0, 1/(L*cos(delta)**2), 0)" in text
    assert "det[g1 g2 g3 g4] = -1/(L**2*cos(delta)**4)" in text


@pytest.mark.integration
def test_a_composed_lifting_and_its_flag_aliases_fit_the_same_model(campaign: Path, tmp_path: Path, capsys) -> None:
    """``--lifting lie+no-raw-theta+lateral`` and ``--lifting lie --no-raw-theta --lateral`` are one model."""
    composed, flagged = tmp_path / "composed.npz", tmp_path / "flagged.npz"
    common = ["fit", str(campaign), "--ridge", "1e-6", "--json", "--out"]
    assert cli.main([*common, str(composed), "--lifting", "lie+lateral+no-raw-theta"]) == 0
    assert json.loads(capsys.readouterr().out)["lifting"] == "lie+no-raw-theta+lateral"
    assert cli.main([*common, str(flagged), "--lifting", "lie", "--no-raw-theta", "--lateral"]) == 0
    capsys.readouterr()
    model, alias = KoopmanEDMDc.load(composed), KoopmanEDMDc.load(flagged)
    assert model.lifting == alias.lifting == "lie+no-raw-theta+lateral" and model.n_state == 7
    for name in ("A_", "B_", "C_"):
        np.testing.assert_array_equal(getattr(model, name), getattr(alias, name))


@pytest.mark.integration
def test_unknown_dictionary_lists_the_valid_ones(campaign: Path, tmp_path: Path, exits_2) -> None:
    exits_2(
        ["fit", str(campaign), "--lifting", "fourier", "--out", str(tmp_path / "m.npz")],
        "unknown lifting dictionary 'fourier'; valid dictionaries: identity, lie, lie-paper, lie-tower",
    )
    exits_2(
        ["fit", str(campaign), "--lifting", "lie+sincos", "--out", str(tmp_path / "m.npz")],
        "unknown wrapper 'sincos'; valid wrappers: no-raw-theta, lateral",
    )
    assert not (tmp_path / "m.npz").exists()


@pytest.mark.integration
def test_damaged_model_files_are_refused(campaign: Path, tmp_path: Path, exits_2) -> None:
    good = tmp_path / "good.npz"
    assert cli.main(["fit", str(campaign), "--lifting", "identity", "--ridge", "0", "--out", str(good)]) == 0
    arrays = dict(np.load(good, allow_pickle=False))
    missing = tmp_path / "missing.npz"
    np.savez(missing, **{k: v for k, v in arrays.items() if k != "B"})
    exits_2(["evaluate", str(missing), str(campaign)], "missing array(s) B")
    shaped = tmp_path / "shaped.npz"
    np.savez(shaped, **{**arrays, "A": arrays["A"][:, :3]})
    exits_2(["evaluate", str(shaped), str(campaign)], str(shaped))
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, **{**arrays, "B": np.array([object()], dtype=object)})
    exits_2(["evaluate", str(pickled), str(campaign)], str(pickled))


@pytest.mark.integration
def test_dataset_with_nan_names_the_run_and_column(campaign: Path, tmp_path: Path, exits_2) -> None:
    source = sorted((campaign / "data").glob("slalom*.parquet"))[0]
    bad = tmp_path / "nan" / source.name
    bad.parent.mkdir()
    table = pq.read_table(source)
    values = table.column("theta").to_numpy().copy()
    values[3] = np.nan
    pq.write_table(table.set_column(table.schema.get_field_index("theta"), "theta", pa.array(values)), bad)
    exits_2(
        ["fit", str(bad.parent), "--lifting", "lie", "--out", str(tmp_path / "m.npz")],
        f"{bad}: column 'theta': non-finite value nan at row 3",
    )


@pytest.mark.integration
def test_evaluate_scores_every_run_no_model_was_fitted_on_and_refuses_a_training_run(
    campaign: Path, tmp_path: Path, capsys, exits_2
) -> None:
    """By default `evaluate` scores the runs of DATA that are not among the model's training runs (by id and
    samples): the condition split's held-out throttle level for a model fitted by condition, the drawn runs for one
    fitted by run; a training run asked for by name exits 2 naming it."""
    by_condition, by_run = tmp_path / "condition.npz", tmp_path / "run.npz"
    assert cli.main(["fit", str(campaign), "--lifting", "lie", "--out", str(by_condition)]) == 0
    assert cli.main(["fit", str(campaign), "--lifting", "lie", "--split", "run", "--out", str(by_run)]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", str(by_condition), str(campaign), "--out", str(tmp_path / "e"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    taus = {
        json.loads(pq.read_schema(campaign / "data" / f"{r}.parquet").metadata[b"testbed"])["params"]["tau"]
        for r in report["test_runs"]
    }
    model = KoopmanEDMDc.load(by_condition)
    assert len(taus) == 1 and set(report["test_runs"]).isdisjoint(model.train_runs_)
    assert set(report["test_runs"]) | set(model.train_runs_) == {p.stem for p in (campaign / "data").glob("*.parquet")}
    assert report["test_runs"] == model.training_["split"]["test"], "the model file records its held-out runs"
    assert cli.main(["evaluate", str(by_run), str(campaign), "--out", str(tmp_path / "e3"), "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)["test_runs"]
    assert scored == KoopmanEDMDc.load(by_run).training_["split"]["test"]
    trained = model.train_runs_[0]
    exits_2(
        ["evaluate", by_condition, campaign, "--test-runs", trained, "--out", tmp_path / "e4"],
        f"run {trained!r}",
        "was in training",
        str(by_condition),
    )

"""``fit_model`` fits for the data's car (its wheelbase in the dictionary and in phi), ``EDMDSettings`` refuses bad
settings, and model files written before the lift's structure was a dictionary wrapper (``settings.raw_theta``,
``settings.lateral``) load with that structure and predict as a model fitted now."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from testbed.car.spec import load_vehicle
from testbed.car.vehicle import WHEELBASE_M
from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.fit import fit_model
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import run_state
from tests.support.paths import GOLDENS

DT = 1.0 / 30.0
DATA = GOLDENS
F1TENTH = load_vehicle("f1tenth")


def turning_runs(meta: dict | None = None) -> list[Trajectory]:
    """Four runs of a car turning at a constant rate, with a small lateral velocity: enough to fit ``lie``. The
    model files ``DATA/model_before_wrappers_*.npz`` were fitted on them (``meta`` None) by the package at commit
    0a23024, before wrappers: ``KoopmanEDMDc(make_dictionary("lie"), ridge=1e-6, raw_theta=False, lateral=True)``
    and ``KoopmanEDMDc(make_dictionary("lie", wheelbase=0.2), ridge=1e-6, inputs="bilinear", wheelbase=0.2)``."""
    rng = np.random.default_rng(7)
    runs = []
    for k in range(4):
        t = np.arange(90) * DT
        theta = 0.4 * k + (0.5 + 0.1 * k) * t
        v = np.full_like(t, 0.2 + 0.02 * k)
        delta = np.full_like(t, 0.05 + 0.02 * k)
        omega = np.gradient(theta, DT)
        x, y = np.cumsum(v * np.cos(theta)) * DT, np.cumsum(v * np.sin(theta)) * DT
        states = np.column_stack([x, y, theta, v, omega, delta])
        vy = 0.01 * np.sin(3 * t + k)
        runs.append(Trajectory(t, states, rng.uniform(0, 1, (90, 2)), {"run_id": f"turn{k}", **(meta or {})}, vy=vy))
    return runs


def meta_of(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as archive:
        return json.loads(str(archive["meta"]))


def test_fit_model_takes_the_wheelbase_of_the_datas_car() -> None:
    """Another car's runs: its L is the dictionary's wheelbase and phi's (reference: the estimator given both by
    hand), unless the dictionary's parameters set one; Nigel's runs (no vehicle metadata) give Nigel's."""
    length = F1TENTH.wheelbase_m
    runs = turning_runs({"vehicle": F1TENTH.to_dict()})
    settings = EDMDSettings(ridge=1e-6, inputs="bilinear")
    model = fit_model(Dataset(tuple(runs)), "lie", settings)
    assert model.dictionary_.wheelbase == model.wheelbase == length != WHEELBASE_M
    hand = EDMDSettings(ridge=1e-6, inputs="bilinear", wheelbase=length)
    by_hand = KoopmanEDMDc(make_dictionary("lie", wheelbase=length), hand).fit(runs)
    for name in ("A_", "B_", "C_"):
        np.testing.assert_array_equal(getattr(model, name), getattr(by_hand, name))
    assert model.meta()["settings"]["wheelbase"] == length
    given = fit_model(Dataset(tuple(runs)), "lie+lateral", settings, params={"wheelbase": "0.2"})
    assert given.dictionary_.base.wheelbase == 0.2 and given.wheelbase == length and given.lateral
    nigel = fit_model(Dataset(tuple(turning_runs())), "lie", settings)
    plain = KoopmanEDMDc(make_dictionary("lie"), settings).fit(turning_runs())
    np.testing.assert_array_equal(nigel.A_, plain.A_)
    assert "wheelbase" not in nigel.meta()["settings"] and nigel.meta()["settings"] == plain.meta()["settings"]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"ridge": -1.0}, "ridge must be a finite number >= 0 or 'cv'"),
        ({"ridge_grid": ("a",)}, "ridge_grid must be non-empty"),
        ({"cv_stride": 0}, "cv_stride must be an integer >= 1"),
        ({"seed": -1}, "seed must be an integer >= 0"),
        ({"dictionary_samples": 1.5}, "dictionary_samples must be an integer"),
        ({"inputs": "quadratic"}, "inputs must be one of linear, bilinear, generic"),
        ({"wheelbase": 0.0}, "wheelbase must be a positive length in m or None"),
    ],
)
def test_bad_settings_are_refused_in_one_line_naming_the_setting(options: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=f"^EDMDSettings: {message}"):
        EDMDSettings(**options)


def test_settings_are_stored_normalized() -> None:
    settings = EDMDSettings(ridge=1, ridge_grid=[1e-3, 0, 1e-6], cv_columns=[0, 1, 3], wheelbase=1)
    assert settings.ridge == 1.0 and isinstance(settings.ridge, float)
    assert settings.ridge_grid == (0.0, 1e-6, 1e-3) and settings.cv_columns == (0, 1, 3)
    assert settings.wheelbase == 1.0 and isinstance(settings.wheelbase, float)
    with pytest.raises(ConfigError, match="settings must be an EDMDSettings, got dict"):
        KoopmanEDMDc(make_dictionary("lie"), {"ridge": 1.0})


def test_a_model_file_saved_before_wrappers_loads_with_its_structure(tmp_path: Path) -> None:
    """The file says ``dictionary: lie`` and ``settings: raw_theta false, lateral true``: it loads as
    ``lie+no-raw-theta+lateral``, predicts as that model fitted now, and a model fitted now writes the same
    dictionary and settings (the format did not change)."""
    path = DATA / "model_before_wrappers_lie_sincos_lateral.npz"
    loaded = KoopmanEDMDc.load(path)
    assert loaded.lifting == "lie+no-raw-theta+lateral" and loaded.meta()["dictionary"]["name"] == "lie"
    assert loaded.raw_theta is False and loaded.lateral is True and loaded.n_state == 7 and loaded.inputs == "linear"
    runs = turning_runs()
    now = KoopmanEDMDc(make_dictionary("lie+no-raw-theta+lateral"), EDMDSettings(ridge=1e-6)).fit(runs)
    assert loaded.feature_names_ == now.feature_names_ and "theta" not in now.feature_names_
    for name in ("A_", "B_", "C_"):
        np.testing.assert_allclose(getattr(loaded, name), getattr(now, name), rtol=1e-9, atol=1e-12)
    x = run_state(runs[1], True)
    np.testing.assert_allclose(loaded.predict(x[0], runs[1].inputs[:20]), now.predict(x[0], runs[1].inputs[:20]))
    old, new = meta_of(path), meta_of(now.save(tmp_path / "now.npz"))
    for key in ("dictionary", "settings", "feature_names", "state_names", "lift_state_names", "input_names"):
        assert new[key] == old[key], key


def test_a_model_file_of_another_wheelbase_saved_before_wrappers_keeps_it() -> None:
    loaded = KoopmanEDMDc.load(DATA / "model_before_wrappers_lie_bilinear_l02.npz")
    assert loaded.lifting == "lie" and loaded.inputs == "bilinear" and loaded.raw_theta and not loaded.lateral
    assert loaded.wheelbase == loaded.dictionary_.wheelbase == 0.2
    settings = EDMDSettings(ridge=1e-6, inputs="bilinear", wheelbase=0.2)
    runs = turning_runs()
    now = KoopmanEDMDc(make_dictionary("lie", wheelbase=0.2), settings).fit(runs)
    x = run_state(runs[2])
    np.testing.assert_allclose(loaded.predict(x[0], runs[2].inputs[:20]), now.predict(x[0], runs[2].inputs[:20]))

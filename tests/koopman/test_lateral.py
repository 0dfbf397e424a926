"""Koopman models at speed: the lateral lift's features, fits that need vy, model files that keep the lift, and
the LTV-MPC that takes (x, y, theta, v, delta, omega, vy) with vy predicted where it is not measured."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from testbed.control.lmpc import KoopmanLMPC
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.errors import DataError, InputError
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.lateral import LATERAL_FEATURES
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import run_state
from testbed.plants.registry import make_plant


@pytest.fixture(scope="module")
def runs() -> list:
    plant = "dynamic-bicycle"
    settings = {"tire_mu": 0.5, "front_stiffness_per_mps": 120.0, "rear_stiffness_per_mps": 90.0, "substeps": 5}
    out = []
    for k, (speed, delta) in enumerate([(0.2, 0.2), (0.25, 0.4), (0.15, 0.3), (0.27, 0.1)]):
        for name in ("skidpad", "slalom"):
            maneuver = make_maneuver(name, {"tau": speed / 0.27 * 0.9, "delta": delta})
            out.append(simulate(make_plant(plant, settings), maneuver, duration_s=4.0, run_id=f"{name}{k}", seed=k))
    return out


def test_the_lateral_lift_appends_omega_vy_and_its_world_components(runs) -> None:
    model = KoopmanEDMDc(make_dictionary("lie+lateral"), EDMDSettings(inputs="bilinear")).fit(runs)
    x = run_state(runs[1], True)
    z = model.lift(x)
    names = model.feature_names_
    assert names[-4:] == list(LATERAL_FEATURES) and z.shape == (len(x), model.A_.shape[0])
    theta, omega, vy = x[:, 2], x[:, 5], x[:, 6]
    np.testing.assert_allclose(z[:, -4:], np.column_stack([omega, vy, vy * np.cos(theta), vy * np.sin(theta)]))
    np.testing.assert_allclose(
        z[:, :14], KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(inputs="bilinear")).fit(runs).lift(x[:, :5])
    )
    np.testing.assert_allclose(model.lift_one(x[7]), z[7])
    assert np.abs(vy).max() > 1e-4, "the runs slide a little, so the features carry something"


def test_a_lateral_fit_refuses_runs_without_vy_in_one_line(runs) -> None:
    old = [dataclasses.replace(runs[0], vy=None), *runs[1:]]
    with pytest.raises(DataError, match="no vy column") as error:
        KoopmanEDMDc(make_dictionary("lie+lateral"), EDMDSettings(inputs="bilinear")).fit(old)
    assert "\n" not in str(error.value)
    KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(inputs="bilinear")).fit(old)  # a plain model does not need vy


def test_a_lateral_model_file_keeps_its_lift(runs, tmp_path) -> None:
    model = KoopmanEDMDc(make_dictionary("lie+lateral"), EDMDSettings(inputs="bilinear")).fit(runs)
    loaded = KoopmanEDMDc.load(model.save(tmp_path / "lateral.npz"))
    assert loaded.lateral and loaded.n_state == 7
    x = run_state(runs[2], True)
    np.testing.assert_array_equal(loaded.predict(x[0], runs[2].inputs[:30]), model.predict(x[0], runs[2].inputs[:30]))
    with pytest.raises(InputError, match=r"shape \(7,\)"):
        loaded.predict(x[0, :5], runs[2].inputs[:30])


def test_the_ltv_mpc_on_a_lateral_model_predicts_vy_where_it_is_not_measured(runs) -> None:
    model = KoopmanEDMDc(make_dictionary("lie+lateral"), EDMDSettings(inputs="bilinear")).fit(runs)
    controller = KoopmanLMPC(model)
    assert controller.state_size == 7
    x = run_state(runs[0], True)[40]
    controller.reset(x, np.array([0.5, 0.2]))
    reference = np.tile(x[:4], (controller.lookahead, 1))
    controller.step(x, reference)
    predicted = controller._predicted_vy
    assert predicted != 0.0
    unmeasured = x.copy()
    unmeasured[6] = np.nan
    plan = controller.step(unmeasured, reference)
    assert np.isfinite(plan.u).all()

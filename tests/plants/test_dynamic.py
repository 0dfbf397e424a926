"""The dynamic bicycle with saturating tires: the Fiala curve against its closed form, identification that
recovers a known car, agreement with MuJoCo's fast car on a skidpad at the friction limit, and the
dynamic-bicycle NMPC against a generic NLP solver."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from testbed.data.trajectory import Trajectory
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.errors import DataError
from testbed.identify.dynamic import identify_dynamic_bicycle
from testbed.plants.dynamic import DynamicBicyclePlant, DynamicBicycleSettings
from testbed.plants.registry import make_plant
from testbed.plants.tires import fiala_force

TRAINING_SPEEDS = (0.75, 1.25, 1.75, 2.25)


def test_fiala_is_linear_at_small_slip_and_saturates_at_mu_fz() -> None:
    c, peak = 300.0, 5.0
    assert fiala_force(np.array(1e-5), np.array(c), peak) == pytest.approx(-c * 1e-5, rel=1e-3)
    slide = np.arctan(3 * peak / c)
    np.testing.assert_allclose(fiala_force(np.array([slide, 0.5, -0.5]), np.array(c), peak), [-peak, -peak, peak])
    just = fiala_force(np.array([slide * (1 - 1e-9)]), np.array(c), peak)
    assert just[0] == pytest.approx(-peak, rel=1e-6), "continuous where the patch starts to slide"
    alphas = np.linspace(0, 0.3, 301)
    assert np.all(np.diff(-fiala_force(alphas, np.array(c), peak)) >= -1e-12), "monotone"
    np.testing.assert_allclose(fiala_force(alphas, np.array(c), 0.0), -c * alphas), "peak 0: the linear tire"


def _campaign(plant_factory, speeds, deltas=(0.15, 0.3)) -> list[Trajectory]:
    runs = [
        simulate(plant_factory(), make_maneuver("straight", {"tau": tau}), duration_s=3.0, run_id=f"straight{tau}")
        for tau in (0.3, 0.6, 1.0)
    ]
    for speed in speeds:
        for delta in deltas:
            for name, extra in (("skidpad", {}), ("slalom", {"frequency_radps": 2.0})):
                maneuver = make_maneuver(name, {"speed_mps": speed, "delta": delta, **extra})
                runs.append(simulate(plant_factory(), maneuver, duration_s=6.0, run_id=f"{name}{speed}_{delta}"))
    return runs


def _radius(run: Trajectory) -> float:
    tail = slice(len(run.t) * 2 // 3, None)
    return float(np.hypot(run.states[tail, 3], run.vy[tail]).mean() / run.states[tail, 4].mean())


def test_identification_recovers_a_known_dynamic_bicycle() -> None:
    truth = DynamicBicycleSettings(
        front_stiffness_nprad=5.0,
        front_stiffness_per_mps=120.0,
        rear_stiffness_nprad=8.0,
        rear_stiffness_per_mps=90.0,
        tire_mu=0.45,
        substeps=5,
        speed_map_tau=(0.5, 1.0),
        speed_map_mps=(1.5, 3.0),
    )
    runs = _campaign(lambda: DynamicBicyclePlant(truth), TRAINING_SPEEDS, (0.15, 0.3, 0.45))
    found, fit = identify_dynamic_bicycle(runs)
    assert found.tire_mu == pytest.approx(0.45, rel=0.03)
    for axle in ("front", "rear"):
        at_speed = [
            getattr(s, f"{axle}_stiffness_nprad") + 1.5 * getattr(s, f"{axle}_stiffness_per_mps")
            for s in (found, truth)
        ]
        assert at_speed[0] == pytest.approx(at_speed[1], rel=0.1), axle
    assert found.speed_map().speed(0.5) == pytest.approx(1.5, rel=0.02)
    assert fit.rms_front_n < 0.1 * truth.peaks()[0]


@pytest.fixture(scope="module")
def fast_car() -> tuple[DynamicBicycleSettings, dict]:
    """nigel-fast (slip tires) at mu = 0.4 identified from skidpads at the training speeds (none at 1.5 m/s)."""
    runs = _campaign(lambda: make_plant("nigel-fast", {"mu": 0.4}), TRAINING_SPEEDS)
    settings, fit = identify_dynamic_bicycle(runs)
    return settings, fit.to_dict()


def test_a_tire_is_identified_without_a_speed_term_and_the_contact_friction_with_one(fast_car) -> None:
    """The slip tire's stiffness does not grow with speed, and the fit does not ask for C_1; MuJoCo's contact
    friction (a damper on slip velocity) is almost all speed term."""
    settings, fit = fast_car
    assert not fit["speed_term_front"] and not fit["speed_term_rear"]
    assert settings.front_stiffness_per_mps == settings.rear_stiffness_per_mps == 0.0
    for axle in ("front", "rear"):
        assert getattr(settings, f"{axle}_stiffness_nprad") == pytest.approx(22.48, rel=0.1), axle
    runs = _campaign(lambda: make_plant("nigel-fast", {"mu": 0.4, "tire_model": "contact"}), TRAINING_SPEEDS)
    contact, contact_fit = identify_dynamic_bicycle(runs)
    assert contact_fit.speed_term_front and contact_fit.speed_term_rear
    for axle in ("front", "rear"):
        at_1_5 = getattr(contact, f"{axle}_stiffness_nprad") + 1.5 * getattr(contact, f"{axle}_stiffness_per_mps")
        assert 1.5 * getattr(contact, f"{axle}_stiffness_per_mps") > 0.8 * at_1_5, axle


def test_identified_dynamic_bicycle_holds_mujocos_skidpad_radius_near_the_limit(fast_car) -> None:
    """At 1.5 m/s and delta 0.2 on mu = 0.4 the fast car runs at 0.6 mu g and drifts wide of the kinematic
    circle by a third; the identified dynamic bicycle follows it within 5 % (measured 1.9 %). Nearer the limit
    the four-wheel car's driven rear axle, which spends grip on traction, saturates first (at 0.8 mu g, delta
    0.25, the single-track model is 14 % wide), and beyond it the car spins."""
    settings, _ = fast_car
    maneuver = make_maneuver("skidpad", {"speed_mps": 1.5, "delta": 0.2})
    mujoco = _radius(simulate(make_plant("nigel-fast", {"mu": 0.4}), maneuver, duration_s=8.0))
    model = _radius(simulate(DynamicBicyclePlant(settings), maneuver, duration_s=8.0))
    kinematic = 0.1415 / np.tan(0.2)
    assert mujoco > 1.25 * kinematic, "the case is beyond the kinematic regime"
    assert model == pytest.approx(mujoco, rel=0.05)
    # the NMPC's own prediction model (one RK4 step per period) at 1.5 m/s and the steering angle held: the speed
    # command that holds 1.5 m/s in the turn is found by fixed-point iteration (the turn adds omega v_y to v_x')
    from testbed.control.dynamic_nmpc import DynamicDiscretization, DynamicNMPCSettings

    predictor = DynamicDiscretization(settings, DynamicNMPCSettings().model_substeps)
    command = 1.5
    for _ in range(8):
        held = predictor.rollout(np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0]), np.tile([command, 0.2], (240, 1)))
        command += 1.5 - held[-1, 3]
    steady = held[-60:]
    assert steady[:, 3] == pytest.approx(1.5, abs=0.01)
    nmpc = float(np.hypot(steady[:, 3], steady[:, 4]).mean() / steady[:, 5].mean())
    assert nmpc == pytest.approx(mujoco, rel=0.05)


def test_identification_without_vy_says_so_in_one_line() -> None:
    run = simulate(make_plant("kinematic-bicycle"), make_maneuver("skidpad", {"tau": 0.5}), duration_s=2.0)
    old = dataclasses.replace(run, vy=None)
    with pytest.raises(DataError, match="no vy column") as error:
        identify_dynamic_bicycle([old])
    assert "\n" not in str(error.value)


def test_dynamic_nmpc_step_matches_slsqp_on_the_same_nlp(fast_car) -> None:
    """One NLP (from a state on a skidpad at 0.6 mu g, the reference a wider circle) solved by the SQP on OSQP to
    convergence and by scipy's SLSQP over the same single-shooting inputs and bounds: the same optimum. (From a
    state at 0.9 mu g on the slip-tire car's identified model OSQP ends "solved inaccurate" after thousands of
    iterations, and the step is counted a fallback.)"""
    from scipy.optimize import minimize

    from testbed.control.dynamic_nmpc import DynamicBicycleNMPC, DynamicNMPCSettings

    car, _ = fast_car
    settings = DynamicNMPCSettings(horizon=10, real_time=False, max_iterations=50, step_tolerance=1e-9)
    controller = DynamicBicycleNMPC(car, settings)
    x = np.array([0.0, 0.0, 0.0, 1.4, 0.2, 1.5, -0.05])
    controller.reset(x, np.array([0.45, 0.2]))
    t = np.arange(1, 11) / 30.0
    radius, speed = 1.0, 1.5
    heading = speed * t / radius
    reference = np.column_stack([radius * np.sin(heading), radius * (1 - np.cos(heading)), heading, np.full(10, speed)])
    plan = controller.step(x, reference)
    assert not plan.fallback
    s0 = np.array([0.0, 0.0, 0.0, 1.4, -0.05, 1.5])
    planned = controller._inputs.copy()  # (v_cmd, delta): the plan in the NLP's own variables
    controller.reset(x, np.array([0.45, 0.2]))  # u_-1 as it was when the step solved
    ours = controller.objective(s0, planned, reference)
    bounds = [(-controller.v_max, controller.v_max), (-settings.steer_max, settings.steer_max)] * 10
    guess = np.tile([float(controller.speed_map.speed(0.45)), 0.2], 10)
    result = minimize(
        lambda u: controller.objective(s0, u.reshape(10, 2), reference),
        guess,
        method="SLSQP",
        bounds=bounds,
        options={"ftol": 1e-12, "maxiter": 500},
    )
    assert result.success
    assert ours == pytest.approx(result.fun, rel=1e-3)
    np.testing.assert_allclose(controller.objective(s0, result.x.reshape(10, 2), reference), result.fun)


def test_without_a_measured_vy_the_dynamic_nmpc_uses_its_own_prediction(fast_car) -> None:
    from testbed.control.dynamic_nmpc import DynamicBicycleNMPC

    controller = DynamicBicycleNMPC(fast_car[0])
    x = np.array([0.0, 0.0, 0.0, 1.5, 0.3, 2.0, -0.04])
    controller.reset(x, np.array([0.5, 0.3]))
    t = np.arange(1, 21) / 30.0
    reference = np.column_stack([1.5 * t, np.zeros(20), np.zeros(20), np.full(20, 1.5)])
    plan = controller.step(x, reference)
    assert plan.states.shape == (21, 4), "the plan reports (x, y, theta, v) like every controller's"
    unmeasured = x.copy()
    unmeasured[6] = np.nan
    predicted = controller._planned[1, 4]
    assert controller._initial_state(unmeasured)[4] == predicted != 0.0
    assert controller._initial_state(x)[4] == -0.04


@pytest.mark.integration
def test_track_cli_runs_the_dynamic_nmpc_identified_from_a_campaign(tmp_path, capsys) -> None:
    import json

    from testbed.cli import main as cli

    spec = tmp_path / "fast.toml"
    spec.write_text(
        'name = "f"\nplant = "nigel-fast"\n[[maneuvers]]\nmaneuver = "straight"\ngrid = { tau = [0.3, 0.6] }\n'
        'duration_s = 2\n[[maneuvers]]\nmaneuver = "skidpad"\n'
        "grid = { speed_mps = [0.75, 1.0, 1.25], delta = [0.15, 0.3] }\nduration_s = 3\n"
    )
    assert cli.main(["campaign", str(spec), "--out", str(tmp_path / "data")]) == 0
    reference = tmp_path / "data" / "data" / "skidpad_speed_mps1_delta0.3.parquet"
    args = ["track", "--controller", "dynamic-bicycle", "--reference", str(reference), "--plant", "nigel-fast"]
    args += ["--bicycle-data", str(tmp_path / "data"), "--out", str(tmp_path / "track"), "--json"]
    capsys.readouterr()
    assert cli.main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["controller"] == "dynamic-bicycle" and not result["failed"]
    assert result["controller_settings"]["car"]["tire_mu"] == pytest.approx(0.4, rel=0.25)
    assert result["x_mse"] + result["y_mse"] < 1e-3


def test_float_rk4_of_the_plant_has_the_bits_of_rk4_step_on_arrays() -> None:
    """The plant integrates its floats with ``rk4_step_floats``; ``rk4_step`` on arrays (the slow reference it
    replaced) on the same rates, pushed and not, at random states and steering: equal to the last bit."""
    from testbed.plants.base import rk4_step, rk4_step_floats

    plant = DynamicBicyclePlant()
    rng = np.random.default_rng(3)
    for _ in range(200):
        z = (*rng.normal(size=3), rng.uniform(-0.5, 3), *rng.normal(scale=0.3, size=2))
        delta, target = rng.uniform(-0.5, 0.5), rng.uniform(-1, 3)
        push = None if rng.random() < 0.5 else tuple(rng.normal(size=3) * (1, 1, 0.1))

        def on_arrays(s: float, y: np.ndarray, inputs: tuple = (target, delta, push)) -> np.ndarray:
            return np.array(plant._rates(tuple(y.tolist()), *inputs))

        def on_floats(s: float, y: tuple, inputs: tuple = (target, delta, push)) -> tuple:
            return plant._rates(y, *inputs)

        h = rng.choice([1 / 600, 1 / 300])
        slow = rk4_step(on_arrays, 0.0, np.array(z), h)
        fast = rk4_step_floats(on_floats, 0.0, z, h)
        assert fast == tuple(slow.tolist())

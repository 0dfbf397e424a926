"""The kinematic-bicycle NMPC: its model against an ODE solver, its SQP against scipy on the same NLP,
its closed loop on the bicycle plant, and its bounds, fallback and heading handling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

from testbed import ConfigError, InputError, KinematicBicyclePlant
from testbed.car import vehicle
from testbed.control.bicycle import bicycle_jacobians, bicycle_predict, bicycle_step
from testbed.control.nmpc import BicycleNMPC, NMPCSettings
from testbed.plants.kinematic import BicycleSettings, bicycle_rollout

SETTINGS = NMPCSettings()
BICYCLE = BicycleSettings()
DT = 1.0 / BICYCLE.control_rate_hz
V_MAX = float(BICYCLE.speed_map().speed(1.0))
# Tight solver settings for comparisons against an independent optimizer: OSQP's polishing makes each
# QP step exact on its active set, so the SQP converges to the NLP's KKT point, not to OSQP's tolerance.
# The sampled problems were drawn for heading weight 10 (the steering bound is active in exactly the cases
# marked so); the comparison holds for any weights.
TIGHT = NMPCSettings(
    max_iterations=100, step_tolerance=1e-10, eps_abs=1e-7, eps_rel=1e-7, polish=True, q=(1e4, 1e4, 10.0, 10.0)
)


def _random_states_inputs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    s = np.column_stack([rng.normal(0, 1, n), rng.normal(0, 1, n), rng.uniform(-4, 4, n), rng.uniform(-0.1, 0.3, n)])
    u = np.column_stack([rng.uniform(-0.27, 0.27, n), rng.uniform(-0.52, 0.52, n)])
    return s, u


def _ode_step(s: np.ndarray, u: np.ndarray, bicycle: BicycleSettings) -> np.ndarray:
    """One period of x' = v cos th, y' = v sin th, th' = v tan(delta) / L, v' = (v_cmd - v) / T_v."""
    v_cmd, delta = u

    def rhs(_t: float, z: np.ndarray) -> list[float]:
        return [
            z[3] * math.cos(z[2]),
            z[3] * math.sin(z[2]),
            z[3] * math.tan(delta) / bicycle.wheelbase_m,
            (v_cmd - z[3]) / bicycle.speed_lag_s,
        ]

    solution = scipy.integrate.solve_ivp(
        rhs, (0.0, 1.0 / bicycle.control_rate_hz), s, method="DOP853", rtol=1e-13, atol=1e-14
    )
    return solution.y[:, -1]


def test_step_matches_a_fine_ode_integration() -> None:
    s, u = _random_states_inputs(np.random.default_rng(0), 20)
    expected = np.array([_ode_step(si, ui, BICYCLE) for si, ui in zip(s, u, strict=True)])
    np.testing.assert_allclose(bicycle_step(s, u), expected, rtol=0, atol=1e-12)
    # a single Gauss-Legendre node (the midpoint rule) is visibly worse: the comparison can tell
    coarse = bicycle_step(s, u, quadrature_nodes=1)
    assert np.abs(coarse - expected).max() > 1e-8


def test_model_is_the_bicycle_plant_without_the_servo() -> None:
    """With the steering at its command (no slewing), the plant's equations (RK4, 10 substeps) agree."""
    rng = np.random.default_rng(1)
    s, u = _random_states_inputs(rng, 8)
    steps = 30
    inputs = np.repeat(u[:, None], steps, axis=1)
    inputs[..., 0] = rng.uniform(-0.26, 0.26, (8, steps))  # changes every step, within the plant's range
    tau = vehicle.NIGEL.speed_map().throttle(inputs[..., 0])
    plant = bicycle_rollout(np.column_stack([s, u[:, 1]]), np.stack([tau, inputs[..., 1]], axis=-1))
    mine = np.array([bicycle_predict(si, ui) for si, ui in zip(s, inputs, strict=True)])
    np.testing.assert_allclose(mine, plant[..., :4], rtol=0, atol=1e-9)


def test_jacobians_match_central_differences() -> None:
    s, u = _random_states_inputs(np.random.default_rng(2), 10)
    f, a, b = bicycle_jacobians(s, u)
    np.testing.assert_allclose(f, bicycle_step(s, u), rtol=0, atol=1e-15)
    h = 1e-6
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        fd = (bicycle_step(s + e, u) - bicycle_step(s - e, u)) / (2 * h)
        np.testing.assert_allclose(a[..., j], fd, rtol=0, atol=1e-8)
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (bicycle_step(s, u + e) - bicycle_step(s, u - e)) / (2 * h)
        np.testing.assert_allclose(b[..., j], fd, rtol=0, atol=1e-8)


def test_predict_is_the_step_applied_repeatedly() -> None:
    rng = np.random.default_rng(3)
    s, u = _random_states_inputs(rng, 25)
    states = [s[0]]
    for k in range(25):
        states.append(bicycle_step(states[-1], u[k]))
    np.testing.assert_allclose(bicycle_predict(s[0], u), np.array(states), rtol=0, atol=1e-13)


# --- the SQP against scipy on the same nonlinear program ---------------------------------------------------


def _arc_problem(rng: np.random.Generator, steer: float, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A reference arc (v_cmd 0.2 m/s, steering ``steer``), an initial state off it by ``scale`` times
    (3 cm, 3 cm, 0.2 rad) standard deviations at a random speed, and a random held input."""
    h = TIGHT.horizon
    reference = bicycle_predict(np.array([0.0, 0.0, 0.0, 0.2]), np.tile([0.2, steer], (h, 1)))[1:]
    off = rng.normal(0, scale * np.array([0.03, 0.03, 0.2]))
    x0 = np.array([*off, rng.uniform(0.05, 0.25), 0.0])
    u0 = np.array([rng.uniform(0.2, 0.9), rng.uniform(-0.3, 0.3)])
    return reference, x0, u0


def _nlp_cost(commands: np.ndarray, x0: np.ndarray, u_prev: np.ndarray, reference: np.ndarray) -> float:
    """The NMPC's cost written out by hand: rollout, tracking and rate terms."""
    states = [x0[:4]]
    for u in commands:
        states.append(bicycle_step(states[-1], u))
    error = np.array(states[1:]) - reference
    rates = np.diff(commands, axis=0, prepend=u_prev[None]) / DT
    return float((np.array(TIGHT.q) * error**2).sum() + (np.array(TIGHT.r) * rates**2).sum())


def _scipy_optimum(x0: np.ndarray, u_prev: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, float]:
    """min over the inputs with the dynamics rolled out, by L-BFGS-B with an adjoint gradient."""
    h, q, r = TIGHT.horizon, np.array(TIGHT.q), np.array(TIGHT.r) / DT**2

    def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
        commands = z.reshape(h, 2)
        states = bicycle_predict(x0[:4], commands)
        _, a, b = bicycle_jacobians(states[:-1], commands)
        error = states[1:] - reference
        rates = np.diff(commands, axis=0, prepend=u_prev[None])
        gradient = 2 * r * rates
        gradient[:-1] -= 2 * r * rates[1:]
        costate = np.zeros(4)
        for k in range(h - 1, -1, -1):
            costate = 2 * q * error[k] + (a[k + 1].T @ costate if k + 1 < h else 0.0)
            gradient[k] += b[k].T @ costate
        return float((q * error**2).sum() + (r * rates**2).sum()), gradient.ravel()

    bounds = [(-V_MAX, V_MAX), (-TIGHT.steer_max, TIGHT.steer_max)] * h
    start = np.tile(np.clip(u_prev, -np.array([V_MAX, TIGHT.steer_max]), [V_MAX, TIGHT.steer_max]), h)
    result = scipy.optimize.minimize(
        objective, start, jac=True, method="L-BFGS-B", bounds=bounds,
        options={"maxiter": 20000, "ftol": 1e-16, "gtol": 1e-12, "maxcor": 50},
    )  # fmt: skip
    return result.x.reshape(h, 2), float(result.fun)


@pytest.mark.parametrize(
    ("seed", "steer", "scale", "steering_bound_active"),
    [
        (1, 0.1, 0.2, False),
        (1, 0.3, 0.2, False),
        (0, 0.45, 1.0, False),  # the speed bound is active instead
        (2, 0.3, 0.2, True),
        (1, 0.45, 0.2, True),
        (1, 0.0, 1.0, True),
        (2, 0.5, 0.5, True),
    ],
)
def test_sqp_reaches_the_optimum_scipy_finds(
    seed: int, steer: float, scale: float, steering_bound_active: bool
) -> None:
    reference, x0, u0 = _arc_problem(np.random.default_rng(seed), steer, scale)
    controller = BicycleNMPC(settings=TIGHT)
    controller.reset(x0, u0)
    plan = controller.step(x0, reference)
    assert plan.status == "solved" and not plan.fallback
    commands = np.column_stack([controller.speed_map.speed(plan.inputs[:, 0]), plan.inputs[:, 1]])
    u_prev = np.array([float(controller.speed_map.speed(u0[0])), u0[1]])
    expected, expected_cost = _scipy_optimum(x0, u_prev, reference)
    cost = _nlp_cost(commands, x0, u_prev, reference)
    assert cost == pytest.approx(expected_cost, rel=1e-8)
    np.testing.assert_allclose(commands, expected, rtol=0, atol=1e-4)
    np.testing.assert_allclose(plan.states, bicycle_predict(x0[:4], commands), rtol=0, atol=1e-12)
    at_bound = np.abs(np.abs(expected[:, 1]) - TIGHT.steer_max) < 1e-9
    assert at_bound.any() == steering_bound_active


# --- closed loop -------------------------------------------------------------------------------------------


def _model_reference(seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """A slalom-like run of the bicycle plant (speeding up, sinusoidal steering): states (n + 1, 5), inputs."""
    t = np.arange(round(seconds * 30)) / 30
    tau = vehicle.NIGEL.speed_map().throttle(np.minimum(0.22, 0.05 + 0.2 * t))
    inputs = np.column_stack([tau, 0.3 * np.sin(2 * np.pi * 0.5 * t)])
    states = bicycle_rollout(np.array([[0.0, 0.0, 0.0, 0.05, 0.0]]), inputs[None])[0]
    return states, inputs


def _track(controller: BicycleNMPC, reference: np.ndarray, u0: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Closed loop on the bicycle plant from ``x0``; (x, y, theta, v) errors at steps 1 .. n - H."""
    plant = KinematicBicyclePlant()
    state = plant.reset(x=x0[0], y=x0[1], theta=x0[2], v=x0[3], delta=x0[4])
    controller.reset(x0, u0)
    h = controller.horizon
    errors = []
    for k in range(len(reference) - h - 1):
        x = np.array([state.x, state.y, state.theta, state.v, state.delta])
        plan = controller.step(x, reference[k + 1 : k + 1 + h, :4])
        assert not plan.fallback
        state = plant.step(*plan.u)
        errors.append(np.array([state.x, state.y, state.theta, state.v]) - reference[k + 1, :4])
    return np.array(errors)


@pytest.mark.parametrize("real_time", [False, True])
def test_tracks_a_reference_the_model_can_follow(real_time: bool) -> None:
    reference, inputs = _model_reference(6.0)
    controller = BicycleNMPC(settings=NMPCSettings(real_time=real_time))
    errors = _track(controller, reference, inputs[0], reference[0])
    rms = np.sqrt((errors**2).mean(axis=0))
    assert rms[0] < 1e-4 and rms[1] < 1e-4 and rms[2] < 1e-3, rms  # m, m, rad
    assert controller.failures == 0
    # holding the first input instead goes 5 cm off: the bound above is not met by doing nothing
    held = bicycle_rollout(reference[:1], np.tile(inputs[0], (len(reference) - 1, 1))[None])[0]
    assert np.abs(held[1 : len(errors) + 1, 1] - reference[1 : len(errors) + 1, 1]).max() > 0.04


@pytest.mark.parametrize("real_time", [False, True])
def test_recovers_from_an_offset_start(real_time: bool) -> None:
    reference, inputs = _model_reference(8.0)
    start = reference[0] + np.array([0.0, 0.03, 0.2, 0.0, 0.0])
    errors = _track(BicycleNMPC(settings=NMPCSettings(real_time=real_time)), reference, inputs[0], start)
    assert np.abs(errors[:3, 1]).max() > 0.02  # it did start off
    assert np.abs(errors[-60:, :3]).max() < 1e-3  # and is on the reference after 6 s


# --- bounds, failures, heading, interface ------------------------------------------------------------------


def test_inputs_stay_within_the_bounds() -> None:
    """A reference too fast and too tight for the car (v 0.4 m/s, steering 0.8 rad) saturates both inputs."""
    h = SETTINGS.horizon
    reference = bicycle_predict(np.array([0.0, 0.0, 0.0, 0.3]), np.tile([0.4, 0.8], (h, 1)))[1:]
    controller = BicycleNMPC()
    controller.reset(np.array([0.0, 0.0, 0.0, 0.2, 0.0]), np.array([0.5, 0.0]))
    plan = controller.step(np.array([0.0, 0.0, 0.0, 0.2, 0.0]), reference)
    assert not plan.fallback
    assert np.all(np.abs(plan.inputs[:, 0]) <= 1.0) and np.all(np.abs(plan.inputs[:, 1]) <= SETTINGS.steer_max)
    assert np.isclose(plan.inputs[:, 0], 1.0).any() and np.isclose(plan.inputs[:, 1], SETTINGS.steer_max).any()
    np.testing.assert_array_equal(plan.u, plan.inputs[0])


def test_a_failed_first_solve_holds_the_previous_input() -> None:
    controller = BicycleNMPC(settings=NMPCSettings(osqp_max_iter=1, eps_abs=1e-12, eps_rel=1e-12))
    reference, _ = _model_reference(2.0)
    u0 = np.array([0.4, 0.1])
    controller.reset(reference[0], u0)
    for k in (1, 2):
        plan = controller.step(reference[0], reference[1 : 1 + controller.horizon, :4])
        assert plan.fallback and plan.status.startswith("qp: ") and controller.failures == k
        np.testing.assert_allclose(plan.inputs, np.tile(u0, (controller.horizon, 1)), atol=1e-12)
    controller.reset(reference[0], u0)
    assert controller.failures == 0


def test_a_failed_solve_applies_the_shifted_previous_plan() -> None:
    reference, inputs = _model_reference(2.0)
    controller = BicycleNMPC()
    h = controller.horizon
    controller.reset(reference[0], inputs[0])
    first = controller.step(reference[0], reference[1 : 1 + h, :4])
    assert not first.fallback
    controller.solver.update_settings(max_iter=1)  # the seam: the next QP cannot finish
    failed = controller.step(reference[1], reference[2 : 2 + h, :4])
    assert failed.fallback and controller.failures == 1
    np.testing.assert_array_equal(failed.u, first.inputs[1])
    np.testing.assert_array_equal(failed.inputs, np.vstack([first.inputs[1:], first.inputs[-1:]]))
    commands = np.column_stack([controller.speed_map.speed(failed.inputs[:, 0]), failed.inputs[:, 1]])
    np.testing.assert_allclose(failed.states, bicycle_predict(reference[1, :4], commands), atol=1e-12)
    controller.solver.update_settings(max_iter=SETTINGS.osqp_max_iter)
    recovered = controller.step(reference[2], reference[3 : 3 + h, :4])
    assert not recovered.fallback and recovered.status == "solved" and controller.failures == 1


@pytest.mark.parametrize("turns", [-2, 1, 3])
def test_heading_is_compared_wrapped(turns: int) -> None:
    reference, inputs = _model_reference(2.0)
    h = SETTINGS.horizon
    x0 = reference[0] + np.array([0.01, -0.02, 0.1, 0.0, 0.0])
    plans = []
    for shift_reference, shift_state in ((0, 0), (turns, 0), (0, turns), (turns, turns)):
        controller = BicycleNMPC()
        x = x0 + np.array([0, 0, 2 * math.pi * shift_state, 0, 0])
        controller.reset(x, inputs[0])
        shifted = reference[1 : 1 + h, :4] + np.array([0, 0, 2 * math.pi * shift_reference, 0])
        plans.append((controller.step(x, shifted), shift_state))
    base = plans[0][0]
    for plan, shift_state in plans[1:]:
        np.testing.assert_allclose(plan.inputs, base.inputs, atol=1e-9)
        turned = base.states + np.array([0, 0, 2 * math.pi * shift_state, 0])
        np.testing.assert_allclose(plan.states, turned, atol=1e-9)


def test_plan_has_the_controller_shapes() -> None:
    reference, inputs = _model_reference(2.0)
    controller = BicycleNMPC(settings=NMPCSettings(horizon=7))
    assert controller.name == "bicycle" and controller.horizon == 7
    controller.reset(reference[0], inputs[0])
    plan = controller.step(reference[0], reference[1:8, :4])
    assert plan.u.shape == (2,) and plan.inputs.shape == (7, 2) and plan.states.shape == (8, 4)
    np.testing.assert_array_equal(plan.states[0], reference[0, :4])
    assert plan.iterations > 0 and controller.sqp_iterations >= 1 and plan.solve_time_s > 0


def test_bad_calls_raise_input_error() -> None:
    controller = BicycleNMPC()
    reference = np.zeros((SETTINGS.horizon, 4))
    with pytest.raises(InputError, match="reference"):
        controller.step(np.zeros(5), reference[:-1])
    with pytest.raises(InputError, match="not finite"):
        controller.step(np.array([0, 0, np.nan, 0, 0]), reference)
    with pytest.raises(InputError, match="x0"):
        controller.reset(np.zeros(4), np.zeros(2))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 0),
        ("q", (1.0, 1.0, 1.0)),
        ("r", (1.0, -1.0)),
        ("steer_max", 2.0),
        ("quadrature_nodes", 11),
        ("real_time", 1),
        ("eps_abs", -1e-3),
    ],
)
def test_bad_settings_are_refused_by_name(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        NMPCSettings(**{field: value})


@pytest.mark.parametrize(
    ("field", "value"),
    [("control_rate_hz", 0.0), ("wheelbase_m", -1.0), ("speed_lag_s", math.inf), ("speed_map_mps", (0.2, 0.1))],
)
def test_bad_model_settings_are_refused_by_name(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field.split("_mps")[0]):
        BicycleSettings(**{field: value})


def test_speed_bound_is_the_maps_full_throttle_speed() -> None:
    assert BicycleNMPC().v_max == pytest.approx(vehicle.SPEED_TABLE_MPS[-1])
    assert BicycleNMPC(BicycleSettings(speed_map_tau=(0.5,), speed_map_mps=(0.1,))).v_max == pytest.approx(0.2)

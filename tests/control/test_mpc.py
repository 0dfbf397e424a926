"""KoopmanLMPC (testbed.control.lmpc): the condensed QP against dynamic programming and the LQR gain, incremental
updates against rebuilt QPs, bounds, the failure policy, heading wrap, the bilinear LTV linearization, and
closed-loop tracking on the kinematic bicycle."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import osqp
import pytest
import scipy.linalg
import scipy.sparse

from testbed import KinematicBicyclePlant, make_maneuver, simulate
from testbed.control import qp_backends
from testbed.control.lmpc import NON_FINITE_QP, SOLVED, KoopmanLMPC, LMPCSettings
from testbed.control.plan import osqp_solve
from testbed.errors import ConfigError, InputError
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.inputs import lift_inputs
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import lift_state

DT = 0.1
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "polish": True}
FAR = {"u_min": (-1e3, -1e3), "u_max": (1e3, 1e3)}


@dataclasses.dataclass
class LinearModel:
    """A lifted model z+ = A z + B u (or B phi(x, u)), x = C z, with the lift z = M x (N = 5; M = I unless
    given, and C = M^-1)."""

    A_: np.ndarray
    B_: np.ndarray
    dt_: float = DT
    inputs: str = "linear"
    mix: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(5))

    def __post_init__(self) -> None:
        self.C_ = np.linalg.inv(self.mix)

    def lift(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=float) @ self.mix.T

    def next(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.A_ @ z + self.B_ @ lift_inputs(self.inputs, self.C_ @ z, u, z)


def linear_model(seed: int = 0, radius: float = 0.97) -> LinearModel:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(5, 5))
    a *= radius / np.max(np.abs(np.linalg.eigvals(a)))
    return LinearModel(a, 0.3 * rng.normal(size=(5, 2)))


def bilinear_model(seed: int = 0) -> LinearModel:
    """Discretized kinematics with heading-dependent input directions: (x, y) driven by tau (cos, sin) theta."""
    rng = np.random.default_rng(seed)
    a = np.eye(5) + 0.01 * rng.normal(size=(5, 5))
    b = 0.02 * rng.normal(size=(5, 7))
    b[0, 3] = b[1, 4] = 0.05  # tau cos theta, tau sin theta
    b[2, 2] = DT  # w
    b[3, 0] = 0.05  # tau
    return LinearModel(a, b, inputs="bilinear")


def generic_model(seed: int = 0) -> LinearModel:
    """A generic bilinear model z+ = A z + B u + u_1 N_1 z + u_2 N_2 z (N = 5)."""
    rng = np.random.default_rng(seed)
    a = np.eye(5) + 0.01 * rng.normal(size=(5, 5))
    return LinearModel(
        a, np.hstack([0.05 * rng.normal(size=(5, 2)), 0.02 * rng.normal(size=(5, 10))]), inputs="generic"
    )


def riccati_plan(
    model: LinearModel, settings: LMPCSettings, z0: np.ndarray, u_prev: np.ndarray, reference: np.ndarray
) -> np.ndarray:
    """The unconstrained optimum of eq. 19 by backward dynamic programming (exact for any horizon).

    Augmented state xi_t = (z_t, u_t-1, 1): xi+ = F xi + G u, output error e_t+1 = E_t+1 xi_t+1 with
    E = [C_r, 0, -r]; V_t(xi) = min_u (u - u_t-1)' P' (u - u_t-1) + (F xi + G u)' W (F xi + G u) with
    W = E' Q E + S_t+1, solved by the Riccati recursion with a cross term; the plan is the forward rollout.
    """
    n, h = len(z0), settings.horizon
    f = scipy.linalg.block_diag(model.A_, np.zeros((2, 2)), np.ones((1, 1)))
    g = np.vstack([model.B_, np.eye(2), np.zeros((1, 2))])
    select = np.zeros((2, n + 3))
    select[:, n : n + 2] = np.eye(2)
    rate, q = np.diag(settings.p) / model.dt_**2, np.diag(settings.q)
    s, gains = np.zeros((n + 3, n + 3)), []
    for t in reversed(range(h)):
        e = np.hstack([model.C_[:4], np.zeros((4, 2)), -reference[t][:, None]])
        w = e.T @ q @ e + s
        cross = g.T @ w @ f - rate @ select
        gain = np.linalg.solve(rate + g.T @ w @ g, cross)
        s = select.T @ rate @ select + f.T @ w @ f - cross.T @ gain
        gains.append(gain)
    xi, plan = np.concatenate([z0, u_prev, [1.0]]), []
    for gain in reversed(gains):
        plan.append(-gain @ xi)
        xi = f @ xi + g @ plan[-1]
    return np.array(plan)


def closed_loop(controller: KoopmanLMPC, model: LinearModel, x0: np.ndarray, reference: np.ndarray, steps: int):
    """The plans of ``steps`` closed-loop steps, the model itself as the plant."""
    x, plans = np.array(x0, dtype=float), []
    for k in range(steps):
        plans.append(controller.step(x, reference[k + 1 : k + 1 + controller.horizon]))
        x = model.next(x, plans[-1].u)
    return plans


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_unconstrained_plan_equals_finite_horizon_riccati(solver: str) -> None:
    """Exact check of the condensing (Phi, Gamma, Hessian, gradient, rate term with u_-1): with bounds far
    away, the whole LMPC plan (not only its first input) equals the finite-horizon LQR plan of the
    backward Riccati recursion for the same cost (time-varying reference, rate penalty, H = 12), with
    either QP solver."""
    model = linear_model(1)
    settings = LMPCSettings(horizon=12, q=(3.0, 2.0, 1.0, 0.5), p=(0.02, 0.05), **FAR, **TIGHT, solver=solver)
    rng = np.random.default_rng(2)
    z0, u_prev, reference = rng.normal(size=5), rng.normal(size=2), rng.normal(size=(12, 4))
    controller = KoopmanLMPC(model, settings)
    controller.reset(z0, u_prev)
    plan = controller.step(z0, reference)
    expected = riccati_plan(model, settings, z0, u_prev, reference)
    assert plan.status == SOLVED and not plan.fallback
    np.testing.assert_allclose(plan.inputs, expected, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(plan.u, expected[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(plan.states, rollout(model, z0, plan.inputs), atol=1e-9)  # C z under the plan


def test_long_horizon_first_input_is_the_lqr_law() -> None:
    """Regulation (zero reference), bounds far away: as H grows, the first input tends to -K xi with K the
    infinite-horizon LQR gain of the rate-augmented system xi = (z, u_-1) from solve_discrete_are (stage
    cost z' C_r' Q C_r z + (u - u_-1)' P' (u - u_-1), i.e. Q_xi = diag(C_r' Q C_r, P'), cross term -P', R = P');
    at H = 60 the finite-horizon gain has converged to well within the tolerance."""
    model = linear_model(3, radius=0.8)
    settings = LMPCSettings(horizon=60, q=(1.0, 1.0, 1.0, 1.0), p=(0.01, 0.01), **FAR, **TIGHT)
    rate = np.diag(settings.p) / DT**2
    f = scipy.linalg.block_diag(model.A_, np.zeros((2, 2)))
    g = np.vstack([model.B_, np.eye(2)])
    q_xi = scipy.linalg.block_diag(model.C_[:4].T @ np.diag(settings.q) @ model.C_[:4], rate)
    cross = np.vstack([np.zeros((5, 2)), -rate])
    s = scipy.linalg.solve_discrete_are(f, g, q_xi, rate, s=cross)
    gain = np.linalg.solve(rate + g.T @ s @ g, g.T @ s @ f + cross.T)
    rng = np.random.default_rng(4)
    z0, u_prev = rng.normal(size=5), rng.normal(size=2)
    controller = KoopmanLMPC(model, settings)
    controller.reset(z0, u_prev)
    plan = controller.step(z0, np.zeros((60, 4)))
    np.testing.assert_allclose(plan.u, -gain @ np.concatenate([z0, u_prev]), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
@pytest.mark.parametrize("kind", ["linear", "bilinear"])
def test_incremental_qp_equals_a_rebuilt_one(kind: str, solver: str) -> None:
    """Over 40 closed-loop steps with active bounds, the warm-started, vector-updated (linear) or
    value-updated (bilinear: P changes) QP solver (OSQP; DAQP from its previous working set) gives the solution
    of the same QP set up from scratch in OSQP (cold, fresh solver, tight tolerances); for the linear MPC also
    that of a freshly built controller at that state."""
    model = linear_model(5) if kind == "linear" else bilinear_model(5)
    settings = LMPCSettings(horizon=10, q=(10.0, 10.0, 1.0, 1.0), eps_abs=1e-9, eps_rel=1e-9, solver=solver)
    controller = KoopmanLMPC(model, settings)
    x = np.array([0.0, 0.0, 0.3, 0.1, 0.0])
    reference = np.column_stack([np.linspace(0, 8, 60), np.linspace(0, -3, 60), np.full(60, 0.5), np.ones(60)])
    controller.reset(x, np.zeros(2))
    u_prev, active = np.zeros(2), 0
    for k in range(40):
        window = reference[k + 1 : k + 11]
        qp = controller.qp(x, window)
        plan = controller.step(x, window)
        fresh = osqp.OSQP()
        fresh.setup(qp.P, qp.q, qp.A, qp.lower, qp.upper, verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=True)
        result = fresh.solve(raise_error=False)
        assert result.info.status == SOLVED and plan.status == SOLVED
        np.testing.assert_allclose(plan.inputs.ravel(), np.clip(result.x, qp.lower, qp.upper), atol=2e-6)
        if kind == "linear":
            rebuilt = KoopmanLMPC(model, settings)
            rebuilt.reset(x, u_prev)
            np.testing.assert_allclose(plan.inputs, rebuilt.step(x, window).inputs, atol=2e-6)
        active += np.isclose(np.abs(plan.inputs), [1.0, 0.5236]).any()
        u_prev, x = plan.u, model.next(x, plan.u)
    assert active >= 5  # the bounds mattered


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
@pytest.mark.parametrize("kind", ["linear", "bilinear"])
def test_input_bounds_hold_on_every_step(kind: str, solver: str) -> None:
    """Driving toward a reference 50 m away saturates the inputs; every planned input stays within the
    (asymmetric) bounds, and the bounds are reached."""
    model = linear_model(7) if kind == "linear" else bilinear_model(7)
    settings = LMPCSettings(horizon=15, u_min=(-0.2, -0.3), u_max=(0.6, 0.1), solver=solver)
    controller = KoopmanLMPC(model, settings)
    reference = np.tile([50.0, -50.0, 2.0, 5.0], (100, 1))
    controller.reset(np.zeros(5), np.zeros(2))
    plans = closed_loop(controller, model, np.zeros(5), reference, 60)
    inputs = np.array([plan.inputs for plan in plans])
    assert (inputs >= np.array(settings.u_min)).all() and (inputs <= np.array(settings.u_max)).all()
    at_bound = np.isclose(inputs, settings.u_min, atol=1e-6) | np.isclose(inputs, settings.u_max, atol=1e-6)
    assert at_bound[..., 0].mean() > 0.3 and at_bound[..., 1].mean() > 0.3
    assert all(plan.status == SOLVED for plan in plans) and controller.failures == 0


def test_forced_solver_failure_falls_back_and_recovers() -> None:
    """OSQP stopped after one iteration (max_iter=1, unreachable tolerance) for H + 3 steps: each step
    applies the previous plan shifted by one (the last input held once it runs out), says fallback, is
    counted; restoring the settings, the next step solves again and equals a freshly built controller's."""
    model, h = linear_model(9), 8
    settings = LMPCSettings(horizon=h, eps_abs=1e-9, eps_rel=1e-9)
    controller = KoopmanLMPC(model, settings)
    reference = np.tile([1.0, -1.0, 0.2, 0.5], (h, 1))
    x = np.array([0.1, 0.0, 0.0, 0.2, 0.0])
    controller.reset(x, np.zeros(2))
    previous = controller.step(x, reference)
    assert previous.status == SOLVED
    controller.solver.update_settings(max_iter=1, eps_abs=1e-15, eps_rel=1e-15)
    for k in range(h + 3):
        plan = controller.step(x, reference)
        assert plan.fallback and plan.status != SOLVED and controller.failures == k + 1
        expected = np.vstack([previous.inputs[1:], previous.inputs[-1:]])
        np.testing.assert_array_equal(plan.inputs, expected)
        np.testing.assert_array_equal(plan.u, expected[0])
        np.testing.assert_allclose(plan.states, rollout(model, x, plan.inputs), atol=1e-12)
        previous = plan
    np.testing.assert_array_equal(plan.inputs, np.tile(plan.inputs[-1], (h, 1)))  # held
    controller.solver.update_settings(max_iter=settings.max_iter, eps_abs=1e-9, eps_rel=1e-9)
    recovered = controller.step(x, reference)
    assert recovered.status == SOLVED and not recovered.fallback and controller.failures == h + 3
    fresh = KoopmanLMPC(model, settings)
    fresh.reset(x, plan.u)
    np.testing.assert_allclose(recovered.inputs, fresh.step(x, reference).inputs, atol=1e-6)


def rollout(model: LinearModel, z: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """(x, y, theta, v) = C_r z of the model's rollout from ``z`` under ``inputs``, shape ``(H + 1, 4)``."""
    states = [z]
    for u in inputs:
        states.append(model.next(states[-1], u))
    return np.array(states) @ model.C_[:4].T


def test_an_osqp_exception_falls_back_and_is_counted(monkeypatch: pytest.MonkeyPatch) -> None:
    model = linear_model(10)
    controller = KoopmanLMPC(model, LMPCSettings(horizon=5))
    reference = np.ones((5, 4))
    controller.reset(np.zeros(5), np.array([0.3, -0.1]))

    def broken(solver: osqp.OSQP) -> None:
        raise osqp.OSQPException("workspace corrupted")

    monkeypatch.setattr(qp_backends, "osqp_solve", broken)
    plan = controller.step(np.zeros(5), reference)
    assert plan.fallback and plan.status.startswith("error") and controller.failures == 1
    np.testing.assert_array_equal(plan.inputs, np.tile([0.3, -0.1], (5, 1)))  # the plan after reset: hold u0
    monkeypatch.undo()
    assert controller.step(np.zeros(5), reference).status == SOLVED


def test_a_failed_daqp_solve_falls_back_names_its_exit_flag_and_recovers(monkeypatch: pytest.MonkeyPatch) -> None:
    """A DAQP solve that ends on an exit flag other than 1 (here its iteration limit, -4) is a fallback named by
    the flag; the next solve after it is DAQP's own again."""
    model = linear_model(10)
    controller = KoopmanLMPC(model, LMPCSettings(horizon=5, solver="daqp"))
    reference = np.ones((5, 4))
    controller.reset(np.zeros(5), np.array([0.3, -0.1]))
    daqp_model = controller.solver

    class AtItsLimit:
        def update(self, **data: Any) -> None:
            daqp_model.update(**data)

        def solve(self) -> tuple[None, float, int, dict[str, int]]:
            return None, 0.0, -4, {"iterations": 9}

    monkeypatch.setattr(controller.backend, "solver", AtItsLimit())
    plan = controller.step(np.zeros(5), reference)
    assert plan.fallback and plan.status == "daqp: iteration limit" and plan.iterations == 9
    assert controller.failures == 1
    np.testing.assert_array_equal(plan.inputs, np.tile([0.3, -0.1], (5, 1)))
    monkeypatch.undo()
    assert controller.backend.solver is daqp_model and controller.step(np.zeros(5), reference).status == SOLVED


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_a_solve_called_solved_with_a_non_finite_solution_falls_back(
    monkeypatch: pytest.MonkeyPatch, solver: str
) -> None:
    """A solution with a NaN that the solver calls solved (DAQP did so on an LTV-MPC's QP whose gradient had grown
    to 1e80) is a fallback, never an input: the shifted previous plan is applied and the failure counted."""
    model = linear_model(10)
    controller = KoopmanLMPC(model, LMPCSettings(horizon=5, solver=solver))
    reference = np.ones((5, 4))
    controller.reset(np.zeros(5), np.array([0.3, -0.1]))
    size = 10

    def overflowed() -> tuple[str, int, np.ndarray, np.ndarray]:
        return SOLVED, 1, np.full(size, np.nan), np.zeros(size)

    monkeypatch.setattr(controller.backend, "solve", overflowed)
    plan = controller.step(np.zeros(5), reference)
    assert plan.fallback and plan.status == f"{solver}: non-finite solution" and controller.failures == 1
    np.testing.assert_array_equal(plan.inputs, np.tile([0.3, -0.1], (5, 1)))
    monkeypatch.undo()
    plan = controller.step(np.zeros(5), reference)
    assert plan.status == SOLVED and np.isfinite(plan.inputs).all()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # NumPy's overflow in the linear model's product
@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_a_step_whose_qp_data_overflow_falls_back_without_a_solve(solver: str) -> None:
    """A finite state and reference whose gradient overflows (a reference 1e306 m away, weighted by 1e4) is not the
    input's fault: the step falls back with ``NON_FINITE_QP`` and the solver is not called; a non-finite reference
    is refused."""
    controller = KoopmanLMPC(linear_model(10), LMPCSettings(horizon=5, solver=solver))
    controller.reset(np.zeros(5), np.array([0.3, -0.1]))
    plan = controller.step(np.zeros(5), np.full((5, 4), 1e306))
    assert plan.fallback and plan.status == NON_FINITE_QP and plan.iterations == 0 and controller.failures == 1
    np.testing.assert_array_equal(plan.inputs, np.tile([0.3, -0.1], (5, 1)))
    assert controller.step(np.zeros(5), np.ones((5, 4))).status == SOLVED
    with pytest.raises(InputError, match="not finite"):
        controller.step(np.zeros(5), np.full((5, 4), np.inf))


def test_unknown_solver_is_refused_naming_the_choices() -> None:
    with pytest.raises(ConfigError, match="solver must be one of osqp, daqp, got 'qpoases'"):
        LMPCSettings(solver="qpoases")


def test_osqp_solve_reads_what_the_public_solve_returns() -> None:
    """``osqp_solve`` (the solver core's fields) and ``OSQP.solve`` agree on a solved and a failed problem,
    and a solver without the core object takes the public path."""
    rng = np.random.default_rng(3)
    root = rng.normal(size=(6, 6))
    hessian, gradient = sparse_upper(root @ root.T + np.eye(6)), rng.normal(size=6)
    box = scipy.sparse.eye(6, format="csc")
    for max_iter in (4000, 1):
        solver = osqp.OSQP()
        solver.setup(hessian, gradient, box, -0.1 * np.ones(6), 0.1 * np.ones(6), verbose=False, max_iter=max_iter)
        status, iterations, x, y = osqp_solve(solver)
        solver.warm_start(x=np.zeros(6), y=np.zeros(6))
        public = solver.solve(raise_error=False)
        assert (status, iterations) == (public.info.status, public.info.iter)
        np.testing.assert_array_equal(x, public.x)
        np.testing.assert_array_equal(y, public.y)
        assert (status == SOLVED) == (max_iter == 4000)

    class PublicOnly:
        def solve(self, raise_error: bool = False) -> Any:
            return public

    assert osqp_solve(PublicOnly())[:2] == (public.info.status, public.info.iter)


def sparse_upper(matrix: np.ndarray) -> scipy.sparse.csc_matrix:
    return scipy.sparse.csc_matrix(np.triu(matrix))


def test_every_step_fails_with_one_iteration_allowed() -> None:
    """The same failure from the settings alone: LMPCSettings(max_iter=1) never solves; u0 is held."""
    model = linear_model(11)
    controller = KoopmanLMPC(model, LMPCSettings(horizon=5, max_iter=1, eps_abs=1e-15, eps_rel=1e-15))
    controller.reset(np.zeros(5), np.array([0.2, 0.1]))
    plans = [controller.step(np.zeros(5), np.ones((5, 4))) for _ in range(3)]
    assert all(p.fallback for p in plans) and controller.failures == 3
    np.testing.assert_array_equal(plans[-1].u, [0.2, 0.1])


@pytest.mark.parametrize("kind", ["linear", "bilinear"])
@pytest.mark.parametrize("turns", [-3, -1, 1, 2])
def test_reference_heading_is_compared_wrapped(kind: str, turns: int) -> None:
    """A reference at theta + 2 pi k (whole horizon) gives the plan of the reference at theta (unaligned, the
    heading error of 2 pi k would dominate the cost); the reference passed in is not modified."""
    model = linear_model(12) if kind == "linear" else bilinear_model(12)
    settings = LMPCSettings(horizon=10, q=(1.0, 1.0, 5.0, 1.0))
    x = np.array([0.1, 0.2, 3.0, 0.3, 0.1])
    reference = np.column_stack([np.linspace(0.1, 1, 10), np.zeros(10), np.linspace(3.0, 3.6, 10), np.ones(10)])
    shifted = reference + np.array([0.0, 0.0, 2 * math.pi * turns, 0.0])
    given = shifted.copy()
    plans = []
    for ref in (reference, shifted):
        controller = KoopmanLMPC(model, settings)
        controller.reset(x, np.zeros(2))
        plans.append(controller.step(x, ref))
    np.testing.assert_allclose(plans[1].inputs, plans[0].inputs, atol=1e-9)
    np.testing.assert_array_equal(shifted, given)


@pytest.mark.parametrize(("kind", "selection"), [("bilinear", True), ("bilinear", False), ("generic", True)])
def test_bilinear_linearization_is_the_rollouts_derivative(kind: str, selection: bool) -> None:
    """White-box: Gamma of the LTV condensing equals the finite-difference derivative of the model's own
    (nonlinear) rollout of (x, y, theta, v) with respect to the plan, and Y_bar that rollout; for
    a C that selects the state and for one that mixes the features (x = C z read in full), and for the generic
    bilinear model."""
    model = bilinear_model(14) if kind == "bilinear" else generic_model(14)
    if not selection:
        model = dataclasses.replace(model, mix=np.eye(5) + 0.3 * np.random.default_rng(16).normal(size=(5, 5)))
    controller = KoopmanLMPC(model, LMPCSettings(horizon=6))
    assert controller._m.selects == selection and controller.bilinear
    rng = np.random.default_rng(15)
    z0, plan = model.lift(np.array([[0.0, 0.0, 0.7, 0.2, 0.1]]))[0], rng.uniform(-0.4, 0.4, 12)

    def outputs(flat: np.ndarray) -> np.ndarray:
        return rollout(model, z0, flat.reshape(6, 2))[1:].ravel()

    y, gamma = controller._ltv.condense(z0, plan)
    y_bar = y[len(controller._m.outputs) :]
    numeric = np.column_stack([(outputs(plan + e) - outputs(plan - e)) / 2e-6 for e in 1e-6 * np.eye(12)])
    np.testing.assert_allclose(gamma, numeric, atol=1e-7)
    np.testing.assert_allclose(y_bar, outputs(plan), atol=1e-12)


def test_bilinear_ltv_mpc_tracks_a_skidpad_on_the_kinematic_bicycle() -> None:
    """End to end: a bilinear ``KoopmanEDMDc`` (``lie`` dictionary) fitted on six kinematic-bicycle runs
    tracks a held-out skidpad (another steering angle and speed) from rest to within 2 cm all the way
    (the circle's radius is 0.46 m), every solve succeeding, at 30 Hz."""
    plant = KinematicBicyclePlant()
    maneuvers = [
        ("skidpad", {"delta": 0.2, "tau": 0.4}),
        ("skidpad", {"delta": 0.45, "tau": 0.8, "direction": "cw"}),
        ("slalom", {"tau": 0.6}),
        ("slalom", {"tau": 0.3, "delta": 0.5}),
        ("eight", {}),
        ("straight", {"tau": 0.9}),
    ]
    runs = [simulate(plant, make_maneuver(n, p), duration_s=10, run_id=f"r{i}") for i, (n, p) in enumerate(maneuvers)]
    model = KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(ridge=1e-8, inputs="bilinear")).fit(runs)
    target = lift_state(simulate(plant, make_maneuver("skidpad", {"delta": 0.3, "tau": 0.6}), duration_s=8).states)
    controller = KoopmanLMPC(model)
    x = lift_state(plant.reset().as_array())
    controller.reset(x, np.zeros(2))
    errors = []
    for k in range(len(target) - 1):
        window = target[np.minimum(np.arange(k + 1, k + 1 + controller.horizon), len(target) - 1), :4]
        plan = controller.step(x, window)
        assert plan.status == SOLVED and plan.solve_time_s > 0
        x = lift_state(plant.step(*plan.u).as_array())
        errors.append(math.hypot(*(x[:2] - target[k + 1, :2])))
    assert max(errors) < 0.02 and controller.failures == 0


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"horizon": 0}, "horizon"),
        ({"horizon": 2.0}, "horizon"),
        ({"q": (1.0, 1.0, 1.0)}, "q"),
        ({"q": (1.0, -1.0, 1.0, 1.0)}, "q"),
        ({"p": (math.nan, 1.0)}, "p"),
        ({"u_min": (1.0, -0.5)}, "u_min"),
        ({"eps_abs": -1.0}, "eps_abs"),
        ({"eps_abs": 0.0, "eps_rel": 0.0}, "eps_abs"),
        ({"max_iter": 0}, "max_iter"),
        ({"polish": 1}, "polish"),
        ({"alpha": 2.0}, "alpha"),
        ({"alpha": True}, "alpha"),
        ({"frame": "body"}, "frame must be one of world, reference, car"),
        ({"hessian": "fast"}, "hessian must be one of exact, keep"),
        ({"hessian_tolerance": -0.1}, "hessian_tolerance"),
        ({"hessian_tolerance": math.inf}, "hessian_tolerance"),
        ({"warm_start_from": "zero"}, "warm_start_from must be one of plan, unconstrained"),
    ],
)
def test_bad_settings_name_the_field(options: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        LMPCSettings(**options)


def test_bad_models_and_inputs_are_refused() -> None:
    model = linear_model(16)
    with pytest.raises(ConfigError, match="lacks A_"):
        KoopmanLMPC(object())
    with pytest.raises(ConfigError, match="inputs must be one of linear, bilinear, generic"):
        KoopmanLMPC(dataclasses.replace(model, inputs="quadratic"))
    with pytest.raises(ConfigError, match=r"B \(N, 7\)"):
        KoopmanLMPC(dataclasses.replace(model, inputs="bilinear"))
    with pytest.raises(ConfigError, match="dt_"):
        KoopmanLMPC(dataclasses.replace(model, dt_=0.0))
    controller = KoopmanLMPC(model, LMPCSettings(horizon=4))
    assert controller.name == "koopman" and controller.horizon == 4
    with pytest.raises(InputError, match=r"reference \(4, 4\)"):
        controller.step(np.zeros(5), np.zeros((5, 4)))
    with pytest.raises(InputError, match="not finite"):
        controller.step(np.zeros(5), np.full((4, 4), np.nan))
    with pytest.raises(InputError, match="u0"):
        controller.reset(np.zeros(5), np.zeros(3))


def _rigid(rows: np.ndarray, angle: float, shift: tuple[float, float]) -> np.ndarray:
    """``rows`` (x, y, theta, ...) turned by ``angle`` about the origin and moved by ``shift``."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.array(rows, dtype=float)
    out[..., 0], out[..., 1] = (
        c * rows[..., 0] - s * rows[..., 1] + shift[0],
        s * rows[..., 0] + c * rows[..., 1] + shift[1],
    )
    out[..., 2] = rows[..., 2] + angle
    return out


@pytest.mark.parametrize("frame", ["car", "reference", "world"])
def test_a_plan_in_a_moving_frame_does_not_change_when_the_whole_problem_moves(frame: str) -> None:
    """Planned in the car's or the reference's frame, a linear model's plan is the same for the same problem
    turned and moved anywhere (its states turned and moved with it); planned in the world frame it is not: a
    constant B steers one way at every heading."""
    model = bilinear_model(3)
    model = LinearModel(model.A_, 0.05 * np.random.default_rng(3).normal(size=(5, 2)))  # a linear model
    x = np.array([0.1, -0.2, 0.4, 0.2, 0.05])
    reference = np.column_stack(
        [0.1 + 0.02 * np.arange(1, 9), -0.2 + 0.01 * np.arange(1, 9), np.full(8, 0.45), np.full(8, 0.2)]
    )
    plans = []
    for angle, shift in ((0.0, (0.0, 0.0)), (2.1, (3.0, -1.5))):
        controller = KoopmanLMPC(model, LMPCSettings(horizon=8, frame=frame, **TIGHT))
        controller.reset(x, np.zeros(2))
        plans.append(controller.step(_rigid(x, angle, shift), _rigid(reference, angle, shift)))
    same = np.allclose(plans[0].inputs, plans[1].inputs, atol=1e-7)
    assert same == (frame != "world")
    if same:
        np.testing.assert_allclose(_rigid(plans[0].states, 2.1, (3.0, -1.5)), plans[1].states, atol=1e-7)

"""The LTV-MPC's fast linearization (testbed.control.lifted.Condensing, LiftedModel.linearize) against a slow,
obviously correct one; the kept Hessians of testbed.control.hessian (the gradient stays exact; the tracking
barely moves); and the whole LTV-MPC step against a QP built and solved from scratch by the slow path."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import osqp
import pytest
import scipy.sparse

from testbed import KinematicBicyclePlant, make_maneuver, simulate
from testbed.car.vehicle import WHEELBASE_M
from testbed.control import kernels
from testbed.control.lifted import Condensing, LiftedModel, check_model, condensed_gamma
from testbed.control.lmpc import SOLVED, KoopmanLMPC, LMPCSettings
from testbed.control.plan import osqp_solve, osqp_update
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.inputs import lift_inputs, phi_one
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import lift_state

DT = 0.1


@dataclasses.dataclass
class Model:
    """A lifted model with the attributes ``check_model`` reads; the lift z = M x (M = I for N = 5)."""

    A_: np.ndarray
    B_: np.ndarray
    C_: np.ndarray
    dt_: float = DT
    inputs: str = "bilinear"

    def lift(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=float) @ np.linalg.pinv(self.C_).T


def random_model(n: int, *, selects: bool, seed: int) -> LiftedModel:
    """A random bilinear lifted model of N = ``n`` features with spectral radius 0.98; C selects (x, y, theta, v,
    delta) = z[:5] or mixes all features into them."""
    rng = np.random.default_rng(seed)
    a = np.eye(n) + 0.2 * rng.normal(size=(n, n))
    a *= 0.98 / np.max(np.abs(np.linalg.eigvals(a)))
    b = 0.1 * rng.normal(size=(n, 7))
    c = np.eye(5, n) if selects else np.eye(5, n) + 0.1 * rng.normal(size=(5, n))
    lm = check_model(Model(a, b, c))
    assert lm.selects == selects
    return lm


def reference_phi_jacobians(theta: float, v: float, tau: float, delta: float, wheelbase: float) -> tuple:
    """d phi / d(theta, v) and d phi / d(tau, delta_cmd), each (7, 2), written out from phi's definition."""
    c, s, t = math.cos(theta), math.sin(theta), math.tan(delta)
    kappa, dkappa = t / wheelbase, 1.0 / (wheelbase * math.cos(delta) ** 2)
    w = v * kappa
    jx = np.zeros((7, 2))
    jx[3, 0], jx[4, 0], jx[5, 0], jx[6, 0] = -tau * s, tau * c, -w * v * s, w * v * c
    jx[2, 1], jx[5, 1], jx[6, 1] = kappa, 2 * w * c, 2 * w * s
    ju = np.zeros((7, 2))
    ju[0, 0], ju[3, 0], ju[4, 0] = 1.0, c, s
    ju[1, 1], ju[2, 1], ju[5, 1], ju[6, 1] = 1.0, v * dkappa, v * v * dkappa * c, v * v * dkappa * s
    return jx, ju


def reference_linearize(lm: LiftedModel, z0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rollout and A_k, B_k one step at a time."""
    zbar, a_k, b_k = [np.array(z0, dtype=float)], [], []
    for tau, delta in u:
        theta, v = lm.theta_v @ zbar[-1]
        phi = np.array(phi_one(tau, delta, theta, v, lm.wheelbase))
        jx, ju = reference_phi_jacobians(theta, v, tau, delta, lm.wheelbase)
        a_k.append(lm.a + lm.b @ jx @ lm.theta_v)
        b_k.append(lm.b @ ju)
        zbar.append(lm.a @ zbar[-1] + lm.b @ phi)
    return np.array(zbar), np.array(a_k), np.array(b_k)


def reference_gamma(outputs: np.ndarray, a_k: np.ndarray, b_k: np.ndarray) -> np.ndarray:
    """Gamma[k, j] = C A_k ... A_j+1 B_j, each block its own product."""
    h, n_out = len(a_k), len(outputs)
    gamma = np.zeros((h * n_out, 2 * h))
    for k in range(h):
        for j in range(k + 1):
            block = b_k[j]
            for i in range(j + 1, k + 1):
                block = a_k[i] @ block
            gamma[k * n_out : (k + 1) * n_out, 2 * j : 2 * j + 2] = outputs @ block
    return gamma


def random_plan(h: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1, 1, h), rng.uniform(-0.5, 0.5, h)])


def random_state(lm: LiftedModel, seed: int) -> np.ndarray:
    return 0.5 * np.random.default_rng(seed).normal(size=lm.a.shape[0])


def compiled(tau: float, delta: float, theta: float, v: float, wheelbase: float) -> tuple[np.ndarray, ...]:
    """(phi ``(7,)``, d phi / d(theta, v), d phi / d(tau, delta_cmd), each ``(7, 2)``) from
    ``kernels.phi_and_jacobians``, into zeros."""
    phi, jx, ju = np.zeros(7), np.zeros((7, 2)), np.zeros((7, 2))
    kernels.phi_and_jacobians(tau, delta, theta, v, wheelbase, phi, ju, jx)
    return phi, jx, ju


def test_the_compiled_phi_is_phi_one_and_its_jacobians_are_written_out() -> None:
    """``kernels.phi_and_jacobians`` (written out for numba, whose cache does not see changes in other files) gives
    ``phi_one``'s 7 components bit for bit over headings, speeds, inputs and wheelbases, and the Jacobians written
    out (every entry, the 0s and 1s too)."""
    rng = np.random.default_rng(21)
    for k in range(500):
        tau, delta, theta, v = rng.uniform([-1, -0.6, -20, -3], [1, 0.6, 20, 3])
        wheelbase = float(rng.choice([WHEELBASE_M, 0.33, rng.uniform(0.05, 2)]))
        phi, jx, ju = compiled(tau, delta, theta, v, wheelbase)
        assert phi.tolist() == list(phi_one(tau, delta, theta, v, wheelbase))
        if k < 20:
            ref_x, ref_u = reference_phi_jacobians(theta, v, tau, delta, wheelbase)
            np.testing.assert_allclose(jx, ref_x, rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(ju, ref_u, rtol=1e-14, atol=1e-14)


def test_phi_jacobians_match_finite_differences() -> None:
    """Every Jacobian entry ``kernels.phi_and_jacobians`` gives (the 0s and 1s too), against central differences of
    phi."""
    rng = np.random.default_rng(13)
    theta, v, u = rng.uniform(-4, 4, 6), rng.uniform(-0.3, 0.3, 6), rng.uniform([-1, -0.5], [1, 0.5], (6, 2))
    triples = [compiled(u[k, 0], u[k, 1], theta[k], v[k], WHEELBASE_M) for k in range(6)]
    jx, ju = np.array([t[1] for t in triples]), np.array([t[2] for t in triples])
    x = np.column_stack([np.zeros((6, 2)), theta, v, np.zeros(6)])
    eps = 1e-6
    for column, (state_col, jac) in enumerate(((2, jx), (3, jx))):
        step = np.zeros(5)
        step[state_col] = eps
        numeric = (lift_inputs("bilinear", x + step, u) - lift_inputs("bilinear", x - step, u)) / (2 * eps)
        np.testing.assert_allclose(jac[:, :, column], numeric, atol=1e-8)
    for column in range(2):
        step = np.zeros(2)
        step[column] = eps
        numeric = (lift_inputs("bilinear", x, u + step) - lift_inputs("bilinear", x, u - step)) / (2 * eps)
        np.testing.assert_allclose(ju[:, :, column], numeric, atol=1e-8)


@pytest.mark.parametrize("selects", [True, False])
@pytest.mark.parametrize(("n", "h"), [(5, 1), (9, 7), (14, 20), (17, 26)])
def test_linearize_equals_the_step_by_step_rollout_and_jacobians(n: int, h: int, selects: bool) -> None:
    lm = random_model(n, selects=selects, seed=n + h)
    z0, u = random_state(lm, h), random_plan(h, n)
    for fast, slow in zip(lm.linearize(z0, u), reference_linearize(lm, z0, u), strict=True):
        np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n_out", [4, 5])
@pytest.mark.parametrize("selects", [True, False])
@pytest.mark.parametrize(("n", "h"), [(5, 1), (5, 2), (9, 7), (14, 20), (17, 26)])
def test_condensing_equals_the_product_of_each_block(n: int, h: int, selects: bool, n_out: int) -> None:
    """The outputs (y_0, Y_bar) and Gamma of ``Condensing`` (the e-sensitivity route, compiled) equal the rollout's
    outputs and the products C A_k ... A_j+1 B_j one block at a time, and so does ``condensed_gamma`` (the generic
    model's route); the plan and z0 are not modified."""
    lm = random_model(n, selects=selects, seed=3 * n + h)
    if n_out == 5:  # a lift tracked through cos and sin: five output rows of its own
        lm = dataclasses.replace(lm, outputs=np.random.default_rng(n).normal(size=(5, n)), sincos=True)
    z0, u = random_state(lm, n), random_plan(h, h)
    zbar, a_k, b_k = reference_linearize(lm, z0, u)
    reference = reference_gamma(lm.outputs, a_k, b_k)
    plan, given = u.ravel(), (z0.copy(), u.ravel().copy())
    condensing = Condensing(lm, h)
    for _ in range(2):
        y, gamma = condensing.condense(z0, plan)
        np.testing.assert_allclose(y, (zbar @ lm.outputs.T).ravel(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gamma, reference, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(z0, given[0])
    np.testing.assert_array_equal(plan, given[1])
    np.testing.assert_allclose(condensed_gamma(lm.outputs, a_k, b_k), reference, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["bilinear", "generic"])
def test_condensing_qp_is_the_hessian_and_gradient_written_out(kind: str) -> None:
    """``Condensing.qp`` (``condense``, compiled for the physics-informed input map, then ``kernels.qp_data``):
    with a Hessian the rule replaces (limit < 0, or Gamma moved past the limit) the new tracking part Gamma' Qb
    Gamma and the gradient Gamma' Qb (Y_bar - R) - H_t U_bar - (rate term, first two entries); with one it keeps
    (Gamma within the limit), None and the same gradient with the held H_t."""
    h, rng = 6, np.random.default_rng(8)
    if kind == "bilinear":
        lm = random_model(9, selects=False, seed=5)
    else:
        n = 5
        a = np.eye(n) + 0.05 * rng.normal(size=(n, n))
        lm = check_model(Model(a, 0.1 * rng.normal(size=(n, 2 + 2 * n)), np.eye(n), inputs="generic"))
    z0, plan = random_state(lm, 1), random_plan(h, 2).ravel()
    tracked, weights, rate_term = rng.normal(size=h * 4), rng.uniform(1, 9, h * 4), rng.normal(size=2)
    condensing = Condensing(lm, h)
    y, gamma = condensing.condense(z0, plan)
    y_bar = y[len(lm.outputs) :]
    tracking = gamma.T @ np.diag(weights) @ gamma
    held_tracking = tracking + np.eye(2 * h)
    for held, kept in [((gamma, held_tracking, -1.0), False), ((gamma + 1e-3, held_tracking, 2e-3), True),
                       ((gamma + 1e-3, held_tracking, 5e-4), False)]:  # fmt: skip
        y_qp, g_mat, new, gradient = condensing.qp(z0, plan, tracked, weights, held, rate_term)
        np.testing.assert_allclose(y_qp, y, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(g_mat, gamma, rtol=1e-13, atol=1e-13)
        used = held_tracking if kept else tracking
        expected = gamma.T @ (weights * (y_bar - tracked)) - used @ plan
        expected[:2] -= rate_term
        assert (new is None) == kept
        if not kept:
            np.testing.assert_allclose(new, tracking, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gradient, expected, rtol=1e-11, atol=1e-11)


def small_bilinear(seed: int) -> Model:
    """Discretized kinematics with heading-dependent input directions (N = 5, z = x)."""
    rng = np.random.default_rng(seed)
    a = np.eye(5) + 0.01 * rng.normal(size=(5, 5))
    b = 0.02 * rng.normal(size=(5, 7))
    b[0, 3] = b[1, 4] = 0.05
    b[2, 2], b[3, 0] = DT, 0.05
    return Model(a, b, np.eye(5))


def reference_ltv_plan(
    lm: LiftedModel, settings: LMPCSettings, z0: np.ndarray, u_prev: np.ndarray, u_bar: np.ndarray, ref: np.ndarray
) -> np.ndarray:
    """One LTV-MPC step from scratch: the slow linearization, the dense QP of eq. 19 and a fresh OSQP."""
    h = settings.horizon
    zbar, a_k, b_k = reference_linearize(lm, z0, u_bar.reshape(h, 2))
    gamma = reference_gamma(lm.outputs, a_k, b_k)
    y_aff = (zbar[1:] @ lm.outputs.T).ravel() - gamma @ u_bar
    weights, rate = np.tile(settings.q, h), np.asarray(settings.p) / lm.dt**2
    diff = np.eye(2 * h) - np.eye(2 * h, k=-2)
    hessian = gamma.T @ np.diag(weights) @ gamma + diff.T @ np.diag(np.tile(rate, h)) @ diff
    gradient = gamma.T @ (weights * (y_aff - ref.ravel()))
    gradient[:2] -= rate * u_prev
    lower, upper = np.tile(settings.u_min, h), np.tile(settings.u_max, h)
    solver = osqp.OSQP()
    box = scipy.sparse.eye(2 * h, format="csc")
    solver.setup(scipy.sparse.csc_matrix(np.triu(hessian)), gradient, box, lower, upper, verbose=False,
                 eps_abs=1e-12, eps_rel=1e-12, polishing=True, max_iter=20000)  # fmt: skip
    result = solver.solve(raise_error=False)
    assert result.info.status == SOLVED
    return np.clip(result.x, lower, upper)


def test_ltv_mpc_applies_the_inputs_of_a_qp_built_from_scratch() -> None:
    """30 closed-loop steps (the model as the plant), bounds active on some: the LTV-MPC (hessian="exact")
    applies the inputs of the QP built by the slow linearization and solved by a fresh OSQP, to 1e-9."""
    model = small_bilinear(4)
    settings = LMPCSettings(horizon=8, q=(10.0, 10.0, 1.0, 1.0), eps_abs=1e-12, eps_rel=1e-12, polish=True)
    controller, lm = KoopmanLMPC(model, settings), check_model(model)
    reference = np.column_stack([np.linspace(0, 6, 50), np.linspace(0, -2, 50), np.full(50, 0.4), np.ones(50)])
    x = np.array([0.0, 0.0, 0.3, 0.1, 0.0])
    controller.reset(x, np.zeros(2))
    u_prev, plan, active = np.zeros(2), np.zeros(16), 0
    for k in range(30):
        window = reference[k + 1 : k + 9]
        applied = controller.step(x, window)
        assert applied.status == SOLVED
        plan = reference_ltv_plan(lm, settings, x, u_prev, np.concatenate([plan[2:], plan[-2:]]), window)
        np.testing.assert_allclose(applied.inputs.ravel(), plan, rtol=0, atol=1e-9)
        active += np.isclose(np.abs(plan), np.tile([1.0, 0.5236], 8)).any()
        u_prev, x = plan[:2], lm.step(x, plan[:2])
    assert active >= 3  # the bounds mattered


def test_a_kept_hessian_keeps_the_gradient_exact_at_the_plan() -> None:
    """The QP with a kept Hessian (the setup's, for the first step) has the exact QP's gradient at the plan it
    linearizes about: P_kept U_bar + q_kept = P U_bar + q."""
    model = small_bilinear(6)
    x, ref = np.array([0.2, -0.1, 0.8, 0.3, 0.1]), np.column_stack([np.linspace(0.3, 2, 10), np.zeros((10, 3))])
    qps = []
    for hessian in ("exact", "keep"):
        controller = KoopmanLMPC(model, LMPCSettings(horizon=10, hessian=hessian, hessian_tolerance=1e9))
        controller.reset(x, np.array([0.3, -0.1]))
        qps.append(controller.qp(x, ref))
    u_bar = np.tile([0.3, -0.1], 10)
    exact, kept = qps
    assert abs(exact.P - kept.P).max() > 1e-3  # the Hessians differ
    slope = [(qp.P + scipy.sparse.triu(qp.P, 1).T) @ u_bar + qp.q for qp in qps]
    np.testing.assert_allclose(slope[1], slope[0], rtol=1e-10, atol=1e-10 * np.abs(slope[0]).max())


def fitted_bilinear() -> KoopmanEDMDc:
    plant = KinematicBicyclePlant()
    maneuvers = [
        ("skidpad", {"delta": 0.2, "tau": 0.4}),
        ("skidpad", {"delta": 0.45, "tau": 0.8, "direction": "cw"}),
        ("slalom", {"tau": 0.6}),
        ("eight", {"tau": 0.4}),
    ]
    runs = [simulate(plant, make_maneuver(n, p), duration_s=8, run_id=f"r{i}") for i, (n, p) in enumerate(maneuvers)]
    return KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(ridge=1e-8, inputs="bilinear")).fit(runs)


def track(model: KoopmanEDMDc, settings: LMPCSettings, target: np.ndarray) -> tuple[float, KoopmanLMPC]:
    """Mean squared position error of a kinematic-bicycle closed loop from rest at the target's first pose."""
    plant, controller = KinematicBicyclePlant(), KoopmanLMPC(model, settings)
    x = lift_state(plant.reset(x=target[0, 0], y=target[0, 1], theta=target[0, 2]).as_array())
    controller.reset(x, np.zeros(2))
    errors = []
    for k in range(len(target) - 1):
        window = target[np.minimum(np.arange(k + 1, k + 1 + controller.horizon), len(target) - 1), :4]
        plan = controller.step(x, window)
        assert plan.status == SOLVED
        x = lift_state(plant.step(*plan.u).as_array())
        errors.append(float(np.hypot(*(x[:2] - target[k + 1, :2]))))
    return float(np.mean(np.square(errors))), controller


def test_kept_hessians_track_as_the_exact_one() -> None:
    """On a kinematic-bicycle eight from rest (10 s): ``hessian="keep"`` (the default tolerance, with either warm
    start) tracks with an MSE within 1e-3 relative of the exact Hessian's while refactoring on fewer steps;
    with a tolerance too large to be reached it never refactors after the setup (the nominal point's Hessian) and
    still tracks to 5 mm RMS (about 2.6x the exact Hessian's error: from rest, far from its nominal point); with
    tolerance 0 it is ``"exact"``."""
    model = fitted_bilinear()
    target = lift_state(simulate(KinematicBicyclePlant(), make_maneuver("eight", {"tau": 0.6}), duration_s=10).states)
    exact, _ = track(model, LMPCSettings(), target)
    for warm in ("plan", "unconstrained"):
        kept, controller = track(model, LMPCSettings(hessian="keep", warm_start_from=warm), target)
        assert abs(kept / exact - 1) < 1e-3
        assert 1 < controller.hessian.updates < len(target) - 1
    settings = LMPCSettings(hessian="keep", hessian_tolerance=1e9, warm_start_from="unconstrained")
    nominal, controller = track(model, settings, target)
    assert nominal < 0.005**2 and controller.hessian.updates == 1
    always, _ = track(model, LMPCSettings(hessian="keep", hessian_tolerance=0.0), target)
    assert always == pytest.approx(exact, rel=1e-9)


def test_osqp_update_through_the_core_equals_the_public_update() -> None:
    """``osqp_update`` (q and P values through the core solver object) gives the answer of ``OSQP.update``."""
    rng = np.random.default_rng(2)
    m = rng.normal(size=(6, 6))
    p0, p1 = m @ m.T + np.eye(6), m.T @ m + 2 * np.eye(6)
    q, box, values = rng.normal(size=6), scipy.sparse.eye(6, format="csc"), scipy.sparse.csc_matrix(np.triu(p1)).data
    answers = []
    for core in (True, False):
        solver = osqp.OSQP()
        solver.setup(scipy.sparse.csc_matrix(np.triu(p0)), np.zeros(6), box, -np.ones(6), np.ones(6), verbose=False)
        if core:
            osqp_update(solver, q, values)
        else:
            solver.update(q=q, Px=values)
        answers.append(osqp_solve(solver)[2])
    np.testing.assert_array_equal(answers[0], answers[1])

"""The symbolic Lie-bracket derivation matches the hand derivation of docs/design.md §6 and the paper's errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import sympy as sp

from testbed.car import vehicle
from testbed.errors import ConfigError
from testbed.koopman.lie.compile import compile_functions
from testbed.koopman.lie.derive import (
    Derivation,
    check_rank,
    derivation_report,
    derive,
    lie_bracket,
    lifting_candidates,
    sample_configurations,
)
from testbed.koopman.lie.systems import (
    DELTA,
    SYSTEMS,
    THETA,
    ControlSystem,
    L,
    V,
    X,
    Y,
    ackermann_car,
    admissible_fields,
    constraint_residuals,
    unicycle,
)

x, y, th, d, v, L = X, Y, THETA, DELTA, V, L
Q = (x, y, th, d)
G1 = sp.ImmutableMatrix([0, 0, 0, 1])
G2 = sp.ImmutableMatrix([sp.cos(th), sp.sin(th), sp.tan(d) / L, 0])
# The hand derivation (docs/design.md §6), written out, not computed.
G3 = sp.ImmutableMatrix([0, 0, 1 / (L * sp.cos(d) ** 2), 0])
G4 = sp.ImmutableMatrix([sp.sin(th) / (L * sp.cos(d) ** 2), -sp.cos(th) / (L * sp.cos(d) ** 2), 0, 0])
DET = -1 / (L**2 * sp.cos(d) ** 4)


def same(a: sp.MatrixBase | sp.Expr, b: sp.MatrixBase | sp.Expr) -> bool:
    """Whether a - b simplifies to zero (entrywise for matrices)."""
    difference = sp.Matrix(a) - sp.Matrix(b) if isinstance(a, sp.MatrixBase) else sp.Matrix([a - b])
    return all(sp.simplify(e) == 0 for e in difference)


def gram_det(*columns: sp.MatrixBase) -> sp.Expr:
    m = sp.Matrix.hstack(*columns)
    return sp.simplify((m.T * m).det())


@pytest.fixture(scope="module")
def car() -> Derivation:
    return derive(ackermann_car())


def test_car_fields_and_brackets_match_the_hand_derivation(car: Derivation) -> None:
    assert car.names == ("g1", "g2", "g3", "g4")
    assert car.labels == ("g1", "g2", "[g1, g2]", "[g2, g3]")
    for got, expected in zip(car.fields, (G1, G2, G3, G4), strict=True):
        assert same(got, expected), (got, expected)
    assert same(car.determinant, DET)
    assert car.rank == 4 and car.full_rank


def test_bracket_sign_convention_and_antisymmetry() -> None:
    # [f, g] = (dg/dq) f - (df/dq) g: [g1, g2] = +d g2/d delta, and swapping the arguments flips the sign.
    assert same(lie_bracket(G1, G2, Q), G3)
    assert same(lie_bracket(G2, G1, Q), -G3)
    assert same(lie_bracket(G2, G2, Q), sp.zeros(4, 1))


def test_g1_g3_is_parallel_to_g3_so_the_papers_g4_adds_no_direction(car: Derivation) -> None:
    bracket = lie_bracket(G1, G3, Q)
    assert not same(bracket, sp.zeros(4, 1))
    assert same(bracket, 2 * sp.tan(d) * G3)
    assert sp.simplify(sp.Matrix.hstack(G1, G2, G3, bracket).det()) == 0
    assert [label for label, _ in car.dropped] == ["[g1, g3]"]
    assert same(car.dropped[0][1], bracket)


def test_papers_third_constraint_row_is_violated_by_g1() -> None:
    system = ackermann_car()
    paper = sp.Matrix.vstack(system.constraints, sp.Matrix([[0, 0, 0, 1]]))  # eq. (14) as printed
    residual = constraint_residuals(paper, (G1, G2))
    assert residual[:2, :] == sp.zeros(2, 2)  # the two axle rows hold for both fields
    assert residual[2, 0] == 1  # (0 0 0 1) . g1 = 1: steering is not allowed at all
    with pytest.raises(ConfigError, match=r"field g1 violates constraint row 3"):
        ControlSystem(name="paper", coordinates=Q, fields=(G1, G2), constraints=paper, parameters={L: 0.1415})


def test_constraint_null_space_spans_g1_and_g2_and_gives_full_rank() -> None:
    system = ackermann_car()
    basis = admissible_fields(system.constraints, Q)
    assert len(basis) == 2
    assert constraint_residuals(system.constraints, basis) == sp.zeros(2, 2)
    assert gram_det(*basis) != 0  # independent
    assert gram_det(*basis, G1) == 0 and gram_det(*basis, G2) == 0  # same distribution as (g1, g2)
    # Denominators are cleared: the basis is defined (and non-zero) when driving straight.
    straight = [sp.Matrix(b).subs({d: 0, th: 0.3, L: 0.1415}) for b in basis]
    assert all(all(e.is_finite for e in b) and any(e != 0 for e in b) for b in straight)
    derived = derive(ControlSystem.from_constraints("car-from-A", Q, system.constraints, parameters=system.parameters))
    assert derived.full_rank
    assert sp.simplify(derived.determinant) != 0


def test_unicycle_bracket_is_sideways_and_rank_is_three() -> None:
    derivation = derive(unicycle())
    assert derivation.labels == ("g1", "g2", "[g1, g2]")
    assert same(derivation.fields[2], sp.Matrix([sp.sin(th), -sp.cos(th), 0]))
    assert derivation.rank == 3 and derivation.full_rank
    assert same(derivation.determinant, sp.Integer(1))
    assert (check_rank(derivation, n_samples=50, seed=3).ranks == 3).all()
    assert [c.name for c in derivation.candidates] == ["cos(theta)", "sin(theta)", "v*cos(theta)", "v*sin(theta)"]


def test_stopping_short_of_the_second_level_fails_the_rank_condition() -> None:
    shallow = derive(ackermann_car(), max_depth=1)
    assert shallow.labels == ("g1", "g2", "[g1, g2]")
    assert not shallow.full_rank and shallow.determinant is None
    assert (check_rank(shallow, n_samples=50).ranks == 3).all()
    with pytest.raises(ConfigError, match="max_depth"):
        derive(ackermann_car(), max_depth=-1)


def test_numeric_rank_and_determinant_at_sampled_and_special_configurations(car: Derivation) -> None:
    check = check_rank(car, n_samples=500, seed=1)
    assert (check.ranks == 4).all()
    assert check.min_singular_values.min() > 0.1
    low, high = np.array(car.system.bounds).T
    assert ((check.configurations >= low) & (check.configurations <= high)).all()
    np.testing.assert_array_equal(check_rank(car, n_samples=20, seed=1).configurations, check.configurations[:20])
    # The paper's cos^2(theta) would be singular at theta = +-pi/2; the derived fields are not.
    special = np.array([[0, 0, np.pi / 2, 0], [1, -2, -np.pi / 2, vehicle.STEER_MAX_RAD], [0, 0, 0, -0.5236]])
    q = np.vstack([check.configurations, special])
    matrices = car.compile()(q)
    wheelbase = vehicle.WHEELBASE_M
    np.testing.assert_allclose(np.linalg.det(matrices), -1 / (wheelbase**2 * np.cos(q[:, 3]) ** 4), rtol=1e-10)


def test_compiled_fields_and_candidates_equal_sympy_evaluation(car: Derivation) -> None:
    rng = np.random.default_rng(7)
    q = sample_configurations(car.system, 12, rng=rng)
    matrices = car.compile()(q)
    assert matrices.shape == (12, 4, 4)
    for point, matrix in zip(q, matrices, strict=True):
        values = dict(zip(Q, point, strict=True)) | {L: vehicle.WHEELBASE_M}
        expected = np.array(car.matrix.subs(values).evalf(), dtype=float)
        np.testing.assert_allclose(matrix, expected, rtol=1e-13, atol=1e-13)
    symbols = (*Q, v)
    exprs = [c.expression for c in car.candidates]
    points = np.column_stack([q, rng.uniform(-0.3, 0.3, len(q))])
    got = compile_functions(exprs, symbols, {L: vehicle.WHEELBASE_M})(points)
    for row, point in zip(got, points, strict=True):
        values = dict(zip(symbols, point, strict=True)) | {L: vehicle.WHEELBASE_M}
        np.testing.assert_allclose(row, [float(e.subs(values).evalf()) for e in exprs], rtol=1e-13)
    compiled = compile_functions(exprs, symbols, {L: vehicle.WHEELBASE_M})
    one_at_a_time = np.vstack([compiled(point[None]) for point in points])  # the one-row (math) path
    np.testing.assert_allclose(one_at_a_time, got, rtol=1e-14, atol=1e-15)
    with pytest.raises(ConfigError, match=r"unbound symbols \['L'\]"):
        compile_functions(exprs, symbols)


def test_one_row_falls_back_to_numpy_where_math_raises() -> None:
    x = sp.Symbol("x")
    reciprocal = compile_functions([1 / x, sp.log(x)], [x])
    with np.errstate(divide="ignore", invalid="ignore"):
        np.testing.assert_array_equal(reciprocal(np.array([[0.0]])), [[np.inf, -np.inf]])
        assert np.isnan(reciprocal(np.array([[-1.0]]))[0, 1])
    np.testing.assert_allclose(reciprocal(np.array([[2.0]])), [[0.5, np.log(2.0)]], rtol=1e-15)


def test_car_candidates_are_the_distinct_components_and_the_velocities(car: Derivation) -> None:
    assert [(c.name, c.source) for c in car.candidates] == [
        ("cos(theta)", "g2[x]"),
        ("sin(theta)", "g2[y]"),
        ("tan(delta)/L", "g2[theta]"),
        ("1/(L*cos(delta)**2)", "g3[theta]"),
        ("sin(theta)/(L*cos(delta)**2)", "g4[x]"),
        ("cos(theta)/(L*cos(delta)**2)", "g4[y]"),  # g4's -cos(theta)/(L cos^2 delta), sign dropped
        ("v*cos(theta)", "v*g2[x]"),
        ("v*sin(theta)", "v*g2[y]"),
        ("v*tan(delta)/L", "v*g2[theta]"),
    ]


def test_duplicates_up_to_sign_and_constant_factors_are_dropped() -> None:
    fields = (
        sp.ImmutableMatrix([sp.cos(th), 3 * sp.sin(th), 0]),
        sp.ImmutableMatrix([-2 * sp.cos(th), th, 1]),
    )
    system = ControlSystem(name="toy", coordinates=(x, y, th), fields=fields, drive=0)
    names = [c.name for c in lifting_candidates(system, system.field_names, fields)]
    # -2 cos and 3 sin repeat cos, sin; theta is a coordinate; 1 is constant; v*3*sin(theta) repeats v*sin.
    assert names == ["cos(theta)", "3*sin(theta)", "v*cos(theta)", "3*v*sin(theta)"]


def test_report_and_json_form(car: Derivation) -> None:
    report = derivation_report(car, n_samples=30)
    for line in (
        "g3 = [g1, g2] = (0, 0, 1/(L*cos(delta)**2), 0)",
        "g4 = [g2, g3] = (sin(theta)/(L*cos(delta)**2), -cos(theta)/(L*cos(delta)**2), 0, 0)",
        "dropped [g1, g3]",
        "det[g1 g2 g3 g4] = -1/(L**2*cos(delta)**4)",
        "rank 4 at 30 of 30 sampled configurations",
        "v*tan(delta)/L",
        "(0 0 0 1)",
    ):
        assert line in report, line
    data = json.loads(json.dumps(car.to_dict(n_samples=30)))
    assert data["numeric"]["full_rank_samples"] == 30 and data["numeric"]["min_singular_value"] > 0.1
    assert data["rank"] == 4 and data["dimension"] == 4 and data["full_rank"]
    assert [f["label"] for f in data["fields"]] == ["g1", "g2", "[g1, g2]", "[g2, g3]"]
    assert same(sp.sympify(data["determinant"], locals={"L": L, "delta": d}), DET)
    assert data["parameters"] == {"L": vehicle.WHEELBASE_M}
    assert set(SYSTEMS) == {"ackermann", "unicycle"}


def test_bad_systems_are_refused() -> None:
    with pytest.raises(ConfigError, match="unknown symbols"):
        ControlSystem(name="bad", coordinates=Q, fields=(G2,))  # L not declared
    with pytest.raises(ConfigError, match="field 1 must be a column of 4"):
        ControlSystem(name="bad", coordinates=Q, fields=(sp.ImmutableMatrix([1, 0, 0]),))
    with pytest.raises(ConfigError, match="'drive'"):
        ControlSystem(name="bad", coordinates=Q, fields=(G1,), drive=1)
    with pytest.raises(ConfigError, match="'wheelbase'"):
        ackermann_car(wheelbase=0.0)

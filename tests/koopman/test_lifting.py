"""Lifting dictionaries: the estimator contract for every registered one, and each one's own features."""

from __future__ import annotations

import copy
import json
import math
import pickle

import numpy as np
import pytest
import sympy as sp

from testbed.car import vehicle
from testbed.errors import ConfigError, DataError, NotFittedError
from testbed.koopman.lifting.base import STATE_NAMES, Dictionary
from testbed.koopman.lifting.heading import WithoutRawTheta
from testbed.koopman.lifting.lateral import LATERAL_FEATURES, WithLateral
from testbed.koopman.lifting.registry import (
    DICTIONARIES,
    WRAPPERS,
    describe_dictionaries,
    describe_wrappers,
    dictionary_from_dict,
    dictionary_parameters,
    make_dictionary,
)

LOW = np.array([-5.0, -5.0, -40.0, -0.3, -vehicle.STEER_MAX_RAD])
HIGH = -LOW
NAMES = sp.symbols("x y theta v delta")
L_SYMBOL, EPS_SYMBOL = sp.symbols("L eps")


def campaign_states(seed: int = 0, n: int = 400) -> np.ndarray:
    """States over the range a campaign visits, with the corners and every theta = pi/2 + k pi in it."""
    rng = np.random.default_rng(seed)
    random = rng.uniform(LOW, HIGH, size=(n, 5))
    k = np.arange(-13, 13)
    headings = np.pi / 2 + k * np.pi  # +-pi/2 + k pi, all within [-40, 40]
    special = rng.uniform(LOW, HIGH, size=(len(headings), 5))
    special[:, 2] = headings
    corners = np.array(np.meshgrid(*zip(LOW, HIGH, strict=True))).reshape(5, -1).T
    return np.vstack([random, special, corners])


X = campaign_states()


def composition() -> Dictionary:
    return make_dictionary("lie") + make_dictionary("poly") + make_dictionary("rbf", n_centers=5)


CASES = {name: (lambda name=name: make_dictionary(name)) for name in DICTIONARIES} | {"lie+poly+rbf": composition}


@pytest.fixture(params=list(CASES), ids=list(CASES))
def make(request: pytest.FixtureRequest):
    return CASES[request.param]


def evaluate_names(names: list[str], states: np.ndarray, **parameters: float) -> np.ndarray:
    """Each name parsed by sympy and evaluated at each state, independently of the package's numpy code."""
    symbols = dict(zip(STATE_NAMES, NAMES, strict=True)) | {"L": L_SYMBOL, "eps": EPS_SYMBOL}
    values = {symbols[k]: p for k, p in parameters.items()}
    exprs = [sp.sympify(name, locals=symbols).subs(values) for name in names]
    return np.array([[float(e.subs(dict(zip(NAMES, row, strict=True)))) for e in exprs] for row in states])


# The contract, for every registered dictionary and a composition.


def test_shapes_names_and_the_state_first(make) -> None:
    dictionary = make().fit(X)
    z = dictionary.transform(X)
    assert z.shape == (len(X), dictionary.n_features) and z.dtype == np.float64
    assert len(dictionary.feature_names) == dictionary.n_features
    assert len(set(dictionary.feature_names)) == dictionary.n_features
    assert dictionary.feature_names[:5] == list(STATE_NAMES)
    np.testing.assert_array_equal(z[:, :5], X)


def test_finite_and_bounded_over_the_campaign_range(make) -> None:
    # theta = pi/2 + k pi is in X: unguarded, 1/(L cos^2 theta) would be about 1e33 there (cos is not exactly 0).
    z = make().fit(X).transform(X)
    assert np.isfinite(z).all()
    assert np.abs(z).max() < 1e4


def test_round_trip_through_json_gives_the_same_transform(make) -> None:
    dictionary = make().fit(X)
    saved = json.loads(json.dumps(dictionary.to_dict()))
    rebuilt = dictionary_from_dict(saved)
    assert rebuilt.feature_names == dictionary.feature_names
    np.testing.assert_array_equal(rebuilt.transform(X), dictionary.transform(X))
    assert rebuilt.to_dict() == saved


def test_pickles_and_copies_after_use(make) -> None:
    # Workers receive dictionaries by pickle and EDMD deep-copies them; compiled functions must not travel.
    dictionary = make().fit(X)
    z = dictionary.transform(X)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(dictionary)).transform(X), z)
    np.testing.assert_array_equal(copy.deepcopy(dictionary).transform(X), z)


def test_no_mutation_of_the_callers_array(make) -> None:
    states = X.copy()
    states.flags.writeable = False  # writing into it would raise
    dictionary = make()
    dictionary.fit(states)
    z = dictionary.transform(states)
    np.testing.assert_array_equal(states, X)
    z[:, 0] = 99.0  # the output does not share memory with the input
    np.testing.assert_array_equal(states, X)


def test_deterministic(make) -> None:
    np.testing.assert_array_equal(make().fit(X).transform(X), make().fit(X).transform(X))


def test_fit_returns_self_and_transform_before_fit_raises_only_where_needed(make) -> None:
    dictionary = make()
    if dictionary.is_fitted():
        assert dictionary.transform(X[:3]).shape == (3, dictionary.n_features)
    else:
        with pytest.raises(NotFittedError, match="call fit"):
            dictionary.transform(X)
        assert issubclass(NotFittedError, ValueError)
    assert dictionary.fit(X) is dictionary


def test_bad_states_are_refused(make) -> None:
    dictionary = make().fit(X)
    with pytest.raises(DataError, match=r"shape \(n, 5\).*reshape\(1, -1\)"):
        dictionary.transform(X[0])
    bad = X[:4].copy()
    bad[2, 3] = np.nan
    with pytest.raises(DataError, match="column 'v' row 2"):
        dictionary.transform(bad)


def test_one_state_lift_equals_the_batch_lift(make) -> None:
    """``transform_one`` (floats and ``math`` for the expression dictionaries) gives each row of
    ``transform`` to rounding, and refuses what ``transform`` refuses."""
    dictionary = make().fit(X)
    batch = dictionary.transform(X)
    one = np.array([dictionary.transform_one(row) for row in X])
    np.testing.assert_allclose(one, batch, rtol=1e-13, atol=1e-13)
    with pytest.raises(DataError, match="column 'v' row 0"):
        dictionary.transform_one(np.array([0.0, 0.0, 0.0, np.inf, 0.0]))
    with pytest.raises(DataError, match=r"shape \(n, 5\)"):
        dictionary.transform_one(np.zeros(4))


# Each dictionary's own features.


def test_lie_features_are_the_derived_expressions() -> None:
    dictionary = make_dictionary("lie")
    assert dictionary.feature_names[5:] == [
        "cos(theta)",
        "sin(theta)",
        "tan(delta)/L",
        "1/(L*cos(delta)**2)",
        "sin(theta)/(L*cos(delta)**2)",
        "cos(theta)/(L*cos(delta)**2)",
        "v*cos(theta)",
        "v*sin(theta)",
        "v*tan(delta)/L",
    ]
    rows = X[::40]
    expected = evaluate_names(dictionary.feature_names[5:], rows, L=vehicle.WHEELBASE_M)
    np.testing.assert_allclose(dictionary.transform(rows)[:, 5:], expected, rtol=1e-13)
    other = make_dictionary("lie", wheelbase=0.3)
    np.testing.assert_allclose(other.transform(rows)[:, 7], np.tan(rows[:, 4]) / 0.3, rtol=1e-14)


def test_lie_paper_is_eq_17_with_the_guard() -> None:
    dictionary = make_dictionary("lie-paper")
    c2 = "Max(eps, cos(theta)**2)"
    assert dictionary.feature_names[5:] == [
        "v*cos(theta)",
        "v*sin(theta)",
        "tan(delta)/L",
        f"1/(L*{c2})",
        f"sin(theta)/(L*{c2})",
        f"-cos(theta)/(L*{c2})",
    ]
    rows = X[::40]
    expected = evaluate_names(dictionary.feature_names[5:], rows, L=vehicle.WHEELBASE_M, eps=0.01)
    np.testing.assert_allclose(dictionary.transform(rows)[:, 5:], expected, rtol=1e-13)
    z = dictionary.transform(X)
    wheelbase = vehicle.WHEELBASE_M
    # Away from the guard (|cos theta| > 0.1) the features are the printed ones.
    c = np.cos(X[:, 2])
    away = np.abs(c) > 0.1
    printed = np.column_stack([1 / (wheelbase * c**2), np.sin(X[:, 2]) / (wheelbase * c**2), -1 / (wheelbase * c)])
    np.testing.assert_allclose(z[away, 8:], printed[away], rtol=1e-12)
    # At theta = pi/2 + k pi the printed features are infinite; the guarded ones stay within the bounds.
    at = np.isclose(np.abs(c), 0, atol=1e-12)
    assert at.sum() == 26
    np.testing.assert_allclose(z[at, 8], 1 / (wheelbase * 0.01), rtol=1e-12)
    assert np.abs(z[:, 8:10]).max() <= 1 / (wheelbase * 0.01) * (1 + 1e-12)
    assert np.abs(z[:, 10]).max() <= 1 / (wheelbase * math.sqrt(0.01)) * (1 + 1e-12)
    looser = make_dictionary("lie-paper", eps=0.1).transform(X)
    assert np.abs(looser[:, 8]).max() == pytest.approx(1 / (wheelbase * 0.1))


def test_dubins_features() -> None:
    dictionary = make_dictionary("dubins")
    x, y, theta, v, _ = X.T
    c, s = np.cos(theta), np.sin(theta)
    expected = np.column_stack([np.ones(len(X)), c, s, v * c, v * s, y * c, x * c, y * s, x * s])
    np.testing.assert_allclose(dictionary.transform(X)[:, 5:], expected, rtol=1e-15)
    assert dictionary.feature_names[5:] == [
        "1",
        "cos(theta)",
        "sin(theta)",
        "v*cos(theta)",
        "v*sin(theta)",
        "y*cos(theta)",
        "x*cos(theta)",
        "y*sin(theta)",
        "x*sin(theta)",
    ]


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_poly_has_every_monomial_up_to_degree(degree: int) -> None:
    dictionary = make_dictionary("poly", degree=degree)
    assert dictionary.n_features == math.comb(5 + degree, degree)
    rows = X[::60]
    np.testing.assert_allclose(dictionary.transform(rows), evaluate_names(dictionary.feature_names, rows), rtol=1e-13)
    without = make_dictionary("poly", degree=degree, include_bias=False)
    assert without.feature_names == [n for n in dictionary.feature_names if n != "1"]


def test_rbf_centres_standardization_and_thin_plate_values() -> None:
    dictionary = make_dictionary("rbf", n_centers=6, seed=3).fit(X)
    np.testing.assert_allclose(dictionary.mean_, X.mean(axis=0))
    np.testing.assert_allclose(dictionary.scale_, X.std(axis=0))
    centres = dictionary.centers_ * dictionary.scale_ + dictionary.mean_
    nearest = [np.flatnonzero(np.isclose(X, c, rtol=0, atol=1e-12).all(axis=1)) for c in centres]
    assert all(len(k) == 1 for k in nearest)  # every centre is a state of the data
    z = dictionary.transform(X)
    for k, index in enumerate(nearest):
        assert abs(z[index[0], 5 + k]) < 1e-9  # phi(0) = 0 at its own centre
    for row in (0, 17, 250):  # reference: the obvious loop
        standardized = (X[row] - dictionary.mean_) / dictionary.scale_
        for k, c in enumerate(dictionary.centers_):
            r = np.linalg.norm(standardized - c)
            assert z[row, 5 + k] == pytest.approx(r**2 * np.log(r) if r > 0 else 0.0, rel=1e-9, abs=1e-12)
    other = make_dictionary("rbf", n_centers=6, seed=4).fit(X)
    assert not np.array_equal(other.centers_, dictionary.centers_)
    with pytest.raises(DataError, match="'n_centers' is 6 but X has only 3 distinct states"):
        make_dictionary("rbf", n_centers=6).fit(np.repeat(X[:3], 4, axis=0))


# Composition.


def test_sum_keeps_the_state_once_then_each_parts_new_features() -> None:
    lie, dubins = make_dictionary("lie"), make_dictionary("dubins")
    total = lie + dubins
    new = [n for n in dubins.feature_names[5:] if n not in lie.feature_names]
    assert new == ["1", "y*cos(theta)", "x*cos(theta)", "y*sin(theta)", "x*sin(theta)"]
    assert total.feature_names == lie.feature_names + new
    z, zl, zd = total.transform(X), lie.transform(X), dubins.transform(X)
    np.testing.assert_array_equal(z[:, : lie.n_features], zl)
    columns = [dubins.feature_names.index(n) for n in new]
    np.testing.assert_array_equal(z[:, lie.n_features :], zd[:, columns])
    poly = make_dictionary("poly")
    assert ((lie + dubins) + poly).feature_names == (lie + (dubins + poly)).feature_names
    assert (lie + lie).feature_names == lie.feature_names


def test_sum_refuses_conflicting_parts() -> None:
    with pytest.raises(ConfigError, match="two 'poly' dictionaries with different settings"):
        make_dictionary("poly", degree=2) + make_dictionary("poly", degree=3)
    with pytest.raises(ConfigError, match="different 'wheelbase'"):
        make_dictionary("lie") + make_dictionary("lie-paper", wheelbase=0.2)
    with pytest.raises(TypeError):
        make_dictionary("lie") + 1


def test_sum_needs_fit_if_a_part_does() -> None:
    total = make_dictionary("dubins") + make_dictionary("rbf", n_centers=4)
    with pytest.raises(NotFittedError):
        total.transform(X)
    assert total.fit(X).is_fitted() and total.parts[1].is_fitted()


# The registry, parameters and saved forms.


def test_make_dictionary_refuses_unknown_names_and_parameters() -> None:
    with pytest.raises(ConfigError, match="unknown lifting dictionary 'koopman'") as error:
        make_dictionary("koopman")
    assert all(name in str(error.value) for name in DICTIONARIES)
    with pytest.raises(ConfigError, match="unknown key 'centres'; valid keys: n_centers, seed"):
        make_dictionary("rbf", centres=3)
    for name, params, field in [
        ("poly", {"degree": 0}, "degree"),
        ("poly", {"degree": 2.5}, "degree"),
        ("rbf", {"n_centers": 0}, "n_centers"),
        ("rbf", {"seed": -1}, "seed"),
        ("lie-paper", {"eps": 0.0}, "eps"),
        ("lie", {"wheelbase": -0.1}, "wheelbase"),
    ]:
        with pytest.raises(ConfigError, match=f"'{field}'"):
            make_dictionary(name, **params)
    assert make_dictionary("poly", degree="3", include_bias="false").n_features == math.comb(8, 3) - 1  # CLI strings


def test_describe_lists_every_dictionary_with_its_defaults() -> None:
    described = {d["name"]: d for d in describe_dictionaries()}
    assert list(described) == list(DICTIONARIES)
    assert described["rbf"]["parameters"] == {
        "n_centers": {"type": "int", "default": 20},
        "seed": {"type": "int", "default": 0},
    }
    assert described["lie-paper"]["parameters"]["eps"] == {"type": "float", "default": 0.01}
    assert described["rbf"]["needs_fit"] and not described["lie"]["needs_fit"]
    for name, entry in described.items():
        assert entry["n_features"] == make_dictionary(name).n_features == len(entry["feature_names"])
    json.dumps(described)


def test_saved_dictionaries_that_do_not_fit_are_refused() -> None:
    saved = make_dictionary("rbf", n_centers=3).fit(X).to_dict()
    with pytest.raises(DataError, match="unknown lifting dictionary 'nope'"):
        dictionary_from_dict({**saved, "name": "nope"})
    with pytest.raises(DataError, match=r"learned 'centers_' must be finite, shape \(3, 5\)"):
        dictionary_from_dict({**saved, "learned": {**saved["learned"], "centers_": saved["learned"]["centers_"][:2]}})
    with pytest.raises(DataError, match="feature names differ"):
        dictionary_from_dict({**make_dictionary("lie").to_dict(), "feature_names": ["x"]})
    with pytest.raises(DataError, match="learns nothing"):
        dictionary_from_dict({"name": "lie", "params": {}, "learned": {"mean_": [0.0]}})
    unfitted = dictionary_from_dict(make_dictionary("rbf").to_dict())
    assert not unfitted.is_fitted()


def test_equal_expression_dictionaries_share_one_compilation() -> None:
    """Two instances with equal settings (a study loading each of its models' ``lie`` dictionary) reuse one
    derivation and compilation; another dictionary or another wheelbase gets its own, with its own features."""
    first, again = make_dictionary("lie"), dictionary_from_dict(make_dictionary("lie").to_dict())
    assert first is not again and first._compiled[1] is again._compiled[1]
    other_car = make_dictionary("lie", wheelbase=0.33)
    tower = make_dictionary("lie-tower")
    assert other_car._compiled[1] is not first._compiled[1] and tower._compiled[1] is not first._compiled[1]
    assert tower.feature_names != first.feature_names
    x = np.array([[0.1, -0.2, 0.3, 0.4, 0.05]])
    assert not np.allclose(other_car.transform(x), first.transform(x))


# Wrappers: composed names (BASE+WRAPPER...), their lift, their saved forms.

LIE = make_dictionary("lie")


def lateral_states(seed: int = 1) -> np.ndarray:
    """``X`` with a yaw rate and a lateral velocity appended: the states a lateral lift takes, shape ``(n, 7)``."""
    rng = np.random.default_rng(seed)
    return np.column_stack([X, rng.uniform(-2, 2, len(X)), rng.uniform(-0.3, 0.3, len(X))])


def test_a_composed_name_wraps_the_base_in_one_order_whatever_order_it_is_written_in() -> None:
    lie = make_dictionary("lie", wheelbase=0.3)
    both = make_dictionary("lie+no-raw-theta+lateral", wheelbase=0.3)
    assert both == WithLateral(WithoutRawTheta(lie)) == make_dictionary("lie+lateral+no-raw-theta", wheelbase=0.3)
    assert both.name == "lie+no-raw-theta+lateral" and make_dictionary("lie+lateral") == WithLateral(LIE)
    assert both.feature_names == [n for n in lie.feature_names if n != "theta"] + list(LATERAL_FEATURES)
    assert both.n_features == len(both.feature_names) == lie.n_features - 1 + 4
    assert dictionary_parameters("lie+lateral") == ("wheelbase",) and dictionary_parameters("dubins+lateral") == ()


def test_the_wrapped_lift_is_the_bases_without_theta_and_with_the_lateral_features() -> None:
    """Reference equivalence: the composed lift equals the base's lift with column 2 deleted and omega, vy,
    vy cos(theta), vy sin(theta) appended, by rows and one state at a time."""
    states = lateral_states()
    theta, omega, vy = states[:, 2], states[:, 5], states[:, 6]
    by_hand = np.column_stack(
        [np.delete(LIE.transform(X), 2, axis=1), omega, vy, vy * np.cos(theta), vy * np.sin(theta)]
    )
    both = make_dictionary("lie+no-raw-theta+lateral")
    np.testing.assert_array_equal(both.transform(states), by_hand)
    one = np.array([both.transform_one(row) for row in states])
    np.testing.assert_allclose(one, by_hand, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(make_dictionary("lie+no-raw-theta").transform(X), np.delete(LIE.transform(X), 2, 1))


def test_a_wrapper_fits_its_base_in_place_and_round_trips_through_json_and_pickle() -> None:
    states = lateral_states()
    wrapped = make_dictionary("rbf+lateral", n_centers=5)
    assert wrapped.fit(states) is wrapped and wrapped.base.is_fitted()  # fitted on the first five columns
    np.testing.assert_array_equal(wrapped.base.transform(X), make_dictionary("rbf", n_centers=5).fit(X).transform(X))
    for dictionary in (wrapped, make_dictionary("lie+no-raw-theta+lateral")):
        saved = json.loads(json.dumps(dictionary.to_dict()))
        assert saved["name"] == dictionary.name and saved["feature_names"] == dictionary.feature_names
        rebuilt = dictionary_from_dict(saved)
        assert rebuilt.to_dict() == saved
        np.testing.assert_array_equal(rebuilt.transform(states), dictionary.transform(states))
        np.testing.assert_array_equal(
            pickle.loads(pickle.dumps(dictionary)).transform(states), rebuilt.transform(states)
        )
        np.testing.assert_array_equal(copy.deepcopy(dictionary).transform(states), rebuilt.transform(states))


def test_bad_composed_names_are_refused_in_one_line_naming_the_valid_parts() -> None:
    for name, message in [
        ("lie+sincos", "lifting 'lie\\+sincos': unknown wrapper 'sincos'; valid wrappers: no-raw-theta, lateral"),
        ("lie+poly", "unknown wrapper 'poly'.*a sum of dictionaries, a \\+ b, is built in Python"),
        ("lie+lateral+lateral", "the wrapper 'lateral' is given twice"),
        ("lie+", "unknown wrapper ''"),
        ("fourier+lateral", "unknown lifting dictionary 'fourier'; valid dictionaries: identity, lie"),
        ("identity+no-raw-theta", "no-raw-theta: dictionary 'identity' must have the state first and cos\\(theta\\)"),
    ]:
        with pytest.raises(ConfigError, match=message) as error:
            make_dictionary(name)
        assert "\n" not in str(error.value)
    assert list(WRAPPERS) == ["no-raw-theta", "lateral"]


def test_saved_wrappers_that_do_not_fit_are_refused() -> None:
    saved = make_dictionary("lie+lateral").to_dict()
    with pytest.raises(DataError, match="'wraps' holds 'dubins', expected 'lie'"):
        dictionary_from_dict({**saved, "wraps": make_dictionary("dubins").to_dict()})
    with pytest.raises(DataError, match="needs a known part"):
        dictionary_from_dict({key: value for key, value in saved.items() if key != "wraps"})
    with pytest.raises(DataError, match="feature names differ"):
        dictionary_from_dict({**saved, "feature_names": ["x"]})
    with pytest.raises(DataError, match="must have the state first and cos"):
        dictionary_from_dict({**saved, "name": "identity+no-raw-theta", "wraps": make_dictionary("identity").to_dict()})


def test_describe_lists_every_wrapper_with_what_it_makes_of_lie() -> None:
    described = {w["name"]: w for w in describe_wrappers()}
    assert list(described) == list(WRAPPERS)
    assert described["no-raw-theta"]["example"] == "lie+no-raw-theta" and described["no-raw-theta"]["n_features"] == 13
    assert described["lateral"]["feature_names"][-4:] == list(LATERAL_FEATURES)
    assert described["lateral"]["n_features"] == 18 and "omega, vy" in described["lateral"]["summary"]
    json.dumps(described)

"""EDMDc: recovery of a known linear (A, B), reference equivalence with DMDc, chunked = one-shot, no pair
across runs, ridge cross-validation, the model file and its documented errors, batch = loop prediction.

The lifting dictionaries are local stand-ins with the interface of ``testbed.lifting`` (``fit``,
``transform``, ``feature_names``, ``n_features``, ``to_dict``; the first 5 features are the state).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from testbed.data.dataset import Dataset
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError, DataError, InputError, NotFittedError
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.inputs import INPUT_NAMES, input_names, lift_inputs
from testbed.koopman.lifting.base import STATE_NAMES
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import STATE_COLUMNS, lift_state, prediction_windows, snapshot_pairs

DT = 1.0 / 30.0


class Identity:
    """psi(x) = x (plain DMDc)."""

    n_features = 5
    feature_names: ClassVar[list[str]] = list(STATE_NAMES)

    def fit(self, x: np.ndarray) -> Identity:
        return self

    def transform(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=float)

    def to_dict(self) -> dict[str, Any]:
        return {"name": "identity"}


class Quadratic:
    """psi(x) = [x, 1, all products x_i x_j (i <= j)]: 21 features."""

    pairs: ClassVar[list[tuple[int, int]]] = [(i, j) for i in range(5) for j in range(i, 5)]
    n_features = 5 + 1 + len(pairs)
    feature_names: ClassVar[list[str]] = [*STATE_NAMES, "1", *(f"{STATE_NAMES[i]}*{STATE_NAMES[j]}" for i, j in pairs)]

    def fit(self, x: np.ndarray) -> Quadratic:
        return self

    def transform(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return np.column_stack([x, np.ones(len(x)), *(x[:, i] * x[:, j] for i, j in self.pairs)])

    def to_dict(self) -> dict[str, Any]:
        return {"name": "quadratic"}


class Mixed:
    """psi(x) = M x with a fixed invertible M: does not start with the state, so C comes from eq. 10."""

    n_features = 5
    feature_names: ClassVar[list[str]] = [f"m{k}" for k in range(5)]
    matrix = np.eye(5) + 0.5 * np.triu(np.ones((5, 5)), 1)

    def fit(self, x: np.ndarray) -> Mixed:
        return self

    def transform(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=float) @ self.matrix.T

    def to_dict(self) -> dict[str, Any]:
        return {"name": "mixed"}


def factory(d: dict[str, Any]) -> Any:
    """A ``dictionary_from_dict`` for the stand-ins."""
    return {"identity": Identity, "quadratic": Quadratic, "mixed": Mixed}[d["name"]]()


def stable_system(seed: int = 0, radius: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(5, 5))
    a *= radius / np.max(np.abs(np.linalg.eigvals(a)))
    return a, rng.normal(size=(5, 2))


def linear_runs(
    a: np.ndarray, b: np.ndarray, *, n_runs: int = 4, steps: int = 60, seed: int = 1, noise: float = 0.0, **options
) -> list[Trajectory]:
    """Runs of x+ = A x + B u from random states under random inputs, x stored in ``STATE_COLUMNS``.

    ``offset`` shifts the initial state of run k by ``k * offset``; ``noise`` is added to the logged states.
    """
    rng = np.random.default_rng(seed)
    runs = []
    for k in range(n_runs):
        u = rng.normal(size=(steps, 2))
        x = np.empty((steps, 5))
        x[0] = rng.normal(size=5) + k * options.get("offset", 0.0)
        for i in range(steps - 1):
            x[i + 1] = a @ x[i] + b @ u[i]
        states = np.zeros((steps, 6))
        states[:, list(STATE_COLUMNS)] = x + noise * rng.normal(size=x.shape)
        runs.append(Trajectory(np.arange(steps) * DT, states, u, {"run_id": f"run{k}", "maneuver": "random"}))
    return runs


def test_lift_state_selects_x_y_theta_v_delta() -> None:
    states = np.arange(12.0).reshape(2, 6)
    np.testing.assert_array_equal(lift_state(states), states[:, [0, 1, 2, 3, 5]])
    np.testing.assert_array_equal(lift_state(states[0]), states[0, [0, 1, 2, 3, 5]])
    with pytest.raises(InputError, match="shape"):
        lift_state(np.zeros((3, 5)))


def test_lift_one_is_lift_of_one_row() -> None:
    a, b = stable_system()
    runs = linear_runs(a, b)
    states = lift_state(runs[0].states[:20])
    for dictionary in (make_dictionary("lie-tower"), Identity()):  # with and without a transform_one
        model = KoopmanEDMDc(dictionary, EDMDSettings(ridge=1e-6)).fit(runs)
        one = np.array([model.lift_one(x) for x in states])
        np.testing.assert_allclose(one, model.lift(states), rtol=1e-13, atol=1e-13)
    with pytest.raises(InputError, match=r"lift_one: x must have shape \(5,\)"):
        model.lift_one(states[:2])
    with pytest.raises(NotFittedError):
        KoopmanEDMDc(Identity()).lift_one(states[0])


@pytest.mark.parametrize("chunk_size", [None, 7, 10_000])
def test_recovers_a_known_linear_system(chunk_size: int | None) -> None:
    a, b = stable_system()
    model = KoopmanEDMDc(Identity(), EDMDSettings(ridge=0.0, chunk_size=chunk_size or 10**9)).fit(linear_runs(a, b))
    np.testing.assert_allclose(model.A_, a, atol=1e-8)
    np.testing.assert_allclose(model.B_, b, atol=1e-8)
    np.testing.assert_array_equal(model.C_, np.eye(5))
    assert model.spectral_radius() == pytest.approx(0.95, abs=1e-8)
    assert model.train_runs_ == ["run0", "run1", "run2", "run3"]
    assert model.fit_metrics_["n_samples"] == 4 * 59
    assert model.dt_ == pytest.approx(DT)


def test_recovers_a_linear_system_inside_a_larger_dictionary() -> None:
    a, b = stable_system()
    model = KoopmanEDMDc(Quadratic(), EDMDSettings(ridge=0.0)).fit(linear_runs(a, b, n_runs=6))
    np.testing.assert_allclose(model.A_[:5, :5], a, atol=1e-8)
    np.testing.assert_allclose(model.A_[:5, 5:], 0.0, atol=1e-8)
    np.testing.assert_allclose(model.B_[:5], b, atol=1e-8)
    np.testing.assert_array_equal(model.C_, np.eye(5, Quadratic.n_features))


def test_identity_dictionary_equals_dmdc_by_lstsq() -> None:
    """Reference: [A B] = lstsq([X U], X+) on all pairs stacked run by run, independently of edmd.py."""
    a, b = stable_system(3)
    runs = linear_runs(a, b, n_runs=5, steps=40, noise=0.05, seed=4)
    rows, targets = [], []
    for run in runs:
        x = run.states[:, [0, 1, 2, 3, 5]]
        rows.append(np.hstack([x[:-1], run.inputs[:-1]]))
        targets.append(x[1:])
    w = np.linalg.lstsq(np.vstack(rows), np.vstack(targets), rcond=None)[0].T
    model = KoopmanEDMDc(Identity(), EDMDSettings(ridge=0.0, chunk_size=13)).fit(runs)
    np.testing.assert_allclose(model.A_, w[:, :5], rtol=0, atol=1e-10)
    np.testing.assert_allclose(model.B_, w[:, 5:], rtol=0, atol=1e-10)


@pytest.mark.parametrize("ridge", [0.0, 1e-3])
def test_chunked_fit_equals_one_shot_fit(ridge: float) -> None:
    a, b = stable_system(5)
    runs = linear_runs(a, b, n_runs=6, steps=50, noise=0.1, seed=6)
    one_shot = KoopmanEDMDc(Quadratic(), EDMDSettings(ridge=ridge, chunk_size=10**9)).fit(runs)
    chunked = KoopmanEDMDc(Quadratic(), EDMDSettings(ridge=ridge, chunk_size=7)).fit(iter(runs))  # a one-shot iterator
    for name in ("A_", "B_", "z_scale_", "u_scale_"):
        reference = getattr(one_shot, name)
        np.testing.assert_allclose(getattr(chunked, name), reference, rtol=0, atol=1e-10 * np.abs(reference).max())


def test_no_pair_crosses_a_run_boundary() -> None:
    """Run k starts 1e4 * k away: one pair across a boundary would spoil the exact recovery."""
    a, b = stable_system(7)
    runs = linear_runs(a, b, n_runs=3, steps=30, offset=1e4)
    for chunk_size in (None, 4, 29):
        pairs = list(snapshot_pairs(runs, chunk_size=chunk_size))
        assert sum(len(p.x) for p in pairs) == 3 * 29
        for p in pairs:
            np.testing.assert_allclose(p.x_next, p.x @ a.T + p.u @ b.T, rtol=1e-12, atol=1e-8)
            assert chunk_size is None or len(p.x) <= chunk_size
    model = KoopmanEDMDc(Identity(), EDMDSettings(chunk_size=11)).fit(runs)
    np.testing.assert_allclose(model.A_, a, atol=1e-8)
    np.testing.assert_allclose(model.B_, b, atol=1e-8)


def test_snapshot_pairs_reject_bad_runs() -> None:
    a, b = stable_system()
    run = linear_runs(a, b, n_runs=1)[0]
    bad = Trajectory(run.t, run.states.copy(), run.inputs, {"run_id": "bad"})
    bad.states[5, 2] = np.nan
    with pytest.raises(DataError, match=r"run 'bad': non-finite states at row 5"):
        list(snapshot_pairs([run, bad]))
    slow = Trajectory(run.t * 2, run.states, run.inputs, {"run_id": "slow"})
    with pytest.raises(DataError, match="sample period"):
        list(snapshot_pairs([run, slow]))
    with pytest.raises(DataError, match="expected a Trajectory"):
        list(snapshot_pairs([run.states]))


def test_eq10_output_matrix_when_the_dictionary_does_not_start_with_the_state() -> None:
    a, b = stable_system(8)
    runs = linear_runs(a, b)
    model = KoopmanEDMDc(Mixed()).fit(runs)
    assert not model.fit_metrics_["c_is_selection"]
    np.testing.assert_allclose(model.C_, np.linalg.inv(Mixed.matrix), atol=1e-10)
    x0, u = lift_state(runs[0].states[0]), runs[0].inputs[:20]
    np.testing.assert_allclose(model.predict(x0, u), lift_state(runs[0].states[:21]), atol=1e-8)


def test_predict_batch_equals_looping_predict() -> None:
    a, b = stable_system(9)
    runs = linear_runs(a, b, n_runs=3, steps=80, noise=0.05)
    model = KoopmanEDMDc(Quadratic(), EDMDSettings(ridge=1e-4)).fit(runs)
    windows = prediction_windows(runs, horizon=15, stride=7)
    assert windows.u.shape == (len(windows.x0), 15, 2) and windows.truth.shape == (len(windows.x0), 16, 5)
    np.testing.assert_array_equal(windows.truth[:, 0], windows.x0)
    batch = model.predict_batch(windows.x0, windows.u)
    loop = np.stack([model.predict(x0, u) for x0, u in zip(windows.x0, windows.u, strict=True)])
    np.testing.assert_allclose(batch, loop, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(batch[:, 0], windows.x0)  # C selects the state exactly
    with pytest.raises(InputError, match="shape"):
        model.predict(windows.x0, windows.u[0])


def test_use_before_fit_raises() -> None:
    model = KoopmanEDMDc(Identity())
    for call in (
        lambda: model.predict(np.zeros(5), np.zeros((3, 2))),
        lambda: model.predict_batch(np.zeros((1, 5)), np.zeros((1, 3, 2))),
        model.spectral_radius,
        lambda: model.save("never.npz"),
    ):
        with pytest.raises(NotFittedError, match="not fitted"):
            call()
    assert not Path("never.npz").exists()


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"ridge": -1.0}, "ridge"),
        ({"ridge": "loo"}, "ridge"),
        ({"ridge_grid": ()}, "ridge_grid"),
        ({"cv_folds": 1}, "cv_folds"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"cv_columns": (5,)}, "cv_columns"),
    ],
)
def test_bad_settings_name_the_setting(options: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        EDMDSettings(**options)


def cv_model(runs: list[Trajectory], seed: int = 0) -> KoopmanEDMDc:
    return KoopmanEDMDc(Quadratic(), EDMDSettings(ridge="cv", cv_folds=4, cv_horizon=10, cv_stride=5, seed=seed)).fit(
        runs
    )


def test_ridge_cv_picks_more_regularization_on_noisy_data() -> None:
    """88 pairs for 23 regressors per feature: on noisy states the quadratic terms overfit unless shrunk."""
    a, b = stable_system(10, radius=0.9)
    clean = cv_model(linear_runs(a, b, n_runs=8, steps=12, seed=11))
    noisy = cv_model(linear_runs(a, b, n_runs=8, steps=12, seed=11, noise=1.0))
    assert clean.ridge_ <= 1e-6 and min(clean.cv_.scores) < 1e-6
    assert noisy.ridge_ >= 1e-3
    assert clean.cv_.ridge == clean.ridge_ and len(clean.cv_.scores) == len(clean.settings.ridge_grid)
    assert len(clean.cv_.fold_scores) == 4
    assert noisy.fit_metrics_["cv"]["ridge"] == noisy.ridge_


def test_ridge_cv_is_deterministic_for_a_seed() -> None:
    a, b = stable_system(12, radius=0.9)
    runs = linear_runs(a, b, n_runs=8, steps=40, seed=13, noise=0.2)
    first, second = cv_model(runs, seed=3), cv_model(Dataset(tuple(runs)), seed=3)
    assert first.cv_ == second.cv_
    np.testing.assert_array_equal(first.A_, second.A_)
    table = first.cv_.to_pandas()
    assert list(table.columns) == ["ridge", "score", "fold_0", "fold_1", "fold_2", "fold_3"]
    assert table["ridge"].tolist() == list(first.settings.ridge_grid)
    with pytest.raises(ConfigError, match="list or a Dataset"):
        cv_model(iter(runs))


def test_save_load_round_trip(tmp_path: Path) -> None:
    a, b = stable_system(14)
    runs = linear_runs(a, b, n_runs=5, steps=50, noise=0.05)
    model = KoopmanEDMDc(Quadratic(), EDMDSettings(ridge="cv", cv_folds=3, cv_horizon=10)).fit(runs)
    path = model.save(tmp_path / "model.npz")
    loaded = KoopmanEDMDc.load(path, dictionary_factory=factory)
    windows = prediction_windows(runs, horizon=20, stride=9)
    np.testing.assert_array_equal(
        loaded.predict_batch(windows.x0, windows.u), model.predict_batch(windows.x0, windows.u)
    )
    assert loaded.ridge_ == model.ridge_ and loaded.cv_ == model.cv_ and loaded.train_runs_ == model.train_runs_
    with np.load(path, allow_pickle=False) as archive:
        assert set(archive.files) == {"A", "B", "C", "z_scale", "u_scale", "meta"}
        meta = json.loads(str(archive["meta"]))
    assert meta["dictionary"] == {"name": "quadratic"} and meta["state_names"] == list(STATE_NAMES)
    assert meta["input_names"] == list(INPUT_NAMES) and meta["dt"] == pytest.approx(DT)
    assert meta["train_runs"] == [f"run{k}" for k in range(5)]


def valid_arrays(tmp_path: Path) -> dict[str, np.ndarray]:
    a, b = stable_system()
    path = KoopmanEDMDc(Identity()).fit(linear_runs(a, b)).save(tmp_path / "good.npz")
    with np.load(path, allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


def without(arrays: dict[str, np.ndarray], name: str) -> dict[str, np.ndarray]:
    return {k: v for k, v in arrays.items() if k != name}


def with_meta(arrays: dict[str, np.ndarray], change: Any) -> dict[str, np.ndarray]:
    meta = json.loads(str(arrays["meta"]))
    change(meta)
    return {**arrays, "meta": np.array(json.dumps(meta))}


MALFORMED = {
    "missing A": (lambda g: without(g, "A"), "missing array"),
    "missing meta": (lambda g: without(g, "meta"), "missing array"),
    "A not square": (lambda g: {**g, "A": np.zeros((5, 4))}, "A must be square"),
    "B rows": (lambda g: {**g, "B": np.zeros((4, 2))}, "B must have shape"),
    "C cols": (lambda g: {**g, "C": np.zeros((5, 6))}, "C must have shape"),
    "object array": (lambda g: {**g, "A": np.array([{"a": 1}], dtype=object)}, "pickled"),
    "NaN in A": (lambda g: {**g, "A": np.full((5, 5), np.nan)}, "non-finite"),
    "string A": (lambda g: {**g, "A": np.array(["x"] * 25).reshape(5, 5)}, "dtype"),
    "meta not JSON": (lambda g: {**g, "meta": np.array("{not json")}, "not valid JSON"),
    "meta a list": (lambda g: {**g, "meta": np.array("[1, 2]")}, "JSON object"),
    "meta not a string": (lambda g: {**g, "meta": np.zeros(3)}, "JSON string"),
    "meta lacks dt": (lambda g: with_meta(g, lambda m: m.pop("dt")), "lacks key.*dt"),
    "bad dt": (lambda g: with_meta(g, lambda m: m.update(dt=-1)), "'dt' must be"),
    "bad state names": (lambda g: with_meta(g, lambda m: m.update(state_names="xy")), "state_names"),
    "unknown dictionary": (
        lambda g: with_meta(g, lambda m: m.update(dictionary={"name": "nope"})),
        "cannot be rebuilt",
    ),
}


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_model_files_are_refused(tmp_path: Path, case: str) -> None:
    make, message = MALFORMED[case]
    path = tmp_path / "bad.npz"
    np.savez(path, **make(valid_arrays(tmp_path)))  # savez pickles object arrays; load must not
    with pytest.raises(DataError, match=message) as caught:
        KoopmanEDMDc.load(path, dictionary_factory=factory)
    assert str(caught.value).startswith(f"{path}: ") and "\n" not in str(caught.value)


@pytest.mark.parametrize("content", [b"", b"not a zip file at all", None])
def test_unreadable_model_files_are_refused(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "model.npz"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError) as caught:
        KoopmanEDMDc.load(path, dictionary_factory=factory)
    assert str(caught.value).startswith(f"{path}: ") and "\n" not in str(caught.value)


def test_fit_without_pairs_and_inconsistent_dictionary() -> None:
    a, b = stable_system()
    one_sample = linear_runs(a, b, n_runs=2, steps=1)
    with pytest.raises(DataError, match="no snapshot pairs"):
        KoopmanEDMDc(Identity()).fit(one_sample)

    class Liar(Identity):
        n_features = 6

    with pytest.raises(ConfigError, match="n_features is 6"):
        KoopmanEDMDc(Liar()).fit(linear_runs(a, b))


class Recorder(Identity):
    """Identity that remembers what ``fit`` was given."""

    def fit(self, x: np.ndarray) -> Recorder:
        self.fitted_on = np.array(x)
        return self


@pytest.mark.parametrize("one_shot", [False, True])
def test_dictionary_is_copied_and_fitted_on_a_bounded_sample(one_shot: bool) -> None:
    a, b = stable_system()
    runs = linear_runs(a, b, n_runs=4, steps=60)
    given = Recorder()
    model = KoopmanEDMDc(given, EDMDSettings(dictionary_samples=50)).fit(iter(runs) if one_shot else runs)
    assert not hasattr(given, "fitted_on")  # the caller's dictionary is not touched
    states = np.concatenate([lift_state(run.states) for run in runs])
    expected = states[:50] if one_shot else states[::5]  # the first states, or every k-th of all runs
    np.testing.assert_array_equal(model.dictionary_.fitted_on, expected)
    np.testing.assert_allclose(model.A_, a, atol=1e-8)


class Tangent(Identity):
    """Appends tan(theta): infinite at theta = pi/2."""

    n_features = 6
    feature_names: ClassVar[list[str]] = [*STATE_NAMES, "tan_theta"]

    def transform(self, x: np.ndarray) -> np.ndarray:
        return np.column_stack([x, np.where(np.isclose(x[:, 2], np.pi / 2), np.inf, np.tan(x[:, 2]))])


def test_non_finite_features_name_the_run() -> None:
    a, b = stable_system()
    runs = linear_runs(a, b, n_runs=2)
    runs[1].states[7, 2] = np.pi / 2
    with pytest.raises(DataError, match=r"run 'run1': dictionary 'identity' gave non-finite features"):
        KoopmanEDMDc(Tangent()).fit(runs)


def test_bilinear_inputs_recover_a_known_bilinear_system(tmp_path: Path) -> None:
    """x+ = A x + B phi(x, u) with the documented phi: recovered to 1e-8, and predictions equal the
    system's own rollout (phi re-evaluated on the predicted state at every step), also after a reload."""
    rng = np.random.default_rng(3)
    a, _ = stable_system(seed=3, radius=0.9)
    b = 0.05 * rng.normal(size=(5, 7))
    runs = []
    for k in range(5):
        u = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.5, 0.5, 50)])
        x = np.empty((50, 5))
        x[0] = rng.normal(size=5)
        for i in range(49):
            x[i + 1] = a @ x[i] + b @ lift_inputs("bilinear", x[i], u[i])
        states = np.zeros((50, 6))
        states[:, list(STATE_COLUMNS)] = x
        runs.append(Trajectory(np.arange(50) * DT, states, u, {"run_id": f"b{k}"}))
    model = KoopmanEDMDc(Identity(), EDMDSettings(ridge=0.0, inputs="bilinear", chunk_size=13)).fit(runs)
    np.testing.assert_allclose(model.A_, a, atol=1e-8)
    np.testing.assert_allclose(model.B_, b, atol=1e-8)
    truth = lift_state(runs[0].states)
    np.testing.assert_allclose(model.predict(truth[0], runs[0].inputs[:-1]), truth, atol=1e-7)
    path = model.save(tmp_path / "bilinear.npz")
    loaded = KoopmanEDMDc.load(path, dictionary_factory=factory)
    assert loaded.inputs == "bilinear" and loaded.meta()["input_names"] == list(input_names("bilinear"))
    np.testing.assert_array_equal(
        loaded.predict(truth[0], runs[0].inputs[:-1]), model.predict(truth[0], runs[0].inputs[:-1])
    )
    with pytest.raises(ConfigError, match="inputs must be one of linear, bilinear"):
        KoopmanEDMDc(Identity(), EDMDSettings(inputs="quadratic"))


def test_generic_bilinear_inputs_recover_a_known_bilinear_system(tmp_path: Path) -> None:
    """z+ = A z + B u + u_1 N_1 z + u_2 N_2 z on the identity lift: A, B, N_1, N_2 recovered to 1e-10 (one chunk
    or many), predictions equal the system's rollout, names say what each input column is, a reload is exact."""
    rng = np.random.default_rng(8)
    a, _ = stable_system(seed=8, radius=0.9)
    b, n1, n2 = 0.05 * rng.normal(size=(5, 2)), 0.02 * rng.normal(size=(5, 5)), 0.02 * rng.normal(size=(5, 5))
    runs = []
    for k in range(4):
        u = np.column_stack([rng.uniform(-1, 1, 60), rng.uniform(-0.5, 0.5, 60)])
        x = np.empty((60, 5))
        x[0] = rng.normal(size=5)
        for i in range(59):
            x[i + 1] = a @ x[i] + b @ u[i] + u[i, 0] * n1 @ x[i] + u[i, 1] * n2 @ x[i]
        states = np.zeros((60, 6))
        states[:, list(STATE_COLUMNS)] = x
        runs.append(Trajectory(np.arange(60) * DT, states, u, {"run_id": f"g{k}"}))
    for chunk in (16384, 7):
        model = KoopmanEDMDc(Identity(), EDMDSettings(ridge=0.0, inputs="generic", chunk_size=chunk)).fit(runs)
        np.testing.assert_allclose(model.A_, a, atol=1e-10)
        np.testing.assert_allclose(model.B_, np.hstack([b, n1, n2]), atol=1e-10)
    truth = lift_state(runs[0].states)
    np.testing.assert_allclose(model.predict(truth[0], runs[0].inputs[:-1]), truth, atol=1e-9)
    names = model.meta()["input_names"]
    assert names[:3] == ["tau", "delta_cmd", "tau*x"] and names[-1] == "delta_cmd*delta" and len(names) == 12
    loaded = KoopmanEDMDc.load(model.save(tmp_path / "generic.npz"), dictionary_factory=factory)
    assert loaded.inputs == "generic"
    np.testing.assert_array_equal(
        loaded.predict(truth[0], runs[0].inputs[:-1]), model.predict(truth[0], runs[0].inputs[:-1])
    )


def test_a_lift_without_raw_theta_sees_theta_and_theta_plus_a_turn_alike(tmp_path: Path) -> None:
    """``lie+no-raw-theta`` drops the heading column: the lift has cos and sin only, so theta and theta + 2 pi lift and
    predict alike (with the raw heading they do not); it survives a reload; it needs cos and sin features."""
    rng = np.random.default_rng(4)
    runs = []
    for k in range(4):
        t = np.arange(80) * DT
        theta = 0.3 * k + 0.8 * t
        states = np.column_stack(
            [np.cos(theta), np.sin(theta), theta, np.full_like(t, 0.2), 0 * t, np.full_like(t, 0.1)]
        )
        runs.append(Trajectory(t, states, rng.uniform(0, 1, (80, 2)), {"run_id": f"c{k}"}))
    model = KoopmanEDMDc(make_dictionary("lie+no-raw-theta"), EDMDSettings(ridge=1e-6)).fit(runs)
    assert "theta" not in model.feature_names_ and {"cos(theta)", "sin(theta)"} <= set(model.feature_names_)
    x = np.array([0.1, 0.2, 0.5, 0.2, 0.1])
    turned = x + np.array([0, 0, 2 * np.pi, 0, 0])
    np.testing.assert_allclose(model.lift(x[None]), model.lift(turned[None]), atol=1e-12)
    np.testing.assert_allclose(model.lift_one(x), model.lift(x[None])[0], atol=1e-12)
    u = np.full((10, 2), 0.5)
    np.testing.assert_allclose(model.predict(x, u)[:, :2], model.predict(turned, u)[:, :2], atol=1e-10)
    raw = KoopmanEDMDc(make_dictionary("lie"), EDMDSettings(ridge=1e-6)).fit(runs)
    assert not np.allclose(raw.predict(x, u)[:, :2], raw.predict(turned, u)[:, :2], atol=1e-6)
    loaded = KoopmanEDMDc.load(model.save(tmp_path / "sincos.npz"))
    assert loaded.raw_theta is False and loaded.feature_names_ == model.feature_names_
    np.testing.assert_array_equal(loaded.predict(x, u), model.predict(x, u))
    with pytest.raises(ConfigError, match="cos\\(theta\\), sin\\(theta\\)"):
        make_dictionary("identity+no-raw-theta")
    with pytest.raises(ConfigError, match="'lie\\+no-raw-theta' has no raw theta; it needs inputs 'linear' or"):
        KoopmanEDMDc(make_dictionary("lie+no-raw-theta"), EDMDSettings(inputs="bilinear"))

"""Shared fixtures for the test suite: the plant, the CLI's exit-2 check, and what the end-to-end tests share, made
once per session in a temporary folder: the quick campaign, a model fitted on it, the quick reproduction.

The campaign and the model are read-only to the tests that share them: a test that changes either fails at the end
of the session, naming the files it changed. A test that needs to change a campaign makes its own. Under
pytest-xdist the workers share them too (the first to need one makes it); the quick reproduction, which tests
change and put back, is each worker's own."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shutil
import signal
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from testbed import EDMDSettings, MujocoPlant, load_dataset
from testbed.cli.main import main
from testbed.koopman.fit import fit_model
from tests.support.cli import run_json

# A shell starts a background job (``make test &``, ``nohup``) with SIGINT ignored, and every child inherits
# that; the tests that stop a subprocess with SIGINT need it to arrive, so this process takes it back (a
# signal handler, unlike an ignored signal, is reset to the default in a child).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

FIXTURE_TUNE_BUDGET = 2
"""Tuning trials per controller of the shared quick reproduction (``quick_reproduction``)."""


@pytest.fixture(scope="module")
def nigel() -> MujocoPlant:
    """The default MuJoCo plant (reset it before use)."""
    return MujocoPlant()


ExitTwo = Callable[..., str]


@pytest.fixture
def exits_2(capsys: pytest.CaptureFixture[str]) -> ExitTwo:
    """``exits_2(argv, *needles, cwd=None)``: run ``testbed ARGV`` (in this process, in folder ``cwd``) and check
    that it exits with status 2 and one line on stderr that holds every needle, with nothing on stdout; returns
    that line. An uncaught exception (what would be a traceback) fails the test."""

    def check(argv: list[str], *needles: str, cwd: Path | None = None) -> str:
        capsys.readouterr()
        with contextlib.chdir(cwd) if cwd is not None else contextlib.nullcontext():
            try:
                status = main([str(a) for a in argv])
            except SystemExit as exit:  # argparse's usage errors
                status = exit.code
        out, err = capsys.readouterr()
        assert status == 2, f"exit status {status}; stderr: {err}"
        assert len(err.strip().splitlines()) == 1, err
        for needle in needles:
            assert needle in err, err
        assert out == "", out
        return err.strip()

    return check


@pytest.fixture(scope="session")
def quick_reproduction(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``testbed reproduce --quick --tune-budget 2`` (the ``ideal`` profile, one seed, every method, each controller
    tuned with 2 trials: the given settings and one drawn), run once per test session; tests that change it put it
    back."""
    out = tmp_path_factory.mktemp("reproduce") / "quick"
    run_json(["reproduce", "--quick", "--tune-budget", str(FIXTURE_TUNE_BUDGET), "--out", out])
    return out


def _fingerprint(folder: Path) -> dict[str, str]:
    """SHA-256 of every file under ``folder``, by path relative to it."""
    return {
        str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


@contextlib.contextmanager
def _read_only(fixture: str, folder: Path) -> Iterator[Path]:
    """``folder`` (what the session fixture ``fixture`` made), checked unchanged when the session ends (file
    permissions would not stop root)."""
    before = _fingerprint(folder)
    yield folder
    after = _fingerprint(folder)
    changed = sorted(name for name in before.keys() | after.keys() if before.get(name) != after.get(name))
    assert not changed, f"a test changed {fixture} (read-only to the tests): {', '.join(changed)} in {folder}"


def _made_once(tmp_path_factory: pytest.TempPathFactory, name: str, make: Callable[[Path], object]) -> Path:
    """The folder ``name`` that ``make(folder)`` fills, made once per test run: in the session's temporary folder,
    or under pytest-xdist in the one its workers share, by the first worker that needs it while the others wait."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        folder = tmp_path_factory.mktemp(name, numbered=False)
        make(folder)
        return folder
    shared = tmp_path_factory.getbasetemp().parent
    folder, done = shared / name, shared / f"{name}.done"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            make(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def quick_campaign(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """``testbed campaign quick`` (the built-in quick campaign, ``ideal``), run once per test run; read-only."""
    folder = _made_once(tmp_path_factory, "quick_campaign", lambda f: run_json(["campaign", "quick", "--out", f / "q"]))
    out = folder / "q"
    with _read_only("quick_campaign", out):
        yield out


def _fit_quick_model(campaign: Path, folder: Path) -> None:
    chosen = load_dataset(campaign).split(test_fraction=0.2, seed=0)
    split = {"description": chosen.description, "test": list(chosen.test.run_ids)}
    fit_model(chosen.train, "lie", EDMDSettings(ridge="cv", inputs="bilinear"), split=split).save(
        folder / "koopman.npz"
    )


@pytest.fixture(scope="session")
def quick_model(quick_campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """``koopman.npz``: a ``lie`` model with bilinear inputs and ridge by cross-validation, fitted on the training
    split of the quick campaign (``test_fraction=0.2, seed=0``), once per test run; read-only."""
    folder = _made_once(tmp_path_factory, "quick_model", lambda out: _fit_quick_model(quick_campaign, out))
    with _read_only("quick_model", folder):
        yield folder / "koopman.npz"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The modules that hold integration tests run first (each module's tests in their order): the long work starts
    at once, and pytest-xdist's workers (``--dist loadscope``: a module to one worker) end on short modules."""
    heavy = {item.nodeid.split("::")[0] for item in items if item.get_closest_marker("integration")}
    items.sort(key=lambda item: item.nodeid.split("::")[0] not in heavy)

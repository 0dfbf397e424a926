"""Shared fixtures and helpers for the test suite."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable
from pathlib import Path

import pytest

from testbed import MujocoPlant
from testbed.cli.main import main
from tests.support.cli import run_json

# A shell starts a background job (``make test &``, ``nohup``) with SIGINT ignored, and every child inherits
# that; the tests that stop a subprocess with SIGINT need it to arrive, so this process takes it back (a
# signal handler, unlike an ignored signal, is reset to the default in a child).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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
    """``testbed reproduce --quick`` (the ``ideal`` profile, one seed, every method), run once per test session;
    tests that change it put it back."""
    out = tmp_path_factory.mktemp("reproduce") / "quick"
    run_json(["reproduce", "--quick", "--out", out])
    return out

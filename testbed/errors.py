"""The testbed's exceptions. Each subclasses a built-in, so callers may catch either.

Messages name the argument or field, say what was expected and what was got, and what to do.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value (plant variant, CLI option, campaign spec) is invalid."""


class InputError(ValueError):
    """A control input or input file is invalid (NaN, infinite, wrong shape or columns)."""


class DataError(ValueError):
    """A dataset or model file is malformed (missing column, NaN, bad shape, bad schema)."""


class PhysicsDivergenceError(RuntimeError):
    """The simulation diverged (non-finite state or a MuJoCo instability warning)."""


class SolverError(RuntimeError):
    """An optimization solver failed where the caller asked for failures to raise."""


class NotFittedError(ValueError, AttributeError):
    """An estimator (lifting dictionary, Koopman model) is used before ``fit`` or ``load``, as in scikit-learn."""


class FolderLockedError(ConfigError):
    """An output folder is held by another live process (``testbed.locks.FolderLock``)."""


class Interrupted(BaseException):
    """The command was stopped by a signal (SIGINT: exit 130, SIGTERM: exit 143); ``progress`` says what was
    finished. A ``BaseException``, like ``KeyboardInterrupt``, so that ``except Exception`` lets it through."""

    def __init__(self, signal_name: str, status: int, progress: str = "") -> None:
        super().__init__(f"interrupted by {signal_name}" + (f": {progress}" if progress else ""))
        self.signal_name, self.status, self.progress = signal_name, status, progress


SIMULATION_FAILURES = (PhysicsDivergenceError, InputError)
"""What ends one simulated run (a campaign's, an open-loop replay's) as failed rather than the command: the plant
diverged or refused an input. (A tracking run also fails on its solver: ``testbed.tracking.run``.)"""


def first_line(error: BaseException) -> str:
    """The first line of an exception's message (its type's name if it has none), for one-line reports."""
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__

"""Start-up: ``testbed --help`` and a subcommand's ``--help`` import none of the heavy libraries (the subcommands
import what they use when they run), the names the help lists are their home tables', and Gymnasium still finds
the environment after ``import testbed``."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from testbed.cli.names import CONTROLLER_SUMMARIES, MANEUVER_NAMES, METHOD_KEYS, MOSTLY

HEAVY = (
    "sympy",
    "numba",
    "rerun",
    "matplotlib",
    "distributed",
    "osqp",
    "gymnasium",
    "scipy",
    "mujoco",
    "pandas",
    "optuna",
    "sqlalchemy",
)
"""Libraries that take from a tenth of a second to seconds to import."""

_HELP = """
import contextlib, io, json, sys
from testbed.cli.main import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main(sys.argv[1:])
    except SystemExit as stop:
        code = stop.code
print(json.dumps({"code": code, "printed": len(out.getvalue()), "modules": sorted(sys.modules)}))
"""


@pytest.mark.parametrize(
    "argv", [["--help"], ["simulate", "--help"], ["track", "--help"], ["fidelity", "--help"], ["tune", "--help"]]
)
def test_help_imports_none_of_the_heavy_libraries(argv: list[str]) -> None:
    done = subprocess.run([sys.executable, "-c", _HELP, *argv], capture_output=True, text=True, check=True)
    seen = json.loads(done.stdout)
    assert seen["code"] == 0 and seen["printed"] > 200
    loaded = {name.split(".")[0] for name in seen["modules"]}
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))
    assert not [m for m in seen["modules"] if m.startswith("testbed.cli.commands")], "imported when one runs"


def test_import_testbed_loads_no_optimizer() -> None:
    script = "import json, sys, testbed; print(json.dumps(sorted(sys.modules)))"
    loaded = {
        name.split(".")[0]
        for name in json.loads(subprocess.run([sys.executable, "-c", script], capture_output=True, check=True).stdout)
    }
    assert "testbed" in loaded and not loaded & {"optuna", "sqlalchemy", "alembic"}, sorted(loaded)


def test_the_names_the_help_lists_are_their_tables() -> None:
    from testbed.control.closed_loop import MOSTLY as FALLBACKS
    from testbed.control.registry import REGISTRY
    from testbed.driving.maneuvers import MANEUVERS
    from testbed.studies.table2 import METHOD

    assert MANEUVER_NAMES == tuple(MANEUVERS)
    assert CONTROLLER_SUMMARIES == {name: entry.summary for name, entry in REGISTRY.items()}
    assert METHOD_KEYS == tuple(METHOD)
    assert MOSTLY == FALLBACKS


def test_gymnasium_finds_the_environment_whichever_is_imported_first() -> None:
    for first, second in (("testbed", "gymnasium"), ("gymnasium", "testbed")):
        script = f"import {first}, {second}, sys; print(gymnasium.spec('testbed/Nigel-v0').entry_point)"
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
        assert done.stdout.strip() == "testbed.envs.gym:NigelEnv", (first, done.stderr)


NOT_USED = {
    "dataset": {"sympy", "numba", "rerun", "matplotlib", "distributed", "osqp", "gymnasium", "mujoco"},
    "import_logs": {"sympy", "numba", "rerun", "matplotlib", "distributed", "osqp", "gymnasium", "mujoco"},
    "lifting": {"numba", "rerun", "matplotlib", "distributed", "osqp", "gymnasium", "mujoco", "pandas"},
    "fit": {"numba", "rerun", "matplotlib", "distributed", "osqp", "gymnasium", "mujoco"},
    "split": {"sympy", "numba", "rerun", "matplotlib", "distributed", "osqp", "gymnasium", "mujoco"},
    "predict": {"distributed", "osqp", "gymnasium", "mujoco"},
    "evaluate": {"numba", "rerun", "distributed", "osqp", "gymnasium", "mujoco"},
    "simulate": {"sympy", "rerun", "matplotlib", "distributed", "osqp", "gymnasium"},
    "calibrate": {"sympy", "rerun", "matplotlib", "distributed", "osqp", "gymnasium"},
    "campaign": {"sympy", "rerun", "distributed", "osqp", "gymnasium"},
    "track": {"matplotlib", "distributed", "gymnasium"},
    "reproduce": {"distributed", "gymnasium"},
    "regime": {"distributed", "gymnasium"},
    "fidelity": {"distributed", "gymnasium"},
    "tune": {"matplotlib", "distributed", "gymnasium", "optuna", "sqlalchemy"},
}
"""For each subcommand's module, heavy libraries it does not use (Dask only with ``campaign --scheduler``, Rerun
only with ``--rrd`` where recording is optional, sympy only for the Lie-bracket dictionaries, Optuna only once
``tune`` runs)."""


def test_each_subcommand_imports_only_what_it_uses() -> None:
    from testbed.cli.main import build_parser

    chosen = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    handlers = {parser.get_default("handler") for parser in chosen.values()}
    assert handlers == set(NOT_USED), "every subcommand has a row"
    script = "import importlib, json, sys; importlib.import_module(sys.argv[1]); print(json.dumps(sorted(sys.modules)))"
    for handler, unused in NOT_USED.items():
        argv = [sys.executable, "-c", script, f"testbed.cli.commands.{handler}"]
        loaded = {
            name.split(".")[0] for name in json.loads(subprocess.run(argv, capture_output=True, check=True).stdout)
        }
        assert not loaded & unused, (handler, sorted(loaded & unused))

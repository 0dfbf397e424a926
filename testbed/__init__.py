"""testbed: a MuJoCo physics testbed for data-driven control of small Ackermann-steered cars.

The whole flow in one namespace: a plant (``make_plant``), maneuvers driven on it (``simulate``,
``run_campaign``), the logged runs (``load_dataset``), a Koopman model fitted on them (``fit_model``, or
``KoopmanEDMDc`` with a dictionary from ``make_dictionary`` and ``EDMDSettings``), and controllers tracking
held-out runs on a plant (``KoopmanLMPC``, ``BicycleNMPC``, ``run_closed_loop``). Each name lives in its stage's
subpackage (``testbed.car``, ``plants``, ``data``, ``driving``, ``koopman``, ``control``, ``outputs``, ``studies``).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import os
import sys
from typing import Any

# dm_control's import picks an OpenGL backend and fails on a machine without a display unless
# MUJOCO_GL is set. The physics needs none, so it defaults to none (a user's setting wins); the Gymnasium
# environment's rgb_array frames are then its top-down drawing, and MuJoCo's renderer with MUJOCO_GL=egl
# (testbed.envs.render).
os.environ.setdefault("MUJOCO_GL", "disabled")

from testbed._version import __version__

_HOMES = {
    "BicycleNMPC": "testbed.control.nmpc",
    "ConfigError": "testbed.errors",
    "DataError": "testbed.errors",
    "InputError": "testbed.errors",
    "PhysicsDivergenceError": "testbed.errors",
    "SolverError": "testbed.errors",
    "BicycleSettings": "testbed.plants.kinematic",
    "CampaignSpec": "testbed.driving.spec",
    "ClosedLoopResult": "testbed.control.closed_loop",
    "Dataset": "testbed.data.dataset",
    "KinematicBicyclePlant": "testbed.plants.kinematic",
    "KoopmanEDMDc": "testbed.koopman.edmd",
    "EDMDSettings": "testbed.koopman.settings",
    "fit_model": "testbed.koopman.fit",
    "KoopmanLMPC": "testbed.control.lmpc",
    "LMPCSettings": "testbed.control.lmpc_settings",
    "MANEUVERS": "testbed.driving.maneuvers",
    "Maneuver": "testbed.driving.maneuvers",
    "MujocoPlant": "testbed.plants.mujoco",
    "NMPCSettings": "testbed.control.nmpc",
    "NigelVariant": "testbed.car.variant",
    "PLANT_TYPES": "testbed.plants.registry",
    "PRESETS": "testbed.plants.registry",
    "Plant": "testbed.plants.base",
    "State": "testbed.plants.base",
    "Trajectory": "testbed.data.trajectory",
    "identify_bicycle": "testbed.identify.kinematic",
    "load_dataset": "testbed.data.dataset",
    "load_model": "testbed.car.variant",
    "load_spec": "testbed.driving.spec",
    "make_controller": "testbed.control.registry",
    "make_dictionary": "testbed.koopman.lifting.registry",
    "make_maneuver": "testbed.driving.maneuvers",
    "make_plant": "testbed.plants.registry",
    "run_campaign": "testbed.driving.campaign",
    "run_closed_loop": "testbed.control.closed_loop",
    "simulate": "testbed.driving.simulate",
    "split": "testbed.data.dataset",
    "track": "testbed.tracking.run",
    "run_job": "testbed.tracking.run",
    "TrackingJob": "testbed.tracking.job",
    "VehicleSpec": "testbed.car.spec",
    "load_vehicle": "testbed.car.spec",
    "import_logs": "testbed.data.importer",
    "log_fidelity": "testbed.studies.sim_to_real",
    "calibrate_to_logs": "testbed.identify.calibrate_logs",
}
"""Where each name of the whole-flow API lives; it is imported from there on first use."""


def __getattr__(name: str) -> Any:
    """Import a name of the API from its home on first use, so that ``import testbed`` (and every worker process
    that unpickles one stage's function) loads only the stages it uses."""
    if name not in _HOMES:
        raise AttributeError(f"module 'testbed' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOMES[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


__all__ = [
    "MANEUVERS",
    "PLANT_TYPES",
    "PRESETS",
    "BicycleNMPC",
    "BicycleSettings",
    "CampaignSpec",
    "ClosedLoopResult",
    "ConfigError",
    "DataError",
    "Dataset",
    "EDMDSettings",
    "InputError",
    "KinematicBicyclePlant",
    "KoopmanEDMDc",
    "KoopmanLMPC",
    "LMPCSettings",
    "Maneuver",
    "MujocoPlant",
    "NMPCSettings",
    "NigelVariant",
    "PhysicsDivergenceError",
    "Plant",
    "SolverError",
    "State",
    "Trajectory",
    "VehicleSpec",
    "__version__",
    "calibrate_to_logs",
    "fit_model",
    "identify_bicycle",
    "import_logs",
    "load_dataset",
    "load_model",
    "load_spec",
    "load_vehicle",
    "log_fidelity",
    "make_controller",
    "make_dictionary",
    "make_maneuver",
    "make_plant",
    "run_campaign",
    "run_closed_loop",
    "simulate",
    "split",
    "track",
]


# Gymnasium environments by id: gymnasium.make("testbed/Nigel-v0", realism="paper") after ``import testbed``. The id is
# registered when Gymnasium is imported (now, if it already is), so that ``import testbed`` (and ``testbed --help``)
# does not import Gymnasium for a user who never makes an environment.
class _RegisterWithGymnasium(importlib.abc.MetaPathFinder):
    """Finds nothing itself: when ``gymnasium`` is about to be imported, it wraps the module's loader so that the
    testbed's environment id is registered as soon as the module has run (``testbed.envs.registration``)."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.loader is not None:
            run = spec.loader.exec_module

            def exec_module(module: Any) -> None:
                run(module)
                importlib.import_module("testbed.envs.registration").register()

            spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


if "gymnasium" in sys.modules:
    importlib.import_module("testbed.envs.registration").register()
elif not any(isinstance(finder, _RegisterWithGymnasium) for finder in sys.meta_path):
    sys.meta_path.insert(0, _RegisterWithGymnasium())

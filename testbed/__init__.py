"""testbed: a MuJoCo physics testbed for data-driven control of small Ackermann-steered cars.

The whole flow in one namespace: a plant (``make_plant``), maneuvers driven on it (``simulate``,
``run_campaign``), the logged runs (``load_dataset``), a Koopman model fitted on them (``KoopmanEDMDc``
with a dictionary from ``make_dictionary``), and controllers tracking held-out runs on a plant
(``KoopmanLMPC``, ``BicycleNMPC``, ``run_closed_loop``). Each name lives in its stage's subpackage
(``testbed.car``, ``plants``, ``data``, ``driving``, ``koopman``, ``control``, ``outputs``, ``studies``).
"""

from __future__ import annotations

import os

# dm_control's import picks an OpenGL backend and fails on a machine without a display unless
# MUJOCO_GL is set; the testbed never renders, so it defaults to none (a user's setting wins).
os.environ.setdefault("MUJOCO_GL", "disabled")

from testbed._version import __version__
from testbed.car.variant import NigelVariant, load_model
from testbed.control.closed_loop import ClosedLoopResult, run_closed_loop
from testbed.control.lmpc import KoopmanLMPC, LMPCSettings
from testbed.control.nmpc import BicycleNMPC, NMPCSettings
from testbed.control.registry import make_controller, track
from testbed.data.dataset import Dataset, load_dataset, split
from testbed.data.trajectory import Trajectory
from testbed.driving.campaign import run_campaign
from testbed.driving.maneuvers import MANEUVERS, Maneuver, make_maneuver
from testbed.driving.simulate import simulate
from testbed.driving.spec import CampaignSpec, load_spec
from testbed.errors import (
    ConfigError,
    DataError,
    InputError,
    PhysicsDivergenceError,
    SolverError,
)
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import make_dictionary
from testbed.plants.base import Plant, State
from testbed.plants.kinematic import BicycleSettings, KinematicBicyclePlant, identify_bicycle
from testbed.plants.mujoco import MujocoPlant
from testbed.plants.registry import PLANT_TYPES, PRESETS, make_plant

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
    "__version__",
    "identify_bicycle",
    "load_dataset",
    "load_model",
    "load_spec",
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

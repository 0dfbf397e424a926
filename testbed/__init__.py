"""testbed: a MuJoCo physics testbed for data-driven control of small Ackermann-steered cars."""

from __future__ import annotations

import os

__version__ = "0.1.0"

# dm_control's import picks an OpenGL backend and fails on a machine without a display unless
# MUJOCO_GL is set; the testbed never renders, so it defaults to none (a user's setting wins).
os.environ.setdefault("MUJOCO_GL", "disabled")

from testbed.analytic import BicycleSettings, KinematicBicyclePlant
from testbed.campaign import CampaignSpec, load_spec, run_campaign
from testbed.dataset import Dataset, load_dataset, split
from testbed.errors import (
    ConfigError,
    DataError,
    InputError,
    PhysicsDivergenceError,
    SolverError,
)
from testbed.maneuvers import MANEUVERS, Maneuver, make_maneuver
from testbed.model import NigelVariant, load_model
from testbed.plant import MujocoPlant, Plant, State, make_plant, plant_types
from testbed.simulate import simulate
from testbed.trajectory import Trajectory

__all__ = [
    "MANEUVERS",
    "BicycleSettings",
    "CampaignSpec",
    "ConfigError",
    "DataError",
    "Dataset",
    "InputError",
    "KinematicBicyclePlant",
    "Maneuver",
    "MujocoPlant",
    "NigelVariant",
    "PhysicsDivergenceError",
    "Plant",
    "SolverError",
    "State",
    "Trajectory",
    "__version__",
    "load_dataset",
    "load_model",
    "load_spec",
    "make_maneuver",
    "make_plant",
    "plant_types",
    "run_campaign",
    "simulate",
    "split",
]

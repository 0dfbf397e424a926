"""One tracking experiment as data: ``TrackingJob`` (what to run, where its files go) and its key.

A job names a controller of ``testbed.control.registry.REGISTRY`` (the replay baseline included), its settings,
the Koopman model file and its SHA-256 (for the Koopman controllers), the identified bicycles (for the NMPCs),
the reference, the plant and its settings, the vehicle, the realism profile and seed, the start offset and the
fallback threshold. Its key (``TrackingJob.key``) is ``testbed.store.result_key("tracking", ...)`` of exactly
that data: nothing is constructed to compute it, and only the identified models the controller reads are in it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.control.closed_loop import MOSTLY, check_offset, check_share
from testbed.control.registry import entry_of
from testbed.data.trajectory import Trajectory
from testbed.errors import ConfigError
from testbed.files import json_ready
from testbed.plants.dynamic import DynamicBicycleSettings
from testbed.plants.kinematic import BicycleSettings
from testbed.plants.registry import parse_settings
from testbed.realism.profile import RealismProfile
from testbed.store import file_sha256, result_key


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class TrackingJob:
    """One tracking run.

    Attributes:
        controller: its registry name (``testbed.control.registry.REGISTRY``; ``replay`` for the baseline).
        reference: the run to follow.
        settings: the controller's settings (its entry's settings type; None: the defaults, or the replay).
        model_path: the Koopman model's ``.npz`` (the Koopman controllers only). model_sha256: its SHA-256
            (computed from the file when None).
        bicycle: the kinematic-bicycle NMPC's identified bicycle (None: the published table).
        car: the dynamic-bicycle NMPC's identified model (None: Nigel's figures with linear tires).
        plant: the registered plant driven. plant_settings: its settings over the preset (``K=V`` values).
        vehicle: the car the plant and the controller's input bounds are built for.
        realism: the profile between plant and controller. seed: its draws' seed.
        start_offset: (forward, leftward, heading) off the reference's first pose, [m, m, rad].
        max_fallback_share: the run failed if more of its steps fell back.
        path: the run's ``.parquet``; its ``.json`` (written last: a finished run) and ``.rrd`` go beside it.
            None: nothing is written (``testbed.tracking.track``).
        record: also write the ``.rrd`` recording.
        label: extra fields of the run's JSON (a study's row, say); not part of the key.
    """

    controller: str
    reference: Trajectory
    settings: Any = None
    model_path: str | None = None
    model_sha256: str | None = None
    bicycle: BicycleSettings | None = None
    car: DynamicBicycleSettings | None = None
    plant: str = "nigel"
    plant_settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    vehicle: VehicleSpec = NIGEL
    realism: RealismProfile = dataclasses.field(default_factory=RealismProfile)
    seed: int = 0
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_fallback_share: float = MOSTLY
    path: str | None = None
    record: bool = False
    label: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        entry = entry_of(self.controller)
        if entry.model_inputs is not None and self.model_path is None:
            raise ConfigError(f"--controller {self.controller} needs --model MODEL.npz")
        if not isinstance(self.vehicle, VehicleSpec):
            raise ConfigError(f"TrackingJob: vehicle must be a VehicleSpec, got {type(self.vehicle).__name__}")
        check_share(self.max_fallback_share)
        check_offset(self.start_offset)
        if self.model_path is not None and self.model_sha256 is None:
            object.__setattr__(self, "model_sha256", file_sha256(Path(self.model_path)))
        if self.record and self.path is None:
            raise ConfigError("TrackingJob: a recording needs a path to write it beside")

    @property
    def name(self) -> str:
        """The run's name: its file stem, else ``<controller>-<reference run id>``."""
        return Path(self.path).stem if self.path else f"{self.controller}-{self.reference.run_id}"

    def resolved_plant_settings(self) -> dict[str, Any]:
        """The plant's full settings (``plant_settings`` over its preset, for ``vehicle``), JSON-ready.

        Raises:
            ConfigError: an unknown plant or setting.
        """
        return json_ready(dataclasses.asdict(parse_settings(self.plant, dict(self.plant_settings), self.vehicle)))

    def how(self) -> dict[str, Any]:
        """What the run's result is computed from, as JSON (the reference's samples apart): the key's data."""
        entry = entry_of(self.controller)
        how: dict[str, Any] = {
            "controller": self.controller,
            "settings": None if self.settings is None else json_ready(dataclasses.asdict(self.settings)),
            "model_sha256": self.model_sha256,
            "plant": self.plant,
            "plant_settings": self.resolved_plant_settings(),
            "vehicle": self.vehicle.to_dict(),
            "max_fallback_share": float(self.max_fallback_share),
        }
        for used in entry.uses:
            value = getattr(self, used)
            how[used] = None if value is None else json_ready(dataclasses.asdict(value))
        if not self.realism.is_ideal:
            how |= {"realism": self.realism.to_dict(), "seed": int(self.seed)}
        if any(self.start_offset):
            how["start_offset"] = [float(v) for v in self.start_offset]
        return how

    def key(self) -> str:
        """``testbed.store.result_key("tracking", how(), reference samples)``: a stored run with another key is
        tracked again."""
        reference = self.reference
        return result_key("tracking", self.how(), reference.t, reference.states, reference.inputs)

    def identity(self) -> dict[str, Any]:
        """The fields that say what the run was, for its JSON and its Parquet metadata."""
        return {
            "name": self.name,
            "controller": self.controller,
            "reference": self.reference.run_id,
            "maneuver": self.reference.meta.get("maneuver", "unknown"),
            "plant": self.plant,
            "plant_set": dict(self.plant_settings),
            "plant_settings": self.resolved_plant_settings(),
            "vehicle": self.vehicle.name,
            "model_path": self.model_path,
            "model_sha256": self.model_sha256,
            **self.label,
        }

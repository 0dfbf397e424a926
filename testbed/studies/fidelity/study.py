"""Plant fidelity (docs/design.md §1): the same inputs and the same controllers on plants of different fidelity.

Open loop (``testbed.studies.fidelity.open_loop``): each held-out run's inputs replayed on every plant (the
replays stored in ``OUT/open_loop`` and reused while the run file, the plant and the package version match).
Closed loop (``closed_loop``): Koopman models identified on each plant, and the bicycle NMPC, track the same
references on every plant. ``run_fidelity`` runs both and writes the report (``report``):
``OUT/fidelity.json``, ``OUT/fidelity.md`` (tables and a summary computed from the numbers), the figures and
the overlay recordings.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from testbed.control.registry import controller_settings
from testbed.data.dataset import load_dataset
from testbed.data.splits import check_split
from testbed.driving.campaign import process_pool, run_campaign
from testbed.driving.spec import load_spec
from testbed.errors import ConfigError
from testbed.plants.registry import PRESETS
from testbed.realism.profile import RealismProfile
from testbed.studies.fidelity.closed_loop import (
    CLOSED_LOOP_PLANTS,
    QUICK_CLOSED_LOOP_PLANTS,
    campaign_progress,
    closed_loop_study,
)
from testbed.studies.fidelity.open_loop import DEFAULT_PLANTS, open_loop_study
from testbed.studies.fidelity.report import write_report


@dataclasses.dataclass(frozen=True, kw_only=True)
class FidelitySettings:
    """What ``run_fidelity`` does.

    Attributes:
        out: output folder.
        quick: the small ``quick`` campaign on every plant, fewer plants, one reference per maneuver (the tests).
        plants: the closed-loop plants (the matrix's columns and the plants models are fit on); None: the
            default set, ``CLOSED_LOOP_PLANTS`` (quick: ``QUICK_CLOSED_LOOP_PLANTS``).
        references_per_maneuver: held-out nigel runs tracked per maneuver (quick: 1).
        seed: seed of the splits and of the ridge cross-validation.
        split: how the held-out runs are chosen, ``"condition"`` (whole throttle levels) or ``"run"``.
        workers: worker processes for campaign runs, tracking runs and the analytic plants' replays; threads for
            the MuJoCo plants' replays (``mujoco.rollout``).
        controller_set: ``--controller-set`` pairs for the controllers (``koopman`` and ``bicycle``).
        realism: the profile every campaign run and tracking run is driven under.
    """

    out: Path = Path("runs/fidelity")
    quick: bool = False
    plants: tuple[str, ...] | None = None
    references_per_maneuver: int = 3
    seed: int = 0
    split: str = "condition"
    workers: int = 2
    controller_set: Mapping[str, str] = dataclasses.field(default_factory=dict)
    realism: RealismProfile = dataclasses.field(default_factory=RealismProfile)

    def __post_init__(self) -> None:
        object.__setattr__(self, "controller_set", dict(self.controller_set))
        controller_settings(self.controller_set, ("koopman", "bicycle"))
        check_split(self.split, 0.2, self.seed)
        if self.plants is not None:
            if not self.plants or len(set(self.plants)) != len(self.plants):
                raise ConfigError(f"'plants' must be distinct plant names, at least one, got {list(self.plants)}")
            for plant in self.plants:
                if plant not in PRESETS:
                    raise ConfigError(f"'plants': unknown plant {plant!r}; valid plants: {', '.join(PRESETS)}")
        for name in ("references_per_maneuver", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name!r} must be an integer >= 1, got {value!r}")

    def open_loop_plants(self) -> tuple[str, ...]:
        """The plants of the open-loop comparison (the reference plant first)."""
        quick = (*DEFAULT_PLANTS[:5], "kinematic-bicycle", "dynamic-bicycle")  # nigel, nigel-contact, mu, dt1ms
        return quick if self.quick else DEFAULT_PLANTS

    def closed_loop_plants(self) -> tuple[str, ...]:
        """The plants of the closed-loop matrix."""
        return self.plants or (QUICK_CLOSED_LOOP_PLANTS if self.quick else CLOSED_LOOP_PLANTS)


REFERENCE_PLANT = "nigel"


def run_fidelity(settings: FidelitySettings, *, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) both halves and write the report; returns the contents of ``OUT/fidelity.json``
    (``open_loop``, ``closed_loop``, ``summary``) and ``outputs`` (name -> path).

    Raises:
        ConfigError: a folder under ``out`` holds another campaign.
        RuntimeError: the reference plant's campaign had failed runs.
    """
    start = time.perf_counter()

    def say(message: str) -> None:
        if progress:
            progress(message if not message.startswith("[") else f"{message} (at {time.perf_counter() - start:.0f} s)")

    out = Path(settings.out)
    campaign = "quick" if settings.quick else "table1"
    plants = settings.open_loop_plants()
    with process_pool(settings.workers) as pool:
        say(f"[1/4] campaign {campaign} on {REFERENCE_PLANT} -> {out / 'campaign'}")
        spec = load_spec(campaign).with_realism(None if settings.realism.is_ideal else settings.realism)
        result = run_campaign(spec, out / "campaign", executor=pool, progress=campaign_progress(say))
        if result.failed:
            raise RuntimeError(f"campaign {campaign}: {result.failed} runs failed; see {out / 'campaign'}")
        _, test = load_dataset(out / "campaign").split(test_fraction=0.2, seed=settings.seed, by=settings.split)
        say(f"[2/4] open loop: {len(test)} held-out runs replayed on {len(plants)} plants")
        table, paths = open_loop_study(
            test,
            plants=plants,
            reference_plant=REFERENCE_PLANT,
            threads=settings.workers,
            executor=pool,
            cache=out / "open_loop",
            progress=say,
        )
        closed_plants = settings.closed_loop_plants()
        say(f"[3/4] closed loop on {', '.join(closed_plants)}")
        study = closed_loop_study(
            out / "campaign",
            out / "closed_loop",
            campaign=campaign,
            plants=closed_plants,
            reference_plant=REFERENCE_PLANT,
            references_per_maneuver=1 if settings.quick else settings.references_per_maneuver,
            seed=settings.seed,
            split=settings.split,
            controller_set=settings.controller_set,
            realism=settings.realism,
            executor=pool,
            progress=say,
        )
    say(f"[4/4] tables, figures and recordings -> {out}")
    return write_report(out, table, paths, test, study)

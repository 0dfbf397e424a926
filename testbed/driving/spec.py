"""Campaign specs: a TOML document expanded into runs, validated before anything runs.

A spec names a plant and variant, a root seed and groups of maneuvers with parameter grids::

    name = "demo"
    root_seed = 7
    plant = "nigel"                 # optional, default nigel
    vehicle = "f1tenth"             # optional, default nigel: a built-in vehicle or a vehicle spec file
    [variant]                       # optional plant settings
    mu = 0.4
    [[maneuvers]]
    maneuver = "skidpad"
    grid = { tau = [0.2, 0.6], delta = [0.1047, 0.5236], direction = ["ccw", "cw"] }
    params = { }                    # optional fixed parameters
    duration_s = "auto"             # or seconds; auto: the maneuver's own default
    repeats = 1                     # runs per grid point (different seeds)
    realism = "paper"               # optional: a profile name or file, or an inline [realism] table

A top-level ``variants`` table of arrays (``variants = { mu = [1.0, 0.4] }``) repeats every run once per point
of that grid of plant settings (applied over ``[variant]``), its id suffixed with the point (``_mu0.4``).

Each run's seed derives from the root seed and its run id. The built-in specs are in
``testbed/driving/campaigns`` (``builtin_names``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from testbed.car.spec import VehicleSpec, load_vehicle
from testbed.car.vehicle import NIGEL
from testbed.driving.maneuvers import MANEUVERS, make_maneuver
from testbed.driving.simulate import check_steps
from testbed.errors import ConfigError, InputError
from testbed.plants.registry import parse_settings
from testbed.realism.profile import RealismProfile, load_profile

BUILTIN_DIR = Path(__file__).resolve().parent / "campaigns"
"""Folder of the built-in campaign specs (``<name>.toml``)."""
_TOP_KEYS = {"name", "root_seed", "plant", "vehicle", "variant", "variants", "maneuvers", "realism"}
_GROUP_KEYS = {"maneuver", "grid", "params", "duration_s", "repeats"}


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: what to drive, for how long, with which seed; ``variant``: the plant settings of
    its point of the spec's ``variants`` grid (over the spec's ``variant``), empty without one."""

    run_id: str
    maneuver: str
    params: dict[str, Any]
    seed: int
    duration_s: float
    variant: dict[str, Any] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The run, JSON-ready; ``variant`` only where it is set (the runs of older specs read as they did)."""
        data = dataclasses.asdict(self)
        if not self.variant:
            del data["variant"]
        return data


@dataclasses.dataclass(frozen=True, kw_only=True)
class CampaignSpec:
    """A validated campaign: plant, variant, root seed, the realism profile and the expanded runs.

    Attributes:
        realism: the profile every run is driven under; None is ``ideal`` (and leaves the spec as it was
            written before profiles existed, so that older campaign directories resume).
    """

    name: str
    root_seed: int
    plant: str
    variant: dict[str, Any]
    maneuvers: tuple[dict[str, Any], ...]
    runs: tuple[RunSpec, ...]
    realism: RealismProfile | None = None
    variants: dict[str, list[Any]] = dataclasses.field(default_factory=dict)
    vehicle: VehicleSpec = NIGEL

    def to_dict(self) -> dict[str, Any]:
        """The spec as written (plant, variant, groups, the profile unless ``ideal``), JSON-ready; runs are
        listed in the manifest."""
        data: dict[str, Any] = {
            "name": self.name,
            "root_seed": self.root_seed,
            "plant": self.plant,
            "variant": self.variant,
            "maneuvers": list(self.maneuvers),
        }
        if self.variants:
            data["variants"] = self.variants
        if self.vehicle != NIGEL:  # Nigel's campaigns read as they did before vehicles were data
            data["vehicle"] = self.vehicle.to_dict()
        if self.realism is not None and not self.realism.is_ideal:
            data["realism"] = self.realism.to_dict()
        return data

    def with_realism(self, profile: RealismProfile | None) -> CampaignSpec:
        """The same campaign under ``profile`` (None keeps the spec's own).

        Raises:
            ConfigError: a run of more control steps than a run may have at the profile's fastest rate.
        """
        if profile is None:
            return self
        if profile.timing.rate_hz_range is not None:
            for run in self.runs:
                check_steps(run.duration_s, 1.0 / profile.timing.rate_hz_range[1], what=f"run {run.run_id!r}")
        return dataclasses.replace(self, realism=profile)

    def with_vehicle(self, vehicle: str | Path | VehicleSpec | None) -> CampaignSpec:
        """The same campaign on ``vehicle`` (a name, a spec file or a spec; None keeps the spec's own), its plant
        settings checked for it.

        Raises:
            ConfigError: unknown vehicle, or settings the vehicle's plant refuses.
        """
        if vehicle is None:
            return self
        car = load_vehicle(vehicle)
        parse_settings(self.plant, self.variant, car)
        return dataclasses.replace(self, vehicle=car)


def derive_seed(root_seed: int, run_id: str) -> int:
    """A run's seed from the root seed and its id (stable across processes and machines), < 2**63."""
    state = np.random.SeedSequence(entropy=root_seed, spawn_key=tuple(run_id.encode())).generate_state(2)
    return int((int(state[0]) << 31) ^ int(state[1]))


def builtin_names() -> list[str]:
    """Names of the built-in campaign specs."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def load_spec(source: str | Path) -> CampaignSpec:
    """A campaign spec from a TOML file or a built-in name (``builtin_names()``).

    A built-in's name is the built-in, whatever the working folder holds (a folder ``quick`` does not hide the
    built-in ``quick``); a file of that name is read when given as a path (``./quick``).

    Raises:
        ConfigError: a one-line message naming the file, the entry and the field that is wrong; a ``source`` that
            is a directory, no file and no built-in, or a file that cannot be read.
    """
    text_source = str(source)
    path = Path(text_source)
    builtins = builtin_names()
    if text_source in builtins:
        path = BUILTIN_DIR / f"{text_source}.toml"
    elif path.is_dir():
        raise ConfigError(
            f"campaign {text_source!r}: a directory, not a campaign file; built-in campaigns: {', '.join(builtins)}"
        )
    elif not path.exists():
        raise ConfigError(
            f"campaign {text_source!r}: no such file, and not a built-in campaign ({', '.join(builtins)})"
        )
    elif not path.is_file():
        raise ConfigError(f"campaign {text_source!r}: not a regular file")
    try:
        document = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"campaign file {path}: invalid TOML: {error}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"campaign file {path}: not a text file") from None
    except OSError as error:
        raise ConfigError(f"campaign file {path}: cannot read it ({error.strerror or error})") from None
    try:
        return parse_spec(document, default_name=path.stem)
    except ConfigError as error:
        raise ConfigError(f"campaign file {path}: {error}") from None


def parse_spec(document: Mapping[str, Any], *, default_name: str = "campaign") -> CampaignSpec:
    """Validate a campaign document (the parsed TOML) and expand its runs.

    Raises:
        ConfigError: unknown key, wrong type, out-of-range value, unknown maneuver, duplicate run, a run of more
            control steps than a run may have (``testbed.driving.simulate.check_steps``, at the plant's fastest
            rate: the variants' and the realism profile's).
    """
    unknown = set(document) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"unknown key {sorted(unknown)[0]!r}; valid keys: {', '.join(sorted(_TOP_KEYS))}")
    name = document.get("name", default_name)
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_." for c in name):
        raise ConfigError(f"'name' must be a non-empty string of letters, digits, '-', '_', '.', got {name!r}")
    root_seed = document.get("root_seed", 0)
    if not isinstance(root_seed, int) or isinstance(root_seed, bool) or root_seed < 0:
        raise ConfigError(f"'root_seed' must be an integer >= 0, got {root_seed!r}")
    plant = document.get("plant", "nigel")
    if not isinstance(plant, str):
        raise ConfigError(f"'plant' must be a string, got {plant!r}")
    vehicle = document.get("vehicle", "nigel")
    if not isinstance(vehicle, str):
        raise ConfigError(f"'vehicle' must be a vehicle name or spec file, got {vehicle!r}")
    car = load_vehicle(vehicle)
    variant = document.get("variant", {})
    if not isinstance(variant, dict):
        raise ConfigError(f"'variant' must be a table of plant settings, got {variant!r}")
    parse_settings(plant, variant, car)
    variants = document.get("variants", {})
    if not isinstance(variants, dict) or not all(isinstance(v, list) and v for v in variants.values()):
        raise ConfigError(f"'variants' must be a table of non-empty arrays of plant settings, got {variants!r}")
    points = [dict(zip(variants, values, strict=True)) for values in itertools.product(*variants.values())]
    rates_hz = []
    for point in points:
        try:
            rates_hz.append(parse_settings(plant, {**variant, **point}, car).control_rate_hz)
        except ConfigError as error:
            raise ConfigError(f"variants: {error}") from None
    groups = document.get("maneuvers")
    if not isinstance(groups, list) or not groups or not all(isinstance(g, dict) for g in groups):
        raise ConfigError("'maneuvers' must be a non-empty array of tables ([[maneuvers]])")

    realism = document.get("realism")
    if realism is not None and not isinstance(realism, str | Mapping):
        raise ConfigError(f"'realism' must be a profile name or file, or a [realism] table, got {realism!r}")
    profile = None if realism is None else load_profile(realism)
    if profile is not None and profile.timing.rate_hz_range is not None:
        rates_hz.append(profile.timing.rate_hz_range[1])
    period_s = 1.0 / max(rates_hz)

    runs: list[RunSpec] = []
    seen: set[str] = set()
    for index, group in enumerate(groups):
        where = f"maneuvers[{index}]"
        for spec in _expand_group(group, where, period_s):
            for point in points:
                run_id = "_".join([spec[0], *(_label(k, v) for k, v in point.items())])
                if run_id in seen:
                    raise ConfigError(f"{where}: run {run_id!r} appears twice; change a grid value or use 'repeats'")
                seen.add(run_id)
                runs.append(RunSpec(run_id, spec[1], spec[2], derive_seed(root_seed, run_id), spec[3], point))
    return CampaignSpec(
        name=name,
        root_seed=root_seed,
        plant=plant,
        variant=dict(variant),
        maneuvers=tuple(groups),
        runs=tuple(runs),
        realism=profile,
        variants={k: list(v) for k, v in variants.items()},
        vehicle=car,
    )


def _expand_group(
    group: Mapping[str, Any], where: str, period_s: float
) -> Iterator[tuple[str, str, dict[str, Any], float]]:
    """The runs of one group: (run id, maneuver, parameters, duration), each checked to fit in a run's control steps
    at ``period_s``."""
    unknown = set(group) - _GROUP_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r}; valid keys: {', '.join(sorted(_GROUP_KEYS))}")
    name = group.get("maneuver")
    if not isinstance(name, str):
        raise ConfigError(f"{where}: 'maneuver' must be one of {', '.join(MANEUVERS)}, got {name!r}")
    if name not in MANEUVERS:
        raise ConfigError(f"{where}: unknown maneuver {name!r}; valid maneuvers: {', '.join(MANEUVERS)}")
    where = f"{where} ({name})"
    grid = group.get("grid", {})
    params = group.get("params", {})
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ConfigError(f"{where}: 'grid' must be a table of non-empty arrays, got {grid!r}")
    if not isinstance(params, dict):
        raise ConfigError(f"{where}: 'params' must be a table, got {params!r}")
    both = set(grid) & set(params)
    if both:
        raise ConfigError(f"{where}: {sorted(both)[0]!r} is in both 'grid' and 'params'")
    duration = group.get("duration_s", "auto")
    if duration != "auto" and not (
        isinstance(duration, (int, float))
        and not isinstance(duration, bool)
        and math.isfinite(duration)
        and duration > 0
    ):
        raise ConfigError(f"{where}: 'duration_s' must be a positive number of seconds or \"auto\", got {duration!r}")
    repeats = group.get("repeats", 1)
    if not isinstance(repeats, int) or isinstance(repeats, bool) or not 1 <= repeats <= 10000:
        raise ConfigError(f"{where}: 'repeats' must be an integer in [1, 10000], got {repeats!r}")

    keys = list(grid)
    for values in itertools.product(*(grid[k] for k in keys)):
        point = dict(zip(keys, values, strict=True))
        try:
            maneuver = make_maneuver(name, {**params, **point})
        except (ConfigError, InputError) as error:
            raise ConfigError(f"{where}: {error}") from None
        seconds = maneuver.default_duration() if duration == "auto" else float(duration)
        check_steps(
            seconds,
            period_s,
            what=f"{where}: " + ("'duration_s'" if duration != "auto" else maneuver.duration_source()),
        )
        label = "_".join([name, *(_label(k, v) for k, v in point.items())])
        for r in range(repeats):
            run_id = label if repeats == 1 else f"{label}_r{r}"
            yield run_id, name, maneuver.to_dict(), seconds


def _label(key: str, value: Any) -> str:
    """A file-name-safe piece of a run id: ``tau0.2`` for numbers, the value itself for strings."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"{key}{value:g}"
    text = Path(str(value)).stem or "x"
    return "".join(c if c.isalnum() or c in "-." else "-" for c in text)

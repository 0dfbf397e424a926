"""Scripted maneuvers (docs/design.md §4, Table 1 of the paper).

A maneuver is a frozen, validated parameter set; ``driver(seed, control_period)`` returns a fresh
``Driver`` (``testbed.driving.drivers``) whose ``command(k, state)`` gives the inputs (tau, delta_cmd) for
control step k from the state at its start. Open-loop maneuvers ignore the state; the eight's and the lane
change's drivers follow a track with human-like imperfections. At speed (the fast car), ``speed_mps`` > 0
replaces the constant throttle ``tau`` by a driver's foot holding that speed (``SpeedHold``) on the skidpad,
the slalom, the eight and the lane change, its throttle wavering by ``foot_noise`` (a human foot is no cruise
control, and a model fitted on a cruise control's data cannot tell the throttle's effect from the speed's);
0 keeps ``tau`` (and the run's parameters as they were written
before speeds existed). Turn direction: ``"ccw"`` turns left (delta > 0) first,
``"cw"`` right. ``MANEUVERS`` registers every maneuver by name; ``make_maneuver`` builds one from a
mapping (CLI ``K=V`` pairs or a TOML table), refusing unknown keys and out-of-range values.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from testbed.car import vehicle
from testbed.car.spec import VehicleSpec
from testbed.car.vehicle import NIGEL
from testbed.config import from_mapping
from testbed.driving import tracks
from testbed.driving.drivers import Driver, OpenLoop, PathDriver, SpeedHold
from testbed.driving.inputs_file import drive_column, read_inputs
from testbed.errors import ConfigError, InputError

DIRECTIONS = ("ccw", "cw")


def _check_range(name: str, value: float, lo: float, hi: float, *, open_lo: bool = False) -> None:
    ok = (lo < value if open_lo else lo <= value) and value <= hi
    if not (math.isfinite(value) and ok):
        bracket = "(" if open_lo else "["
        raise ConfigError(f"{name!r} must be in {bracket}{lo}, {hi}], got {value}")


def _check_direction(direction: str) -> float:
    if direction not in DIRECTIONS:
        raise ConfigError(f"'direction' must be one of {', '.join(DIRECTIONS)}, got {direction!r}")
    return 1.0 if direction == "ccw" else -1.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class Maneuver:
    """Base of every maneuver: a constant throttle and where the run starts."""

    name: ClassVar[str]
    tau: float = 0.5

    def __post_init__(self) -> None:
        _check_range("tau", self.tau, -vehicle.THROTTLE_MAX, vehicle.THROTTLE_MAX)

    def initial_pose(self) -> tuple[float, float, float]:
        """(x, y, theta) the run starts at, at rest, [m, m, rad]."""
        return 0.0, 0.0, 0.0

    def default_duration(self) -> float:
        """A duration that shows the maneuver's character, s."""
        return 20.0

    def duration_source(self) -> str:
        """What ``default_duration`` comes from, for messages about it."""
        return f"the {self.name} maneuver's own duration"

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        """A fresh driver for one run of vehicle ``car`` (whose drive input the normalized ``tau`` becomes:
        ``VehicleSpec.scripted_drive``)."""
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """Parameters, JSON-ready."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True, kw_only=True)
class AtSpeed(Maneuver):
    """A maneuver that may be driven at a held speed: ``speed_mps`` > 0 replaces the constant throttle by a
    driver's foot holding it (``SpeedHold``), wavering by ``foot_noise`` (module docstring)."""

    speed_mps: float = 0.0
    foot_noise: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_range("speed_mps", self.speed_mps, 0.0, 20.0)
        _check_range("foot_noise", self.foot_noise, 0.0, 0.5)

    def to_dict(self) -> dict[str, Any]:
        """Parameters, JSON-ready; ``speed_mps`` and ``foot_noise`` only where they are set (the runs written
        before speeds existed keep their parameters)."""
        values = super().to_dict()
        for quiet in ("speed_mps", "foot_noise"):
            if not values[quiet]:
                del values[quiet]
        return values

    def _speed(self) -> float:
        """The speed the run is driven at: ``speed_mps`` where set, else the table's steady speed at this
        throttle, m/s."""
        held = self.speed_mps
        return held if held > 0 else max(NIGEL.steady_speed(abs(self.tau)), 1e-3)

    def _foot(self, period: float, seed: int, car: VehicleSpec = NIGEL) -> SpeedHold | None:
        """The speed-holding foot of a run at ``speed_mps`` (seeded), or None at constant throttle; a speed car's
        foot commands the speed itself (its motor controller holds it)."""
        if self.speed_mps <= 0:
            return None
        rng = np.random.default_rng([seed, 0xF007])
        if car.actuation == "speed":
            noise = self.foot_noise * car.scripted_speed_mps
            return SpeedHold(self.speed_mps, period, noise=noise, rng=rng, command_speed=True, limit=car.speed_max_mps)
        return SpeedHold(self.speed_mps, period, noise=self.foot_noise, rng=rng)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Straight(Maneuver):
    """Constant throttle, zero steer (gives the tau -> v map)."""

    name = "straight"

    def default_duration(self) -> float:
        return 10.0

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        return OpenLoop(lambda t: (self.tau, 0.0), control_period, drive=car.scripted_drive)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Skidpad(AtSpeed):
    """Constant throttle and steering: a circle of radius about L / tan(delta)."""

    name = "skidpad"
    delta: float = 0.3142
    direction: str = "ccw"

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_range("delta", self.delta, 0.0, vehicle.STEER_MAX_RAD)
        _check_direction(self.direction)

    def default_duration(self) -> float:
        """One full circle at the table speed plus 3 s to settle, at most 120 s."""
        if self.delta == 0.0:
            return 20.0
        return min(120.0, math.tau * vehicle.kinematic_radius(self.delta) / self._speed() + 3.0)

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        delta = _check_direction(self.direction) * self.delta
        return OpenLoop(
            lambda t: (self.tau, delta), control_period, self._foot(control_period, seed, car), car.scripted_drive
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class Slalom(AtSpeed):
    """The paper's slalom: delta = delta_lim * sin(pi/2 + w t) after an optional straight lead-in."""

    name = "slalom"
    delta: float = 0.3142
    direction: str = "ccw"
    frequency_radps: float = 1.0
    lead_in_s: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_range("delta", self.delta, 0.0, vehicle.STEER_MAX_RAD)
        _check_direction(self.direction)
        _check_range("frequency_radps", self.frequency_radps, 0.0, 20.0, open_lo=True)
        _check_range("lead_in_s", self.lead_in_s, 0.0, 600.0)

    def default_duration(self) -> float:
        """Four periods after the lead-in."""
        return self.lead_in_s + 4 * math.tau / self.frequency_radps

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        amplitude = _check_direction(self.direction) * self.delta

        def profile(t: float) -> tuple[float, float]:
            if t < self.lead_in_s:
                return self.tau, 0.0
            return self.tau, amplitude * math.sin(math.pi / 2 + self.frequency_radps * (t - self.lead_in_s))

        return OpenLoop(profile, control_period, self._foot(control_period, seed, car), car.scripted_drive)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RampSteer(Maneuver):
    """AutoDRIVE's slow steer ramp: straight lead-in, then delta ramps at ``rate_radps`` to ``delta``, held."""

    name = "ramp-steer"
    delta: float = vehicle.STEER_MAX_RAD
    direction: str = "ccw"
    rate_radps: float = 0.006
    lead_in_s: float = 2.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_range("delta", self.delta, 0.0, vehicle.STEER_MAX_RAD)
        _check_direction(self.direction)
        _check_range("rate_radps", self.rate_radps, 0.0, vehicle.STEER_SLEW_RADPS, open_lo=True)
        _check_range("lead_in_s", self.lead_in_s, 0.0, 600.0)

    def default_duration(self) -> float:
        """Lead-in, the ramp, and 3 s at the final angle."""
        return self.lead_in_s + self.delta / self.rate_radps + 3.0

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        sign = _check_direction(self.direction)

        def profile(t: float) -> tuple[float, float]:
            return self.tau, sign * min(self.delta, self.rate_radps * max(0.0, t - self.lead_in_s))

        return OpenLoop(profile, control_period, drive=car.scripted_drive)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Fishhook(Maneuver):
    """NHTSA-shaped fishhook: lead-in, steer to +delta, dwell, counter-steer to -delta, hold."""

    name = "fishhook"
    delta: float = vehicle.STEER_MAX_RAD
    direction: str = "ccw"
    steer_rate_radps: float = 3.0
    dwell_s: float = 0.25
    lead_in_s: float = 2.0
    hold_s: float = 3.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_range("delta", self.delta, 0.0, vehicle.STEER_MAX_RAD, open_lo=True)
        _check_direction(self.direction)
        _check_range("steer_rate_radps", self.steer_rate_radps, 0.0, 100.0, open_lo=True)
        for name in ("dwell_s", "lead_in_s", "hold_s"):
            _check_range(name, getattr(self, name), 0.0, 600.0)

    def default_duration(self) -> float:
        return self.lead_in_s + 3 * self.delta / self.steer_rate_radps + self.dwell_s + self.hold_s

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        sign = _check_direction(self.direction)
        ramp = self.delta / self.steer_rate_radps
        t1 = self.lead_in_s + ramp  # at +delta
        t2 = t1 + self.dwell_s  # dwell ends
        t3 = t2 + 2 * ramp  # at -delta

        def profile(t: float) -> tuple[float, float]:
            if t < self.lead_in_s:
                angle = 0.0
            elif t < t1:
                angle = self.steer_rate_radps * (t - self.lead_in_s)
            elif t < t2:
                angle = self.delta
            elif t < t3:
                angle = self.delta - self.steer_rate_radps * (t - t2)
            else:
                angle = -self.delta
            return self.tau, sign * angle

        return OpenLoop(profile, control_period, drive=car.scripted_drive)


@dataclasses.dataclass(frozen=True, kw_only=True)
class PathFollowing(AtSpeed):
    """A scripted human driving a track (``track()``), the eight's and the lane change's driver
    (``PathDriver``): curvature feedforward plus feedback on the lateral and heading errors to the track's
    nearest point (spatial natural frequency ``gain_per_m``, damping 0.8, the same at every speed), reacting
    ``reaction_s`` late, with band-limited steering noise (standard deviation ``noise_rad``, corner
    ``noise_hz``) seeded per run; at speed it looks one reaction time ahead."""

    tau: float = 0.6
    direction: str = "ccw"
    reaction_s: float = 0.15
    noise_rad: float = 0.02
    noise_hz: float = 0.5
    gain_per_m: float = 5.0

    def __post_init__(self) -> None:
        _check_range("tau", self.tau, 0.0, vehicle.THROTTLE_MAX, open_lo=True)
        super().__post_init__()
        _check_direction(self.direction)
        _check_range("reaction_s", self.reaction_s, 0.0, 2.0)
        _check_range("noise_rad", self.noise_rad, 0.0, 0.2)
        _check_range("noise_hz", self.noise_hz, 0.0, 15.0, open_lo=True)
        _check_range("gain_per_m", self.gain_per_m, 0.0, 50.0, open_lo=True)

    def track(self) -> tracks.Track:
        """The track the driver follows."""
        raise NotImplementedError

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        return PathDriver(
            self.track(),
            tau=car.scripted_drive(self.tau),
            wheelbase=car.wheelbase_m,
            steer_max=car.steer_max_rad,
            rng=np.random.default_rng(seed),
            period=control_period,
            gain_per_m=self.gain_per_m,
            reaction_s=self.reaction_s,
            noise_rad=self.noise_rad,
            noise_hz=self.noise_hz,
            speed=self._foot(control_period, seed, car),
            preview=self.speed_mps > 0,  # a driver at speed looks ahead
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class Eight(PathFollowing):
    """The scripted human (``PathFollowing``) driving the figure-eight track (``tracks.figure_eight``) at
    constant throttle or a held speed; the noise is seeded per run, so repeated laps differ slightly but stay
    on the track."""

    name = "eight"
    lobe_m: float = 1.0
    laps: float = 1.1

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_range("lobe_m", self.lobe_m, 0.3, 20.0)
        _check_range("laps", self.laps, 0.0, 100.0, open_lo=True)

    def track(self) -> tracks.Track:
        """The track this eight follows."""
        return tracks.figure_eight(lobe_m=self.lobe_m, mirror=self.direction == "cw")

    def initial_pose(self) -> tuple[float, float, float]:
        return tracks.EIGHT_START

    def default_duration(self) -> float:
        """``laps`` laps at the table speed, plus the launch."""
        return self.laps * 5.2441 * self.lobe_m / self._speed() + 1.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class LaneChange(PathFollowing):
    """The ISO 3888-1 double lane change, scaled to the car (``tracks.lane_change``), driven at ``speed_mps``
    (or at throttle ``tau``) by the eight's scripted human, then straight on for ``run_out_m``.

    ``direction`` ``"ccw"`` moves left first, ``"cw"`` right.
    """

    name = "lane-change"
    noise_rad: float = 0.01
    scale: float = tracks.NIGEL_SCALE
    run_out_m: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_range("scale", self.scale, 1.0, 100.0)
        _check_range("run_out_m", self.run_out_m, 0.0, 100.0)

    def track(self) -> tracks.Track:
        """The course, from the origin along +x, its run-out included."""
        course = tracks.lane_change(scale=self.scale, mirror=self.direction == "cw")
        if self.run_out_m <= 0:
            return course
        extra = np.arange(1, round(self.run_out_m / 0.001) + 1) * 0.001
        xy = np.vstack([course.xy, np.column_stack([course.xy[-1, 0] + extra, np.full_like(extra, course.xy[-1, 1])])])
        return tracks.open_track(xy)

    def default_duration(self) -> float:
        """The course and its run-out at the run's speed, plus the launch."""
        return (sum(tracks.ISO_3888_1_M) / self.scale + self.run_out_m) / self._speed() + 1.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class Replay(Maneuver):
    """Any (t, drive, delta_cmd) sequence from a CSV file, held piecewise-constant and played open-loop. The drive
    column is named by the vehicle's input (``VehicleSpec.drive_input``): ``tau`` for a throttle car, ``speed_cmd``
    for a speed-commanded one; a file of the other kind is refused when the run's vehicle is known."""

    name = "replay"
    path: str = ""

    def __post_init__(self) -> None:
        if not self.path:
            raise ConfigError("'path' must name a CSV file with columns t, tau (or speed_cmd), delta_cmd")
        self.table()

    def drive_column(self) -> str:
        """The file's drive column: ``tau`` or ``speed_cmd``."""
        return drive_column(self.table())

    def table(self) -> pd.DataFrame:
        """The validated inputs table (``testbed.driving.inputs_file.read_inputs``)."""
        return read_inputs(Path(self.path))

    def default_duration(self) -> float:
        t = self.table()["t"].to_numpy()
        return float(t[-1] + (t[-1] - t[-2] if len(t) > 1 else 1.0 / 30.0))

    def duration_source(self) -> str:
        return f"inputs file {self.path} (its last time and last step)"

    def driver(self, seed: int, control_period: float, car: VehicleSpec = NIGEL) -> Driver:
        frame = self.table()
        drive = self.drive_column()
        if drive != car.drive_input:
            kind = "a throttle" if drive == "tau" else "a speed command"
            raise InputError(
                f"inputs file {self.path}: column {drive!r} is {kind}, but vehicle {car.name} takes "
                f"{car.drive_input!r} ({car.actuation} actuation): name its drive column {car.drive_input!r}"
            )
        times, tau, delta = (frame[c].to_numpy() for c in ("t", drive, "delta_cmd"))

        def profile(t: float) -> tuple[float, float]:
            i = max(0, int(np.searchsorted(times, t + 1e-9, side="right")) - 1)
            return float(tau[i]), float(delta[i])

        return OpenLoop(profile, control_period)


MANEUVERS: Mapping[str, type[Maneuver]] = {
    m.name: m for m in (Straight, Skidpad, Slalom, RampSteer, Fishhook, Eight, LaneChange, Replay)
}
"""Every registered maneuver by name."""


def make_maneuver(name: str, params: Mapping[str, Any] | None = None) -> Maneuver:
    """Build maneuver ``name`` with ``params``.

    Raises:
        ConfigError: unknown maneuver (the valid ones listed), unknown parameter, wrong type or range.
    """
    if name not in MANEUVERS:
        raise ConfigError(f"unknown maneuver {name!r}; valid maneuvers: {', '.join(MANEUVERS)}")
    return from_mapping(MANEUVERS[name], dict(params or {}), f"maneuver {name}")

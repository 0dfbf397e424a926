"""What ``testbed tune`` searches: per controller, its weights and horizon (and the estimator, under a profile with
one), as Optuna distributions, and how a trial's parameters become the controller's settings.

Searched, each on a log scale except the horizon and the estimator:

- state weights ``q`` on the errors of (x, y, theta, v): ``q_xy`` (x and y share one weight, so the search does not
  prefer a direction of the floor), ``q_theta``, ``q_v``;
- input-rate weights (the NMPCs' ``r`` on (v_cmd, delta), the LMPCs' ``p`` on (tau, delta_cmd)): ``rate_drive``,
  ``rate_steer``;
- ``horizon``, steps, in ``HORIZONS``;
- ``estimator``: whether the controller sees the EKF's estimate (``"ekf"``) or the plain measurement (``"none"``),
  under a profile whose sensors are not exact (noise, bias, outliers or their own rates): the profile's own choice
  first. The filter uses only what the controller could have known (the measurements and its own commands), so
  running one is the controller's choice, as it is on a real car. Under exact sensing nothing is searched.

The controllers' costs have no weight on the inputs themselves and no terminal weight, so neither is searched.
Every other field keeps the base settings' value (``controller_settings``: the delay the profile puts in the
loop, the vehicle's bounds, the solver's settings); a trial without the estimator compensates the delay of the
profile without it (``RealismProfile.controller_delay_s``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from testbed.control.lmpc_settings import LMPCSettings
from testbed.control.nmpc import NMPCSettings
from testbed.control.registry import controller_settings, entry_of
from testbed.errors import ConfigError
from testbed.realism.profile import EstimatorSettings, RealismProfile

SPACE_VERSION = 2
"""Bumped when a range or a parameter of the search changes: a study with another version is another study (2: the
estimator is searched under any inexact sensing, not only under a profile that runs one)."""
HORIZONS = (10, 15, 20, 25, 30)
"""The horizons tried, steps (the default 20 among them)."""
LOG_RANGES: Mapping[str, tuple[float, float]] = {
    "q_xy": (1e2, 1e5),
    "q_theta": (1.0, 1e4),
    "q_v": (1e-1, 1e3),
    "rate_drive": (1e-5, 10.0),
    "rate_steer": (1e-5, 10.0),
}
"""Each weight's range, searched on a log scale (the defaults ``TRACKING_WEIGHTS`` and rate weights 1e-3..1e-2 lie
inside; ``q`` in ``[1/m^2, 1/rad^2, s^2/m^2]``, the rates in the units of the controller's rate weights)."""


def rate_field(controller: str) -> str:
    """The input-rate weights' field of ``controller``'s settings: ``"p"`` (the LMPCs) or ``"r"`` (the NMPCs).

    Raises:
        ConfigError: a controller that takes no settings (the replay).
    """
    settings_type = entry_of(controller).settings_type
    if settings_type is None:
        raise ConfigError(f"--controller {controller}: it takes no settings, there is nothing to tune")
    if issubclass(settings_type, LMPCSettings):
        return "p"
    if issubclass(settings_type, NMPCSettings):
        return "r"
    raise ConfigError(f"--controller {controller}: no search space for {settings_type.__name__}")


def estimators(realism: RealismProfile) -> tuple[str, ...]:
    """The estimators tried under ``realism``: its own first, then the other of ``"ekf"`` and ``"none"``; none
    (nothing is searched) when its sensors are exact and it runs no estimator."""
    if realism.estimator.kind != "none":
        return (realism.estimator.kind, "none")
    return () if realism.sensors.exact else ("none", "ekf")


def describe(controller: str, realism: RealismProfile) -> dict[str, Any]:
    """The search space of ``controller`` under ``realism``, as JSON (what a study's record holds)."""
    space: dict[str, Any] = {name: {"log_uniform": list(bounds)} for name, bounds in LOG_RANGES.items()} | {
        "horizon": {"choices": list(HORIZONS)}
    }
    if estimators(realism):
        space["estimator"] = {"choices": list(estimators(realism))}
    return {"version": SPACE_VERSION, "rate_field": rate_field(controller), "parameters": space}


def suggest(trial: Any, realism: RealismProfile) -> dict[str, Any]:
    """A trial's parameters, drawn from ``trial`` (an ``optuna.Trial``), in a fixed order."""
    params: dict[str, Any] = {name: trial.suggest_float(name, *bounds, log=True) for name, bounds in LOG_RANGES.items()}
    params["horizon"] = trial.suggest_categorical("horizon", list(HORIZONS))
    if estimators(realism):
        params["estimator"] = trial.suggest_categorical("estimator", list(estimators(realism)))
    return params


def base_params(controller: str, settings: Any, realism: RealismProfile) -> dict[str, Any]:
    """The parameters of ``settings`` (the base settings), brought inside the space: each weight clipped to its
    range, the horizon the nearest of ``HORIZONS``, the profile's own estimator (the first trial a study runs)."""
    rates = getattr(settings, rate_field(controller))
    values = {"q_xy": settings.q[0], "q_theta": settings.q[2], "q_v": settings.q[3]}
    values |= {"rate_drive": rates[0], "rate_steer": rates[1]}
    params: dict[str, Any] = {
        name: float(min(max(values[name], low), high)) for name, (low, high) in LOG_RANGES.items()
    }
    params["horizon"] = min(HORIZONS, key=lambda h: (abs(h - settings.horizon), h))
    if estimators(realism):
        params["estimator"] = realism.estimator.kind
    return params


def trial_realism(realism: RealismProfile, params: Mapping[str, Any]) -> RealismProfile:
    """``realism`` with the trial's estimator (named ``<name>-estimator-<kind>`` when it is not the profile's)."""
    kind = params.get("estimator", realism.estimator.kind)
    if kind == realism.estimator.kind:
        return realism
    return dataclasses.replace(realism, name=f"{realism.name}-estimator-{kind}", estimator=EstimatorSettings(kind=kind))


def trial_settings(
    controller: str,
    params: Mapping[str, Any],
    realism: RealismProfile,
    *,
    base: Mapping[str, str] | None = None,
    vehicle: Any = None,
) -> Any:
    """``controller``'s settings for a trial: ``base`` pairs (``controller_settings``) under the trial's profile
    (``trial_realism``), with the trial's weights and horizon.

    Raises:
        ConfigError: a bad ``base`` pair.
    """
    extra = {"vehicle": vehicle} if vehicle is not None else {}
    settings = controller_settings(dict(base or {}), [controller], realism=trial_realism(realism, params), **extra)
    q = (params["q_xy"], params["q_xy"], params["q_theta"], params["q_v"])
    rates = (params["rate_drive"], params["rate_steer"])
    return dataclasses.replace(
        settings[controller], q=q, horizon=int(params["horizon"]), **{rate_field(controller): rates}
    )

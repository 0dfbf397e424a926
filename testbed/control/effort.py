"""Actuator effort of a tracking run: how hard its commands move and how hard its servo works.

Beside the MSEs, a run says how it got there (``ClosedLoopResult.metrics``, every study's tables): a controller
whose steering command jumps from step to step, or that keeps the servo at its slew limit, tracks with an
effort no real servo and no real car's driver would accept. Over a run's ``n`` control steps (rows; row k's
command applied over [t_k, t_k+1)), the ``n - 1`` differences between consecutive rows give:

- ``steer_step_rms_rad``: the RMS of the steering command's change from one step to the next, rad per step;
- ``steer_rate_rms_radps``: the RMS of the true steering angle's rate, its change between consecutive rows over
  their true times, rad/s;
- ``slew_limited_fraction``: the share of those intervals over which the servo ran at its slew limit,
  |change of the true angle| >= ``SLEW_TOLERANCE`` x slew rate x interval;
- ``drive_step_rms``: the RMS of the drive input's (throttle tau, or a speed car's ``speed_cmd``, m/s) change
  from one step to the next, per step.

The commands are what the loop issued after saturation to the actuators' ranges (the run file's ``tau`` or
``speed_cmd`` and ``delta_cmd``). A run of fewer than two rows has no step: its effort is None, as is a run
that ended before its first step (``testbed.tracking.run.failed_metrics``).
"""

from __future__ import annotations

import numpy as np

EFFORT_KEYS = ("steer_step_rms_rad", "steer_rate_rms_radps", "slew_limited_fraction", "drive_step_rms")
"""The effort metrics of every tracking run, in table order (module docstring)."""
SLEW_TOLERANCE = 0.99
"""An interval is at the slew limit when the true angle moved at least this share of what the slew rate allows
over it. The bicycles integrate the servo's ramp exactly, MuJoCo's steering joint follows its integrator
actuator's ramp to within 0.5 % once it is under way (it lags by about a third of a 30 Hz period: a ramp's first
interval moves about 70 % of the limit and is not counted); a ramp that reaches its command inside an interval
moves less by the share of the interval left. So 1 % keeps a ramp's steady intervals in and its ends out."""


def actuator_effort(
    inputs: np.ndarray, true_t: np.ndarray, true_delta: np.ndarray, steer_slew_radps: float
) -> dict[str, float | None]:
    """The effort metrics of one run (module docstring).

    Args:
        inputs: the commands, shape ``(n, 2)``, ``[tau or m/s, rad]`` (drive, steering).
        true_t: the rows' true times, shape ``(n,)``, s.
        true_delta: the true steering angle at each row, shape ``(n,)``, rad.
        steer_slew_radps: the servo's slew-rate limit, rad/s.

    Returns:
        ``EFFORT_KEYS`` -> float (None for each when ``n < 2``).
    """
    inputs, true_t, true_delta = (np.asarray(a, dtype=float) for a in (inputs, true_t, true_delta))
    if len(true_t) < 2:
        return dict.fromkeys(EFFORT_KEYS, None)
    command = np.diff(inputs, axis=0)
    interval, moved = np.diff(true_t), np.diff(true_delta)
    return {
        "steer_step_rms_rad": _rms(command[:, 1]),
        "steer_rate_rms_radps": _rms(moved / interval),
        "slew_limited_fraction": float(np.mean(np.abs(moved) >= SLEW_TOLERANCE * steer_slew_radps * interval)),
        "drive_step_rms": _rms(command[:, 0]),
    }


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2)))

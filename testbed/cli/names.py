"""The names the help texts list, kept here so that building the parser (and ``--help``) imports none of the
stages: the maneuvers, the controllers with their one-line summaries, Table 2's methods and the fallback
threshold. Each is checked equal to its home table by the tests (``tests/cli/test_startup.py``)."""

from __future__ import annotations

MANEUVER_NAMES = ("straight", "skidpad", "slalom", "ramp-steer", "fishhook", "eight", "lane-change", "replay")
"""``testbed.driving.maneuvers.MANEUVERS``, in its order."""

CONTROLLER_SUMMARIES = {
    "koopman": "the LTV-MPC on a Koopman model with bilinear inputs",
    "koopman-linear": "the LMPC on the paper's linear-input Koopman model (Table 2's)",
    "bicycle": "the kinematic-bicycle NMPC (the paper's baseline)",
    "dynamic-bicycle": "the NMPC on an identified dynamic bicycle",
    "replay": "no controller: the reference's recorded inputs played open loop (the trivial baseline)",
}
"""``testbed.control.registry.REGISTRY``'s names and summaries, in its order."""

METHOD_KEYS = (
    "koopman-linear",
    "koopman",
    "bicycle",
    "replay",
    "generic-bilinear",
    "map-identity",
    "map-poly",
    "map-dubins",
    "linear-sincos",
    "linear-reference-frame",
    "linear-car-frame",
)
"""``testbed.studies.table2.METHOD``'s keys, in its order."""

MOSTLY = 0.5
"""``testbed.control.closed_loop.MOSTLY``: a run failed if more of its steps fell back."""

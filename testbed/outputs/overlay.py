"""Overlay recordings: many paths over one run in one ``.rrd``, a colour per path (the fidelity study's)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from testbed.data.trajectory import Trajectory
from testbed.outputs.figures import plant_colours
from testbed.outputs.layout import PATHS
from testbed.outputs.rrd_files import verify_rrd


def record_overlay(
    path: Path, run: Trajectory, states: dict[str, np.ndarray], *, group: str = "plants", reference: bool = False
) -> Path:
    """An .rrd of paths over one run: each entry of ``states`` (shape ``(n, >= 2)``, x and y [m] first) under
    ``map/<group>/<name>``, where a ``/`` in the name nests (``plant/controller``) and the name's last part
    picks the colour; with ``reference``, ``run``'s own path in black under ``map/reference``."""
    stream = rr.RecordingStream("testbed-fidelity", recording_id=f"fidelity-{group}-{run.run_id}")
    stream.save(path)
    stream.log(PATHS.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    if reference:
        stream.log(PATHS.reference, rr.LineStrips2D([run.states[:, :2]], colors=[(0, 0, 0)], radii=0.006), static=True)
    last = list(dict.fromkeys(name.split("/")[-1] for name in states))
    palette = np.round(plant_colours(len(last))[:, :3] * 255).astype(np.uint8)
    for name, xy in states.items():
        colour = palette[last.index(name.split("/")[-1])]
        strip = rr.LineStrips2D([xy[:, :2]], colors=[colour], radii=0.003)
        stream.log([PATHS.map, group, *name.split("/")], strip, static=True)
    stream.flush()
    stream.disconnect()
    verify_rrd(path)
    return path

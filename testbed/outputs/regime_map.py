"""The regime map's heatmap: one controller's position MSE over (speed, mu), one panel per maneuver, lost cells
marked."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from testbed.files import write_atomic


def regime_heatmap(
    cells: Sequence[dict[str, Any]],
    controller: str,
    path: str | Path,
    *,
    speeds: Sequence[float],
    mus: Sequence[float],
    dpi: int = 110,
) -> Path:
    """Write ``controller``'s map to ``path`` (PNG): per maneuver, log10 position MSE in each (speed, mu) cell,
    annotated; a cell where any run lost the car says how many, one where all did is grey."""
    maneuvers = sorted({c["maneuver"] for c in cells if c["controller"] == controller})
    fig = Figure(figsize=(4.2 * max(1, len(maneuvers)) + 0.8, 3.6))
    axes = fig.subplots(1, max(1, len(maneuvers)), squeeze=False)[0]
    norm = LogNorm(1e-6, 1e-1)
    image = None
    for ax, maneuver in zip(axes, maneuvers, strict=False):
        grid = np.full((len(mus), len(speeds)), np.nan)
        for c in cells:
            if c["controller"] != controller or c["maneuver"] != maneuver:
                continue
            i, j = list(mus).index(c["mu"]), list(speeds).index(c["speed_mps"])
            if c["pos_mse"] is not None:
                grid[i, j] = max(c["pos_mse"], 1e-6)
            lost = round(c["lost_fraction"] * c["n_runs"])
            text = (
                "lost"
                if c["pos_mse"] is None
                else f"{c['pos_mse']:.0e}" + (f"\n{lost}/{c['n_runs']} lost" if lost else "")
            )
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
        ax.set_facecolor("0.8")
        image = ax.imshow(grid, norm=norm, cmap="viridis_r", aspect="auto", origin="lower")
        ax.set_xticks(range(len(speeds)), [f"{s:g}" for s in speeds])
        ax.set_yticks(range(len(mus)), [f"{m:g}" for m in mus])
        ax.set_xlabel("speed, m/s")
        if ax is axes[0]:
            ax.set_ylabel("mu")
        ax.set_title(f"{controller}: {maneuver}")
    if image is not None:
        fig.colorbar(image, ax=list(axes), label="position MSE, m^2")
    path = Path(path)
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=dpi, bbox_inches="tight"))
    return path

"""``testbed campaign``: a campaign of maneuvers on a plant, locally or on a Dask cluster, to a dataset folder,
its manifest and an overview figure (``testbed.driving.campaign``)."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from testbed.cli.progress import ProgressBar
from testbed.data.dataset import load_dataset
from testbed.driving.campaign import run_campaign
from testbed.driving.spec import load_spec
from testbed.errors import ConfigError
from testbed.outputs.figures import campaign_overview
from testbed.realism.profile import load_profile


def _cluster(args: argparse.Namespace) -> Any:
    """The Dask cluster's executor for ``--scheduler`` (Dask is imported only then), else a context of None: the
    campaign's own process pool."""
    if not args.scheduler:
        return contextlib.nullcontext()
    from testbed.driving.executors import dask_executor

    return dask_executor(args.scheduler, args.workers)


def _recorder(args: argparse.Namespace) -> Any:
    """The recording factory for ``--rrd`` (Rerun is imported only then), else None."""
    if not args.rrd:
        return None
    from testbed.outputs.rerun.recording import recording

    return recording


def run(args: argparse.Namespace) -> int:
    spec = load_spec(args.config).with_realism(None if args.realism is None else load_profile(args.realism))
    spec = spec.with_vehicle(args.vehicle)
    out = Path(args.out) if args.out else Path("runs") / spec.name
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    progress = None if args.json else ProgressBar(sys.stderr)
    with _cluster(args) as executor:
        result = run_campaign(
            spec,
            out,
            executor=executor,
            workers=args.workers,
            recorder=_recorder(args),
            progress=progress,
            overwrite=args.overwrite,
        )
    if progress:
        progress.finish()
    overview = campaign_overview(load_dataset(out), out / "overview.png") if result.succeeded else None
    if args.json:
        print(json.dumps({**result.to_dict(), "overview": str(overview) if overview else None}))
    else:
        print(
            f"campaign {spec.name}: {result.succeeded}/{result.runs} runs succeeded, {result.failed} failed, "
            f"{result.simulated_s:.0f} simulated s in {result.wall_s:.1f} s"
        )
        print(f"  manifest  {out / 'manifest.json'}")
        print(f"  data      {out / 'data'}/")
        if args.rrd:
            print(f"  rrd       {out / 'rrd'}/   (open one with: rerun {out / 'rrd'}/<run_id>.rrd)")
        if overview:
            print(f"  overview  {overview}")
    return 0 if result.failed == 0 else 1

"""``testbed split DATA --out FILE``: a dataset's training and held-out runs, chosen as ``fit`` would choose them,
written to a split file that ``fit --split-file`` and ``evaluate --split-file`` read (``testbed.cli.selection``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from testbed.cli.selection import choose_split, write_split_file
from testbed.data.dataset import load_dataset
from testbed.errors import ConfigError


def run(args: argparse.Namespace) -> int:
    if args.out is None:
        raise ConfigError("split needs --out FILE.json (or FILE.txt): where the split goes")
    out = Path(args.out)
    if out.suffix not in (".json", ".txt"):
        raise ConfigError(f"--out must name a .json or .txt file, got {args.out!r}")
    data = load_dataset(*args.data)
    chosen = choose_split(data, args)
    write_split_file(out, chosen, [str(d) for d in args.data])
    if args.json:
        print(
            json.dumps(
                {
                    "out": str(out),
                    "train": len(chosen.train),
                    "test": len(chosen.test),
                    "description": chosen.description,
                }
            )
        )
    else:
        print(f"{chosen.description}; wrote {out} ({len(chosen.train)} train, {len(chosen.test)} test)")
    return 0

"""Which runs of a dataset train and which are held out, as ``fit``, ``evaluate`` and ``split`` are told
(``testbed.cli.options.RUN_SELECTION``).

A run list (``--train-runs``, ``--test-runs``) is comma-separated run ids or globs (``fnmatch``: ``skidpad_*``);
a glob that matches no run, or an id that is no run, is refused in one line. A split file is JSON
(``{"train": [...], "test": [...]}``, as ``testbed split`` writes it, with its ``description``) or text, one
``train ID`` or ``test ID`` per line (``#`` starts a comment).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from testbed.data.dataset import Dataset, DatasetSplit
from testbed.errors import ConfigError
from testbed.files import write_text_atomic

SPLIT_FORMAT = "testbed-split/1"
"""The ``format`` of a JSON split file."""


def expand_runs(text: str, run_ids: Sequence[str], option: str) -> list[str]:
    """The run ids that ``text`` (comma-separated ids or globs) names, in the dataset's order, each once.

    Raises:
        ConfigError: an empty list, or a glob that matches no run (an unknown plain id is left to the split,
            which names the closest ids).
    """
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise ConfigError(f"{option}: no run ids given")
    chosen: list[str] = []
    for item in items:
        if any(c in item for c in "*?["):
            matched = [r for r in run_ids if fnmatch.fnmatchcase(r, item)]
            if not matched:
                raise ConfigError(f"{option}: {item!r} matches none of the {len(run_ids)} runs")
            chosen += [r for r in matched if r not in chosen]
        elif item not in chosen:
            chosen.append(item)
    return chosen


def read_split_file(path: str | Path) -> tuple[list[str], list[str]]:
    """(train, test) run ids of a split file (module docstring).

    Raises:
        ConfigError: an unreadable file, malformed JSON or lines, or an id in both lists; one line naming the file.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"--split-file {path}: cannot be read ({error.__class__.__name__})") from None
    if text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ConfigError(f"--split-file {path}: not valid JSON ({error.msg} at line {error.lineno})") from None
        lists = [data.get(key, []) for key in ("train", "test")]
        if not all(isinstance(ids, list) and all(isinstance(r, str) for r in ids) for ids in lists):
            raise ConfigError(f"--split-file {path}: 'train' and 'test' must be lists of run ids")
        train, test = lists
    else:
        train, test = [], []
        for number, line in enumerate(text.splitlines(), start=1):
            words = line.split("#", 1)[0].split()
            if not words:
                continue
            if len(words) != 2 or words[0] not in ("train", "test"):
                raise ConfigError(f"--split-file {path}: line {number}: expected 'train ID' or 'test ID', got {line!r}")
            (train if words[0] == "train" else test).append(words[1])
    both = sorted(set(train) & set(test))
    if both:
        raise ConfigError(f"--split-file {path}: run {both[0]!r} is listed as both train and test")
    if not train and not test:
        raise ConfigError(f"--split-file {path}: lists no runs")
    return train, test


def choose_split(data: Dataset, args: argparse.Namespace) -> DatasetSplit:
    """The split of ``data`` that ``args`` asks for: a split file, run lists, ``--split none`` (every run trains)
    or a drawn split by condition or by run.

    Raises:
        ConfigError: a split file with run lists; what ``expand_runs``, ``read_split_file`` and
            ``Dataset.split`` refuse.
    """
    lists = args.train_runs is not None or args.test_runs is not None
    if args.split_file is not None:
        if lists:
            raise ConfigError("--split-file lists the runs; give it or --train-runs/--test-runs, not both")
        train, test = read_split_file(args.split_file)
        return data.split(train_runs=train or None, test_runs=test or None)
    if lists:
        ids = data.run_ids
        train = None if args.train_runs is None else expand_runs(args.train_runs, ids, "--train-runs")
        test = None if args.test_runs is None else expand_runs(args.test_runs, ids, "--test-runs")
        return data.split(train_runs=train, test_runs=test)
    if args.split == "none":
        return data.split(test_fraction=0.0, seed=args.seed)
    return data.split(test_fraction=args.test_fraction, seed=args.seed, by=args.split)


def split_record(split: DatasetSplit) -> dict[str, Any]:
    """What a model file and an evaluation record of a split: its description and the held-out ids."""
    return {"description": split.description, "test": list(split.test.run_ids)}


def write_split_file(path: Path, split: DatasetSplit, sources: Sequence[str]) -> Path:
    """Write ``split`` to ``path`` atomically: JSON, or for a ``.txt`` path a ``train ID`` / ``test ID`` line per
    run under a comment line of the description."""
    if path.suffix == ".txt":
        lines = [f"# {split.description}", *(f"train {r}" for r in split.train.run_ids)]
        lines += [f"test {r}" for r in split.test.run_ids]
        write_text_atomic(path, "\n".join(lines) + "\n")
        return path
    record = {
        "format": SPLIT_FORMAT,
        "data": list(sources),
        "description": split.description,
        "train": list(split.train.run_ids),
        "test": list(split.test.run_ids),
    }
    write_text_atomic(path, json.dumps(record, indent=1) + "\n")
    return path

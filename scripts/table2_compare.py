"""Table 2's main rows side by side from several reproductions: position MSE x + y per maneuver and method.

    python scripts/table2_compare.py LABEL=DIR [LABEL=DIR ...] [--methods a,b,...]

Each DIR is a ``testbed reproduce`` output folder (its ``table2.json``); prints a Markdown table, its header the
labels, one row per (maneuver, method), one column per DIR ("failed (k/n)" where every run failed).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def cell(row: dict | None) -> str:
    if row is None:
        return "–"
    if row["x_mse"] is None:
        return f"failed ({row['n_failed']}/{row['n_runs']})"
    text = f"{row['x_mse'] + row['y_mse']:.2e}"
    return text + (f" ({row['n_failed']} failed)" if row["n_failed"] else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tables", nargs="+", metavar="LABEL=DIR")
    parser.add_argument("--methods", default="koopman-linear,koopman,bicycle,replay")
    args = parser.parse_args()
    columns = []
    for item in args.tables:
        label, _, folder = item.partition("=")
        rows = json.loads((Path(folder) / "table2.json").read_text())
        columns.append((label, {(r["maneuver"], r["method"]): r for r in rows}))
    methods = args.methods.split(",")
    labels = {}
    for _, rows in columns:
        labels |= {m: r["label"] for (_, m), r in rows.items()}
    print("| maneuver | method | " + " | ".join(label for label, _ in columns) + " |")
    print("|---|---|" + "---|" * len(columns))
    for maneuver in ("skidpad", "slalom", "eight"):
        for method in methods:
            cells = " | ".join(cell(rows.get((maneuver, method))) for _, rows in columns)
            print(f"| {maneuver} | {labels.get(method, method)} | {cells} |")


if __name__ == "__main__":
    main()

"""Append-only CSV logs of training runs (one row per evaluation or epoch; plotted into curves.png)."""

from __future__ import annotations

import csv
from pathlib import Path


def append_row(path: Path, row: dict) -> None:
    """Append `row` to the CSV at `path`, writing the header first when the file is new."""
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)

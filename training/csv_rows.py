"""One CSV row per result dict, in a fixed column order (floats to 6 significant digits)."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Mapping, Sequence


def write_rows(path: str | Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{row[k]:.6g}" if isinstance(row.get(k), float) else row.get(k, ""))
                             for k in columns})

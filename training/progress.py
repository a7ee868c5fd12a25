"""progress.csv: one row per evaluation, written as it happens, trimmed on resume."""

from __future__ import annotations

import csv
import os
from pathlib import Path

COLUMNS = ("step", "eval_mean_return", "eval_std_return", "eval_mean_length", "episodes", "updates",
           "wall_time_s", "steps_per_s")


class ProgressLog:
    def __init__(self, path: Path, keep_rows: int | None = None) -> None:
        """Open for appending; `keep_rows` (on resume) first trims to that many data rows."""
        self.path = path
        if keep_rows is None or not path.exists():
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(COLUMNS)
            self.rows = 0
        else:
            lines = path.read_text().splitlines(keepends=True)
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text("".join(lines[: 1 + keep_rows]))
            os.replace(tmp, path)
            self.rows = min(keep_rows, len(lines) - 1)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row[c]) for c in COLUMNS])
            f.flush()
            os.fsync(f.fileno())
        self.rows += 1


def _fmt(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def read_progress(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]

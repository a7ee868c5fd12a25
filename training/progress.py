"""progress.csv: one row per evaluation, written as it happens, trimmed on resume."""

from __future__ import annotations

import csv
import os
from pathlib import Path

from qmlp_common.atomic import atomic_write_bytes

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
            atomic_write_bytes(path, "".join(lines[: 1 + keep_rows]).encode())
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


def record_evaluation(progress: ProgressLog, tb, step: int, res, *, episodes: int, updates: int, wall_s: float,
                      steps_per_s: float, losses: dict[str, float]) -> dict:
    """Write one evaluation (progress.csv row and TensorBoard scalars) and return the row.

    `res` is a training.evaluate.EvalResult; `losses` the agent's last training scalars.
    """
    row = {"step": step, "eval_mean_return": res.mean, "eval_std_return": res.std,
           "eval_mean_length": res.mean_length, "episodes": episodes, "updates": updates,
           "wall_time_s": wall_s, "steps_per_s": steps_per_s}
    progress.write(row)
    tb.add_scalar("eval/mean_return", res.mean, step)
    tb.add_scalar("perf/steps_per_s", steps_per_s, step)
    for name, v in losses.items():
        tb.add_scalar(f"train/{name}", v, step)
    return row

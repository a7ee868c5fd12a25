"""progress.csv: one row per evaluation, written as it happens, trimmed on resume.

A run with training perturbations has three more columns beside the nominal evaluation's:
perturbed_mean_return, perturbed_std_return, perturbed_mean_length (the same actor, as many
episodes, under the training perturbations, with seeds of their own). A run without them
writes the columns it always wrote.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

from qmlp_common.atomic import atomic_write_bytes

COLUMNS = ("step", "eval_mean_return", "eval_std_return", "eval_mean_length", "episodes", "updates",
           "wall_time_s", "steps_per_s")
PERTURBED_COLUMNS = ("perturbed_mean_return", "perturbed_std_return", "perturbed_mean_length")
"""the evaluation under the training perturbations (runs that have them)"""


def columns(perturbed: bool) -> tuple[str, ...]:
    """progress.csv's header: COLUMNS, with PERTURBED_COLUMNS after the nominal evaluation's for a perturbed run."""
    return COLUMNS[:4] + PERTURBED_COLUMNS + COLUMNS[4:] if perturbed else COLUMNS


class ProgressLog:
    def __init__(self, path: Path, keep_rows: int | None = None, *, perturbed: bool = False) -> None:
        """Open for appending; `keep_rows` (on resume) first trims to that many data rows."""
        self.path = path
        self.columns = columns(perturbed)
        if keep_rows is None or not path.exists():
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(self.columns)
            self.rows = 0
        else:
            lines = path.read_text().splitlines(keepends=True)
            atomic_write_bytes(path, "".join(lines[: 1 + keep_rows]).encode())
            self.rows = min(keep_rows, len(lines) - 1)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row[c]) for c in self.columns])
            f.flush()
            os.fsync(f.fileno())
        self.rows += 1


def _fmt(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def read_progress(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def record_evaluation(progress: ProgressLog, tb, step: int, res, *, episodes: int, updates: int, wall_s: float,
                      steps_per_s: float, losses: dict[str, float], perturbed=None) -> dict:
    """Write one evaluation (progress.csv row and TensorBoard scalars) and return the row.

    `res` is a training.evaluate.EvalResult; `perturbed` the one under the training perturbations
    (None: the run has none); `losses` the agent's last training scalars.
    """
    row = {"step": step, "eval_mean_return": res.mean, "eval_std_return": res.std,
           "eval_mean_length": res.mean_length, "episodes": episodes, "updates": updates,
           "wall_time_s": wall_s, "steps_per_s": steps_per_s}
    if perturbed is not None:
        row |= {"perturbed_mean_return": perturbed.mean, "perturbed_std_return": perturbed.std,
                "perturbed_mean_length": perturbed.mean_length}
        tb.add_scalar("eval/perturbed_mean_return", perturbed.mean, step)
    progress.write(row)
    tb.add_scalar("eval/mean_return", res.mean, step)
    tb.add_scalar("perf/steps_per_s", steps_per_s, step)
    for name, v in losses.items():
        tb.add_scalar(f"train/{name}", v, step)
    return row

"""Helpers for tests that run `qmlp train` as a real child process and read its run directory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from training.progress import read_progress

DETERMINISTIC = ("step", "eval_mean_return", "eval_std_return", "eval_mean_length", "episodes", "updates")
"""progress.csv columns that are the same for the same seed on the same machine (all but the wall-clock ones)"""


def train_child(args: list[str], log: Path) -> subprocess.Popen:
    """`python -m qmlp_ros train ARGS` as a child (one torch thread), output appended to `log`."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    with open(log, "ab") as f:
        return subprocess.Popen([sys.executable, "-m", "qmlp_ros", "train", *args], stdout=f,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)


def last_eval_step(run_dir: Path) -> int:
    """The step of the last row of run_dir/progress.csv, -1 if none yet."""
    try:
        lines = (run_dir / "progress.csv").read_text().splitlines()
        return int(lines[-1].split(",")[0]) if len(lines) > 1 else -1
    except (FileNotFoundError, ValueError, IndexError):
        return -1


def progress_table(run_dir: Path) -> list[tuple]:
    """run_dir/progress.csv's DETERMINISTIC columns, row by row."""
    return [tuple(r[c] for c in DETERMINISTIC) for r in read_progress(run_dir / "progress.csv")]

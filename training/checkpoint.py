"""Resumable training state, written atomically.

RUN_DIR/checkpoint/ holds `state-<step>.pt` files (torch.save of tensors and plain Python
values only, read back with `weights_only=True`, so no code runs on load), the replay
log's segments under `buffer/`, and `latest.json`, the pointer to the newest complete
state. A state is written to a temp name, fsynced and renamed, and only then does
`latest.json` (itself replaced atomically) name it: a kill at any moment leaves the
previous checkpoint intact.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from qmlp_common.atomic import atomic_open, atomic_write_bytes


def save_checkpoint(run_dir: Path, state: dict, step: int) -> Path:
    ck = run_dir / "checkpoint"
    ck.mkdir(parents=True, exist_ok=True)
    path = ck / f"state-{step:012d}.pt"
    with atomic_open(path) as f:
        torch.save(state, f)
    atomic_write_bytes(ck / "latest.json", json.dumps({"state": path.name, "step": step}).encode())
    for old in ck.glob("state-*.pt"):
        if old != path:
            old.unlink()
    return path


def checkpoint_step(run_dir: Path) -> int | None:
    """The step of a run's newest complete checkpoint, or None if it has none yet (read from the pointer alone)."""
    from .storage import checkpoint_step as pointer_step

    ptr = run_dir / "checkpoint" / "latest.json"
    return pointer_step(ptr.read_text() if ptr.is_file() else None)


def load_checkpoint(run_dir: Path) -> dict | None:
    """The newest complete training state of a run, or None if it has none yet."""
    ptr = run_dir / "checkpoint" / "latest.json"
    if not ptr.is_file():
        return None
    name = json.loads(ptr.read_text())["state"]
    return torch.load(run_dir / "checkpoint" / name, weights_only=True)

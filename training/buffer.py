"""The replay buffer: preallocated float32 arrays, shared zero-copy with torch for sampling.

Storage is numpy (adding one transition is a few array writes, no torch dispatch); the
torch tensors are views of the same memory, so a sampled batch is one index_select per field.
For checkpoints, the buffer is an append-only log of transitions numbered 0, 1, 2, ... ;
slot = number mod capacity. `save_new` writes only the transitions added since the last
save, as segment files, so a checkpoint costs O(new data), not O(buffer).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor


class Batch(NamedTuple):
    obs: Tensor         # (B, obs_dim)
    action: Tensor      # (B, act_dim)
    reward: Tensor      # (B, 1)
    next_obs: Tensor    # (B, obs_dim)
    not_done: Tensor    # (B, 1), 0.0 only on true terminals, never on time limits


class ReplayBuffer:
    FIELDS = ("obs", "action", "reward", "next_obs", "not_done")

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, generator: torch.Generator) -> None:
        self.capacity = int(capacity)
        widths = {"obs": obs_dim, "action": act_dim, "reward": 1, "next_obs": obs_dim, "not_done": 1}
        self.np = {k: np.zeros((self.capacity, w), np.float32) for k, w in widths.items()}
        self.t = {k: torch.from_numpy(v) for k, v in self.np.items()}
        self.total = 0
        """transitions ever added (the log's length)"""
        self.saved = 0
        """transitions already written by save_new"""
        self.generator = generator

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    def add(self, obs, action, reward: float, next_obs, terminated: bool) -> None:
        i = self.total % self.capacity
        self.np["obs"][i] = obs
        self.np["action"][i] = action
        self.np["reward"][i, 0] = reward
        self.np["next_obs"][i] = next_obs
        self.np["not_done"][i, 0] = 0.0 if terminated else 1.0
        self.total += 1

    def sample(self, batch_size: int) -> Batch:
        idx = torch.randint(0, len(self), (batch_size,), generator=self.generator)
        return Batch(*(self.t[k].index_select(0, idx) for k in self.FIELDS))

    # --- checkpoints ----------------------------------------------------------------
    def save_new(self, folder: Path) -> None:
        """Write transitions [saved, total) as segments; drop segments older than the capacity."""
        folder.mkdir(parents=True, exist_ok=True)
        start = max(self.saved, self.total - self.capacity)
        while start < self.total:
            end = min(self.total, (start // self.capacity + 1) * self.capacity)  # no wrap inside a segment
            a, b = start % self.capacity, (end - 1) % self.capacity + 1
            tmp = folder / f".seg-{start:012d}-{end:012d}.tmp.npz"
            with open(tmp, "wb") as f:
                np.savez(f, **{k: v[a:b] for k, v in self.np.items()})
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, folder / f"seg-{start:012d}-{end:012d}.npz")
            start = end
        self.saved = self.total
        for seg in folder.glob("seg-*.npz"):
            _, _, e = seg.stem.split("-")
            if int(e) <= self.total - self.capacity:
                seg.unlink()

    def load(self, folder: Path, total: int) -> None:
        """Restore the buffer as it was when `total` transitions had been added."""
        lo = max(0, total - self.capacity)
        covered = 0
        for seg in sorted(folder.glob("seg-*.npz")):
            _, s, e = seg.stem.split("-")
            s, e = int(s), int(e)
            first, last = max(lo, s), min(total, e)
            if first >= last:
                continue
            with np.load(seg) as z:
                for k in self.FIELDS:
                    a = first % self.capacity  # a segment never wraps, so neither does its slice
                    self.np[k][a : a + last - first] = z[k][first - s : last - s]
            covered += last - first
        if covered != total - lo:
            raise FileNotFoundError(f"{folder}: replay segments cover {covered} of the {total - lo} transitions "
                                    "the checkpoint needs; the run directory is incomplete")
        self.total = self.saved = total

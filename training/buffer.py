"""The replay buffer: preallocated float32 arrays, shared zero-copy with torch for sampling.

It holds K seeds' buffers side by side (K = 1 for a single run), each sampled with its own
torch.Generator, so that a seed-batched run's batches are (K, B, ...) and each seed's
draws are those of a run of its own. Storage is numpy (adding one transition is a few
array writes, no torch dispatch); a torch tensor views the same memory, and a transition is
one row, so a sampled batch is one index_select.
For checkpoints, the buffer is an append-only log of transitions numbered 0, 1, 2, ... ;
slot = number mod capacity. `save_new` writes only the transitions added since the last
save, as segment files, so a checkpoint costs O(new data), not O(buffer).

A run killed between writing a checkpoint's segments and its state file leaves orphan
segments (covering transitions past the last committed state). The resumed run's history
from there on may differ (its next checkpoint may land at another step), so orphans are
never trusted. A checkpoint's segments all end at or before its `total` (they are written
just before its state), so: `load` ignores segments that reach past `total`, reads the rest
oldest first (a segment of the resumed run overrides an orphan of the killed one where they
overlap) and counts the union of the ranges covered; `save_new` deletes every segment that
reaches past what this buffer has saved (or loaded) before it writes its own.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from qmlp_common.atomic import atomic_open


class Batch(NamedTuple):
    obs: Tensor         # (K, B, obs_dim)
    action: Tensor      # (K, B, act_dim)
    reward: Tensor      # (K, B, 1)
    next_obs: Tensor    # (K, B, obs_dim)
    not_done: Tensor    # (K, B, 1), 0.0 only on true terminals, never on time limits


class ReplayBuffer:
    FIELDS = ("obs", "action", "reward", "next_obs", "not_done")

    def __init__(self, obs_dim: int, act_dim: int, capacity: int,
                 generators: torch.Generator | list[torch.Generator]) -> None:
        self.capacity = int(capacity)
        self.generators = [generators] if isinstance(generators, torch.Generator) else list(generators)
        self.K = len(self.generators)
        widths = {"obs": obs_dim, "action": act_dim, "reward": 1, "next_obs": obs_dim, "not_done": 1}
        # One row per transition, the fields side by side, so a batch is a single index_select.
        # np.zeros maps untouched pages lazily: memory grows as the buffer fills.
        self.rows = np.zeros((self.K, self.capacity, sum(widths.values())), np.float32)
        self.np: dict[str, np.ndarray] = {}
        self.cols: dict[str, slice] = {}
        c = 0
        for k, w in widths.items():
            self.cols[k] = slice(c, c + w)
            self.np[k] = self.rows[:, :, c : c + w]  # a view
            c += w
        self._rows_t = torch.from_numpy(self.rows).view(self.K * self.capacity, c)
        self._offsets = torch.arange(self.K).mul_(self.capacity).unsqueeze_(1)
        self.total = 0
        """transitions ever added (the log's length)"""
        self.saved = [0] * self.K
        """per seed: transitions already written by save_new"""
        self._kept: dict[int, tuple[Tensor, Tensor, Tensor, Batch]] = {}
        """batch size -> (indices, flat indices, rows, Batch of views of the rows): sample(reuse=True)'s tensors"""

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        """One transition per seed: obs (K, obs_dim) or (obs_dim,) when K = 1; reward, terminated (K,) or scalars."""
        i = self.total % self.capacity
        self.np["obs"][:, i] = obs
        self.np["action"][:, i] = action
        self.np["reward"][:, i, 0] = reward
        self.np["next_obs"][:, i] = next_obs
        self.np["not_done"][:, i, 0] = 1.0 - np.asarray(terminated, np.float32)
        self.total += 1

    def sample(self, batch_size: int, *, reuse: bool = False) -> Batch:
        """(K, B, ...) batch; seed k's indices drawn from seed k's generator.

        reuse: the same draws, written into tensors this buffer keeps, which the next
        reuse=True sample overwrites; no allocation and no new views (a third of the cost of
        a sample, measured: benchmarks/README.md), for a loop that is done with each batch
        before it draws the next (the trainer).
        """
        n = len(self)
        if reuse:
            return self._sample_kept(n, batch_size)
        if self.K == 1:
            idx = torch.randint(0, n, (batch_size,), generator=self.generators[0])
        else:
            idx = torch.stack([torch.randint(0, n, (batch_size,), generator=g) for g in self.generators])
            idx = idx.add_(self._offsets).view(-1)
        rows = self._rows_t.index_select(0, idx).view(self.K, batch_size, -1)
        return Batch(*(rows[..., self.cols[k]] for k in self.FIELDS))

    def _sample_kept(self, n: int, batch_size: int) -> Batch:
        if batch_size not in self._kept:
            idx = torch.empty((self.K, batch_size), dtype=torch.int64)
            rows = torch.empty((self.K * batch_size, self._rows_t.shape[1]))
            view = rows.view(self.K, batch_size, -1)
            self._kept[batch_size] = (idx, idx.view(-1), rows, Batch(*(view[..., self.cols[k]] for k in self.FIELDS)))
        idx, flat, rows, batch = self._kept[batch_size]
        for k, g in enumerate(self.generators):
            torch.randint(0, n, (batch_size,), generator=g, out=idx[k])
        if self.K > 1:
            idx.add_(self._offsets)
        torch.index_select(self._rows_t, 0, flat, out=rows)
        return batch

    # --- checkpoints ----------------------------------------------------------------
    def save_new(self, folder: Path, k: int = 0) -> None:
        """Write seed k's transitions [saved, total) as segments in `folder`; drop segments older than the capacity."""
        folder.mkdir(parents=True, exist_ok=True)
        # Orphans of a killed run: segments (or temp files) past what this buffer saved or loaded.
        # Committed segments all end at or before `saved`; anything beyond is another history.
        for seg in [*folder.glob("seg-*.npz"), *folder.glob(".seg-*.tmp.npz")]:
            if _segment_range(seg)[1] > self.saved[k]:
                seg.unlink()
        start = max(self.saved[k], self.total - self.capacity)
        while start < self.total:
            end = min(self.total, (start // self.capacity + 1) * self.capacity)  # no wrap inside a segment
            a, b = start % self.capacity, (end - 1) % self.capacity + 1
            tmp = folder / f".seg-{start:012d}-{end:012d}.tmp.npz"
            with atomic_open(folder / f"seg-{start:012d}-{end:012d}.npz", tmp) as f:
                np.savez(f, **{name: v[k, a:b] for name, v in self.np.items()})  # type: ignore[arg-type]
            start = end
        self.saved[k] = self.total
        for seg in folder.glob("seg-*.npz"):
            if _segment_range(seg)[1] <= self.total - self.capacity:
                seg.unlink()

    def load(self, folders: Path | list[Path], total: int) -> None:
        """Restore the buffer as it was when `total` transitions had been added (seed k's from folders[k])."""
        folders = [folders] if isinstance(folders, Path) else list(folders)
        if len(folders) != self.K:
            raise ValueError(f"{len(folders)} replay folders for a buffer of {self.K} seeds")
        for k, folder in enumerate(folders):
            self._load_seed(k, Path(folder), total)
        self.total = total
        self.saved = [total] * self.K

    def _load_seed(self, kk: int, folder: Path, total: int) -> None:
        lo = max(0, total - self.capacity)
        covered = np.zeros(total - lo, bool)
        # Orphans of a killed run (module docstring): skip those reaching past `total`; where older
        # ones overlap, the newest file (the resumed run's) is read last and wins.
        segs = sorted(folder.glob("seg-*.npz"), key=lambda p: (p.stat().st_mtime_ns, _segment_range(p)))
        for seg in segs:
            s, e = _segment_range(seg)
            first, last = max(lo, s), e
            if e > total or first >= last:
                continue
            with np.load(seg) as z:
                for k in self.FIELDS:
                    a = first % self.capacity  # a segment never wraps, so neither does its slice
                    self.np[k][kk, a : a + last - first] = z[k][first - s : last - s]
            covered[first - lo : last - lo] = True
        n_covered = int(covered.sum())
        if n_covered != total - lo:
            raise FileNotFoundError(f"{folder}: replay segments cover {n_covered} of the {total - lo} transitions "
                                    "the checkpoint needs; the run directory is incomplete")


def _segment_range(path: Path) -> tuple[int, int]:
    """[start, end) transition numbers of a segment file `seg-<start>-<end>.npz` (or its temp name)."""
    name = path.name.lstrip(".")
    _, s, e = name.split(".")[0].split("-")
    return int(s), int(e)

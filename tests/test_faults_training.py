"""Fault: a training run killed (SIGKILL) again and again, then resumed to completion.

- Three kills at seeded random points of one run, each resumed with `qmlp train --resume`:
  progress.csv ends with every evaluation step exactly once, its numbers are those of the
  same run uninterrupted, and the final actor loads.
- The replay log's orphan segments (written by a checkpoint whose state file never
  landed, because the run was killed in between) never corrupt or block a later resume.
"""

from __future__ import annotations

import os
import random
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.policy_file import load_policy
from tests.train_helpers import last_eval_step, progress_table
from tests.train_helpers import train_child as start
from training.buffer import ReplayBuffer
from training.config import TrainConfig
from training.progress import read_progress
from training.trainer import train

OBS, ACT = 3, 1


def filled(buf: ReplayBuffer, n: int, value: float) -> ReplayBuffer:
    """Add n transitions whose obs hold `value` + their number (so each lineage is recognisable)."""
    for _ in range(n):
        v = value + buf.total
        buf.add(np.full(OBS, v), np.zeros(ACT), 0.0, np.full(OBS, v), False)
    return buf


def fresh(capacity: int = 1000) -> ReplayBuffer:
    return ReplayBuffer(OBS, ACT, capacity, torch.Generator().manual_seed(0))


def test_orphan_segment_of_a_killed_checkpoint_does_not_break_the_next_resume(tmp_path):
    """Killed after seg-100-200 was written but before its state: the resumed run checkpoints at 150."""
    folder = tmp_path / "buffer"
    run1 = filled(fresh(), 100, 0.0)
    run1.save_new(folder)  # checkpoint at 100, state committed
    filled(run1, 100, 0.0)
    run1.save_new(folder)  # seg-100-200 written ... and the state file never was: killed
    assert sorted(p.name for p in folder.glob("seg-*")) == ["seg-000000000000-000000000100.npz",
                                                            "seg-000000000100-000000000200.npz"]
    run2 = fresh()
    run2.load(folder, 100)  # resumed from the state at 100
    filled(run2, 50, 1000.0)  # another history from here on (its transitions differ)
    run2.save_new(folder)  # its next checkpoint lands at 150
    assert not (folder / "seg-000000000100-000000000200.npz").exists(), "the orphan is gone"
    run3 = fresh()
    run3.load(folder, 150)  # raised "replay segments cover 200 of the 150 transitions" before
    np.testing.assert_array_equal(run3.np["obs"][0, :150], run2.np["obs"][0, :150])
    assert run3.np["obs"][0, 120, 0] == 1000.0 + 120, "the resumed run's transitions, not the orphan's"


def segment(folder: Path, buf: ReplayBuffer, start: int, end: int, mtime_ns: int) -> None:
    """Write buf's transitions [start, end) as a segment file, as an older writer left it."""
    np.savez(folder / f"seg-{start:012d}-{end:012d}.npz", **{k: v[0, start:end] for k, v in buf.np.items()})
    os.utime(folder / f"seg-{start:012d}-{end:012d}.npz", ns=(mtime_ns, mtime_ns))


def test_load_ignores_orphans_left_by_an_older_writer(tmp_path):
    """Run directories where an orphan still lies beside the resumed run's segments (written before the fix)."""
    folder = tmp_path / "buffer"
    folder.mkdir()
    killed = filled(fresh(), 200, 0.0)  # history A, killed after writing seg-100-200
    resumed = filled(filled(fresh(), 100, 0.0), 150, 1000.0)  # history B from 100 on
    t = time.time_ns()
    segment(folder, killed, 0, 100, t - 3_000_000_000)
    segment(folder, killed, 100, 200, t - 2_000_000_000)  # the orphan
    segment(folder, resumed, 100, 150, t - 1_000_000_000)
    d = fresh()
    d.load(folder, 150)  # the orphan reaches past 150: skipped
    np.testing.assert_array_equal(d.np["obs"][0, :150], resumed.np["obs"][0, :150])
    segment(folder, resumed, 150, 250, t)  # B went on to a checkpoint at 250: the orphan lies inside it
    e = fresh()
    e.load(folder, 250)  # counted once, and B's newer segments win where they overlap
    np.testing.assert_array_equal(e.np["obs"][0, :250], resumed.np["obs"][0, :250])
    (folder / "seg-000000000150-000000000250.npz").unlink()
    with pytest.raises(FileNotFoundError, match="cover 200 of the 250"):
        fresh().load(folder, 250)  # a real hole is still reported


# --- three kills of a real `qmlp train`, resumed ---------------------------------------------------
# Pendulum episodes are 200 steps; evaluations every 100 steps, checkpoints at the episode end after
# every 200: a kill drops evaluations past the last checkpoint, which the resume must redo once.
CFG = dict(env="Pendulum-v1", algo="td3", actor="qmlp", seed=5, steps=1200, start_steps=200, batch_size=32,
           hidden=16, critic_hidden=32, eval_every=100, eval_episodes=1, checkpoint_every=200, buffer_size=5_000)
KILLS = 3
KILL_SEED = 9


def resumed_at(text: str) -> int:
    """The step of the last "resumed DIR at step N" line of a training log."""
    line = [ln for ln in text.splitlines() if ln.startswith("resumed ")][-1]
    return int(line.split(" at step ")[1].split()[0].replace(",", ""))


@pytest.mark.timeout(240)
def test_three_sigkills_at_random_points_then_resume_to_completion(tmp_path):
    rng = random.Random(KILL_SEED)
    run, log = tmp_path / "run", tmp_path / "train.log"
    args = [f"--{k.replace('_', '-')}={v}" for k, v in CFG.items()] + [f"--out={run}"]
    killed_at = []
    for i in range(KILLS):
        # a random point: once this process has evaluated a random number of steps past where it
        # started (the first run past its first checkpoint, at step 200), plus a short random delay,
        # so the kill lands anywhere: in an update, an evaluation, a checkpoint's writes. A resumed
        # run is only timed from its "resumed" line: before it, progress.csv still holds the killed
        # run's rows, and a fast machine would kill the new process before it resumed at all.
        gap = rng.randrange(50, 150) + (200 if i == 0 else 0)
        delay = rng.uniform(0.0, 0.05)
        proc = start(args if i == 0 else [f"--resume={run}"], log)
        try:
            deadline = time.monotonic() + 90
            while log.read_text().count("resumed ") < i:
                assert proc.poll() is None, f"run {i} ended before resuming:\n" + log.read_text()[-2000:]
                assert time.monotonic() < deadline, f"run {i} never resumed"
                time.sleep(0.01)
            target = (resumed_at(log.read_text()) if i else 0) + gap
            while last_eval_step(run) < target:
                assert proc.poll() is None, f"run {i} ended early:\n" + log.read_text()[-2000:]
                assert time.monotonic() < deadline, f"run {i} never evaluated step {target}"
                time.sleep(0.005)
            time.sleep(delay)
            os.kill(proc.pid, signal.SIGKILL)
            assert proc.wait(timeout=10) == -signal.SIGKILL
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        killed_at.append(last_eval_step(run))
    assert max(killed_at) < CFG["steps"], f"every kill landed before the end: {killed_at}"
    proc = start([f"--resume={run}"], log)
    assert proc.wait(timeout=150) == 0, log.read_text()[-2000:]
    text = log.read_text()
    assert text.count("resumed ") == KILLS, text[-2000:]  # every restart resumed, none started over
    steps = [int(r["step"]) for r in read_progress(run / "progress.csv")]
    assert steps == list(range(0, CFG["steps"] + 1, CFG["eval_every"])), "every evaluation exactly once"
    whole = tmp_path / "uninterrupted"
    train(TrainConfig(**CFG), whole, progress_bar=False, log=lambda *a, **k: None)
    assert progress_table(run) == progress_table(whole), "killed three times and resumed, it is the uninterrupted run"
    pol = load_policy(run / "last.safetensors", obs_dim=3, act_dim=1)
    assert pol.card.train_steps == CFG["steps"]
    assert np.isfinite(pol.numpy_actor()(np.zeros(3, np.float32))).all()
    load_policy(run / "best.safetensors", obs_dim=3, act_dim=1)

"""The replay buffer past its capacity: wrap-around, sampling, checkpoint segments, resume.

Every transition i is recognisable: obs = i, action = -i, reward = 10 i, next_obs = i + 0.5,
terminated on every third. A buffer of capacity C holds the last C of them, whatever the
order of wrapping, saving and loading.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.buffer import ReplayBuffer
from training.config import TrainConfig
from training.progress import read_progress
from training.trainer import train

OBS, ACT = 2, 1


def buffer(capacity: int, seed: int = 0) -> ReplayBuffer:
    return ReplayBuffer(OBS, ACT, capacity, torch.Generator().manual_seed(seed))


def add(buf: ReplayBuffer, n: int) -> ReplayBuffer:
    for _ in range(n):
        i = buf.total
        buf.add(np.full(OBS, i), np.full(ACT, -i), 10.0 * i, np.full(OBS, i + 0.5), i % 3 == 0)
    return buf


def drawn(buf: ReplayBuffer, n: int = 2000) -> np.ndarray:
    """The transition numbers of n sampled rows, after checking each row's fields belong together."""
    b = buf.sample(n)
    i = b.obs[0, :, 0].numpy()
    np.testing.assert_array_equal(b.obs[0].numpy(), np.repeat(i[:, None], OBS, 1))
    np.testing.assert_array_equal(b.action[0, :, 0].numpy(), -i)
    np.testing.assert_array_equal(b.reward[0, :, 0].numpy(), 10 * i)
    np.testing.assert_array_equal(b.next_obs[0, :, 0].numpy(), i + 0.5)
    np.testing.assert_array_equal(b.not_done[0, :, 0].numpy(), (i % 3 != 0).astype(np.float32))
    return i.astype(int)


def test_sampling_draws_only_the_filled_rows():
    buf = add(buffer(10), 3)
    assert len(buf) == 3
    assert set(drawn(buf)) == {0, 1, 2}  # never one of the 7 empty (all-zero) rows, and every filled one


def test_wrap_around_overwrites_the_oldest():
    buf = add(buffer(5), 12)
    assert len(buf) == 5 and buf.total == 12
    assert set(drawn(buf)) == {7, 8, 9, 10, 11}


def test_save_new_across_the_wrap_and_load_after_it(tmp_path):
    folder = tmp_path / "buffer"
    buf = add(buffer(5), 3)
    buf.save_new(folder)  # transitions [0, 3)
    add(buf, 4)  # 5 and 6 overwrite 0 and 1
    buf.save_new(folder)  # [3, 7): crosses the wrap
    loaded = buffer(5)
    loaded.load(folder, 7)
    assert len(loaded) == 5 and loaded.total == 7
    assert set(drawn(loaded)) == {2, 3, 4, 5, 6}
    add(buf, 6)  # 13 in all: nothing of the first segment is still held
    buf.save_new(folder)
    again = buffer(5)
    again.load(folder, 13)
    assert set(drawn(again)) == {8, 9, 10, 11, 12}
    np.testing.assert_array_equal(again.rows, buf.rows)


def test_resume_after_the_wrap_continues_as_the_uninterrupted_buffer(tmp_path):
    folder = tmp_path / "buffer"
    whole = add(buffer(5, seed=1), 7)
    whole.save_new(folder)  # a checkpoint after the wrap
    resumed = buffer(5, seed=1)
    resumed.load(folder, 7)
    add(whole, 6)
    add(resumed, 6)
    np.testing.assert_array_equal(resumed.rows, whole.rows)
    np.testing.assert_array_equal(drawn(resumed, 50), drawn(whole, 50))
    resumed.save_new(folder)  # the resumed run's next checkpoint
    third = buffer(5)
    third.load(folder, 13)
    np.testing.assert_array_equal(third.rows, whole.rows)


@pytest.mark.timeout(120)
def test_training_resumed_after_the_buffer_wrapped_is_the_uninterrupted_run(tmp_path):
    """A 150-transition buffer, a checkpoint at step 200 (wrapped), resumed to 400: the same progress.csv."""
    cfg = dict(env="Pendulum-v1", algo="td3", actor="qmlp", seed=2, steps=400, start_steps=100, batch_size=16,
               hidden=8, critic_hidden=16, eval_every=100, eval_episodes=1, checkpoint_every=200, buffer_size=150)
    quiet = dict(progress_bar=False, log=lambda *a, **k: None)
    train(TrainConfig(**cfg), tmp_path / "whole", **quiet)
    train(TrainConfig(**{**cfg, "steps": 200}), tmp_path / "split", **quiet)  # ends at an episode end
    train(TrainConfig(**cfg), tmp_path / "split", **quiet)  # resumes from the checkpoint at 200

    def table(d):
        return [(r["step"], r["eval_mean_return"], r["episodes"], r["updates"]) for r in read_progress(d / "progress.csv")]

    assert [r[0] for r in table(tmp_path / "split")] == [0, 100, 200, 300, 400]
    assert table(tmp_path / "split") == table(tmp_path / "whole")

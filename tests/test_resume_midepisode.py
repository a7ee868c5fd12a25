"""Checkpoints in the middle of an episode: a batch on an env whose episodes vary in length resumes as a batch.

Hopper-v5 under random actions ends its episodes after 20-100 steps, each seed at its own steps, so a
checkpoint every 150 steps falls inside an episode for every seed. The checkpoint holds the env RNG's
state before that episode's reset and the actions since (training.trainer's docstring); resume replays
them, through the run's perturbations (latencies and dynamics drawn per episode, noise, drops) and the
observation history, and the run goes on as if never stopped.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests.train_helpers import progress_table as table
from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import TrainConfig
from training.trainer import train, train_seeds

PERTURBED = {"obs_latency_steps": [0, 1], "action_latency_steps": [0, 1], "mass_scale": [0.8, 1.2],
             "obs_noise": 0.01, "action_noise": 0.05, "drop_prob": 0.05}
HOPPER = TrainConfig(env="Hopper-v5", algo="td3", actor="qmlp", steps=600, start_steps=200, batch_size=16,
                     hidden=16, critic_hidden=32, eval_every=100, eval_episodes=1, checkpoint_every=150,
                     buffer_size=2000, obs_history=2, perturbations=PERTURBED)
QUIET = dict(progress_bar=False, log=lambda *a, **k: None)


@pytest.mark.timeout(300)
def test_a_batch_stopped_mid_episode_resumes_as_the_uninterrupted_batch(tmp_path):
    seeds = [0, 1]
    whole = [tmp_path / "whole" / f"s{s}" for s in seeds]
    split = [tmp_path / "split" / f"s{s}" for s in seeds]
    train_seeds(HOPPER, seeds, whole, **QUIET)
    train_seeds(dataclasses.replace(HOPPER, steps=350), seeds, split, **QUIET)  # checkpoints at 150, 300, 350
    states = [load_checkpoint(d) for d in split]
    assert [s["t"] for s in states] == [350, 350]  # one step for the batch
    assert all(len(s["episode_actions"]) > 0 for s in states), "the test needs both seeds stopped mid-episode"
    assert len({len(s["episode_actions"]) for s in states}) == 2, "and at different points of their episodes"
    train_seeds(HOPPER, seeds, split, **QUIET)  # resumes the batch at 350, replaying each seed's episode
    for w, s in zip(whole, split, strict=True):
        assert [int(r[0]) for r in table(w)] == list(range(0, 601, 100))
        assert table(s) == table(w)


@pytest.mark.timeout(120)
def test_a_replay_that_disagrees_with_the_checkpoint_is_refused(tmp_path):
    cfg = dataclasses.replace(HOPPER, steps=250, perturbations={})
    train(cfg, tmp_path, **QUIET)
    state = load_checkpoint(tmp_path)
    assert len(state["episode_actions"]) > 0
    state["episode_return"] += 1.0  # as if the env had stepped differently the first time
    save_checkpoint(tmp_path, state, state["t"])
    with pytest.raises(ValueError, match=r"replaying the episode in progress .* did not step deterministically"):
        train(dataclasses.replace(cfg, steps=300), tmp_path, **QUIET)


@pytest.mark.timeout(120)
def test_checkpoints_from_before_replay_still_resume(tmp_path):
    # written at an episode end, with env_rng the state before the next reset and no episode fields
    cfg = TrainConfig(env="Pendulum-v1", algo="td3", actor="qmlp", steps=600, start_steps=200, batch_size=16,
                      hidden=16, critic_hidden=32, eval_every=100, eval_episodes=1, checkpoint_every=200,
                      buffer_size=2000)
    train(cfg, tmp_path / "whole", **QUIET)
    train(dataclasses.replace(cfg, steps=400), tmp_path / "old", **QUIET)  # Pendulum: 400 is an episode end
    state = load_checkpoint(tmp_path / "old")
    assert len(state["episode_actions"]) == 0 and state["env_rng"] is not None
    for key in ("episode_actions", "episode_return", "obs"):
        del state[key]
    save_checkpoint(tmp_path / "old", state, state["t"])
    train(cfg, tmp_path / "old", **QUIET)
    assert table(tmp_path / "old") == table(tmp_path / "whole")
    assert isinstance(load_checkpoint(tmp_path / "old")["episode_actions"], torch.Tensor)

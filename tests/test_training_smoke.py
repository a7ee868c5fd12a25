"""Tiny-budget runs of both algorithms with all four actors: the loop runs, updates, evaluates, saves.

300 steps teach Pendulum nothing measurable, so no return is asserted here: that learning works
is tests/test_training_learning.py's (TD3 + Q-MLP past -400 in 8k steps).
"""

from __future__ import annotations

import numpy as np
import pytest

from policies.arch import ACTOR_KINDS
from policies.policy_file import load_policy
from training.config import TrainConfig
from training.progress import read_progress
from training.trainer import train

TINY = dict(env="Pendulum-v1", steps=300, start_steps=100, batch_size=32, hidden=16, critic_hidden=32,
            eval_every=150, eval_episodes=1, checkpoint_every=150, buffer_size=10_000)


@pytest.mark.parametrize("algo", ["td3", "sac"])
@pytest.mark.parametrize("actor", ACTOR_KINDS)
def test_tiny_run_updates_evaluates_and_saves(tmp_path, algo, actor):
    cfg = TrainConfig(algo=algo, actor=actor, **TINY)
    out = train(cfg, tmp_path, progress_bar=False, log=lambda *a, **k: None)
    assert out["steps"] == 300
    rows = read_progress(tmp_path / "progress.csv")
    assert [int(r["step"]) for r in rows] == [0, 150, 300]
    assert all(r["eval_mean_length"] == 200 for r in rows)  # Pendulum episodes are truncated at 200
    assert rows[0]["updates"] == 0 and rows[-1]["updates"] > 0  # the agent did update
    first = load_policy(tmp_path / "best.safetensors", obs_dim=3, act_dim=1)
    last = load_policy(tmp_path / "last.safetensors", obs_dim=3, act_dim=1)
    assert last.card.spec.kind == actor and last.card.spec.algo == algo and last.card.train_steps == 300
    assert first.card.eval_return == pytest.approx(max(r["eval_mean_return"] for r in rows), rel=1e-5)
    a = last.numpy_actor()(np.array([1.0, 0.0, 0.5]))
    assert a.shape == (1,) and -2.0 <= a[0] <= 2.0
    assert any(p.name.startswith("events") for p in (tmp_path / "tb").iterdir())

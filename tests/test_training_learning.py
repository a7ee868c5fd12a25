"""A learning test that fails if learning is broken: TD3 with the Q-MLP actor on Pendulum-v1.

Random actions score about -1200 to -1500 on Pendulum; a swing-up policy scores above -200.
The run: 7k steps, 500 of them random, batches of 64, learning rates 1e-3. Seed 0 passed -400
by 5k steps (best -97; best.safetensors -488 on the 5 fresh episodes), seeds 1-4 by 6k-7k
(best -128 to -267, fresh -222 to -279). The paper's settings (3e-4, batches of 100, 1k random
steps) need 8k steps for such margins (seed 4 passed -400 only at 8k): 66-71 s against 53-58 s
on a 2-core AMD EPYC. The threshold, -400, leaves room for numerical
changes to the update while failing any run that does not learn.
"""

from __future__ import annotations

import pytest

from training.config import TrainConfig
from training.evaluate import evaluate_policy_file
from training.progress import read_progress
from training.trainer import train

THRESHOLD = -400.0


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_td3_qmlp_learns_pendulum(tmp_path):
    cfg = TrainConfig(env="Pendulum-v1", algo="td3", actor="qmlp", seed=0, steps=7000, start_steps=500,
                      batch_size=64, actor_lr=1e-3, critic_lr=1e-3, eval_every=1000, eval_episodes=3)
    out = train(cfg, tmp_path, progress_bar=False, log=lambda *a, **k: None)
    rows = read_progress(tmp_path / "progress.csv")
    curve = [round(r["eval_mean_return"]) for r in rows]
    assert rows[0]["eval_mean_return"] < -900, f"an untrained actor should score like random actions: {curve}"
    assert out["best_return"] >= THRESHOLD, f"TD3 + Q-MLP did not learn Pendulum in 7k steps: {curve}"
    # the best policy file is the learnt actor: it holds up on episodes it was not selected on
    res = evaluate_policy_file(tmp_path / "best.safetensors", episodes=5, seed=123)
    assert res.mean >= THRESHOLD - 200, f"best.safetensors scores {res.mean:.0f} on fresh episodes"

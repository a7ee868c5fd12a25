"""A learning test that fails if learning is broken: TD3 with the Q-MLP actor on Pendulum-v1.

Random actions score about -1200 to -1500 on Pendulum; a swing-up policy scores above -200.
The reference run (seed 0, 8k steps, 1k random steps) passed -200 by 6k steps and ended near
-90; the threshold, -400, leaves room for numerical changes to the update while failing any
run that does not learn (around 50 s on a loaded 2-core machine).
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
    cfg = TrainConfig(env="Pendulum-v1", algo="td3", actor="qmlp", seed=0, steps=8000, start_steps=1000,
                      eval_every=1000, eval_episodes=3)
    out = train(cfg, tmp_path, progress_bar=False, log=lambda *a, **k: None)
    rows = read_progress(tmp_path / "progress.csv")
    curve = [round(r["eval_mean_return"]) for r in rows]
    assert rows[0]["eval_mean_return"] < -900, f"an untrained actor should score like random actions: {curve}"
    assert out["best_return"] >= THRESHOLD, f"TD3 + Q-MLP did not learn Pendulum in 8k steps: {curve}"
    # the best policy file is the learnt actor: it holds up on episodes it was not selected on
    res = evaluate_policy_file(tmp_path / "best.safetensors", episodes=5, seed=123)
    assert res.mean >= THRESHOLD - 200, f"best.safetensors scores {res.mean:.0f} on fresh episodes"

"""Termination is not truncation: the stored flag, on an env that terminates and on a time limit,
and the TD target that cuts its bootstrap on termination alone.

A `qmlp train` run's replay log (its checkpoint's segments), single and seed-batched, is
compared with the same episodes replayed here from their seed and the stored actions on a plain
`gymnasium.make` env: every transition's `not_done` must be 0 exactly where the env said
`terminated`, and 1 where it said `truncated` (Pendulum-v1's 200-step limit) or neither.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from qmlp_ros.cli.main import main
from tests.rl_helpers import constant_critics, hand_batch, make_agent, set_nets
from training.buffer import ReplayBuffer

SEED = 4


def replay_log(env_id: str, steps: int, tmp_path, batched: bool) -> ReplayBuffer:
    """The replay log of a `qmlp train` run of `steps` random actions (start_steps = steps: no learning).

    batched: the seed-batched trainer (`--seeds`), which stores its transitions on its own path.
    """
    flags = [f"--env={env_id}", "--algo=td3", "--actor=mlp", "--hidden=8", "--critic-hidden=8", f"--steps={steps}",
             f"--start-steps={steps}", f"--eval-every={steps}", "--eval-episodes=1", f"--checkpoint-every={steps}",
             f"--buffer-size={steps}"]
    seed = [f"--seeds={SEED}", f"--out={tmp_path}/run-{{seed}}"] if batched else [f"--seed={SEED}", f"--out={tmp_path}/run-{SEED}"]
    assert main(["train", *flags, *seed]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id)
    buf = ReplayBuffer(env.observation_space.shape[0], env.action_space.shape[0], steps, torch.Generator())
    env.close()
    buf.load(tmp_path / f"run-{SEED}" / "checkpoint" / "buffer", steps)
    return buf


def env_flags(env_id: str, seed: int, buf: ReplayBuffer) -> tuple[np.ndarray, np.ndarray]:
    """(terminated, truncated) per stored transition, from the env itself, replaying the stored actions."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)  # as the trainer: the seed once, then plain resets
    term, trunc = np.zeros(buf.total, bool), np.zeros(buf.total, bool)
    for i in range(buf.total):
        np.testing.assert_allclose(buf.np["obs"][0, i], obs, rtol=1e-5, atol=1e-5, err_msg=f"transition {i}")
        obs, _, term[i], trunc[i], _ = env.step(buf.np["action"][0, i])
        np.testing.assert_allclose(buf.np["next_obs"][0, i], obs, rtol=1e-5, atol=1e-5, err_msg=f"transition {i}")
        if term[i] or trunc[i]:
            obs, _ = env.reset()
    env.close()
    return term, trunc


@pytest.mark.parametrize("batched", [False, True], ids=["single", "seed-batched"])
def test_hopper_terminations_are_stored_as_terminal(tmp_path, batched):
    buf = replay_log("Hopper-v5", 300, tmp_path, batched)
    term, trunc = env_flags("Hopper-v5", SEED, buf)
    assert term.sum() >= 3, f"random actions should make Hopper fall several times in 300 steps, got {term.sum()}"
    assert not trunc.any()
    np.testing.assert_array_equal(buf.np["not_done"][0, :, 0], (~term).astype(np.float32))


@pytest.mark.parametrize("batched", [False, True], ids=["single", "seed-batched"])
def test_time_limit_truncation_is_not_stored_as_terminal(tmp_path, batched):
    buf = replay_log("Pendulum-v1", 400, tmp_path, batched)
    term, trunc = env_flags("Pendulum-v1", SEED, buf)
    assert np.flatnonzero(trunc).tolist() == [199, 399] and not term.any()
    np.testing.assert_array_equal(buf.np["not_done"][0, :, 0], np.ones(400, np.float32))


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_td_target_cuts_the_bootstrap_only_on_termination(algo):
    """Q_1 = 1, Q_2 = 2; target critics 5 and 3 (min 3); gamma 0.5; r = 1, 2, 3, 4; terminal rows 2 and 4.

    y = r + gamma * not_done * 3 = [2.5, 2, 4.5, 4] (SAC's entropy term is made negligible: alpha 1e-9);
    critic loss = mean((1 - y)^2) + mean((2 - y)^2) = (2.25 + 1 + 12.25 + 9) / 4 + (0.25 + 0 + 6.25 + 4) / 4 = 8.75.
    Without the cut (y = [2.5, 3.5, 4.5, 5.5]) it would be 41 / 4 + 21 / 4 = 15.5.
    """
    agent = make_agent(algo, gamma=0.5, init_alpha=1e-9)
    d = agent.state_dict()
    set_nets(agent, critic=constant_critics(1.0, 2.0, d["critic"]), critic_target=constant_critics(5.0, 3.0, d["critic"]))
    agent.update(hand_batch([1.0, 2.0, 3.0, 4.0], [1.0, 0.0, 1.0, 0.0]))
    assert float(agent.losses()["critic_loss"][0]) == pytest.approx(8.75, rel=1e-6)

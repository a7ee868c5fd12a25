"""BipedalWalker episodes depend on their reset RNG state and actions alone (sim_bridge.box2d_world).

Stock gymnasium BipedalWalker keeps one Box2D world across resets, and the same reset state and
actions step differently after another history; make_env's FreshBox2DWorld gives each reset a new
world, which checkpoint replay (training.trainer) needs: a BipedalWalker batch stopped mid-episode
resumes to the uninterrupted run.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from sim_bridge.box2d_world import FreshBox2DWorld
from sim_bridge.envs import make_env
from tests.train_helpers import progress_table as table
from training.checkpoint import load_checkpoint
from training.config import TrainConfig
from training.trainer import train_seeds


def episode_after(env: gym.Env, history: int, actions: np.ndarray) -> tuple[dict, float, np.ndarray]:
    """Run `history` random episodes on `env`, then one with `actions` from the RNG state it is at:
    that state, the episode's return and its last observation."""
    rng = np.random.default_rng(7)
    env.reset(seed=0)
    for _ in range(history):
        for a in rng.uniform(-1, 1, (1600, 4)).astype(np.float32):
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                break
        env.reset()
    state = env.unwrapped.np_random.bit_generator.state
    return (state, *play(env, actions))


def play(env: gym.Env, actions: np.ndarray) -> tuple[float, np.ndarray]:
    obs, _ = env.reset()
    ret = 0.0
    for a in actions:
        obs, r, terminated, _, _ = env.step(a)
        ret += float(r)
        if terminated:
            break
    return ret, obs


def replay_from(env: gym.Env, state: dict, actions: np.ndarray) -> tuple[float, np.ndarray]:
    env.reset(seed=0)
    env.unwrapped.np_random.bit_generator.state = state
    return play(env, actions)


ACTIONS = np.random.default_rng(1).uniform(-1, 1, (200, 4)).astype(np.float32)


def test_make_env_gives_bipedalwalker_a_fresh_world_and_leaves_other_envs_alone():
    assert isinstance(make_env("BipedalWalker-v3"), FreshBox2DWorld)
    assert not isinstance(make_env("Pendulum-v1"), FreshBox2DWorld)


def test_the_same_reset_state_and_actions_step_alike_whatever_came_before():
    state, ret, obs = episode_after(make_env("BipedalWalker-v3"), 1, ACTIONS)
    assert replay_from(make_env("BipedalWalker-v3"), state, ACTIONS) == (ret, pytest.approx(obs, abs=0))
    # why the wrapper exists: gymnasium's own env, one earlier episode, then the same state and actions
    stock_state, stock_ret, _ = episode_after(gym.make("BipedalWalker-v3"), 1, ACTIONS)
    assert stock_state == state
    stock_replay, _ = replay_from(gym.make("BipedalWalker-v3"), state, ACTIONS)
    assert stock_replay != stock_ret, "stock BipedalWalker no longer depends on its history: FreshBox2DWorld can go"


@pytest.mark.timeout(300)
def test_a_bipedalwalker_batch_stopped_mid_episode_resumes_as_the_uninterrupted_batch(tmp_path):
    cfg = TrainConfig(env="BipedalWalker-v3", algo="td3", actor="qmlp", steps=700, start_steps=200, batch_size=16,
                      hidden=16, critic_hidden=32, eval_every=350, eval_episodes=1, checkpoint_every=200,
                      buffer_size=2000)
    seeds = [0, 1]
    whole = [tmp_path / "whole" / f"s{s}" for s in seeds]
    split = [tmp_path / "split" / f"s{s}" for s in seeds]
    quiet = dict(progress_bar=False, log=lambda *a, **k: None)
    train_seeds(cfg, seeds, whole, **quiet)
    train_seeds(dataclasses.replace(cfg, steps=400), seeds, split, **quiet)
    assert all(len(load_checkpoint(d)["episode_actions"]) > 0 for d in split), "stopped mid-episode"
    train_seeds(cfg, seeds, split, **quiet)  # replays each seed's episode: refused if it stepped otherwise
    for w, s in zip(whole, split, strict=True):
        assert table(s) == table(w)

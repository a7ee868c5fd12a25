"""Sim-to-sim parity: `qmlp sim` in lockstep gives `qmlp eval`'s returns, MLP and Q-MLP, two envs."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from qmlp_ros.bag.analysis import read_records
from qmlp_ros.parity import Difference, ParityConfig, check_parity, first_difference, mismatched
from qmlp_ros.testing import random_policy
from sim_bridge.core import SimCore
from tests.ros_helpers import qmlp_cmd

STEPS = {"HalfCheetah-v5": 120, "Hopper-v5": 150}
"""--max-episode-steps per env: short episodes (a random Hopper falls well before 150)"""




def test_mismatched_names_missing_and_differing_episodes():
    assert mismatched([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == []
    assert mismatched([1.0, 2.0 + 1e-6, None], [1.0, 2.0, 3.0]) == [1, 2]
    assert mismatched([1.0], [1.0, 2.0]) == [1]
    assert mismatched([1000.0 + 1e-10], [1000.0]) == []


def test_difference_describes_where():
    d = Difference(1, 7, "observation", 3, 0.5, 0.25)
    assert d.describe() == "episode 1, step 7: observation component 3 differs: ROS 0.5, in-process 0.25 (|diff| 0.25)"
    assert Difference(0, 0, "observation", 2, 1.0, 2.0).describe().startswith("episode 0, reset observation:")


@pytest.mark.ros
@pytest.mark.timeout(150)
@pytest.mark.parametrize(("env", "kind"), [("HalfCheetah-v5", "mlp"), ("HalfCheetah-v5", "qmlp"),
                                           ("Hopper-v5", "mlp")])
def test_parity_lockstep_equals_eval(ros_domain, tmp_path, env, kind):
    pol = random_policy(tmp_path / f"{kind}.safetensors", env, kind)
    bag = tmp_path / "bag"
    rep = check_parity(ParityConfig(str(pol), env, episodes=2, seed=3, max_episode_steps=STEPS[env], bag=str(bag)))
    assert rep.ok, rep.render()
    assert rep.sim_failures == [] and rep.first_difference is None
    assert rep.ros_returns == pytest.approx(rep.eval_returns, abs=1e-9)
    assert rep.ros_lengths == rep.eval_lengths
    if env != "HalfCheetah-v5" or kind != "mlp":
        return
    # --- the locator, on this real bag: a replay that departs is caught where it departs --------
    rec = read_records(bag)
    core = SimCore(env, env_kwargs={"max_episode_steps": STEPS[env]})
    try:
        assert first_difference(rec, pol_actor(pol), core, seed=3, episodes=2) is None
        other = pol_actor(random_policy(tmp_path / "other.safetensors", env, kind, seed=9))
        d = first_difference(rec, other, core, seed=3, episodes=2)
        assert (d.episode, d.step, d.what, d.index) == (0, 1, "action", 0), d.describe()
        d = first_difference(rec, pol_actor(pol), core, seed=4, episodes=2)  # wrong seed: the reset differs
        assert (d.episode, d.step, d.what) == (0, 0, "observation"), d.describe()
        assert d.index is not None and d.ros != d.in_process
        d = first_difference(rec, pol_actor(pol), core, seed=3, episodes=3)
        assert (d.episode, d.what) == (2, "missing_episode")
    finally:
        core.close()
    noisy = SimCore(env, env_kwargs={"max_episode_steps": STEPS[env]}, obs_noise=0.01)
    try:  # observation noise in the replay: the reset observation already departs
        d = first_difference(rec, pol_actor(pol), noisy, seed=3, episodes=2)
        assert (d.episode, d.step, d.what) == (0, 0, "observation"), d.describe()
    finally:
        noisy.close()


@pytest.mark.ros
@pytest.mark.timeout(150)
def test_parity_with_an_observation_history(ros_domain, tmp_path):
    """A history-3 Q-MLP: the policy node keeps the history per episode (restarted at each episode's first
    observation) exactly as `qmlp eval` does, so the ROS loop gives the same episodes."""
    env = "HalfCheetah-v5"
    pol = random_policy(tmp_path / "h3.safetensors", env, "qmlp", seed=5, obs_history=3)
    rep = check_parity(ParityConfig(str(pol), env, episodes=3, seed=11, max_episode_steps=STEPS[env],
                                    bag=str(tmp_path / "bag")))
    assert rep.ok, rep.render()
    assert rep.first_difference is None
    assert rep.ros_returns == pytest.approx(rep.eval_returns, abs=1e-9)
    # what the node and qmlp eval feed the actor: [o_t, o_t-1, o_t-2, a_t-1, a_t-2], the first observation
    # repeated and zero actions at an episode's start (the same weights without the history act otherwise)
    from policies.policy_file import load_policy

    loaded = load_policy(pol)
    actor, policy = loaded.numpy_actor(), loaded.policy()
    core = SimCore(env, env_kwargs={"max_episode_steps": STEPS[env]})
    try:
        o0 = core.reset(seed=11)
        a0 = policy(o0)
        assert np.array_equal(a0, actor(np.concatenate([o0, o0, o0, np.zeros(12)]).astype(np.float32)))
        o1 = core.step(a0).obs
        a1 = policy(o1)
        assert np.array_equal(a1, actor(np.concatenate([o1, o0, o0, a0, np.zeros(6)]).astype(np.float32)))
        assert not np.array_equal(a1, actor(np.concatenate([o1, o1, o1, np.zeros(12)]).astype(np.float32)))
    finally:
        core.close()


def pol_actor(path):
    from policies.policy_file import load_policy

    return load_policy(path).numpy_actor()


@pytest.mark.ros
@pytest.mark.timeout(150)
def test_check_parity_cli_hopper_qmlp(ros_domain, tmp_path):
    pol = random_policy(tmp_path / "q.safetensors", "Hopper-v5", "qmlp", seed=1)
    r = subprocess.run(qmlp_cmd("check-parity", str(pol), "--episodes", "2", "--max-episode-steps", "150", "--json"),
                       capture_output=True, text=True, timeout=140, env=os.environ | {"PYTHONUNBUFFERED": "1"},
                       cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["env"] == "Hopper-v5" and rep["first_difference"] is None
    assert len(rep["ros_returns"]) == 2 and rep["ros_returns"] == pytest.approx(rep["eval_returns"], abs=1e-9)
    assert rep["max_abs_difference"] <= 1e-9
    text = subprocess.run(qmlp_cmd("check-parity", str(tmp_path / "missing.safetensors")), capture_output=True,
                          text=True, timeout=60, cwd=tmp_path)
    assert text.returncode == 2 and "check-parity: error" in text.stderr

"""Sim-to-sim parity: `qmlp sim` in lockstep gives `qmlp eval`'s returns, MLP and Q-MLP, two envs; and over
the robot interface (/joint_states, /odom, /effort_controller/commands), three envs, both command interfaces."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from qmlp_ros.bag.analysis import read_records
from qmlp_ros.parity import Difference, ParityConfig, check_parity, first_difference, mismatched
from qmlp_ros.testing import random_policy
from sim_bridge import topics as T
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


@pytest.mark.ros
@pytest.mark.timeout(150)
def test_perturbed_loop_equals_eval_under_the_same_perturbations(ros_domain, tmp_path):
    """Observation latency, a latency range drawn per episode, drops and dynamics, with a history policy:
    `qmlp sim` lockstep gives `qmlp eval`'s returns under the same settings (one implementation: the core's
    latency, dynamics and drop draws are the bridge's, and a dropped observation reaches neither policy)."""
    from policies.policy_file import load_policy
    from qmlp_ros.launcher import SimConfig, bridge_config, run_sim
    from sim_bridge.params import check_train_perturbations, core_settings
    from training.evaluate import run_episodes

    env, steps = "HalfCheetah-v5", STEPS["HalfCheetah-v5"]
    pol = random_policy(tmp_path / "h2.safetensors", env, "qmlp", seed=2, obs_history=2)
    settings = {"obs_latency_steps": 1, "action_latency_steps": 1, "drop_prob": 0.1, "mass_scale": [0.8, 1.2],
                "friction_scale": [0.9, 1.1], "perturb_seed": 4}
    res = run_sim(SimConfig(env=env, policy=str(pol), bridge=bridge_config(episodes=2, seed=21, **settings),
                            bag=None, max_episode_steps=steps, log_dir=str(tmp_path / "logs")))
    assert res.ok, res.failures
    ros = [e["return"] for e in sorted(res.episodes, key=lambda e: e["episode"])]
    core = SimCore(env, env_kwargs={"max_episode_steps": steps}, **core_settings(check_train_perturbations(settings)))
    try:
        ref = run_episodes(load_policy(pol).policy(), core, 2, 21)  # what qmlp eval runs
    finally:
        core.close()
    assert ros == pytest.approx(ref.returns.tolist(), abs=1e-9)
    assert res.bridge_status.get("dropped", 0) > 0  # drops happened, and still the same episodes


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


# --- the robot interface (issue 13): the same loop over /joint_states, /odom, /effort_controller/commands ---
ANT_KWARGS = {"include_cfrc_ext_in_observation": False}
ROBOT_STEPS = {"HalfCheetah-v5": 100, "Hopper-v5": 120, "Ant-v5": 50}
"""--max-episode-steps per env of the robot-interface parity runs"""


@pytest.fixture(scope="module")
def trained_ant(tmp_path_factory):
    """An Ant-v5 policy from a short `qmlp train --env-kwargs` (issue 13 item 8): 300 steps, a small Q-MLP."""
    from qmlp_ros.cli.main import main

    run = tmp_path_factory.mktemp("ant") / "run"
    assert main(["train", "--env", "Ant-v5", "--env-kwargs", json.dumps(ANT_KWARGS), "--steps", "300",
                 "--start-steps", "100", "--batch-size", "32", "--hidden", "16", "--critic-hidden", "32",
                 "--eval-every", "300", "--eval-episodes", "1", "--checkpoint-every", "300", "--buffer-size", "1000",
                 "--out", str(run)]) == 0
    return run


def test_training_with_env_kwargs_records_them_and_eval_makes_that_env(trained_ant):
    from policies.policy_file import load_policy
    from training.evaluate import evaluate_policy_file

    assert json.loads((trained_ant / "config.json").read_text())["env_kwargs"] == ANT_KWARGS
    card = load_policy(trained_ant / "best.safetensors").card
    assert card.env_kwargs == ANT_KWARGS and card.obs_dim == 27  # 105 with the contact forces
    assert card.layout is not None and card.layout["env_kwargs"] == ANT_KWARGS and card.layout["base_body"] == "torso"
    res = evaluate_policy_file(trained_ant / "best.safetensors", episodes=1)  # what `qmlp eval` runs: the card's env
    assert res.episodes[0].length > 0


def robot_policy(tmp_path, env, request):
    if env == "Ant-v5":
        return request.getfixturevalue("trained_ant") / "best.safetensors"
    return random_policy(tmp_path / "p.safetensors", env, "mlp" if env == "HalfCheetah-v5" else "qmlp", seed=2)


@pytest.mark.ros
@pytest.mark.timeout(200)
@pytest.mark.parametrize("command_interface", ["normalized", "effort"])
@pytest.mark.parametrize("env", ["HalfCheetah-v5", "Hopper-v5", "Ant-v5"])
def test_robot_interface_lockstep_equals_eval(ros_domain, tmp_path, request, env, command_interface):
    """`qmlp sim --interface robot` in lockstep gives `qmlp eval`'s returns: the policy node builds the observation
    from /joint_states (and /odom) with the card's layout, the bridge turns commands back into actions. With effort
    commands too: action x gear / gear is the action bit for bit (float32 actions, integer gears), measured 0.0."""
    pol = robot_policy(tmp_path, env, request)
    bag = tmp_path / "bag"
    rep = check_parity(ParityConfig(str(pol), env, episodes=2, seed=5, max_episode_steps=ROBOT_STEPS[env],
                                    bag=str(bag), interface="robot", command_interface=command_interface))
    assert rep.ok, rep.render()
    assert rep.first_difference is None and rep.ros_lengths == rep.eval_lengths
    assert rep.max_abs_difference is not None and rep.max_abs_difference <= 1e-9
    print(f"{env} {command_interface}: largest |return difference| {rep.max_abs_difference:.3g}")
    # --- the bag: robot topics only, every state answered by its command, analysed like a qmlp-interface bag ---
    from qmlp_ros.bag.analysis import analyze

    a = analyze(bag)
    p, c = a.pairing, a.counts
    assert c.get(T.OBSERVATION, 0) == 0 and c.get(T.ACTION, 0) == 0 and c[T.JOINT_STATES] == p["observations"]
    assert p["interface"] == "robot" and p["unanswered"] == p["stale"] == p["orphans"] == 0
    # the node answers the terminal states too (it cannot tell them; the run's last may come after it was stopped)
    assert p["answered"] >= p["observations"] - 1 and p["terminal_observations"] == 2
    assert p["unstamped"] == 1  # the zero command at deactivate
    assert a.steps["watchdog"] == 0 and a.latency_ms is not None
    assert [e["return"] for e in a.episodes] == pytest.approx(rep.ros_returns, abs=1e-9)
    rec = read_records(bag)
    assert (c.get(T.ODOM, 0) > 0) == (env == "Ant-v5")
    if env == "Ant-v5":  # the free base: one /odom per state, with its stamp
        assert {o.stamp_ns for o in rec.odoms} == {s.stamp_ns for s in rec.joint_states}


@pytest.mark.ros
@pytest.mark.timeout(200)
def test_robot_interface_with_an_observation_history_equals_eval(ros_domain, tmp_path):
    """A history-3 policy through the robot interface: the bridge marks each episode's first /joint_states
    (header.frame_id episode_start) and the robot node starts the history again there, as `qmlp eval` does at
    each reset; without the mark the history would run on across episodes and the second one would differ."""
    env = "HalfCheetah-v5"
    pol = random_policy(tmp_path / "h3.safetensors", env, "qmlp", seed=5, obs_history=3)
    bag = tmp_path / "bag"
    rep = check_parity(ParityConfig(str(pol), env, episodes=3, seed=7, max_episode_steps=ROBOT_STEPS[env],
                                    bag=str(bag), interface="robot", command_interface="normalized"))
    assert rep.ok, rep.render()
    assert rep.first_difference is None and rep.ros_lengths == rep.eval_lengths
    assert rep.ros_returns == pytest.approx(rep.eval_returns, abs=1e-9)

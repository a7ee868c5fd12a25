"""Closed-loop scenario tests written with the `closed_loop` fixture (qmlp_ros/testing.py).

Each starts recorder, policy node and bridge over real DDS and asserts on the bag:
noise degrades returns, latency k shows as k steps in the pairing, the watchdog takes over
when the policy node dies.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from policies.policy_file import load_policy
from qmlp_ros.testing import ClosedLoop, leased_domain, random_policy
from sim_bridge import topics as T
from sim_bridge.core import SimCore
from training.evaluate import run_episodes

pytestmark = [pytest.mark.ros]
ROOT = Path(__file__).resolve().parent.parent
DECENT = [ROOT / "policies/shipped/HalfCheetah-v5-td3-qmlp.safetensors",
          ROOT / "runs/HalfCheetah-v5-td3-qmlp-s0/best.safetensors"]
"""a trained HalfCheetah actor, shipped or from the local training run; else Pendulum is trained"""
ACTION_NOISE_LEVELS = (0.0, 0.1, 0.25)
LATENCY = (3, 2, 40)
"""the latency test's (action latency steps, observation latency steps, episode steps)"""


@pytest.fixture(scope="module")
def decent_policy(tmp_path_factory) -> tuple[Path, str, int]:
    """(policy file, env, max_episode_steps) of a policy that does better than chance."""
    out = tmp_path_factory.mktemp("decent")
    for p in DECENT:
        if p.is_file():
            dst = out / "policy.safetensors"
            shutil.copyfile(p, dst)  # a training run may rewrite best.safetensors meanwhile
            return dst, "HalfCheetah-v5", 200
    from training.config import TrainConfig
    from training.trainer import train

    cfg = TrainConfig(env="Pendulum-v1", algo="td3", actor="qmlp", steps=4000, start_steps=1000, batch_size=64,
                      hidden=32, critic_hidden=64, eval_every=2000, eval_episodes=1, checkpoint_every=4000,
                      buffer_size=10_000)
    train(cfg, out / "run", progress_bar=False, log=lambda *a, **k: None)
    return out / "run" / "best.safetensors", "Pendulum-v1", 200


@pytest.fixture(scope="module")
def lockstep_runs(decent_policy, tmp_path_factory) -> dict:
    """The lockstep loops of the tests below, run at once, each in a ROS domain of its own (lockstep: what they
    record does not depend on what else runs; one after the other they took four start-ups and shutdowns):
    ("noise", sigma) -> the decent policy under each ACTION_NOISE_LEVELS sigma, "latency" -> a random policy
    under LATENCY's action and observation latency."""
    policy, env, steps = decent_policy
    k_act, k_obs, lat_steps = LATENCY
    tmp = tmp_path_factory.mktemp("lockstep")
    runs = {("noise", sigma): (policy, env, {"episodes": 2, "max_episode_steps": steps, "action_noise": sigma})
            for sigma in ACTION_NOISE_LEVELS}
    runs["latency"] = (random_policy(tmp / "p.safetensors"), "HalfCheetah-v5",
                       {"episodes": 1, "max_episode_steps": lat_steps, "action_latency_steps": k_act,
                        "obs_latency_steps": k_obs})
    with contextlib.ExitStack() as stack:
        loops = {}
        for i, (key, (pol, env_id, kw)) in enumerate(runs.items()):
            stack.enter_context(leased_domain())  # os.environ's ROS_DOMAIN_ID while the loop starts: its parts' own
            (d := tmp / f"run{i}").mkdir()
            starter = ClosedLoop(d)
            stack.callback(starter.close)  # any part still running at the end is stopped by PID
            loops[key] = starter.start(pol, env_id, **kw)
        return {key: loop.finish() for key, loop in loops.items()}


@pytest.mark.timeout(150)
def test_action_noise_degrades_returns_monotonically(lockstep_runs, decent_policy):
    """Returns fall with each action-noise level, and each level's are the in-process evaluation's (the bridge's
    noise is the paper's model with eval's seeding)."""
    policy, env, steps = decent_policy
    means = []
    for sigma in ACTION_NOISE_LEVELS:
        run = lockstep_runs[("noise", sigma)]
        a = run.analysis
        assert a.returns["n"] == 2 and a.steps["watchdog"] == 0 and a.pairing["unanswered"] == 0
        assert a.pairing["lag_steps"] == {"0": 2 * steps}  # lockstep: every action answers its own step
        # the bridge's noise is the paper's model with eval's seeding: the same returns as in-process
        core = SimCore(env, action_noise=sigma, env_kwargs={"max_episode_steps": steps})
        try:
            ref = run_episodes(load_policy(policy).numpy_actor(), core, 2, seed=0)
        finally:
            core.close()
        np.testing.assert_allclose(run.returns, ref.returns, rtol=1e-12, atol=1e-9)
        means.append(a.returns["mean"])
    assert all(b < a for a, b in zip(means, means[1:], strict=False)), f"means over {ACTION_NOISE_LEVELS}: {means}"


@pytest.mark.timeout(150)
def test_latency_k_shows_as_k_steps_in_the_pairing(lockstep_runs):
    k_act, k_obs, steps = LATENCY
    run = lockstep_runs["latency"]
    lags = run.lags
    assert len(lags) == steps
    # the first k_act steps apply the safe action that fills the latency line: it answers nothing
    assert [lg.lag_steps for lg in lags[:k_act]] == [None] * k_act
    assert all(lg.lag_steps == k_act for lg in lags[k_act:]), [lg.lag_steps for lg in lags]
    assert run.analysis.pairing["lag_steps"] == {str(k_act): steps - k_act}
    # observation latency: the policy sees the reset observation k_obs more times, then the env moves on
    obs = [o.values for o in sorted(run.records.observations, key=lambda o: o.stamp_ns)]
    assert all(o == obs[0] for o in obs[: k_obs + 1])
    assert obs[k_obs + 1] != obs[0]
    assert run.analysis.steps["watchdog"] == 0


@pytest.mark.timing
@pytest.mark.timeout(120)
def test_watchdog_shows_when_the_policy_node_dies(closed_loop, tmp_path):
    steps, timeout = 80, 0.05
    loop = closed_loop.start(random_policy(tmp_path / "p.safetensors"), "HalfCheetah-v5", episodes=2,
                             max_episode_steps=steps, watchdog_timeout=timeout)
    assert set(loop.pids) == {"recorder", "policy_node", "bridge"}
    loop.wait_for_episodes(1)
    killed_ns = time.time_ns()  # the recorder's log times are on this clock (DDS reception time)
    loop.kill("policy_node")  # SIGKILL by PID, mid-run
    run = loop.finish()
    a, recs = run.analysis, sorted(run.records.steps, key=lambda s: s.stamp_ns)
    assert len(recs) == 2 * steps and a.returns["n"] == 2, "the bridge kept stepping to the end"
    wd = [s for s in recs if s.flags & T.FLAG_WATCHDOG]
    before = [s for s in recs if s.log_ns < killed_ns]
    after = [s for s in recs if s.log_ns > killed_ns + 500_000_000]  # past any action still in flight
    # a loaded machine may miss the odd 50 ms deadline while the policy lives; after its death, every step.
    # (The first episode's last steps may reach the recorder just after the launcher heard the episode end.)
    assert len(before) >= steps - 5 and sum(bool(s.flags & T.FLAG_WATCHDOG) for s in before) <= len(before) // 10
    assert len(after) > steps // 2 and all(s.flags & T.FLAG_WATCHDOG for s in after)
    assert all(s.action_stamp_ns is None and not any(s.action) for s in wd), "safe action (zeros), answering nothing"
    assert a.steps["watchdog"] == len(wd) == run.result.bridge_status["watchdog"]
    gaps = np.diff([s.log_ns for s in after]) / 1e9
    assert np.median(gaps) >= timeout * 0.9, "each watchdog step waited the timeout"

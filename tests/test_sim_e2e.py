"""`qmlp sim` end to end over real DDS: bag read back, counts, returns, parity, swap, SIGINT."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from policies.policy_file import load_policy
from qmlp_ros.bag.analysis import analyze, read_records
from qmlp_ros.bag.reader import iter_messages, message_counts, read_run_metadata, read_summary
from qmlp_ros.swap_client import swap
from qmlp_ros.testing import random_policy
from sim_bridge import topics as T
from sim_bridge.core import SimCore
from tests.ros_helpers import qmlp_cmd, wait_for
from training.evaluate import run_episodes

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"




def sim(tmp_path, *args, timeout=240):
    return subprocess.run(qmlp_cmd("sim", "--env", ENV, *args), capture_output=True, text=True, timeout=timeout,
                          env=os.environ | {"PYTHONUNBUFFERED": "1"}, cwd=tmp_path)


@pytest.mark.timeout(300)
def test_sim_lockstep_bag_counts_returns_and_parity(ros_domain, tmp_path):
    pol = random_policy(tmp_path / "p.safetensors", seed=0)
    bag = tmp_path / "bag"
    r = sim(tmp_path, "--policy", str(pol), "--episodes", "2", "--max-episode-steps", "150", "--bag", str(bag),
            "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout)
    assert res["ok"] and len(res["episodes"]) == 2
    printed = [e["return"] for e in res["episodes"]]

    # --- the bag, read back by the mcap library's ROS 2 decoder ---------------------------
    summary = read_summary(bag)
    counts = message_counts(bag)
    assert counts == summary.counts()
    meta = read_run_metadata(bag)
    assert meta["recorded_counts"] == counts
    assert meta["policy_sha256"] == [load_policy(pol).sha256]
    bridge, policy = res["bridge_status"], res["policy_status"]
    assert counts[T.STEP] == bridge["steps"] == 300
    assert counts[T.ACTION] == policy["actions"]
    assert counts[T.OBSERVATION] == policy["observations"]
    assert counts[T.CLOCK] == counts[T.JOINT_STATES] == counts[T.OBSERVATION]
    # qmlp sim's own check of the bag against the bridge's counts: one step message per step, a clock tick and
    # joint state per step and per reset (one per episode); equal, so the run is ok
    assert res["bag_counts"] == {T.STEP: {"published": 300, "recorded": 300},
                                 T.CLOCK: {"published": 302, "recorded": 302},
                                 T.JOINT_STATES: {"published": 302, "recorded": 302}}
    n_decoded = sum(1 for _ in iter_messages(bag, topics=[T.STEP]))
    assert n_decoded == 300

    # --- returns recomputed from the recorded rewards equal those qmlp sim printed -----------
    a = analyze(bag)
    assert [e["return"] for e in a.episodes] == pytest.approx(printed, abs=1e-9)
    assert a.steps["watchdog"] == 0 and a.pairing["unanswered"] == 0

    # --- parity: the same returns as in-process evaluation, same policy and seeds -------------
    core = SimCore(ENV, env_kwargs={"max_episode_steps": 150})
    ref = run_episodes(load_policy(pol).numpy_actor(), core, 2, seed=0)
    np.testing.assert_allclose(printed, ref.returns, rtol=0, atol=1e-9)


def _observations_and_actions(bag):
    rec = read_records(bag)
    obs = {o.stamp_ns: np.array(o.values) for o in rec.observations}
    return rec, obs


@pytest.mark.timeout(300)
def test_swap_during_run_changes_actions_at_the_recorded_step(closed_loop, tmp_path):
    pa = random_policy(tmp_path / "a.safetensors", seed=1)
    pb = random_policy(tmp_path / "b.safetensors", seed=2)
    loop = closed_loop.start(pa, env=ENV, episodes=3, max_episode_steps=2000)
    loop.wait_for_episodes(1)  # a whole episode on policy a, however slow the machine
    ok, reason = swap(str(pb), timeout=20)  # what `qmlp swap` calls, without a process start-up
    assert ok, reason
    run = loop.finish()
    rec, obs = _observations_and_actions(run.bag)
    swaps = [m.value for m in rec.active_policy if m.value.get("swaps")]
    assert len(swaps) == 1, "the swap is in the bag"
    since = swaps[0]["since_stamp_ns"]
    act_a, act_b = load_policy(pa).numpy_actor(), load_policy(pb).numpy_actor()
    before = after = 0
    for s in rec.steps:  # every applied action answers its own observation: no step missed
        assert s.flags == 0 and s.action_stamp_ns is not None
        x = obs[s.action_stamp_ns].astype(np.float32)
        want = (act_a if s.action_stamp_ns < since else act_b)(x)
        np.testing.assert_array_equal(np.array(s.action), want.astype(np.float64))
        before += s.action_stamp_ns < since
        after += s.action_stamp_ns >= since
    assert before >= 2000 and after > 10 and before + after == 6000
    assert analyze(run.bag).swaps[0]["effect"]["delay_steps"] == 0


@pytest.mark.timeout(200)
def test_sigint_gives_finished_bag(ros_domain, tmp_path):
    pol = random_policy(tmp_path / "p.safetensors", seed=3)
    bag = tmp_path / "bag"
    p = subprocess.Popen(qmlp_cmd("sim", "--env", ENV, "--policy", str(pol), "--episodes", "50", "--bag", str(bag)),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                         env=os.environ | {"PYTHONUNBUFFERED": "1"}, start_new_session=True,
                         # SIGINT as Ctrl-C gives it, even when the suite was started in the background with it ignored
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        wait_for(lambda: (bag / "metadata.yaml").exists() or any(bag.glob("*.mcap")), 60, what="the bag")
        time.sleep(6)
        os.kill(p.pid, signal.SIGINT)
        out, _ = p.communicate(timeout=150)  # an orderly stop of three parts; slow under load
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
    assert p.returncode != 0 and "interrupted" in out, out
    summary = read_summary(bag)  # a complete file: summary and statistics present
    assert summary.counts()[T.STEP] > 0
    assert (bag / "metadata.yaml").is_file()
    assert read_run_metadata(bag)["recorded_counts"][T.STEP] == summary.counts()[T.STEP]


@pytest.mark.timeout(200)
def test_sim_robot_interface_summary_and_bag_analyze_agree(ros_domain, tmp_path):
    """`qmlp sim --interface robot`: the loop over /joint_states and /effort_controller/commands alone (no
    /qmlp/observation or /qmlp/action in the bag), and what its summary prints is what `qmlp bag analyze` finds."""
    pol = random_policy(tmp_path / "p.safetensors", seed=3)
    bag = tmp_path / "bag"
    r = sim(tmp_path, "--policy", str(pol), "--episodes", "2", "--max-episode-steps", "80", "--bag", str(bag),
            "--interface", "robot")
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "robot interface (effort commands)" in out and "policy node, state to command: p50" in out
    assert "bridge: watchdog 0, late 0, missing 0, rejected 0, clipped 0, dropped 0" in out
    printed = [float(line.split("return")[1].split()[0]) for line in out.splitlines() if "episode " in line
               and ": return" in line]
    counts = message_counts(bag)
    assert counts[T.JOINT_STATES] == counts[T.CLOCK] == 162 and T.OBSERVATION not in counts
    assert counts[T.EFFORT_COMMANDS] == 162 + 1  # every state answered, and the zero command at deactivate
    a = subprocess.run(qmlp_cmd("bag", "analyze", str(bag), "--json"), capture_output=True, text=True, timeout=60)
    assert a.returncode == 0, a.stderr
    d = json.loads(a.stdout)
    assert [round(e["return"], 2) for e in d["episodes"]] == pytest.approx(printed, abs=0.006)
    assert d["run"]["interface"] == "robot" and d["run"]["command_interface"] == "effort"
    assert d["pairing"]["unanswered"] == 0 and d["pairing"]["answered"] == 162 and d["steps"]["watchdog"] == 0
    assert d["latency_ms"]["p50"] > 0 and d["policy_latency_ms"]["p50"] > 0
    text = subprocess.run(qmlp_cmd("bag", "analyze", str(bag)), capture_output=True, text=True, timeout=60).stdout
    assert "162 states, 162 commands" in text and "unstamped 1" in text and "(state to command, recorder times)" in text

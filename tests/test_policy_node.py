"""The policy node over real DDS: answers, bad observations, swaps accepted and rejected."""

from __future__ import annotations

import array
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from policies.arch import ActorSpec
from policies.networks import make_actor
from policies.policy_file import PolicyCard, load_policy, save_policy
from sim_bridge import topics
from tests.ros_helpers import qmlp_cmd, wait_for

pytestmark = [pytest.mark.ros]


def write_policy(path, obs=17, act=6, seed=0, kind="qmlp"):
    spec = ActorSpec.build(kind, obs, act, 32, kappa=1.0)
    actor = make_actor(spec, -np.ones(act), np.ones(act), seed=seed)
    save_policy(path, PolicyCard("HalfCheetah-v5", spec, [-1.0] * act, [1.0] * act), actor.state_dict())
    return path


class Peer:
    """An in-process stand-in for the bridge: publishes observations, collects actions."""

    def __init__(self):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("test_peer", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.actions: list[JointState] = []
        self.active: list[dict] = []
        self.status: list[dict] = []
        self.pub = self.node.create_publisher(JointState, topics.OBSERVATION, topics.qos("loop"))
        self.node.create_subscription(JointState, topics.ACTION, self.actions.append, topics.qos("loop"))
        self.node.create_subscription(String, topics.ACTIVE_POLICY, lambda m: self.active.append(json.loads(m.data)),
                                      topics.qos("latched"))
        self.node.create_subscription(String, topics.POLICY_STATUS, lambda m: self.status.append(json.loads(m.data)),
                                      topics.qos("latched"))
        self.k = 0

    def spin(self, seconds=0.05):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def wait(self, pred, timeout=20.0, what="condition"):
        def check():
            self.ex.spin_once(timeout_sec=0.02)
            return pred()
        return wait_for(check, timeout, interval=0, what=what)

    def send(self, obs) -> int:
        """Publish one observation with a fresh stamp; return the stamp in ns."""
        self.k += 1
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(self.k * 50_000_000, 1_000_000_000)
        m.position = array.array("d", np.asarray(obs, np.float64).tobytes())
        self.pub.publish(m)
        return self.k * 50_000_000

    def answer(self, obs, timeout=10.0) -> np.ndarray:
        n = len(self.actions)
        stamp = self.send(obs)
        self.wait(lambda: len(self.actions) > n, timeout, "an action")
        a = self.actions[-1]
        assert topics.stamp_to_ns(a.header.stamp) == stamp
        return np.array(a.effort)

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def peer(ros_domain):
    p = Peer()
    try:
        yield p
    finally:
        p.close()


def start_node(procs, policy, *extra):
    node = procs.start(qmlp_cmd("policy-node", "--policy", str(policy), *extra), "policy_node")
    return node


def connected(peer, node):
    peer.wait(lambda: peer.pub.get_subscription_count() > 0 and peer.active, 30, "the policy node")
    assert node.alive(), node.output()


@pytest.mark.timeout(90)
def test_answers_swaps_and_rejections(procs, peer, tmp_path):
    pdir = tmp_path / "policies"
    pdir.mkdir()
    p0 = write_policy(pdir / "a.safetensors", seed=0)
    p1 = write_policy(pdir / "b.safetensors", seed=1)
    node = start_node(procs, p0, "--policy-dir", str(pdir))
    connected(peer, node)
    rng = np.random.default_rng(0)
    x = rng.normal(size=17)
    ref0 = load_policy(p0).numpy_actor()(x.astype(np.float32))
    ref1 = load_policy(p1).numpy_actor()(x.astype(np.float32))
    np.testing.assert_array_equal(peer.answer(x), ref0.astype(np.float64))

    # --- bad observations: no action, counted -----------------------------------------
    n = len(peer.actions)
    peer.send(np.ones(5))
    peer.send(np.array([np.nan] * 17))
    peer.send(np.array([np.inf] * 17))
    np.testing.assert_array_equal(peer.answer(x), ref0)  # the node is still serving
    assert len(peer.actions) == n + 1

    # --- rejected swaps: the reason names the problem; the old policy stays ---------------
    def swap(path):
        r = subprocess.run(qmlp_cmd("swap", str(path)), capture_output=True, text=True, timeout=60,
                           env=os.environ | {"PYTHONUNBUFFERED": "1"})
        return r.returncode, r.stdout.strip()

    corrupt = pdir / "corrupt.safetensors"
    corrupt.write_bytes(p1.read_bytes()[:-64])
    wrong = write_policy(pdir / "hopper.safetensors", obs=11, act=3)
    outside = write_policy(tmp_path / "outside.safetensors", seed=2)
    link = pdir / "link.safetensors"
    link.symlink_to(outside)
    for path, why in ((pdir / "missing.safetensors", "no such file"), (corrupt, "truncated"),
                      (wrong, "made for obs_dim 11, act_dim 3"), (outside, "outside policy_dir"),
                      (link, "outside policy_dir")):
        rc, out = swap(path)
        assert rc == 1 and out.startswith("rejected:") and why in out, out
        np.testing.assert_array_equal(peer.answer(x), ref0)

    # --- accepted swap: the next observation is answered by the new policy -------------------
    rc, out = swap(p1)
    assert rc == 0 and out.startswith("accepted"), out
    np.testing.assert_array_equal(peer.answer(x), ref1)
    peer.wait(lambda: any(a["sha256"] == load_policy(p1).sha256 for a in peer.active), 10, "active_policy")
    swap_msg = [a for a in peer.active if a["sha256"] == load_policy(p1).sha256][-1]
    assert swap_msg["since_stamp_ns"] == topics.stamp_to_ns(peer.actions[-1].header.stamp)

    peer.wait(lambda: peer.status and peer.status[-1]["swaps"] == 1, 10, "status")
    st = peer.status[-1]
    assert st["bad_length"] == 1 and st["non_finite"] == 2 and st["rejected_swaps"] == 5
    assert node.stop() == 0


@pytest.mark.timeout(60)
def test_bad_initial_policy_exits_with_reason(procs, tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x80\x04garbage")
    node = start_node(procs, bad)
    assert node.wait(30) == 2
    assert "not a qmlp policy file" in node.output() or "pickle" in node.output()


def test_cli_help_lists_ros_commands():
    out = subprocess.run([sys.executable, "-m", "qmlp_ros", "--help"], capture_output=True, text=True, timeout=60)
    assert "policy-node" in out.stdout and "swap" in out.stdout


@pytest.mark.timeout(90)
def test_waits_for_its_action_subscribers_before_taking_observations(procs, peer, tmp_path):
    """--wait-for-action-subscribers 2: no observation subscription until /qmlp/action has 2 subscribers
    (qmlp sim's bridge and recorder), so the bridge, which waits for that subscription, starts only then."""
    node = start_node(procs, write_policy(tmp_path / "p.safetensors"), "--wait-for-action-subscribers", "2")
    peer.wait(lambda: peer.active, 30, "the policy node's latched active policy")
    peer.spin(1.0)
    assert node.alive(), node.output()
    assert peer.pub.get_subscription_count() == 0, "one action subscriber (the peer) is not enough"
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    second = rclpy.create_node("second_action_subscriber", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(second)
    try:
        got = []
        second.create_subscription(JointState, topics.ACTION, got.append, topics.qos("loop"))
        peer.wait(lambda: peer.pub.get_subscription_count() > 0, 30, "the observation subscription")
        x = np.random.default_rng(1).normal(size=17)
        peer.answer(x)
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert got, "the second subscriber heard the first action too"
    finally:
        ex.shutdown()
        second.destroy_node()
        rclpy.shutdown(context=ctx)

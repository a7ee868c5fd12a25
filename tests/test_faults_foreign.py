"""Fault: a foreign publisher on /qmlp/observation and /qmlp/action while the loop runs.

The stranger (a node in this test process, loopback only, in the test's own ROS domain)
sends bounded bursts of bad messages: wrong lengths (empty, short, long, 10^6 elements),
NaN, +Inf, -Inf; actions stamped with no observation's stamp and with the current one.
Nothing may crash; every bad message is counted (policy_status bad_length/non_finite,
bridge_status rejected/stale); nothing non-finite reaches MuJoCo (the bag's applied
actions) or the actor (the policy node answers only the bridge's observations); the loop's
own steps keep coming during the bursts.

The flood can overflow a DDS transport queue (a shared-memory port, a socket buffer) and take a
sample of the loop's own with it. Fast DDS resends a lost reliable sample at the writer's next
heartbeat, every 3 s by default (Fast DDS 2.14); in lockstep nothing else is in flight, so the loop
waits that long. That happened once in CI at the 1 s watchdog this test used to run with: the
watchdog's safe action stepped in (correct behaviour, but not what is under test here). The test
therefore runs with WATCHDOG_S above one heartbeat period and bounds the longest wait of the loop
by one heartbeat repair (STALL_S). Every project process now runs with a 100 ms writer heartbeat
(sim_bridge/fastdds_profiles.xml, README "DDS"); the bounds stay those of Fast DDS's 3 s default,
which a user's own profiles file brings back.
"""

from __future__ import annotations

import array
import json
import math
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from qmlp_ros.bag.reader import iter_messages, read_run_metadata, read_summary
from qmlp_ros.testing import random_policy as small_policy
from sim_bridge import topics as T
from sim_bridge.envs import env_info
from tests.ros_helpers import wait_for

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"
INFO = env_info(ENV)
FOREIGN = "foreign"
"""header.frame_id of every foreign message, so the bag tells them from the loop's"""
FOREIGN_SEC = 1_000_000
"""foreign observations are stamped from here on: a sim time this run never reaches"""
HUGE = 10**6
BURSTS, PER_BURST, PAUSE_S = 4, 100, 0.25
"""bounded: 4 bursts of 100 observations + 100 actions, back to back, 0.25 s apart (+ 3 huge each)"""
HEARTBEAT_S = 3.0
"""Fast DDS 2.14's default heartbeat period: when a lost reliable sample is resent at the latest"""
WATCHDOG_S = HEARTBEAT_S + 2.0
"""the bridge's watchdog_timeout here: above one lost-and-resent sample"""
STALL_S = HEARTBEAT_S + 0.5
"""the longest the loop's steps may pause during the bursts: one heartbeat repair (quiet: < 0.2 s)"""




def bad_values(i: int, n: int) -> tuple[list[float] | array.array, str]:
    """The i-th bad vector for a topic of n values, and what the receiver must count it as."""
    kind = i % 6
    if kind == 0:
        return [], "length"
    if kind == 1:
        return [0.1] * (n - 1), "length"
    if kind == 2:
        return [0.1] * (n + 1), "length"
    v = [0.1] * n
    v[i % n] = (math.nan, math.inf, -math.inf)[kind - 3]
    return v, "non_finite"


class Stranger:
    """A node of its own rclpy context that publishes on the loop's topics and hears its observations."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState

        self.JointState = JointState
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("stranger", context=self.ctx, start_parameter_services=False)
        self.obs_pub = self.node.create_publisher(JointState, T.OBSERVATION, T.qos("loop"))
        self.act_pub = self.node.create_publisher(JointState, T.ACTION, T.qos("loop"))
        self.latest_ns = 0  # stamp of the bridge's latest observation heard

        def on_obs(m):
            if m.header.frame_id != FOREIGN:
                self.latest_ns = T.stamp_to_ns(m.header.stamp)

        self.node.create_subscription(JointState, T.OBSERVATION, on_obs, T.qos("loop"))
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.stop = threading.Event()
        self.thread.start()

    def _spin(self) -> None:
        while not self.stop.is_set() and self.ctx.ok():
            self.ex.spin_once(timeout_sec=0.05)

    def msg(self, stamp_ns: int, field: str, values):
        m = self.JointState()
        m.header.frame_id = FOREIGN
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        setattr(m, field, values if isinstance(values, array.array) else array.array("d", values))
        return m

    def close(self) -> None:
        import rclpy

        self.stop.set()
        self.thread.join(timeout=2)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@pytest.mark.timeout(120)
def test_foreign_garbage_on_observation_and_action_is_counted_and_never_applied(closed_loop, tmp_path):
    from rclpy.duration import Duration

    loop = closed_loop.start(small_policy(tmp_path / "p.safetensors"), ENV, episodes=0, max_episode_steps=300,
                             watchdog_timeout=WATCHDOG_S, check=False)
    status = lambda: loop.sim.monitor.bridge_status or {}  # noqa: E731
    wait_for(lambda: status().get("steps", 0) >= 300, 60, what="the loop running")
    stranger = Stranger()
    try:
        # the bridge and the recorder hear actions; the policy node, the recorder (and we) observations
        wait_for(lambda: stranger.act_pub.get_subscription_count() >= 2 and
                 stranger.obs_pub.get_subscription_count() >= 3 and stranger.latest_ns, 20, what="matching")
        time.sleep(0.5)
        expect_obs = {"length": 0, "non_finite": 0}
        sent_act = 0
        huge = array.array("d", bytes(8 * HUGE))  # 10^6 zeros, 8 MB
        t_start = time.time_ns()
        for b in range(BURSTS):
            for i in range(PER_BURST):
                j = b * PER_BURST + i
                v, kind = bad_values(j, INFO.obs_dim)
                stranger.obs_pub.publish(stranger.msg((FOREIGN_SEC + j) * 1_000_000_000, "position", v))
                expect_obs[kind] += 1
                v, _ = bad_values(j, INFO.act_dim)
                # half answer no observation (stale), half the current one (rejected, or stale if late)
                stamp = stranger.latest_ns if j % 2 else 0
                stranger.act_pub.publish(stranger.msg(stamp, "effort", v))
                sent_act += 1
            if b < 3:
                stranger.obs_pub.publish(stranger.msg((FOREIGN_SEC + 10_000 + b) * 1_000_000_000, "position", huge))
                expect_obs["length"] += 1
                stranger.act_pub.publish(stranger.msg(stranger.latest_ns, "effort", huge))
                sent_act += 1
            time.sleep(PAUSE_S)
        t_end = time.time_ns()
        for pub in (stranger.obs_pub, stranger.act_pub):
            assert pub.wait_for_all_acked(Duration(seconds=10)), "every foreign message delivered"
        time.sleep(1.0)  # let the nodes take what was delivered
        assert all(p.poll() is None for p in loop.sim.procs.values()), "no part crashed"
    finally:
        stranger.close()
    loop.stop()
    run = loop.finish()
    assert not run.result.failures, run.result.failures

    # --- every bad message counted -----------------------------------------------------------
    m = re.search(r"policy_node counts: (\{.*\})", Path(run.result.logs["policy_node"]).read_text())
    policy = json.loads(m.group(1))
    assert policy["bad_length"] == expect_obs["length"] and policy["non_finite"] == expect_obs["non_finite"], policy
    bridge = read_run_metadata(run.bag)["bridge_status"]  # the last one, published at exit
    flag_at = T.STEP_FIELDS.index("flags")
    wd_at = [round((x.log_time - t_start) / 1e9, 3) for x in iter_messages(run.bag, topics=[T.STEP])
             if int(x.msg.position[flag_at]) & T.FLAG_WATCHDOG]
    assert bridge["state"] == "stopped" and bridge["watchdog"] == 0, (
        f"watchdog steps at {wd_at} s after the bursts began (they lasted {(t_end - t_start) / 1e9:.2f} s); {bridge}")
    assert bridge["rejected"] + bridge["stale"] == sent_act, (bridge, sent_act)

    # --- nothing non-finite reached MuJoCo or the actor ----------------------------------------
    counts = read_summary(run.bag).counts()
    applied = [np.asarray(x.msg.effort) for x in iter_messages(run.bag, topics=[T.STEP])]
    assert len(applied) == bridge["steps"] == counts[T.STEP]
    a = np.stack(applied)
    assert a.shape[1] == INFO.act_dim and np.isfinite(a).all()
    assert (a >= INFO.action_low).all() and (a <= INFO.action_high).all()
    own, foreign = [], 0
    for x in iter_messages(run.bag, topics=[T.ACTION]):
        if x.msg.header.frame_id == FOREIGN:
            foreign += 1
        else:
            own.append((T.stamp_to_ns(x.msg.header.stamp), np.asarray(x.msg.effort)))
    assert foreign == sent_act, "the recorder kept every foreign action too"
    assert len(own) == policy["actions"] == policy["observations"] - policy["bad_length"] - policy["non_finite"]
    assert all(v.shape == (INFO.act_dim,) and np.isfinite(v).all() for _, v in own)
    assert max(s for s, _ in own) < FOREIGN_SEC * 1_000_000_000, "no answer to a foreign observation"

    # --- the loop's own messages kept flowing during the bursts ---------------------------------
    logs = np.array([x.log_time for x in iter_messages(run.bag, topics=[T.STEP], decode=False)])
    span = t_end - t_start
    inside = np.sort(logs[(logs >= t_start) & (logs <= t_end)])
    during, before = inside.size, int(((logs >= t_start - span) & (logs < t_start)).sum())
    longest = float(np.diff(np.concatenate([[t_start], inside, [t_end]])).max()) / 1e9
    # the stranger's bursts share two loaded cores with the loop: slower, and never stalled beyond one
    # heartbeat repair of a sample the flood made DDS lose
    assert during >= 0.1 * before and longest < STALL_S, (f"{during} steps during the bursts, {before} in as long "
                                                      f"before; longest wait {longest:.3f} s")
    print(f"steps: {before} in the {span / 1e9:.2f} s before the bursts, {during} during (longest wait "
          f"{longest * 1e3:.0f} ms); bridge {bridge}; policy {policy}")

"""The bridge playing the robot (`interface robot`, issue 13 item 7): the stepping rules for commands
without DDS, then over real DDS with a commander of the test's own: /clock, /joint_states (and /odom)
with one stamp per step, Float64MultiArray commands paired by their label, in effort and normalized
units, and every bad command counted as the qmlp interface counts a bad action."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from sim_bridge import topics as T
from sim_bridge.core import SimCore
from sim_bridge.layouts import layout_for
from sim_bridge.params import BridgeConfig, EnvLimits, problems
from sim_bridge.stepper import Kind, Stepper, Verdict, command_stamp
from tests.ros_helpers import qmlp_cmd

ENV, DT_NS = "HalfCheetah-v5", 50_000_000
GEARS = layout_for(ENV).gears  # bthigh 120, bshin 90, bfoot 60, fthigh 120, fshin 60, ffoot 30


# --- the rules, no ROS -----------------------------------------------------------------------------
def test_command_stamp_reads_the_label():
    assert command_stamp("stamp_ns=1250000000") == 1_250_000_000
    for label in ("stamp_ns=none", "", None, "stamp_ns=", "stamp_ns=-5", "stamp_ns=1.5", "ns=100", "stamp=100"):
        assert command_stamp(label) is None, label


def robot_stepper(command_interface: str) -> tuple[Stepper, SimCore]:
    core = SimCore(ENV)
    cfg = BridgeConfig(interface="robot", command_interface=command_interface)
    st = Stepper(core, 0.05, cfg, 0.0, gears=GEARS)
    st.begin_episode(DT_NS, 0.0, 0, 0)
    st.start_wait(0.0)
    return st, core


def test_effort_commands_are_divided_by_the_gear_exactly():
    st, core = robot_stepper("effort")
    action = np.float32([0.3, -0.7, 0.123, 1.0, -1.0, 0.5]).astype(np.float64)
    r = st.on_command(f"stamp_ns={DT_NS}", action * GEARS, 0.01)
    assert r.verdict is Verdict.TAKEN
    d = st.lockstep_decision(0.02)
    assert d is not None and d.kind is Kind.ANSWER and d.answers_ns == DT_NS
    assert np.array_equal(d.action, action)  # bit for bit: float32 actions times small integer gears
    core.close()


def test_normalized_commands_are_the_action_and_bad_ones_are_counted():
    st, core = robot_stepper("normalized")
    good = [0.1] * 6
    assert st.on_command(f"stamp_ns={DT_NS}", [0.1] * 5, 0.0).verdict is Verdict.REJECTED  # wrong length
    assert st.on_command(f"stamp_ns={DT_NS}", [0.1, np.nan, 0, 0, 0, 0], 0.0).verdict is Verdict.REJECTED
    assert st.on_command(f"stamp_ns={DT_NS}", [0.1, np.inf, 0, 0, 0, 0], 0.0).verdict is Verdict.REJECTED
    r = st.on_command("stamp_ns=none", [0.0] * 6, 0.0)  # the zero command at a policy node's deactivate
    assert r.verdict is Verdict.UNSTAMPED and "zero command" in r.reason
    assert st.on_command("", good, 0.0).verdict is Verdict.UNSTAMPED
    assert st.on_command(f"stamp_ns={2 * DT_NS}", good, 0.0).verdict is Verdict.STALE  # answers another state
    assert st.lockstep_decision(0.1) is None  # nothing taken yet: still waiting
    assert st.on_command(f"stamp_ns={DT_NS}", [2.0, 0, 0, 0, 0, 0], 0.0).clipped  # out of bounds: clipped
    assert st.on_command(f"stamp_ns={DT_NS}", good, 0.0).verdict is Verdict.STALE  # a second answer
    assert (core.counters.rejected, st.n.unstamped, st.n.stale, core.counters.clipped) == (3, 2, 2, 1)
    d = st.lockstep_decision(0.2)
    assert d.kind is Kind.ANSWER and d.action.tolist() == [1.0, 0, 0, 0, 0, 0]
    core.close()


def test_effort_needs_the_gears():
    core = SimCore(ENV)
    with pytest.raises(ValueError, match="gear"):
        Stepper(core, 0.05, BridgeConfig(interface="robot"), 0.0)
    Stepper(core, 0.05, BridgeConfig(interface="robot", command_interface="normalized"), 0.0)  # needs none
    core.close()


def test_robot_interface_refuses_observation_perturbations():
    limits = EnvLimits(6, (-1.0,) * 6, (1.0,) * 6, 0.05, True)
    assert problems(BridgeConfig(interface="robot", action_noise=0.1, drop_prob=0.1, mass_scale=(0.9, 1.1)),
                    limits) == []
    bad = problems(BridgeConfig(interface="robot", obs_noise=0.01, obs_latency_ms=50.0), limits)
    assert len(bad) == 1 and bad[0].startswith("obs_noise, obs_latency_ms perturb /qmlp/observation")
    assert problems(BridgeConfig(interface="robots"), limits) == ["interface must be one of qmlp, robot, got 'robots'"]
    assert "command_interface must be one of effort, normalized" in problems(
        BridgeConfig(command_interface="torque"), limits)[0]


# --- over DDS: a commander of the test's own -----------------------------------------------------------
class Commander:
    """Plays the policy node's part in robot mode: answers each /joint_states with `answer(stamp_ns, index)`,
    a list of (label, data) commands; records every message the bridge sends."""

    def __init__(self, domain: int, answer, env: str = ENV) -> None:
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray, String

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("test_commander", context=self.ctx)
        self.answer, self.Float64MultiArray = answer, Float64MultiArray
        self.states: list[tuple[int, dict]] = []
        self.clocks: list[int] = []
        self.odoms: dict[int, Odometry] = {}
        self.steps: list = []
        self.status: dict = {}
        self.pub = self.node.create_publisher(Float64MultiArray, T.EFFORT_COMMANDS, T.robot_qos("command"))
        n = self.node
        n.create_subscription(JointState, T.JOINT_STATES, self._on_state, T.robot_qos("state"))
        n.create_subscription(Clock, T.CLOCK, lambda m: self.clocks.append(T.stamp_to_ns(m.clock)), T.qos("clock"))
        n.create_subscription(Odometry, T.ODOM, lambda m: self.odoms.__setitem__(T.stamp_to_ns(m.header.stamp), m),
                              T.robot_qos("state"))
        n.create_subscription(JointState, T.STEP, lambda m: self.steps.append(m), T.qos("loop"))
        n.create_subscription(String, T.BRIDGE_STATUS, lambda m: setattr(self, "status", json.loads(m.data)),
                              T.qos("latched"))
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)

    def _on_state(self, msg) -> None:
        stamp = T.stamp_to_ns(msg.header.stamp)
        self.states.append((stamp, {"name": list(msg.name), "position": list(msg.position)}))
        for label, data in self.answer(stamp, len(self.states) - 1) or []:
            m = self.Float64MultiArray(data=[float(x) for x in data])
            from std_msgs.msg import MultiArrayDimension

            m.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
            self.pub.publish(m)

    def spin_until(self, pred, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not pred() and time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.05)
        assert pred(), f"not done within {timeout} s (status {self.status})"

    def close(self) -> None:
        self.ex.shutdown(timeout_sec=0)
        self.node.destroy_node()
        self.ctx.try_shutdown()


def bridge(procs, env: str, max_steps: int, name: str = "bridge", **params):
    ros = [x for k, v in params.items() for x in ("-p", f"{k}:={v}")]
    return procs.start(qmlp_cmd("bridge", "--env", env, "--max-episode-steps", str(max_steps), "--ros-args",
                                "-p", "interface:=robot", *ros), name)


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_lockstep_commands_through_the_stepping_rules(procs):
    good = np.array([0.2, -0.4, 0.6, -0.2, 0.3, -0.5])
    effort = good * GEARS

    def answer(stamp, i):
        k = i % 8  # the reset state is 0, then one state per step (episodes of 7 steps)
        lbl = f"stamp_ns={stamp}"
        return {
            0: [(lbl, effort[:5]), (lbl, effort)],  # wrong length (rejected), then a good one
            1: [(lbl, [np.nan] + list(effort[1:])), (lbl, effort)],  # NaN: rejected
            2: [(f"stamp_ns={stamp - DT_NS}", effort), (lbl, effort)],  # answers the previous state: stale
            3: [("stamp_ns=none", np.zeros(6)), (lbl, effort)],  # the zero command: unstamped
            4: [],  # silence: the watchdog's safe action
            7: [(lbl, effort)],  # the terminal state (truncated): answered, never applied
        }.get(k, [(lbl, effort)])

    c = Commander(procs.domain, answer)
    try:
        b = bridge(procs, ENV, 7, seed=4, episodes=2, watchdog_timeout=0.3)
        c.spin_until(lambda: b.p.poll() is not None and c.status.get("state") == "done", 90)
        assert b.wait(10) == 0, b.output()[-2000:]
        st = c.status
        assert st["interface"] == "robot" and st["steps"] == 14 and st["episodes"] == 2
        assert (st["rejected"], st["stale"], st["unstamped"], st["watchdog"]) == (4, 2, 2, 2), st
        # one stamp per step: every state has its /clock tick, states are dt apart, every step record too
        stamps = [s for s, _ in c.states]
        assert stamps == sorted(set(stamps)) and len(stamps) == 16 and set(stamps) <= set(c.clocks)
        assert np.all(np.diff(stamps) == DT_NS) and {T.stamp_to_ns(m.header.stamp) for m in c.steps} <= set(stamps)
        assert not c.odoms  # a planar robot: no /odom
        assert c.states[0][1]["name"][:3] == ["rootx", "rootz", "rooty"]
        applied = {int(m.position[4]): np.array(m.effort) for m in c.steps[:7]}  # step index -> applied action
        np.testing.assert_array_equal(applied[1], good)  # effort / gear: exactly the action
        np.testing.assert_array_equal(applied[5], np.zeros(6))  # the watchdog's safe action
        flags = [int(m.position[6]) for m in c.steps[:7]]
        assert flags == [0, 0, 0, 0, T.FLAG_WATCHDOG, 0, 0]
        assert c.node.count_publishers(T.OBSERVATION) == 0 and c.node.count_subscribers(T.ACTION) == 0
    finally:
        c.close()


@pytest.mark.timing
@pytest.mark.ros
@pytest.mark.timeout(120)
def test_realtime_late_commands_and_the_free_base_odometry(procs):
    """Ant-v5 without contact forces in real time: /odom beside each /joint_states with its stamp, the
    pose the env's own qpos; answers that come a tick late are applied flagged late. Real time (50 ms
    ticks), not 10x: the answer is this test's own callback, which on a loaded machine (the suite's
    other worker) missed the 5 ms ticks of 10x often enough to make half the steps missing, not late."""
    kwargs = {"include_cfrc_ext_in_observation": False}
    gears = layout_for("Ant-v5", kwargs).gears
    pending: list[tuple[str, np.ndarray]] = []

    def answer(stamp, i):  # each state is answered only when the next one comes: every command a step late
        out = list(pending)
        pending[:] = [(f"stamp_ns={stamp}", np.full(8, 0.1) * gears)]
        return out

    c = Commander(procs.domain, answer)
    try:
        b = procs.start(qmlp_cmd("bridge", "--env", "Ant-v5", "--env-kwargs", json.dumps(kwargs),
                                 "--max-episode-steps", "40", "--ros-args", "-p", "interface:=robot",
                                 "-p", "mode:=realtime", "-p", "rate_factor:=1.0", "-p", "episodes:=1",
                                 "-p", "seed:=2"), "bridge")
        c.spin_until(lambda: b.p.poll() is not None and c.status.get("state") == "done", 90)
        assert b.wait(10) == 0, b.output()[-2000:]
        st = c.status
        assert st["steps"] == 40 and st["late"] > 20 and st["rejected"] == 0, st
        stamps = [s for s, _ in c.states]
        assert set(c.odoms) == set(stamps)  # one /odom per state, with its stamp
        first = c.odoms[stamps[0]]
        import gymnasium as gym

        env = gym.make("Ant-v5", **kwargs)
        env.reset(seed=2)
        q = env.unwrapped.data.qpos
        p, o = first.pose.pose.position, first.pose.pose.orientation
        assert (p.x, p.y, p.z) == tuple(q[0:3]) and (o.w, o.x, o.y, o.z) == tuple(q[3:7])
        assert (first.header.frame_id, first.child_frame_id) == ("odom", "base_link")
        env.close()
    finally:
        c.close()


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_a_bad_start_is_one_line(procs):
    b = bridge(procs, "BipedalWalker-v3", 10, "walker")
    assert b.wait(30) == 2
    assert "interface robot: BipedalWalker-v3's observation needs simulator-only quantities" in b.output()
    b = procs.start(qmlp_cmd("bridge", "--env", "Ant-v5", "--env-kwargs", "[1]"), "bad-kwargs")
    assert b.wait(30) == 2 and "env_kwargs must be a JSON object" in b.output()
    b = bridge(procs, ENV, 10, "noise", obs_noise=0.1)
    assert b.wait(30) == 2 and "perturb /qmlp/observation" in b.output()


def test_rclpy_time_source_private_api_the_robot_node_uses(ros_domain):
    """robot_node._take_over_time_source: Node._time_source, TimeSource._clock_sub (made for use_sim_time) and
    TimeSource.clock_callback, which sets the node's ROS clock."""
    import rclpy
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    try:
        node = rclpy.create_node("pin", context=ctx, parameter_overrides=[Parameter("use_sim_time", value=True)])
        ts = node._time_source
        assert ts._clock_sub is not None
        node.destroy_subscription(ts._clock_sub)
        ts._clock_sub = None
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = 12, 500
        ts.clock_callback(msg)
        assert node.get_clock().now().nanoseconds == 12_000_000_500
        node.destroy_node()
    finally:
        ctx.try_shutdown()

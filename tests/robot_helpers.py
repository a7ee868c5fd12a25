"""A robot of the tests' own (not the bridge): a plain rclpy node in the test process that steps a
Gymnasium env through sim_bridge.core.SimCore, publishes what a ros2_control robot publishes,
and applies the commands it receives.

- /joint_states: every hinge and slide joint of the model, plus joints the policy does not know,
  in a new random order each message (sensor_msgs/JointState, position, velocity, effort);
- /odom (free-base models): nav_msgs/Odometry in REP 105 frames (sim_bridge.odometry), with the
  joint state's stamp;
- /effort_controller/commands in: each value goes to the actuator of the joint the policy's layout
  names for it, by name, as the env's action (normalized) or divided by the actuator's gear, read
  from the model (effort), as a motor actuator turns a control into a force.
Stamps are this node's ROS time (the system clock), strictly increasing.
"""

from __future__ import annotations

import array
import json
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String

from sim_bridge import topics
from sim_bridge.core import SimCore, episode_seed
from sim_bridge.joints import MujocoJoints
from sim_bridge.odometry import free_base_odometry
from tests.ros_helpers import wait_for

EXTRA_JOINTS = ["camera_pan", "gripper_finger", "wheel_left"]


class Command:
    """One command as received: values, the stamp label, and when (time.monotonic)."""

    def __init__(self, msg: Float64MultiArray) -> None:
        self.data = np.array(msg.data, dtype=np.float64)
        label = msg.layout.dim[0].label if msg.layout.dim else ""
        v = label.partition("stamp_ns=")[2]
        self.stamp_ns = None if v in ("", "none") else int(v)
        self.t = time.monotonic()


class TestRobot:
    """The robot: `env_id` made with `env_kwargs` (max_episode_steps included), driven by commands."""

    __test__ = False  # not a pytest class

    def __init__(self, env_id: str, env_kwargs: dict, action_joints: list[str], command_interface: str = "effort",
                 seed: int = 0, joint_states_topic: str = topics.JOINT_STATES,
                 commands_topic: str = topics.EFFORT_COMMANDS) -> None:
        self.core = SimCore(env_id, env_kwargs=env_kwargs)
        u = self.core.env.unwrapped
        self.joints = MujocoJoints(u.model, u.data)
        self.odom_reader = free_base_odometry(u.model, u.data)
        import mujoco

        m = u.model
        actuator_of = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(m.actuator_trnid[i, 0])): i
                       for i in range(m.nu)}
        self.act_index = np.array([actuator_of[j] for j in action_joints], dtype=np.intp)
        self.gear = np.array([float(m.actuator_gear[i, 0]) for i in self.act_index])
        self.command_interface = command_interface
        self.rng = np.random.default_rng(seed)
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("test_robot", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.js_pub = self.node.create_publisher(JointState, joint_states_topic, topics.robot_qos("state"))
        self.odom_pub = self.node.create_publisher(Odometry, topics.ODOM, topics.robot_qos("state"))
        self.commands: list[Command] = []
        self.status: list[dict] = []
        self.active: list[dict] = []
        self.commands_sub = self.node.create_subscription(Float64MultiArray, commands_topic,
                                                          lambda m: self.commands.append(Command(m)),
                                                          topics.robot_qos("command"))
        self.node.create_subscription(String, topics.POLICY_STATUS, lambda m: self.status.append(json.loads(m.data)),
                                      topics.qos("latched"))
        self.node.create_subscription(String, topics.ACTIVE_POLICY, lambda m: self.active.append(json.loads(m.data)),
                                      topics.qos("latched"))
        self.diagnostics: list[DiagnosticStatus] = []
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, lambda m: self.diagnostics.extend(m.status),
                                      topics.robot_qos("diagnostics"))
        self._last_stamp = 0
        self.sent: list[tuple[int, np.ndarray]] = []
        """(stamp_ns, the env's observation) of every state published by publish_state()"""

    # --- ROS plumbing -------------------------------------------------------------------------------
    def spin(self, seconds: float = 0.05) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.005)

    def wait(self, pred, timeout: float = 20.0, what: str = "condition"):
        def check():
            self.ex.spin_once(timeout_sec=0.01)
            return pred()
        return wait_for(check, timeout, interval=0, what=what)

    def wait_state(self, state: str, timeout: float = 30.0) -> dict:
        """Wait for the policy node's latched status to say lifecycle `state`; returns that status."""
        self.wait(lambda: self.status and self.status[-1].get("state") == state, timeout, f"policy node {state}")
        return self.status[-1]

    def connected(self, timeout: float = 30.0) -> None:
        """The policy node reads our joint states and we read its commands."""
        self.wait(lambda: self.js_pub.get_subscription_count() > 0, timeout, "the policy node's /joint_states reader")
        topic = self.commands_sub.topic_name
        self.wait(lambda: self.node.count_publishers(topic) > 0, timeout, "the policy node's commands")
        if self.odom_reader is not None:
            self.wait(lambda: self.odom_pub.get_subscription_count() > 0, timeout, "the policy node's /odom reader")

    def now_ns(self) -> int:
        t = max(self.node.get_clock().now().nanoseconds, self._last_stamp + 1)
        self._last_stamp = t
        return t

    # --- the robot's messages -------------------------------------------------------------------------
    def joint_state_msg(self, stamp_ns: int) -> JointState:
        pos, vel, eff = self.joints.read()
        names = list(self.joints.names) + EXTRA_JOINTS
        k = len(EXTRA_JOINTS)
        pos = np.concatenate([pos, self.rng.normal(size=k)])
        vel = np.concatenate([vel, self.rng.normal(size=k)])
        eff = np.concatenate([eff, np.zeros(k)])
        order = self.rng.permutation(len(names))
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        m.name = [names[i] for i in order]
        m.position = array.array("d", pos[order].tobytes())
        m.velocity = array.array("d", vel[order].tobytes())
        m.effort = array.array("d", eff[order].tobytes())
        return m

    def odom_msg(self, stamp_ns: int) -> Odometry:
        o = self.odom_reader.read()
        m = Odometry()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        m.header.frame_id, m.child_frame_id = self.odom_reader.frame_id, self.odom_reader.child_frame_id
        p, q = m.pose.pose.position, m.pose.pose.orientation
        p.x, p.y, p.z = o.position
        q.x, q.y, q.z, q.w = o.orientation_xyzw
        lin, ang = m.twist.twist.linear, m.twist.twist.angular
        lin.x, lin.y, lin.z = o.linear
        ang.x, ang.y, ang.z = o.angular
        return m

    def publish_state(self, obs: np.ndarray | None = None, stamp_ns: int | None = None) -> int:
        """Publish the env's current state (joint states, and odom with the same stamp); returns the stamp."""
        stamp = self.now_ns() if stamp_ns is None else stamp_ns
        self.js_pub.publish(self.joint_state_msg(stamp))
        if self.odom_reader is not None:
            self.odom_pub.publish(self.odom_msg(stamp))
        if obs is not None:
            self.sent.append((stamp, np.asarray(obs, np.float64).copy()))
        return stamp

    def action_of(self, cmd: Command) -> np.ndarray:
        """The env action a command means: by joint name, divided by the gear for effort commands."""
        values = cmd.data / self.gear if self.command_interface == "effort" else cmd.data
        a = np.zeros(self.core.info.act_dim)
        a[self.act_index] = values
        return a

    def exchange(self, obs: np.ndarray, timeout: float = 10.0) -> Command:
        """Lockstep: publish the state, wait for the one command that answers it."""
        n = len(self.commands)
        stamp = self.publish_state(obs)
        self.wait(lambda: len(self.commands) > n, timeout, f"a command answering the state of {stamp} ns")
        cmd = self.commands[n]
        assert cmd.stamp_ns == stamp, (cmd.stamp_ns, stamp)
        return cmd

    def run_episodes(self, episodes: int, seed: int) -> list[tuple[float, int]]:
        """(return, length) of each episode, episode i seeded episode_seed(seed, i) as qmlp eval does."""
        out = []
        for i in range(episodes):
            obs = self.core.reset(seed=episode_seed(seed, i))
            while True:
                r = self.core.step(self.action_of(self.exchange(obs)))
                obs = r.obs
                if r.terminated or r.truncated:
                    break
            out.append((self.core.episode_return, self.core.episode_length))
        return out

    def close(self) -> None:
        self.ex.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)
        self.core.close()

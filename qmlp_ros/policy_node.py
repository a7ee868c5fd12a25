"""The policy node: answers each observation with an action, and swaps policies at runtime.

This docstring is the manual of `interface qmlp` (the default: the sim loop's own topics).
With `interface robot` the same process runs `qmlp_ros.robot_node.RobotPolicyNode` instead:
standard robot topics (/joint_states, /odom in; /effort_controller/commands out), a lifecycle
node; its docstring is that mode's manual. `main()` picks the class from `interface`.

Topics
| topic | type | QoS | direction | rate |
|---|---|---|---|---|
| /qmlp/observation | sensor_msgs/JointState | loop (reliable; this reader keeps last 1000) | in | every env step |
| /qmlp/action | sensor_msgs/JointState | loop | out | one per valid observation |
| /qmlp/active_policy | std_msgs/String (JSON) | latched (transient local) | out | at start and every swap |
| /qmlp/policy_status | std_msgs/String (JSON) | latched | out | 1 Hz and at exit |
| /diagnostics | diagnostic_msgs/DiagnosticArray | diagnostics (reliable, keep last 10) | out | 1 Hz (sim_bridge.diagnostics) |

An action's header.stamp is the stamp of the observation it answers; its `effort` is the
action (the env's units), `name` is empty. See sim_bridge/topics.py for the convention.

Observation history: a policy whose card has `obs_history` K > 1 acts on the last K
observations and the last K - 1 actions it sent (policies.history, as in training and `qmlp
eval`). The node keeps that history per episode: an observation whose header.frame_id is
`episode_start` (topics.EPISODE_START: the bridge marks each episode's first) starts it
again, and a swapped-in policy starts its own at its first observation.

Parameters
| name | type | default | meaning |
|---|---|---|---|
| interface | string, read-only | qmlp | `qmlp` (this node) or `robot` (qmlp_ros.robot_node) |
| policy | string | (required) | path of the policy file; set it at runtime to swap |
| policy_dir | string, read-only | "" | if set, only files inside it (links resolved) may be loaded |
| env | string, read-only | "" | env id to check dims against (default: the first policy's dims) |
| log_throttle_s | double | 1.0 | at most one log line per this many seconds per kind of bad input |
| wait_for_action_subscribers | int, read-only | 0 | at start, subscribe to /qmlp/observation only once /qmlp/action has this many matched subscribers |
| backend | string, read-only | numpy | what computes the action: `numpy` (NumpyActor) or `onnxruntime` (an ONNX file from `qmlp export --onnx`, or a policy file exported in memory) |

`backend` is read-only: it is a deployment choice made at start, and a swap keeps it (under
`onnxruntime` a swap may name an ONNX file or a policy file; under `numpy` an ONNX file is
rejected with that reason). Everything else (topics, checks, swaps, counts, latency figures)
is the same for both; /qmlp/active_policy names the backend.

`wait_for_action_subscribers`: the bridge starts stepping once /qmlp/observation has its
subscribers (wait_for_policy, wait_for_recorder), but it cannot see whether the recorder has
matched the policy node's /qmlp/action. `qmlp sim` sets 2 when it records (the bridge and the
recorder), so that the first action of a run is recorded too, however slow DDS discovery is.

Threads: the control path (observation in, action out) runs on the main thread, which waits
on the observation subscription alone (sim_bridge.ros_process.Pump: one wait set, the message taken
and handed to `on_observation`). Everything else (parameter services, so swap validation;
the status timer) runs in a SingleThreadedExecutor on a second thread, which never sees the
observation subscription (its callback group `ControlPath` is never executable by an
executor). This keeps validation off the control path, as a MultiThreadedExecutor with two
callback groups did, without an executor's per-callback overhead on every observation.

Swapping: setting `policy` (from `qmlp swap`, or `ros2 param set` on a full ROS install)
validates the file in the parameter service's thread, off the control path: resolve
links, policy_dir, format, checksum, architecture, dims against the running ones. A
rejected file gives a failed SetParametersResult whose reason names the problem, and the
old policy stays. An accepted one is staged and takes over at the next observation; the
old policy answers every observation until then, so no control step is missed.

Bad input: an observation of the wrong length or holding NaN/Inf gets no action; it is
counted (policy_status) and logged at most once per log_throttle_s.

Exit (SIGINT/SIGTERM): the last status, then a wait of at most sim_bridge.ros_process.EXIT_ACK_S
(8 s) until every reader has acknowledged every action and status, so that a recorder that
missed one still gets it and the rest of /qmlp/action (ros_process.wait_until_acked); the robot
interface does the same for its commands. With the opt-in 100 ms writer heartbeat
(ros_process.DDS_PROFILES_FILE) that takes ~0.1 s, 0.6-3 s without.
"""

from __future__ import annotations

import array
import json
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.callback_groups import CallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from policies.history import reset_policy
from sim_bridge import topics
from sim_bridge.diagnostics import Report, Reporter
from sim_bridge.diagnostics_msg import diagnostic_array as report_to_msg
from sim_bridge.ros_process import EXIT_ACK_S, Pump, run_node, wait_until_acked

from .policy_swap import Candidate, SwapRejected, validate

LATENCY_WINDOW = 4096
CONTROL_WAIT_S = 0.1
"""the control thread's longest wait for an observation (then it checks for shutdown)"""


class ControlPath(CallbackGroup):
    """Entities no executor runs: the control thread takes their messages itself (a `Pump`)."""

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


def declare_shared_parameters(node: Node) -> None:
    """The parameters both interfaces have (qmlp: PolicyNode; robot: robot_node.RobotPolicyNode)."""
    node.declare_parameter("interface", "qmlp", ParameterDescriptor(
        type=ParameterType.PARAMETER_STRING, read_only=True, description="qmlp or robot: which topics (fixed at start)"))
    node.declare_parameter("policy", "", ParameterDescriptor(
        type=ParameterType.PARAMETER_STRING, description="policy file; set at runtime to swap"))
    node.declare_parameter("policy_dir", "", ParameterDescriptor(
        type=ParameterType.PARAMETER_STRING, read_only=True,
        description="only files inside this directory may be loaded (empty: any)"))
    node.declare_parameter("log_throttle_s", 1.0, ParameterDescriptor(
        type=ParameterType.PARAMETER_DOUBLE, description="seconds between repeated bad-input log lines"))
    node.declare_parameter("backend", "numpy", ParameterDescriptor(
        type=ParameterType.PARAMETER_STRING, read_only=True,
        description="numpy or onnxruntime: what computes the action (fixed at start)"))


def diagnostic_array(node: Node, report: Report) -> DiagnosticArray:
    """A diagnostics.Report as the /diagnostics message, stamped with the node's clock."""
    return report_to_msg(report, node.get_clock().now().nanoseconds)


class PolicyNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("policy_node", **kwargs)
        # --- parameters ---------------------------------------------------------------
        declare_shared_parameters(self)
        self.declare_parameter("env", "", ParameterDescriptor(
            type=ParameterType.PARAMETER_STRING, read_only=True, description="env id whose dims policies must fit"))
        self.declare_parameter("wait_for_action_subscribers", 0, ParameterDescriptor(
            type=ParameterType.PARAMETER_INTEGER, read_only=True,
            description="at start, subscribe to the observations only once /qmlp/action has this many subscribers"))
        self.wait_for_action_subscribers = int(self.get_parameter("wait_for_action_subscribers").value)
        self.backend = self.get_parameter("backend").value
        self.policy_dir = self.get_parameter("policy_dir").value or None
        self.env_id = self.get_parameter("env").value or None
        self.throttle = float(self.get_parameter("log_throttle_s").value)
        self.obs_dim = self.act_dim = None
        if self.env_id:
            from sim_bridge.envs import env_info

            info = env_info(self.env_id)
            self.obs_dim, self.act_dim = info.obs_dim, info.act_dim
        first = validate(self.get_parameter("policy").value, self.policy_dir, self.obs_dim, self.act_dim,
                         self.env_id, self.backend)  # SwapRejected ends the node before it serves anything
        self.obs_dim, self.act_dim = first.policy.card.obs_dim, first.policy.card.act_dim
        self.active: Candidate = first
        self._pending: Candidate | None = None
        self._lock = threading.Lock()  # guards _pending between the parameter and control threads
        self.counts = {"observations": 0, "actions": 0, "bad_length": 0, "non_finite": 0, "swaps": 0,
                       "rejected_swaps": 0}
        self._lat = np.zeros(LATENCY_WINDOW)
        # --- entities -------------------------------------------------------------------
        # The observation subscription belongs to the control thread alone (ControlPath: the
        # executor never waits on it); parameter services and the timer (default group) run in
        # the executor's thread, so validating a swap never blocks control.
        control = ControlPath()
        self.action_pub = self.create_publisher(JointState, topics.ACTION, topics.qos("loop"))
        self.active_pub = self.create_publisher(String, topics.ACTIVE_POLICY, topics.qos("latched"))
        self.status_pub = self.create_publisher(String, topics.POLICY_STATUS, topics.qos("latched"))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.robot_qos("diagnostics"))
        self._reporter = Reporter(f"{self.get_name()}: policy", "observations", "actions",
                                  ("bad_length", "non_finite", "rejected_swaps"))
        self._control_group = control
        self.obs_sub = None if self.wait_for_action_subscribers > 0 else self._subscribe_observations()
        self.create_timer(1.0, self.publish_status)
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self._action = JointState()
        self._publish_active(since_stamp=None)
        card = first.policy.card
        self.get_logger().info(f"serving {first.path} ({card.spec.kind} {card.spec.algo}, {card.env_id}, "
                               f"sha256 {first.policy.sha256[:12]}, backend {self.backend})")

    # --- control path -----------------------------------------------------------------
    def on_observation(self, msg: JointState) -> None:
        t0 = time.perf_counter()
        if self._pending is not None:
            with self._lock:
                self.active, self._pending = self._pending, None
            self.counts["swaps"] += 1
            self._publish_active(since_stamp=msg.header.stamp)
        self.counts["observations"] += 1
        obs = np.frombuffer(msg.position, dtype=np.float64)
        if obs.shape[0] != self.obs_dim:
            self.counts["bad_length"] += 1
            self.get_logger().warning(
                f"observation has {obs.shape[0]} values, the policy expects {self.obs_dim}: no action sent "
                f"({self.counts['bad_length']} so far)", throttle_duration_sec=self.throttle)
            return
        if not np.isfinite(obs).all():
            self.counts["non_finite"] += 1
            self.get_logger().warning(f"observation holds NaN or Inf: no action sent "
                                      f"({self.counts['non_finite']} so far)", throttle_duration_sec=self.throttle)
            return
        if msg.header.frame_id == topics.EPISODE_START:
            reset_policy(self.active.actor)  # a new episode: a history policy starts its history again
        action = self.active.actor(obs.astype(np.float32))
        out = self._action
        out.header.stamp = msg.header.stamp
        out.effort = array.array("d", action.astype(np.float64).tobytes())
        self.action_pub.publish(out)
        n = self.counts["actions"]
        self._lat[n % LATENCY_WINDOW] = time.perf_counter() - t0
        self.counts["actions"] = n + 1

    stop_requested = False
    """set by SIGINT/SIGTERM (main's handlers): the control loop ends, the last status goes out"""

    def _subscribe_observations(self):
        return self.create_subscription(JointState, topics.OBSERVATION, self.on_observation,
                                        topics.qos("loop", reader=True), callback_group=self._control_group)

    def _wait_for_action_subscribers(self) -> bool:
        """Block until /qmlp/action has `wait_for_action_subscribers` matched subscribers; False if stopped first."""
        n, next_log = self.wait_for_action_subscribers, time.monotonic() + 5.0
        while self.context.ok() and not self.stop_requested:
            have = self.action_pub.get_subscription_count()
            if have >= n:
                return True
            if time.monotonic() >= next_log:
                self.get_logger().info(f"waiting for {n} subscribers of {topics.ACTION} (have {have}) "
                                       "before taking observations")
                next_log += 5.0
            time.sleep(0.005)
        return False

    def run_control(self) -> None:
        """The control thread: answer observations until SIGINT/SIGTERM or the context shuts down."""
        if self.obs_sub is None:
            if not self._wait_for_action_subscribers():
                return
            self.obs_sub = self._subscribe_observations()
        pump = Pump(self, [self.obs_sub])
        while self.context.ok() and not self.stop_requested:
            try:
                pump.pump(CONTROL_WAIT_S)
            except Exception:  # the context went down under the wait: shutdown, not a fault
                if self.context.ok():
                    raise
                break

    # --- parameters (executor's other thread) -------------------------------------------
    def on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name == "log_throttle_s":
                if p.type_ != p.Type.DOUBLE or not p.value > 0:
                    return SetParametersResult(successful=False, reason="log_throttle_s must be a double > 0")
                self.throttle = float(p.value)
            elif p.name == "policy":
                if p.type_ != p.Type.STRING:
                    return SetParametersResult(successful=False, reason=f"policy must be a string path, got {p.type_.name}")
                try:
                    cand = validate(p.value, self.policy_dir, self.obs_dim, self.act_dim, self.env_id, self.backend)
                except SwapRejected as e:
                    self.counts["rejected_swaps"] += 1
                    self.get_logger().warning(f"swap rejected: {e}")
                    return SetParametersResult(successful=False, reason=str(e))
                with self._lock:
                    self._pending = cand
                self.get_logger().info(f"swap accepted: {cand.path} (sha256 {cand.policy.sha256[:12]}), "
                                       "active from the next observation")
        return SetParametersResult(successful=True)

    # --- reporting ----------------------------------------------------------------------
    def _publish_active(self, since_stamp) -> None:
        a = self.active
        c = a.policy.card
        d = {"path": a.path, "sha256": a.policy.sha256, "env": c.env_id, "kind": c.spec.kind, "algo": c.spec.algo,
             "since_stamp_ns": None if since_stamp is None else topics.stamp_to_ns(since_stamp),
             "since_observation": self.counts["observations"], "swaps": self.counts["swaps"], "backend": self.backend}
        self.active_pub.publish(String(data=json.dumps(d)))

    def status(self) -> dict:
        n = min(self.counts["actions"], LATENCY_WINDOW)
        lat = self._lat[:n] * 1e3
        d: dict[str, object] = dict(self.counts)
        if n:
            d["latency_ms"] = {f"p{q}": float(np.percentile(lat, q)) for q in (50, 95, 99)} | {"max": float(lat.max())}
        return d

    def publish_status(self) -> None:
        st = self.status()
        self.status_pub.publish(String(data=json.dumps(st)))
        lat = st.get("latency_ms")
        counts = {k: v for k, v in st.items() if isinstance(v, int)}
        self.diag_pub.publish(diagnostic_array(self, self._reporter.report(
            time.monotonic(), "serving", True, counts, {"interface": "qmlp", "backend": self.backend},
            {"latency_ms": lat} if isinstance(lat, dict) else None)))


def close(node: PolicyNode) -> None:
    """The last status (once the services' thread is gone), then the wait until every reader has acknowledged
    every action and status (a recorder that missed one gets it repaired: sim_bridge.ros_process.wait_until_acked),
    and the counts on stdout."""
    node.publish_status()
    late = wait_until_acked((node.action_pub, node.active_pub, node.status_pub, node.diag_pub))
    if late:
        node.get_logger().warning(f"at exit, not acknowledged by every reader within {EXIT_ACK_S:g} s: {', '.join(late)}")
    print("policy_node counts: " + json.dumps(node.status()), flush=True)


def read_interface() -> str:
    """The `interface` parameter this process's policy node gets (-p, --params-file, remapped node name).

    The node class depends on it (a plain node or a lifecycle node), so it is read before the
    node exists, from a short-lived probe node of the same name: rcl resolves the overrides
    exactly as it will for the node itself. The probe costs about 5 ms (the process's first
    node pays DDS's start, which the real node then does not).
    """
    import rclpy

    from .robot_interface import INTERFACES, StartError

    probe = rclpy.create_node("policy_node", start_parameter_services=False, enable_rosout=False)
    try:
        value = probe.declare_parameter("interface", "qmlp").value
    except Exception as e:  # an override of another type (rclpy's InvalidParameterTypeException)
        raise StartError(f"interface must be one of {', '.join(INTERFACES)}, got an invalid value ({e})") from None
    finally:
        probe.destroy_node()
    if value not in INTERFACES:
        raise StartError(f"interface must be one of {', '.join(INTERFACES)}, got {value!r}")
    return str(value)


def make_node() -> Node:
    """The policy node of this process's `interface`: PolicyNode (qmlp) or RobotPolicyNode (robot)."""
    if read_interface() == "robot":
        from .robot_node import RobotPolicyNode

        return RobotPolicyNode()
    return PolicyNode()


def _close(node) -> None:
    if isinstance(node, PolicyNode):
        close(node)
    else:
        node.close()


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT/SIGTERM; 2 if the initial policy is rejected (or, in robot
    mode, a parameter is invalid or autostart's configure fails).

    The one node idiom (sim_bridge.ros_process.run_node): the control path has the main
    thread, services and the status timer an executor on a second one.
    """
    from .robot_interface import StartError

    def run(node, _executor) -> int:
        node.run_control()
        return 0

    try:
        return run_node(make_node, run, argv=sys.argv if args is None else args, executor="thread", close=_close)
    except (SwapRejected, StartError) as e:
        print(f"qmlp policy-node: error: {e}", flush=True)
        return 2

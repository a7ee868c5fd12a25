"""The policy node with `interface robot`: standard robot topics in and out, a ROS 2 managed node.

It drives what ros2_control drives (or the bridge playing the robot): it reads
`sensor_msgs/JointState` (and, for a floating base, `nav_msgs/Odometry`), builds the policy's
observation itself with the policy's layout (policies.layout, by joint name: any order,
extra joints ignored), and publishes `std_msgs/Float64MultiArray` commands the way a
forward_command_controller takes them. No Gymnasium is needed when the policy card carries
its layout. The rules (state assembly, age, timing) are qmlp_ros.robot_interface's; this node
moves messages in and out.

Topics
| topic (default; a parameter, and remappable) | type | QoS | direction | rate |
|---|---|---|---|---|
| /joint_states | sensor_msgs/JointState | state (reliable or, `state_qos`, best effort; keep last 10) | in | the robot's |
| /odom (free-base layouts only) | nav_msgs/Odometry | state | in | with each joint state, same stamp |
| /effort_controller/commands | std_msgs/Float64MultiArray | command (reliable; this writer keeps last 5000) | out | one per state acted on, only while active |
| /clock (with use_sim_time) | rosgraph_msgs/Clock | best effort | in | the sim's |
| /qmlp/active_policy | std_msgs/String (JSON) | latched | out | on configure and every swap |
| /qmlp/policy_status | std_msgs/String (JSON) | latched | out | 1 Hz, on every transition, at exit |
| /diagnostics | diagnostic_msgs/DiagnosticArray | diagnostics (reliable, keep last 10) | out | 1 Hz |
| ~/transition_event | lifecycle_msgs/TransitionEvent | rcl's | out | on every transition |

A command's `data` holds one value per action joint, in the layout's action order (`qmlp
policy info` lists it; it is the env's actuator order): with `command_interface effort`
action x actuator gear (N m for a hinge, N for a slide), with `normalized` the action in the
env's units. `layout.dim[0]` describes the one dimension (label `stamp_ns=<the stamp, in ns,
of the state the command answers>`, or `stamp_ns=none` for the zero command; size = stride =
number of joints), so a recording pairs each command with its state; a
forward_command_controller reads only `data`.

Parameters (`interface` is read by qmlp_ros.policy_node.main to choose this class; the rows from
`interface` on are robot_interface.ROBOT_PARAMS, and tests/test_robot_interface.py keeps them equal)
| name | type | default | meaning |
|---|---|---|---|
| `policy` | string | (required) | policy file; set it at runtime to swap |
| `policy_dir` | string, read-only | "" | if set, only files inside it (links resolved) may be loaded |
| `log_throttle_s` | double | 1.0 | at most one log line per this many seconds per kind of bad input |
| `backend` | string, read-only | numpy | `numpy` or `onnxruntime` (as in qmlp mode) |
| `use_sim_time` | bool | false | the node's clock (state ages, timer ticks) follows /clock |
| `interface` | string, read-only | `qmlp` | `qmlp`: /qmlp/observation in, /qmlp/action out (the sim loop); `robot`: /joint_states (+ /odom) in, /effort_controller/commands out, a lifecycle node |
| `control_mode` | string, read-only | `on_state` | `on_state`: answer each complete state (lockstep); `timer`: act every control period on the latest complete state |
| `command_interface` | string, read-only | `effort` | `effort`: action x actuator gear (N m or N, what an effort controller takes); `normalized`: the action in the env's units |
| `max_state_age_s` | double | `0.1` | s by the node's clock (sim time with use_sim_time); an older state is not acted on: the command is withheld and counted |
| `control_period_s` | double, read-only | `0.0` | s; timer mode's period; 0: the layout's dt (the policy's control period, e.g. 0.05 for HalfCheetah-v5) |
| `autostart` | bool, read-only | false | configure and activate at start (`qmlp sim` sets it); otherwise the node waits, unconfigured, for `ros2 lifecycle set` |
| `wait_for_command_subscribers` | int, read-only | `0` | with `autostart`: activate only once the commands topic has this many matched subscribers, at most WAIT_FOR_SUBSCRIBERS_S (`qmlp sim` sets 2 when it records: the bridge and the recorder, so the bag holds the first command) |
| `joint_states_topic` | string, read-only | `/joint_states` | sensor_msgs/JointState in (or remap: `-r /joint_states:=...`) |
| `odom_topic` | string, read-only | `/odom` | nav_msgs/Odometry in, free-base layouts only |
| `commands_topic` | string, read-only | `/effort_controller/commands` | std_msgs/Float64MultiArray out |
| `state_qos` | string, read-only | `reliable` | reliability of the state readers: `reliable` (what joint_state_broadcaster offers) or `best_effort` (for a sensor-data QoS driver) |

Services: the standard lifecycle ones, `~/change_state` (lifecycle_msgs/ChangeState),
`~/get_state`, `~/get_available_states`, `~/get_available_transitions`,
`~/get_transition_graph`; and the parameter services.

Lifecycle (design "Managed nodes"): the node starts `unconfigured` (or, with `autostart`,
walks itself to `active`; a configure that fails then ends the process, exit status 2).
- configure: load and validate `policy` (as a swap does), take its layout (the card's, or
  derived from its env id for older files; an env whose observation needs simulator-only
  terms is refused, naming them and the env options that remove them), subscribe to /odom
  if the layout has a free base. Fails, and stays unconfigured, with the reason logged.
- activate: commands from the next state (on_state) or tick (timer) on; a policy with an
  observation history (policies.history) starts its history again from that state, and again
  at each state whose /joint_states header.frame_id is `episode_start` (topics.EPISODE_START:
  the bridge in `qmlp sim --interface robot` marks an episode's first state so; a robot never
  does, and its history runs on from activation).
- deactivate: publishes exactly one zero command (zero effort; the zero action), then no more.
- cleanup: forgets the policy; shutdown: as deactivate if active. SIGINT/SIGTERM while active
  deactivates first, so the robot gets its zero command.
States are taken and checked in every state (counted), acted on only while active.

Complete states, age, timing (qmlp_ros.robot_interface): a complete state is a joint state
(planar layouts) or a joint state and an odometry with the same stamp (free base). A state
whose stamp is not newer than the last one's is `out_of_order`; one that does not fit the
layout (missing joint, duplicated joint, array lengths, NaN/Inf, no odom, a quaternion far from
unit) is rejected; a state older than `max_state_age_s` by the node's clock is withheld
(`stale`), one stamped more than that ahead of it too (`clock_mismatch`). Each is counted and
logged at most once per log_throttle_s per kind; none stops the node. `on_state` answers each
complete state; `timer` acts every control period (an absolute schedule on the node's clock:
wall time, or /clock with use_sim_time) on the latest complete state, again after checking its
age; a tick that finds no newer state acts again on the same one (`reused_states`).

Swapping: as in qmlp mode (qmlp_ros.policy_swap: validated off the control path, staged, taking
over at the next state acted on, so no step is missed), and the new policy's layout must
equal the running one's (observation sources and clips, action joints and gears, dt).

/qmlp/policy_status (JSON): `interface`, `state` (lifecycle), `control_mode`,
`command_interface`, and counters: `joint_states`, `odoms`, `states`, `commands`,
`zero_commands`, `rejected_<kind>`, `withheld_<stale|clock_mismatch|no_state>`, `unpaired`,
`states_while_inactive`, `ignored_unconfigured`, `non_finite_actions`, `swaps`,
`rejected_swaps`, `stale_at_send` (withheld_stale caught right before publishing), `late_commands`
(the publish itself returned after the state was older than max_state_age_s: DDS held it up, see
"Graph changes" in the README); timer mode: `ticks`, `missed_ticks`, `late_ticks`, `reused_states`;
`latency_ms` (state received, or tick, to command published), `state_age_ms` (at the command),
`tick_lateness_ms` (timer) as p50/p95/p99/max over the last 4096.

Threads: as in qmlp mode, the control path (state subscriptions; the /clock subscription
of sim-time mode, which also drives the timer) has the main thread, waiting on those
subscriptions alone (sim_bridge.ros_process.Pump; in on_state mode a wait ends only for a state,
and the /clock messages that came before it are taken first); lifecycle and parameter services and
the status timer run in the executor's thread. The timer is not an rclpy timer for that
reason: an rclpy timer would share the executor's thread with swap validation (tens of ms) and
the services. Commands are published under a lock that deactivate takes too, so no command
follows the zero command. With use_sim_time that /clock subscription also sets the node's ROS
clock, in place of rclpy's own time source subscription (which would run every /clock message
through the executor's thread); the status timer runs on the steady clock: 1 Hz of wall time.

Speed: /clock and /joint_states are subscribed raw (their CDR bytes) and read by sim_bridge.cdr, which
reads only the stamp, positions and velocities and decodes the joint names only when their bytes
change; rclpy's own conversion of every field and name into Python objects was most of the node's
cost per state (figures: benchmarks/README.md). Bytes sim_bridge.cdr does not read (another
encoding) go through rclpy's deserialize_message: the same content either way. `latency_ms` starts
when the state's bytes are taken, so it includes reading them.
"""

from __future__ import annotations

import array
import json
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.clock import Clock as RclpyClock
from rclpy.clock import ClockType
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from policies.history import reset_policy
from policies.layout import LayoutError, ObservationLayout, OdomState
from sim_bridge import cdr, topics
from sim_bridge.diagnostics import Reporter, Window
from sim_bridge.layouts import policy_layout
from sim_bridge.ros_process import EXIT_ACK_S, Pump, wait_until_acked

from .policy_node import CONTROL_WAIT_S, LATENCY_WINDOW, ControlPath, declare_shared_parameters, diagnostic_array
from .policy_swap import Candidate, SwapRejected, validate
from .robot_interface import (
    REJECT_KINDS,
    ROBOT_PARAMS,
    WITHHELD_KINDS,
    Outcome,
    RobotControl,
    StartError,
    State,
    check_param,
    command_values,
    same_layout,
)

_EPISODE_START = topics.EPISODE_START.encode()
_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "int": ParameterType.PARAMETER_INTEGER,
          "double": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING}
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE
WAIT_FOR_SUBSCRIBERS_S = 30.0
"""autostart with wait_for_command_subscribers: the longest wait for them before activating anyway (logged)"""


class RobotPolicyNode(LifecycleNode):
    stop_requested = False
    """set by SIGINT/SIGTERM (main's handlers): the control loop ends"""

    def __init__(self, **kwargs) -> None:
        super().__init__("policy_node", **kwargs)
        # --- parameters ---------------------------------------------------------------
        declare_shared_parameters(self)
        for p in ROBOT_PARAMS:
            if p.name == "interface":  # declared with the shared ones
                continue
            try:
                self.declare_parameter(p.name, p.default, ParameterDescriptor(
                    type=_TYPES[p.type], read_only=p.read_only, description=p.meaning))
            except InvalidParameterTypeException as e:  # e.g. max_state_age_s:=1 (an int for a double)
                raise StartError(f"{p.name} must be a {p.type}, got another type ({e})") from None
        get = self.get_parameter
        for p in ROBOT_PARAMS:
            why = check_param(p.name, get(p.name).value)
            if why:
                raise StartError(why)
        self.policy_dir = get("policy_dir").value or None
        self.backend = get("backend").value
        self.throttle = float(get("log_throttle_s").value)
        self.control_mode = get("control_mode").value
        self.command_interface = get("command_interface").value
        self.max_state_age_s = float(get("max_state_age_s").value)
        self.control_period_s = float(get("control_period_s").value)
        self.sim_time = bool(get("use_sim_time").value)
        # --- state ----------------------------------------------------------------------
        self.lifecycle_state = "unconfigured"
        self.control: RobotControl | None = None
        self.layout: ObservationLayout | None = None
        self.active: Candidate | None = None
        self._pending: Candidate | None = None
        self._lock = threading.Lock()  # guards _pending between the parameter and control threads
        self._cmd_lock = threading.Lock()  # _serving and publishing: no command after deactivate's zero
        self._serving = False
        self._gears = np.zeros(0)
        self._sim_now_ns: int | None = None
        self._last_log: dict[str, float] = {}
        self.counts = {"commands": 0, "zero_commands": 0, "states_while_inactive": 0, "ignored_unconfigured": 0,
                       "non_finite_actions": 0, "swaps": 0, "rejected_swaps": 0, "late_commands": 0}
        self._latency, self._age, self._lateness = (Window(LATENCY_WINDOW) for _ in range(3))
        self._reporter = Reporter(f"{self.get_name()}: policy", "states", "commands",
                                  [f"rejected_{k}" for k in REJECT_KINDS] + [f"withheld_{k}" for k in WITHHELD_KINDS]
                                  + ["non_finite_actions", "rejected_swaps", "late_commands"])
        # --- entities -------------------------------------------------------------------
        # State subscriptions (and the control thread's own /clock) belong to the control thread
        # (ControlPath: no executor runs them); services, parameters and the status timer run in
        # the executor's thread, so a swap's validation never holds up control.
        self._control_group = ControlPath()
        best_effort = get("state_qos").value == "best_effort"
        self._state_qos = topics.robot_qos("state", best_effort=best_effort)
        self.command_pub = self.create_lifecycle_publisher(Float64MultiArray, get("commands_topic").value,
                                                           topics.robot_qos("command", writer=True))
        self.active_pub = self.create_publisher(String, topics.ACTIVE_POLICY, topics.qos("latched"))
        self.status_pub = self.create_publisher(String, topics.POLICY_STATUS, topics.qos("latched"))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.robot_qos("diagnostics"))
        # /clock and /joint_states are taken raw (their CDR bytes) and read by sim_bridge.cdr: rclpy's conversion
        # of each into Python objects was most of the node's own cost per state (module docstring, "Speed")
        subs = []
        self._clock_sub: Subscription | None = None
        if self.sim_time:  # the control thread's clock (best effort, as rclpy's own time source reads it)
            self._clock_sub = self.create_subscription(
                Clock, topics.CLOCK, self.on_clock, QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT),
                callback_group=self._control_group, raw=True)
            subs.append(self._clock_sub)
        subs.append(self.create_subscription(JointState, get("joint_states_topic").value, self.on_joint_states,
                                             self._state_qos, callback_group=self._control_group, raw=True))
        self._js_reader = cdr.JointStateReader()
        self._history_restart_ns: int | None = None
        """the stamp of the last state marked episode_start not yet acted on: the history starts again there"""
        self._clock_msg = Clock()  # what rclpy's time source takes, refilled from each raw /clock
        self._subs = subs
        self._subs_changed = threading.Event()
        self._odom_topic = get("odom_topic").value
        self._odom_sub: Subscription | None = None
        self._cmd = Float64MultiArray()
        self._dim = MultiArrayDimension()
        self._cmd.layout.dim = [self._dim]
        # 1 Hz of wall time: on the node's clock (sim time with use_sim_time) a lockstep sim at 25x real time
        # made it 25 Hz, each a status and a diagnostics message built in the executor's thread
        self.create_timer(1.0, self.publish_status, clock=RclpyClock(clock_type=ClockType.STEADY_TIME))
        if self.sim_time:
            self._take_over_time_source()
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self.publish_status()
        if get("autostart").value:
            if self.trigger_configure() != SUCCESS:
                raise StartError(f"autostart: configure failed: {self._configure_error}")
            self._wait_for_command_subscribers(int(get("wait_for_command_subscribers").value))
            if self.trigger_activate() != SUCCESS:
                raise StartError("autostart: activate failed")

    _configure_error = ""

    def _wait_for_command_subscribers(self, n: int) -> None:
        """Autostart: activate only once the commands topic has `n` matched subscribers (discovery runs in DDS's
        threads: no spinning needed), or after WAIT_FOR_SUBSCRIBERS_S. A bridge that waits for `active` then
        starts only when the recorder too hears the commands, as the qmlp interface's wait_for_action_subscribers."""
        if n <= 0:
            return
        deadline = time.monotonic() + WAIT_FOR_SUBSCRIBERS_S
        while self.command_pub.get_subscription_count() < n and self.context.ok():
            if time.monotonic() > deadline:
                self.get_logger().warning(f"{self.command_pub.get_subscription_count()} of {n} subscribers of "
                                          f"{self.command_pub.topic_name} after {WAIT_FOR_SUBSCRIBERS_S:g} s: "
                                          "activating anyway")
                return
            time.sleep(0.01)

    # --- lifecycle (executor's thread; autostart: __init__) --------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            cand = validate(self.get_parameter("policy").value, self.policy_dir, None, None, None, self.backend)
            layout, origin = policy_layout(cand.policy.card)
            control = RobotControl(layout, self.control_mode, self.max_state_age_s, self.control_period_s)
        except (SwapRejected, LayoutError, ValueError) as e:
            self._configure_error = str(e)
            self.get_logger().error(f"configure failed: {e}")
            return FAILURE
        if layout.needs_odom and self._odom_sub is None:
            self._odom_sub = self.create_subscription(Odometry, self._odom_topic, self.on_odom, self._state_qos,
                                                      callback_group=self._control_group)
            self._subs = [*self._subs, self._odom_sub]
            self._subs_changed.set()
        self.layout, self.active, self._gears = layout, cand, layout.gears
        with self._lock:
            self._pending = None
        n = layout.act_dim
        self._zero = Float64MultiArray(data=[0.0] * n)
        self._zero.layout.dim = [MultiArrayDimension(label="stamp_ns=none", size=n, stride=n)]
        self._dim.size = self._dim.stride = n
        self.control = control
        self.lifecycle_state = "inactive"
        card = cand.policy.card
        period = f", period {control.period_s:g} s" if control.schedule else ""
        self.get_logger().info(
            f"configured: {cand.path} ({card.spec.kind} {card.spec.algo}, {card.env_id}, sha256 "
            f"{cand.policy.sha256[:12]}, backend {self.backend}); layout from the {origin}: {layout.summary()}; "
            f"{self.control_mode}{period}, {self.command_interface} commands")
        self._publish_active(since_stamp_ns=None)
        self.publish_status()
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.control is None:
            return FAILURE
        ret = super().on_activate(state)  # enables the command publisher
        if ret != SUCCESS:
            return ret
        self.control.restart()
        if self.active is not None:  # a policy with an observation history starts it again at its first state
            reset_policy(self.active.actor)
        with self._cmd_lock:
            self._serving = True
        self.lifecycle_state = "active"
        self.get_logger().info("active: commanding")
        self.publish_status()
        return SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_commanding()
        self.lifecycle_state = "inactive"
        self.publish_status()
        return super().on_deactivate(state)  # disables the command publisher

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.control = self.layout = self.active = None
        with self._lock:
            self._pending = None
        self.lifecycle_state = "unconfigured"
        self.publish_status()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._serving:
            self._stop_commanding()
            super().on_deactivate(state)
        self.control = None
        self.lifecycle_state = "finalized"
        self.publish_status()
        return super().on_shutdown(state)

    def _stop_commanding(self) -> None:
        """Exactly one zero command, then none: the control thread checks _serving under the same lock."""
        with self._cmd_lock:
            if not self._serving:
                return
            self._serving = False
            self.command_pub.publish(self._zero)
            self.counts["zero_commands"] += 1
        self.get_logger().info("deactivated: one zero command sent, no more commands")

    # --- control path (main thread) ----------------------------------------------------------
    def _now_ns(self) -> int:
        """The node's clock: /clock as the control thread last took it (use_sim_time), else ROS time."""
        if self.sim_time:
            return self._sim_now_ns if self._sim_now_ns is not None else 0
        return self.get_clock().now().nanoseconds

    def _take_over_time_source(self) -> None:
        """With use_sim_time, rclpy's time source subscribes to /clock in the executor's thread: a Python
        callback through the executor for every step (measured: +0.35-0.45 ms of CPU per step of a lockstep
        sim, as much as the rest of the node). The control thread takes /clock anyway, so it feeds the node's
        ROS clock (on_clock) and that subscription goes (rclpy private: Node._time_source, TimeSource._clock_sub;
        pinned in tests/test_bridge_robot.py)."""
        ts = self._time_source
        if ts._clock_sub is not None:
            self.destroy_subscription(ts._clock_sub)
            ts._clock_sub = None

    def on_clock(self, raw: bytes) -> None:
        """A /clock message's bytes (raw subscription): the node's sim time, and in timer mode maybe a tick."""
        ns = cdr.clock_ns(raw)
        msg = self._clock_msg
        if ns is None:  # not little-endian plain CDR: rclpy reads it
            msg = deserialize_message(raw, Clock)
            ns = topics.stamp_to_ns(msg.clock)
        else:
            msg.clock.sec, msg.clock.nanosec = divmod(ns, 1_000_000_000)
        self._sim_now_ns = ns
        self._time_source.clock_callback(msg)  # the node's ROS clock (use_sim_time), as rclpy's own callback sets it
        self._maybe_tick(ns)

    def on_joint_states(self, raw: bytes) -> None:
        """A /joint_states message's bytes (raw subscription), read by sim_bridge.cdr (or rclpy, as a fallback)."""
        t = time.perf_counter()
        ctl = self.control
        if ctl is None:
            self.counts["ignored_unconfigured"] += 1
            return
        js = self._js_reader.read(raw)
        if js is None:
            msg = deserialize_message(raw, JointState)
            js = cdr.JointStateContent(topics.stamp_to_ns(msg.header.stamp), msg.name, msg.position, msg.velocity,
                                       msg.header.frame_id.encode())
        if js.frame_id == _EPISODE_START:
            self._history_restart_ns = js.stamp_ns
        self._handle(ctl.joint_states(js.stamp_ns, js.name, js.position, js.velocity, self._now_ns(), t), None)

    def on_odom(self, msg: Odometry) -> None:
        t = time.perf_counter()
        ctl = self.control
        if ctl is None:
            self.counts["ignored_unconfigured"] += 1
            return
        self._handle(ctl.odom(topics.stamp_to_ns(msg.header.stamp), OdomState.from_msg(msg), self._now_ns(), t), None)

    def _maybe_tick(self, schedule_now_ns: int) -> None:
        """Timer mode: act if a tick is due by the schedule's clock (monotonic, or /clock in sim time)."""
        ctl = self.control
        if ctl is None or ctl.schedule is None or not self._serving or not ctl.schedule.due(schedule_now_ns):
            return
        t = time.perf_counter()
        self._lateness.add(ctl.schedule.lateness_ns / 1e9)
        self._handle(ctl.tick(self._now_ns()), t)

    def _handle(self, out: Outcome, t0: float | None) -> None:
        if out.problem is not None:
            self._log_problem(*out.problem)
        if out.state is None:
            return
        if not self._serving:
            self.counts["states_while_inactive"] += 1
            return
        self._act(out.state, out.state.received_s if t0 is None else t0)

    def _act(self, state: State, t0: float) -> None:
        if self._pending is not None:
            with self._lock:
                self.active, self._pending = self._pending, None
            self.counts["swaps"] += 1
            self._publish_active(since_stamp_ns=state.stamp_ns)
        cand = self.active
        assert cand is not None
        if self._history_restart_ns is not None and state.stamp_ns >= self._history_restart_ns:
            reset_policy(cand.actor)  # an episode's first state (the simulator's mark): the history starts here
            self._history_restart_ns = None
        values = command_values(cand.actor(state.obs.astype(np.float32)), self._gears, self.command_interface)
        if not np.all(np.isfinite(values)):
            self.counts["non_finite_actions"] += 1
            self._log_problem("non_finite_actions", "the policy's action holds NaN or Inf: no command")
            return
        ctl = self.control
        if ctl is not None:  # the age again: the process may have been held up since it was judged
            out = ctl.recheck(state, self._now_ns())
            if out.problem is not None:
                self._log_problem(*out.problem)
                return
        msg = self._cmd
        msg.data = array.array("d", values.tobytes())
        self._dim.label = f"stamp_ns={state.stamp_ns}"
        with self._cmd_lock:
            if not self._serving:
                return
            self.command_pub.publish(msg)
            self.counts["commands"] += 1
        self._latency.add(time.perf_counter() - t0)
        age_ns = self._now_ns() - state.stamp_ns
        self._age.add(age_ns / 1e9)
        if ctl is not None and age_ns > ctl.max_age_ns:  # handed over fresh; the publish call itself took that long
            self.counts["late_commands"] += 1
            self._log_problem("late_commands", f"a command's publish returned when its state was {age_ns / 1e9:.3f} s "
                              "old, over max_state_age_s: DDS held the publish up (a graph change?)")

    def _log_problem(self, kind: str, message: str) -> None:
        """At most one line per log_throttle_s per kind (rclpy's throttle is per call site)."""
        now = time.monotonic()
        if now - self._last_log.get(kind, -np.inf) < self.throttle:
            return
        self._last_log[kind] = now
        ctl = self.control
        n = (ctl.counts.get(kind) if ctl is not None else None) or self.counts.get(kind, 0)
        self.get_logger().warning(f"{message} ({kind}: {n} so far)")

    def run_control(self) -> None:
        """The control thread: take states (and /clock) until SIGINT/SIGTERM or the context shuts down."""
        pump = self._pump()
        while self.context.ok() and not self.stop_requested:
            if self._subs_changed.is_set():  # configure subscribed to /odom
                self._subs_changed.clear()
                pump = self._pump()
            timeout = CONTROL_WAIT_S
            ctl = self.control
            wall_timer = ctl is not None and ctl.schedule is not None and not self.sim_time and self._serving
            if wall_timer:
                assert ctl is not None and ctl.schedule is not None
                timeout = min(timeout, ctl.schedule.wait_ns(time.monotonic_ns()) / 1e9)
            try:
                pump.pump(timeout)
            except Exception:  # the context went down under the wait: shutdown, not a fault
                if self.context.ok():
                    raise
                break
            if wall_timer:
                self._maybe_tick(time.monotonic_ns())

    def _pump(self) -> Pump:
        """The control thread's wait: on_state mode wakes for states only and takes the /clock messages that came
        before each (in lockstep one wake-up per step instead of two: the bridge publishes /clock right before the
        state); timer mode with use_sim_time wakes for /clock too, which drives its ticks."""
        if self._clock_sub is not None and self.control_mode == "on_state":
            return Pump(self, self._subs, wake_on=[s for s in self._subs if s is not self._clock_sub])
        return Pump(self, self._subs)

    # --- parameters (executor's thread) -----------------------------------------------------------
    def on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name == "log_throttle_s":
                if p.type_ != p.Type.DOUBLE or not p.value > 0:
                    return SetParametersResult(successful=False, reason="log_throttle_s must be a double > 0")
                self.throttle = float(p.value)
            elif p.name == "max_state_age_s":
                why = check_param(p.name, p.value)
                if why:
                    return SetParametersResult(successful=False, reason=why)
                self.max_state_age_s = float(p.value)
                if self.control is not None:
                    self.control.set_max_state_age(self.max_state_age_s)
            elif p.name == "policy":
                if p.type_ != p.Type.STRING:
                    return SetParametersResult(successful=False, reason=f"policy must be a string path, got {p.type_.name}")
                try:
                    cand = self._validate_swap(p.value)
                except SwapRejected as e:
                    self.counts["rejected_swaps"] += 1
                    self.get_logger().warning(f"swap rejected: {e}")
                    return SetParametersResult(successful=False, reason=str(e))
                if self.layout is None:
                    self.get_logger().info(f"policy set to {cand.path}; loaded at configure")
                    continue
                with self._lock:
                    self._pending = cand
                self.get_logger().info(f"swap accepted: {cand.path} (sha256 {cand.policy.sha256[:12]}), "
                                       "active from the next state acted on")
        return SetParametersResult(successful=True)

    def _validate_swap(self, path: str) -> Candidate:
        running = self.layout
        card = self.active.policy.card if self.active is not None else None
        cand = validate(path, self.policy_dir, card.obs_dim if card else None, card.act_dim if card else None,
                        None, self.backend)
        if running is None:
            return cand
        try:
            new, _ = policy_layout(cand.policy.card)
        except LayoutError as e:
            raise SwapRejected(f"{path}: {e}") from None
        why = same_layout(running, new)
        if why:
            raise SwapRejected(f"{path}: {why}; a swap keeps the robot, so the layout must stay the same")
        return cand

    # --- reporting (executor's thread) -------------------------------------------------------------
    def _publish_active(self, since_stamp_ns: int | None) -> None:
        a = self.active
        if a is None:
            return
        c = a.policy.card
        d = {"path": a.path, "sha256": a.policy.sha256, "env": c.env_id, "kind": c.spec.kind, "algo": c.spec.algo,
             "since_stamp_ns": since_stamp_ns, "swaps": self.counts["swaps"], "backend": self.backend,
             "interface": "robot"}
        self.active_pub.publish(String(data=json.dumps(d)))

    def all_counts(self) -> dict[str, int]:
        ctl = self.control
        return dict(self.counts) | (dict(ctl.counts) if ctl is not None else {})

    def status(self) -> dict:
        d: dict[str, object] = {"interface": "robot", "state": self.lifecycle_state,
                                "control_mode": self.control_mode, "command_interface": self.command_interface}
        d |= self.all_counts()
        for key, w in (("latency_ms", self._latency), ("state_age_ms", self._age), ("tick_lateness_ms", self._lateness)):
            if w.n:
                d[key] = w.percentiles()
        return d

    def publish_status(self) -> None:
        st = self.status()
        self.status_pub.publish(String(data=json.dumps(st)))
        lat = {k: v for k, v in st.items() if k.endswith("_ms") and isinstance(v, dict)}
        extra = {"interface": "robot", "control_mode": self.control_mode, "command_interface": self.command_interface}
        self.diag_pub.publish(diagnostic_array(self, self._reporter.report(
            time.monotonic(), self.lifecycle_state, self.lifecycle_state == "active", self.all_counts(), extra, lat)))

    def close(self) -> None:
        """At exit (services' thread gone): deactivate if active (the zero command), the last status, then the
        wait until every reader has acknowledged every command and status (a recorder that missed one gets it
        repaired: sim_bridge.ros_process.wait_until_acked)."""
        if self._serving:
            self.trigger_deactivate()
        self.publish_status()
        late = wait_until_acked((self.command_pub, self.active_pub, self.status_pub, self.diag_pub))
        if late:
            self.get_logger().warning(f"at exit, not acknowledged by every reader within {EXIT_ACK_S:g} s: "
                                      f"{', '.join(late)}")
        print("policy_node counts: " + json.dumps(self.status()), flush=True)

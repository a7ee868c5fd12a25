"""The loop's ROS 2 interface: topic names, stock message types, QoS, and the stamp convention.

This one table is shared by the bridge, the policy node, the recorder and bag analysis
(and the README's topic table is written from it). Only stock common_interfaces types are
used, so any ROS 2 Jazzy tool can echo and record them.

Stamp convention (how a recording tells which observation each action answers, and when):
- every observation gets a new sim-time stamp `t_k` (the sim clock ticks once per env step
  and once per reset, so stamps are unique and increasing for the bridge's whole life);
  the stamp is the observation's id;
- an action's header.stamp is the stamp of the observation it answers (pair by equality);
- `/qmlp/step`, one per env step, says what was applied and when: its stamp is the sim time
  after the step (= the stamp of the next observation), its `effort` the action MuJoCo
  received, and its named values (STEP_FIELDS) the reward, termination, truncation, the
  episode and step index, the stamp of the observation whose action was applied, and flags.
- `/qmlp/sim_state` (MuJoCo envs) carries the simulator's full state after each step and
  each reset, with the same stamp as that step's (or reset's) other messages: a bag can be
  replayed exactly (`qmlp bag render`); its layout is sim_bridge/sim_state.py's.
"""

from __future__ import annotations

from dataclasses import dataclass

# --- names -------------------------------------------------------------------------------
CLOCK = "/clock"
JOINT_STATES = "/joint_states"
OBSERVATION = "/qmlp/observation"
EPISODE_START = "episode_start"
"""header.frame_id of an episode's first published observation on /qmlp/observation (empty on the others):
where a policy with an observation history (policies.history) starts its history again"""
ACTION = "/qmlp/action"
STEP = "/qmlp/step"
SIM_STATE = "/qmlp/sim_state"
EPISODE = "/qmlp/episode"
PERTURBATIONS = "/qmlp/perturbations"
BRIDGE_STATUS = "/qmlp/bridge_status"
ACTIVE_POLICY = "/qmlp/active_policy"
POLICY_STATUS = "/qmlp/policy_status"
RECORDER_STATUS = "/qmlp/recorder_status"

# Services of the bridge (stock std_srvs types).
SRV_RESET = "/qmlp/reset"  # std_srvs/Trigger: new episode, seeded from the `seed` parameter sequence
SRV_PAUSE = "/qmlp/pause"  # std_srvs/SetBool: data=true pauses, false resumes
SRV_STEP = "/qmlp/step_once"  # std_srvs/Trigger: while paused, advance `pause_step_count` steps

STEP_FIELDS = ("reward", "terminated", "truncated", "episode", "step", "action_stamp", "flags")
"""`/qmlp/step` JointState.name, in order; JointState.position holds the values.
action_stamp: stamp (float seconds) of the observation whose action was applied; NaN when
the applied action answers no observation (the watchdog's safe action, the action-latency
line filling at an episode's start, a drop at an episode's start). Under action latency
action_stamp and flags travel with the action, i.e. describe the one applied, chosen k
steps earlier."""

# Bit flags in STEP_FIELDS["flags"].
FLAG_LATE = 1  # realtime: the applied action answered an older observation than the latest
FLAG_WATCHDOG = 2  # no valid action in time: the safe action was applied
FLAG_CLIPPED = 4  # the action was outside the bounds and was clipped
FLAG_DROPPED = 8  # a message of this step was dropped by the drop perturbation


@dataclass(frozen=True)
class TopicSpec:
    name: str
    type: str
    """pkg/msg/Type"""
    qos: str
    """a key of QOS below"""
    rate: str
    units: str
    publisher: str


DIAGNOSTICS = "/diagnostics"
DIAGNOSTICS_QOS_DOC = ("reliable, volatile, keep last 10: what diagnostic_aggregator, rqt_robot_monitor and "
                       "Foxglove read")

QOS_DOC = {
    "loop": "reliable, volatile, keep last 5000: the control loop. A reliable writer can resend only what it "
            "still holds: 5000 samples ride out 3-5 s of a descheduled reader at lockstep rates (on a 2-core "
            "machine with two trainings running, depth 100 lost messages at 1,000 steps/s and depth 1000 "
            "lost 250 in one 0.8 s stall of the recorder at 1,500 steps/s). The loop's own readers keep last 1000, so "
            "that a foreign burst queues at most 1000 messages ahead of the loop's next one",
    "clock": "reliable, volatile, keep last 5000, as loop: it is recorded at the step rate (rclpy's time "
             "source subscribes best-effort, which matches a reliable writer)",
    "latched": "reliable, transient local, keep last 1: late joiners (the recorder) get the current value",
    "events": "reliable, transient local, keep last 100: episode boundaries, none lost to a late recorder",
    "diagnostics": DIAGNOSTICS_QOS_DOC,
}

TOPICS = (
    TopicSpec(CLOCK, "rosgraph_msgs/msg/Clock", "clock", "every env step and reset", "sim time", "bridge"),
    TopicSpec(JOINT_STATES, "sensor_msgs/msg/JointState", "loop", "every env step and reset",
              "rad or m, rad/s or m/s, N or N m (MuJoCo joints)", "bridge"),
    TopicSpec(OBSERVATION, "sensor_msgs/msg/JointState", "loop", "every env step and reset",
              "position = the env's observation vector, its units", "bridge"),
    TopicSpec(ACTION, "sensor_msgs/msg/JointState", "loop", "one per observation",
              "effort = the action vector, the env's action units", "policy node"),
    TopicSpec(STEP, "sensor_msgs/msg/JointState", "loop", "every env step",
              "position = STEP_FIELDS values; effort = applied action", "bridge"),
    TopicSpec(SIM_STATE, "sensor_msgs/msg/JointState", "loop", "every env step and reset (MuJoCo envs)",
              "name = time, qpos/..., qvel/..., act/...; position = MjData time, qpos, qvel, act "
              "(sim_bridge/sim_state.py)", "bridge"),
    TopicSpec(EPISODE, "std_msgs/msg/String", "events", "per episode start and end", "JSON", "bridge"),
    TopicSpec(PERTURBATIONS, "std_msgs/msg/String", "latched", "at start and on every change", "JSON", "bridge"),
    TopicSpec(BRIDGE_STATUS, "std_msgs/msg/String", "latched", "1 Hz, on pause and at exit", "JSON counters", "bridge"),
    TopicSpec(DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", "diagnostics",
              "1 Hz (bridge: with each bridge_status)",
              "one DiagnosticStatus per node (`sim_bridge: bridge`, `policy_node: policy`): level, message, key/value "
              "state, counters, rates, latency percentiles (sim_bridge/diagnostics.py); both interfaces",
              "bridge, policy node"),
    TopicSpec(ACTIVE_POLICY, "std_msgs/msg/String", "latched", "at start and on every swap", "JSON", "policy node"),
    TopicSpec(POLICY_STATUS, "std_msgs/msg/String", "latched", "1 Hz and at exit", "JSON counters", "policy node"),
    TopicSpec(RECORDER_STATUS, "std_msgs/msg/String", "latched", "1 Hz and at exit (not recorded)",
              "JSON: state, messages, sim_time, free_mb; at exit reason and exit_status", "recorder"),
)


READER_DEPTH = 1000
"""history of the loop's own readers (policy node, bridge) on loop and clock topics: a foreign burst
queues at most this many messages ahead of the loop's next one (the recorder keeps its own, deeper)"""


def qos(kind: str, reader: bool = False):
    """The rclpy QoSProfile for a QOS key; `reader=True` for the loop's own subscriptions (READER_DEPTH)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if kind == "diagnostics":
        return robot_qos(kind)
    depth = {"loop": 5000, "clock": 5000, "latched": 1, "events": 100}[kind]
    if reader and kind in ("loop", "clock"):
        depth = READER_DEPTH
    durability = DurabilityPolicy.TRANSIENT_LOCAL if kind in ("latched", "events") else DurabilityPolicy.VOLATILE
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=durability)


def markdown_table() -> str:
    """The README's topic table, written from TOPICS and QOS_DOC (a test keeps them equal)."""
    rows = ["| topic | type | QoS | rate | units / content | publisher |", "|---|---|---|---|---|---|"]
    rows += [f"| `{t.name}` | {t.type} | {t.qos} | {t.rate} | {t.units} | {t.publisher} |" for t in TOPICS]
    rows += [""] + [f"- **{k}**: {v}" for k, v in QOS_DOC.items()]
    return "\n".join(rows)


def topic(name: str) -> TopicSpec:
    """The spec of a loop topic (TOPICS) or, failing that, of a robot-interface topic (ROBOT_TOPICS)."""
    for t in TOPICS:
        if t.name == name:
            return t
    for t in ROBOT_TOPICS:
        if t.name == name:
            return t
    raise KeyError(name)


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_seconds(ns: int) -> float:
    return ns / 1e9


# --- the robot interface (issue 13): the standard topics a robot's drivers speak ------------------
# Not in TOPICS (but /joint_states and /diagnostics, which both interfaces have): these are the policy node's
# `interface robot` topics, and the bridge's when it plays the robot (its `interface robot`: /joint_states and
# /odom out, with the loop's QoS, commands in); the README's robot-interface table is written from ROBOT_TOPICS.
ODOM = "/odom"
EFFORT_COMMANDS = "/effort_controller/commands"

ROBOT_QOS_DOC = {
    "state": "reliable, volatile, keep last 10: what ros2_control's joint_state_broadcaster offers (the system "
             "default QoS); a reliable reader matches only reliable writers, so for a driver publishing "
             "sensor-data (best-effort) QoS set the policy node's `state_qos` to best_effort. Older states "
             "are of no use to a controller, so the reader keeps only 10",
    "command": "reliable, volatile, keep last 10: what a forward_command_controller subscribes with (the "
               "system default QoS); a reliable writer matches reliable and best-effort readers. The policy node's "
               "writer keeps the last 5000, as the loop's writers do (depth is no part of QoS matching): with depth "
               "10 a recorder held up for 10 ms at lockstep rates lost commands (354 of 1,002 on a loaded 2-core "
               "machine)",
    "diagnostics": DIAGNOSTICS_QOS_DOC,
}

ROBOT_TOPICS = (
    TopicSpec(JOINT_STATES, "sensor_msgs/msg/JointState", "state", "the robot's state rate",
              "name, position (rad or m), velocity (rad/s or m/s); matched by name, any order", "robot"),
    TopicSpec(ODOM, "nav_msgs/msg/Odometry", "state", "with each joint state (same stamp), free-base robots",
              "pose of base_link in odom (m, quaternion), twist in base_link (m/s, rad/s)", "robot"),
    TopicSpec(EFFORT_COMMANDS, "std_msgs/msg/Float64MultiArray", "command", "one per state acted on",
              "data = one value per action joint, the layout's order: N m or N (effort) or the env's action "
              "units (normalized)", "policy node"),
    TopicSpec(DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", "diagnostics", "1 Hz",
              "one DiagnosticStatus per node: level, message, key/value counts, rates, latency", "policy node, bridge"),
)


ROBOT_WRITER_DEPTH = 5000
"""history of the policy node's command writer (robot_qos(..., writer=True)): what it can resend to a late reader"""


def robot_qos(kind: str, best_effort: bool = False, writer: bool = False):
    """The rclpy QoSProfile for a ROBOT_QOS_DOC key; `best_effort=True` for a best-effort state reader;
    `writer=True` for the policy node's command writer (ROBOT_WRITER_DEPTH: see ROBOT_QOS_DOC's command)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if kind not in ROBOT_QOS_DOC:
        raise KeyError(kind)
    reliability = ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=ROBOT_WRITER_DEPTH if writer else 10,
                      reliability=reliability, durability=DurabilityPolicy.VOLATILE)


def robot_markdown_table() -> str:
    """The README's robot-interface topic table, written from ROBOT_TOPICS and ROBOT_QOS_DOC."""
    rows = ["| topic | type | QoS | rate | units / content | publisher |", "|---|---|---|---|---|---|"]
    rows += [f"| `{t.name}` | {t.type} | {t.qos} | {t.rate} | {t.units} | {t.publisher} |" for t in ROBOT_TOPICS]
    rows += [""] + [f"- **{k}**: {v}" for k, v in ROBOT_QOS_DOC.items()]
    return "\n".join(rows)

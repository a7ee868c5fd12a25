"""The policy node's robot interface, as plain rules fed with time and message content (no ROS here).

The node (`qmlp_ros.robot_node`) only moves messages in and out; what it does with them is
decided here, so every rule is unit-tested without DDS (tests/test_robot_interface.py):

- **Parameters** (`ROBOT_PARAMS`): one definition of each robot-mode parameter; the node
  declares them from it and the README's table is written from it.
- **State assembly** (`StateAssembler`): /joint_states (and, for a free base, /odom) into the
  policy's observation, through the layout's builder (policies.layout). A *complete state* is
  one joint state (planar layouts), or a joint state and an odometry with the same stamp
  (free-base layouts). A message whose stamp is not newer than the last complete state's is
  `out_of_order`; one that does not fit the layout is rejected with the builder's kind
  (missing_joint, duplicate_joint, length, non_finite, no_odom, bad_quaternion). A pending
  message replaced before its partner came is counted `unpaired` (not an error: two topics).
- **Age** (`judge_age`): a state older than `max_state_age_s` by the node's clock is `stale`;
  one stamped more than `max_state_age_s` *ahead* of the clock is `clock_mismatch` (robot
  stamps on another clock than the node's: `use_sim_time` set on one side only). Either is
  withheld: no command, counted; the robot's controller timeout (or the bridge's watchdog)
  takes over. `clock_mismatch` is judged on arrival in both modes and does not count as the
  last state for the order check (one garbage stamp from the future must not make every
  later state `out_of_order`); `stale` is judged on arrival (on_state) or at the tick (timer),
  and again right before the command goes out (`recheck`: the node may have been held up in
  between, e.g. by a DDS graph change freezing its process; counted `stale_at_send` too).
- **Control timing** (`RobotControl`): `on_state` answers each complete state as it comes;
  `timer` acts every control period (`TickSchedule`) on the latest complete state.
- **Commands** (`command_values`): the action in the layout's action-joint order, as efforts
  (action x gear, N m or N) or as the action itself (`normalized`, the env's units).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from policies.layout import ObservationInputError, ObservationLayout, OdomState

# --- parameters --------------------------------------------------------------------------------
INTERFACES = ("qmlp", "robot")
CONTROL_MODES = ("on_state", "timer")
COMMAND_INTERFACES = ("effort", "normalized")
STATE_QOS = ("reliable", "best_effort")


class StartError(ValueError):
    """A policy node that cannot start: a parameter value outside its choices, or autostart's
    configure failing; the message says what was expected and what came (exit status 2)."""


@dataclass(frozen=True)
class RobotParam:
    """One parameter of the policy node in robot mode."""

    name: str
    type: str
    """bool, int, double or string"""
    default: object
    read_only: bool
    meaning: str
    choices: tuple[str, ...] = ()


ROBOT_PARAMS: tuple[RobotParam, ...] = (
    RobotParam("interface", "string", "qmlp", True, "`qmlp`: /qmlp/observation in, /qmlp/action out (the sim loop); "
               "`robot`: /joint_states (+ /odom) in, /effort_controller/commands out, a lifecycle node", INTERFACES),
    RobotParam("control_mode", "string", "on_state", True, "`on_state`: answer each complete state (lockstep); "
               "`timer`: act every control period on the latest complete state", CONTROL_MODES),
    RobotParam("command_interface", "string", "effort", True, "`effort`: action x actuator gear (N m or N, what an "
               "effort controller takes); `normalized`: the action in the env's units", COMMAND_INTERFACES),
    RobotParam("max_state_age_s", "double", 0.1, False, "s by the node's clock (sim time with use_sim_time); an "
               "older state is not acted on: the command is withheld and counted"),
    RobotParam("control_period_s", "double", 0.0, True, "s; timer mode's period; 0: the layout's dt (the "
               "policy's control period, e.g. 0.05 for HalfCheetah-v5)"),
    RobotParam("autostart", "bool", False, True, "configure and activate at start (`qmlp sim` sets it); "
               "otherwise the node waits, unconfigured, for `ros2 lifecycle set`"),
    RobotParam("wait_for_command_subscribers", "int", 0, True, "with `autostart`: activate only once the commands "
               "topic has this many matched subscribers, at most WAIT_FOR_SUBSCRIBERS_S (`qmlp sim` sets 2 when it "
               "records: the bridge and the recorder, so the bag holds the first command)"),
    RobotParam("joint_states_topic", "string", "/joint_states", True, "sensor_msgs/JointState in "
               "(or remap: `-r /joint_states:=...`)"),
    RobotParam("odom_topic", "string", "/odom", True, "nav_msgs/Odometry in, free-base layouts only"),
    RobotParam("commands_topic", "string", "/effort_controller/commands", True, "std_msgs/Float64MultiArray out"),
    RobotParam("state_qos", "string", "reliable", True, "reliability of the state readers: `reliable` (what "
               "joint_state_broadcaster offers) or `best_effort` (for a sensor-data QoS driver)", STATE_QOS),
)
"""The robot-mode parameters (besides the ones both interfaces have: policy, policy_dir,
log_throttle_s, backend). `interface` itself is read by both."""


def robot_param(name: str) -> RobotParam:
    for p in ROBOT_PARAMS:
        if p.name == name:
            return p
    raise KeyError(name)


def check_param(name: str, value: object) -> str | None:
    """None if `value` is valid for robot parameter `name`, else the reason (expected vs got)."""
    p = robot_param(name)
    if p.choices and value not in p.choices:
        return f"{name} must be one of {', '.join(p.choices)}, got {value!r}"
    if name == "max_state_age_s" and not (isinstance(value, float) and math.isfinite(value) and value > 0):
        return f"max_state_age_s must be a finite double > 0 (seconds), got {value!r}"
    if name == "wait_for_command_subscribers" and not (isinstance(value, int) and value >= 0):
        return f"wait_for_command_subscribers must be an integer >= 0, got {value!r}"
    if name == "control_period_s" and not (isinstance(value, float) and math.isfinite(value) and value >= 0):
        return f"control_period_s must be a finite double >= 0 (seconds; 0: the layout's dt), got {value!r}"
    return None


def params_markdown_table() -> str:
    """The README's (and the node docstring's) robot-parameter table, written from ROBOT_PARAMS."""
    rows = ["| name | type | default | meaning |", "|---|---|---|---|"]
    for p in ROBOT_PARAMS:
        kind = p.type + (", read-only" if p.read_only else "")
        default = str(p.default).lower() if isinstance(p.default, bool) else f"`{p.default}`"
        rows.append(f"| `{p.name}` | {kind} | {default} | {p.meaning} |")
    return "\n".join(rows)


# --- kinds of what is not acted on ---------------------------------------------------------------
REJECT_KINDS = (*ObservationInputError.KINDS, "out_of_order")
"""a message (or the state it completes) that cannot be used: counted `rejected_<kind>`"""
WITHHELD_KINDS = ("stale", "clock_mismatch", "no_state")
"""a command not sent although the node is active: counted `withheld_<kind>` (no_state: a timer
tick with no complete state yet)"""


class StateRejected(ValueError):
    """A state message that is not used; `kind` is one of REJECT_KINDS, the message says why."""

    def __init__(self, kind: str, message: str) -> None:
        assert kind in REJECT_KINDS, kind
        self.kind = kind
        super().__init__(message)


class State(NamedTuple):
    """A complete state: its stamp (ns, the node's clock), the observation, when it was received."""

    stamp_ns: int
    obs: np.ndarray
    """float64, the env's order"""
    received_s: float
    """time.perf_counter() when the message completing it was taken (for the latency figures)"""


# --- state assembly ----------------------------------------------------------------------------------
class _Pending(NamedTuple):
    stamp_ns: int
    content: tuple


class StateAssembler:
    """Pairs /joint_states and /odom by stamp into complete states and builds their observation."""

    def __init__(self, layout: ObservationLayout) -> None:
        self.layout = layout
        self.build = layout.builder()
        self.needs_odom = layout.needs_odom
        self.last_stamp_ns: int | None = None
        """stamp of the last complete state (used or rejected)"""
        self._before: int | None = None
        self.unpaired = 0
        self._js: _Pending | None = None
        self._odom: _Pending | None = None

    def joint_states(self, stamp_ns: int, names: Sequence[str], position: Sequence[float] | np.ndarray,
                     velocity: Sequence[float] | np.ndarray, received_s: float) -> State | None:
        """A sensor_msgs/JointState's content: the complete state it makes, or None (waiting for
        its /odom). Raises StateRejected."""
        self._check_order("joint_states", stamp_ns, self._js)
        if not self.needs_odom:
            return self._complete(stamp_ns, (names, position, velocity), None, received_s)
        if self._odom is not None and self._odom.stamp_ns == stamp_ns:
            odom = self._odom.content[0]
            self._odom = None
            return self._complete(stamp_ns, (names, position, velocity), odom, received_s)
        self.unpaired += self._js is not None
        self._js = _Pending(stamp_ns, (names, position, velocity))
        return None

    def odom(self, stamp_ns: int, odom: OdomState, received_s: float) -> State | None:
        """A nav_msgs/Odometry's content (free-base layouts): the complete state it makes, or None."""
        self._check_order("odom", stamp_ns, self._odom)
        if self._js is not None and self._js.stamp_ns == stamp_ns:
            js = self._js.content
            self._js = None
            return self._complete(stamp_ns, js, odom, received_s)
        self.unpaired += self._odom is not None
        self._odom = _Pending(stamp_ns, (odom,))
        return None

    def _check_order(self, topic: str, stamp_ns: int, pending: _Pending | None) -> None:
        last = self.last_stamp_ns
        if last is not None and stamp_ns <= last:
            raise StateRejected("out_of_order", f"{topic} stamped {stamp_ns / 1e9:.9f} s is not newer than the last "
                                f"state ({last / 1e9:.9f} s); states must come with increasing stamps")
        if pending is not None and stamp_ns <= pending.stamp_ns:
            raise StateRejected("out_of_order", f"{topic} stamped {stamp_ns / 1e9:.9f} s is not newer than the "
                                f"previous {topic} ({pending.stamp_ns / 1e9:.9f} s)")

    def forget(self, state: State) -> None:
        """Undo the order check's advance for `state` (the last complete one): a state stamped ahead of
        the clock must not make every later, correctly stamped one `out_of_order`."""
        if self.last_stamp_ns == state.stamp_ns:
            self.last_stamp_ns = self._before

    def _complete(self, stamp_ns: int, js: tuple, odom: OdomState | None, received_s: float) -> State:
        self._before, self.last_stamp_ns = self.last_stamp_ns, stamp_ns
        if self._js is not None and self._js.stamp_ns < stamp_ns:  # a joint state whose odom never came
            self.unpaired += 1
            self._js = None
        if self._odom is not None and self._odom.stamp_ns < stamp_ns:
            self.unpaired += 1
            self._odom = None
        names, position, velocity = js
        try:
            obs = self.build(names, position, velocity, odom)
        except ObservationInputError as e:
            raise StateRejected(e.kind, str(e)) from None
        return State(stamp_ns, obs, received_s)


def judge_age(stamp_ns: int, now_ns: int, max_age_ns: int) -> tuple[str, str] | None:
    """None if a state stamped `stamp_ns` may be acted on at `now_ns`, else (kind, message)."""
    age = now_ns - stamp_ns
    if age > max_age_ns:
        return "stale", (f"state stamped {stamp_ns / 1e9:.6f} s is {age / 1e9:.3f} s old at {now_ns / 1e9:.6f} s "
                         f"(max_state_age_s {max_age_ns / 1e9:g}): no command")
    if age < -max_age_ns:
        return "clock_mismatch", (f"state stamped {stamp_ns / 1e9:.6f} s is {-age / 1e9:.3f} s ahead of this node's "
                                  f"clock ({now_ns / 1e9:.6f} s): the robot stamps on another clock (use_sim_time "
                                  "set on one side only?); no command")
    return None


# --- timing --------------------------------------------------------------------------------------------
class TickSchedule:
    """An absolute schedule of control ticks, `period_ns` apart from the first `due()` call.

    `due(now)` is true once per tick at or after its time; when the caller was held up past
    whole periods, the ticks it missed are skipped (counted `missed`), never bunched up.
    """

    def __init__(self, period_ns: int) -> None:
        if period_ns <= 0:
            raise ValueError(f"control period must be > 0 ns, got {period_ns}")
        self.period_ns = int(period_ns)
        self.next_ns: int | None = None
        self.missed = 0
        self.lateness_ns = 0
        """how late the last due tick was taken (now - its scheduled time)"""

    def due(self, now_ns: int) -> bool:
        if self.next_ns is None:
            self.next_ns = now_ns
        if now_ns < self.next_ns:
            return False
        behind = (now_ns - self.next_ns) // self.period_ns
        self.missed += int(behind)
        tick = self.next_ns + behind * self.period_ns
        self.lateness_ns = now_ns - tick
        self.next_ns = tick + self.period_ns
        return True

    def wait_ns(self, now_ns: int) -> int:
        """ns until the next tick (0 if one is due)."""
        return 0 if self.next_ns is None else max(0, self.next_ns - now_ns)

    def restart(self) -> None:
        """Start afresh at the next `due()` (on activate)."""
        self.next_ns = None


# --- commands --------------------------------------------------------------------------------------------
def command_values(action: np.ndarray, gears: np.ndarray, command_interface: str) -> np.ndarray:
    """The command for `action` (the env's units, the layout's action order), float64.

    effort: action x gear (N m per action unit on a hinge, N on a slide); normalized: the action.
    """
    a = np.asarray(action, dtype=np.float64)
    if command_interface == "effort":
        return a * gears
    if command_interface == "normalized":
        return a
    raise ValueError(f"command_interface must be one of {', '.join(COMMAND_INTERFACES)}, got {command_interface!r}")


# --- the control rules --------------------------------------------------------------------------------
class Outcome(NamedTuple):
    """What the node does with an input: act on `state` (None: nothing to send), and report `problem`
    (kind, message), already counted, in a throttled log line."""

    state: State | None = None
    problem: tuple[str, str] | None = None


NOTHING = Outcome()


class RobotControl:
    """The robot-mode rules of one configured policy: which states are acted on, and when.

    Counts (`counts`, cumulative): joint_states, odoms (messages taken), states (complete),
    rejected_<kind> (REJECT_KINDS), withheld_<kind> (WITHHELD_KINDS), unpaired, and in timer
    mode ticks, missed_ticks (periods skipped because the node was held up), late_ticks (a tick
    taken more than half a period late), reused_states (a tick acting again on the state the
    previous tick used: no newer state came in between); stale_at_send (the part of withheld_stale
    caught by `recheck`, right before publishing: the state went stale while its command was made).
    """

    def __init__(self, layout: ObservationLayout, control_mode: str, max_state_age_s: float,
                 control_period_s: float = 0.0) -> None:
        if control_mode not in CONTROL_MODES:
            raise ValueError(f"control_mode must be one of {', '.join(CONTROL_MODES)}, got {control_mode!r}")
        self.layout = layout
        self.mode = control_mode
        self.assembler = StateAssembler(layout)
        self.max_age_ns = int(round(max_state_age_s * 1e9))
        period = control_period_s or layout.dt
        if control_mode == "timer" and not period:
            raise ValueError(f"timer mode needs a control period: the {layout.env_id} layout has no dt; set "
                             "control_period_s")
        self.period_s = float(period) if period else None
        self.schedule = TickSchedule(int(round(self.period_s * 1e9))) if control_mode == "timer" and self.period_s \
            else None
        self.latest: State | None = None
        self._acted_stamp: int | None = None
        self.counts: dict[str, int] = {"joint_states": 0, "odoms": 0, "states": 0, "unpaired": 0, "stale_at_send": 0}
        self.counts |= {f"rejected_{k}": 0 for k in REJECT_KINDS}
        self.counts |= {f"withheld_{k}": 0 for k in WITHHELD_KINDS}
        if self.schedule is not None:
            self.counts |= {"ticks": 0, "missed_ticks": 0, "late_ticks": 0, "reused_states": 0}

    def set_max_state_age(self, seconds: float) -> None:
        self.max_age_ns = int(round(seconds * 1e9))

    # --- inputs -----------------------------------------------------------------------------------
    def joint_states(self, stamp_ns: int, names: Sequence[str], position, velocity, now_ns: int,
                     received_s: float) -> Outcome:
        self.counts["joint_states"] += 1
        try:
            state = self.assembler.joint_states(stamp_ns, names, position, velocity, received_s)
        except StateRejected as e:
            return self._rejected(e)
        return self._state(state, now_ns)

    def odom(self, stamp_ns: int, odom: OdomState, now_ns: int, received_s: float) -> Outcome:
        self.counts["odoms"] += 1
        try:
            state = self.assembler.odom(stamp_ns, odom, received_s)
        except StateRejected as e:
            return self._rejected(e)
        return self._state(state, now_ns)

    def tick(self, now_ns: int) -> Outcome:
        """Timer mode, at a due tick: the latest complete state to act on, or why none."""
        assert self.schedule is not None, "tick() is for timer mode"
        self.counts["ticks"] += 1
        self.counts["missed_ticks"] = self.schedule.missed
        if 2 * self.schedule.lateness_ns > self.schedule.period_ns:
            self.counts["late_ticks"] += 1
        s = self.latest
        if s is None:
            return self._withheld("no_state", "timer tick with no complete state yet: no command")
        problem = judge_age(s.stamp_ns, now_ns, self.max_age_ns)
        if problem is not None:
            return self._withheld(*problem)
        if self._acted_stamp == s.stamp_ns:
            self.counts["reused_states"] += 1
        self._acted_stamp = s.stamp_ns
        return Outcome(s)

    def recheck(self, state: State, now_ns: int) -> Outcome:
        """Right before a command answering `state` is published: act only if the state is still no older
        than max_state_age_s (judged on arrival or at the tick, but the node can be held up between that and
        the publish: a GIL held by a thread blocked in DDS, the OS); else withheld `stale`, counted."""
        problem = judge_age(state.stamp_ns, now_ns, self.max_age_ns)
        if problem is not None and problem[0] == "stale":
            self.counts["stale_at_send"] += 1
            return self._withheld(*problem)
        return Outcome(state)

    def restart(self) -> None:
        """On activate: the timer starts afresh, and no state from before counts as acted on."""
        if self.schedule is not None:
            self.schedule.restart()
        self._acted_stamp = None

    # --- internals ----------------------------------------------------------------------------------
    def _state(self, state: State | None, now_ns: int) -> Outcome:
        self.counts["unpaired"] = self.assembler.unpaired
        if state is None:
            return NOTHING
        self.counts["states"] += 1
        problem = judge_age(state.stamp_ns, now_ns, self.max_age_ns)
        if problem is not None and problem[0] == "clock_mismatch":  # judged on arrival in both modes
            self.assembler.forget(state)
            return self._withheld(*problem)
        if self.mode == "timer":  # the age is judged at the tick
            self.latest = state
            return NOTHING
        if problem is not None:
            return self._withheld(*problem)
        return Outcome(state)

    def _rejected(self, e: StateRejected) -> Outcome:
        self.counts["unpaired"] = self.assembler.unpaired
        self.counts[f"rejected_{e.kind}"] += 1
        return Outcome(None, (f"rejected_{e.kind}", f"{e}: state not used"))

    def _withheld(self, kind: str, message: str) -> Outcome:
        self.counts[f"withheld_{kind}"] += 1
        return Outcome(None, (f"withheld_{kind}", message))


def same_layout(running: ObservationLayout, new: ObservationLayout) -> str | None:
    """None if a policy with layout `new` can take over from one with `running` on the same robot,
    else the first difference (what a swap's rejection says)."""
    if new.obs_dim != running.obs_dim or new.act_dim != running.act_dim:
        return (f"its layout has {new.obs_dim} observation and {new.act_dim} action elements, the running one "
                f"{running.obs_dim} and {running.act_dim}")
    for i, (was, now) in enumerate(zip(running.observation, new.observation, strict=True)):
        if was != now:
            return (f"observation element {i} is {now.source} (clip {now.clip}), the running policy's {was.source} "
                    f"(clip {was.clip})")
    for i, (drove, drives) in enumerate(zip(running.action, new.action, strict=True)):
        if drove != drives:
            return (f"action element {i} drives {drives.joint} x{drives.gear:g}, the running policy's {drove.joint} "
                    f"x{drove.gear:g}")
    if new.dt != running.dt:
        return f"its control period (dt) is {new.dt} s, the running policy's {running.dt} s"
    return None

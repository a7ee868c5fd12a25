"""`qmlp bridge`: a MuJoCo (or any continuous-action Gymnasium) env that behaves like a robot on ROS 2.

The node wraps a `SimCore` (sim_bridge/core.py: env, seeded reset, action rule, noise,
latency, dynamics perturbations) and speaks the interface of `sim_bridge/topics.py`.

Usage:
    qmlp bridge --env HalfCheetah-v5 --ros-args -p mode:=lockstep -p seed:=0 -p episodes:=5

## Topics (QoS keys from sim_bridge/topics.py)
| name                 | type                     | QoS     | rate                      | content |
|----------------------|--------------------------|---------|---------------------------|---------|
| /clock               | rosgraph_msgs/Clock      | clock   | every step and reset      | sim time: +dt per env step and per reset, never backwards |
| /joint_states        | sensor_msgs/JointState   | loop    | every step and reset      | MuJoCo hinge/slide joints (sim_bridge/joints.py) |
| /qmlp/observation    | sensor_msgs/JointState   | loop    | every step and reset      | position = the env's observation (after noise, latency); header.stamp = its id; header.frame_id = `episode_start` on an episode's first (topics.EPISODE_START) |
| /qmlp/action (sub)   | sensor_msgs/JointState   | loop    | one per observation       | effort = action; header.stamp = stamp of the observation it answers |
| /qmlp/step           | sensor_msgs/JointState   | loop    | every step                | name = STEP_FIELDS, position = their values, effort = applied action |
| /qmlp/sim_state      | sensor_msgs/JointState   | loop    | every step and reset      | MuJoCo envs: name = time, qpos/.., qvel/.., act/..; position = the full state (sim_bridge/sim_state.py) |
| /qmlp/episode        | std_msgs/String          | events  | episode start and end     | JSON, below |
| /qmlp/perturbations  | std_msgs/String          | latched | start and every change    | JSON: all perturbation settings and this episode's dynamics draw |
| /qmlp/bridge_status  | std_msgs/String          | latched | 1 Hz, on pause, at exit   | JSON counters, below |
| /diagnostics         | diagnostic_msgs/DiagnosticArray | diagnostics | with each bridge_status | one DiagnosticStatus `sim_bridge: bridge` (below); both interfaces |

With `interface robot` (read-only) the bridge plays the robot, and /qmlp/observation and /qmlp/action
are neither published nor read:
| name                        | type                       | QoS     | rate                 | content |
|-----------------------------|----------------------------|---------|----------------------|---------|
| /clock                      | rosgraph_msgs/Clock        | clock   | every step and reset | published first |
| /odom (free-base envs)      | nav_msgs/Odometry          | loop    | every step and reset | the free joint's body in `odom` (sim_bridge/odometry.py), the step's stamp; not published when the state is dropped |
| /joint_states               | sensor_msgs/JointState     | loop    | every step and reset | as above, the step's stamp; header.frame_id `episode_start` on an episode's first (a history policy starts again there); not published when the state is dropped |
| /effort_controller/commands (sub) | std_msgs/Float64MultiArray | command | one per state | data in actuator order: efforts (`command_interface effort`, divided by the gear) or the action (`normalized`); layout.dim[0].label `stamp_ns=<stamp of the state it answers>` |
Commands go through the same rules as actions (sim_bridge/stepper.py, Stepper.on_command); one whose
label names no state (`stamp_ns=none`: a policy node's zero command at deactivate) counts `unstamped`.
With a qmlp policy node on the graph (it publishes /qmlp/policy_status) the start also waits for its
state `active`. Observation noise and latency are refused (they act on /qmlp/observation's vector).

Every message of one step carries the same stamp: the sim time after the step, which is
also the stamp (= id) of the next observation. A reset ticks the clock too, so the first
observation of an episode has a stamp of its own. The terminal observation of an episode
is published (for complete recordings) but no action is waited for; answers to it are
ignored without being counted (but for bad content: wrong length, NaN or Inf count as
rejected).

`/qmlp/step` values: reward, terminated (0/1), truncated (0/1), episode (index since the
node started), step (index within the episode, from 1), action_stamp (seconds; the stamp
of the observation whose action reached MuJoCo, NaN when it was a safe action that answers
no observation), flags (topics.FLAG_*: how the applied action was chosen; with action
latency they describe the action applied, chosen k steps earlier).

`/qmlp/episode` JSON: `{"event": "start", "episode", "seed", "stamp", "dynamics"}` and
`{"event": "end", "episode", "seed", "stamp", "return", "length", "terminated",
"truncated", "reason"}` with reason "terminated", "truncated" or "reset" (a reset service
call cut it; such an episode does not count towards `episodes`).

`/qmlp/bridge_status` JSON: state (running, paused, done, stopped), mode, interface, sim_time, episode,
steps, episodes (complete), interrupted (cut by reset), rejected, clipped, watchdog, late,
missing, dropped, stale, overruns, unstamped (robot interface), steps_per_s (since the last status), elapsed_s (wall
seconds since the first episode began), and in realtime
period_error_ms {n, p50, p90, p99, max, within_1ms} (tick time minus its scheduled time, last 2000
ticks; within_1ms: the fraction of ticks at most 1 ms off).

`/diagnostics` (sim_bridge/diagnostics.py; stamped with the sim time of the latest message): one
DiagnosticStatus named `<node name>: bridge`, hardware_id the env id. Level OK while stepping cleanly
or not stepping by design (waiting for a policy, paused, done), WARN when in the last period an
action (command) was rejected or stale, a command unstamped, a step went to the watchdog or ran on
a late or missing action, a realtime tick overran, or no valid action came while stepping; ERROR
when every step of the period was the watchdog's safe action. Values: state (waiting, running,
paused, done, stopped), mode, interface, command_interface (robot), env, sim_time, episode,
`<actions|commands>_per_s` and `steps_per_s` over the period, the cumulative counters of
bridge_status plus `actions` (qmlp) or `commands` (robot): the valid answers taken, and
`answer_latency_ms_p50/p95/p99/max` (wall time from publishing an observation or state to taking
the valid action or command that answers it, the last 4096), in realtime `period_error_ms_*`
and `within_1ms` as in bridge_status.

## Stepping
The rules below are `sim_bridge/stepper.py`'s (`Stepper`, fed with wall time and messages, no
ROS; its docstring has them as tables, tests/test_stepper.py checks them); the node moves
messages between DDS and it, steps the core and publishes.
- start (both modes, unless wait_for_policy is false): wait until /qmlp/observation has a
  subscriber and /qmlp/action a publisher, so the first observations are not lost to DDS
  discovery; the clock does not start before.
- lockstep: publish the observation, wait for the first valid action whose stamp equals
  it, step. Actions answering any other observation are ignored and counted `stale`.
  Same seed and same answers: the same episode, whatever the timing.
- realtime: ticks on an absolute wall schedule (t0 + k x dt x rate_factor, plus jitter);
  each tick applies the latest valid action received (zero-order hold). A new action that
  answers an older observation than the latest is `late` (FLAG_LATE); no new action since
  the last tick is `missing` (the held action is applied, FLAG_LATE). An action older than
  the one held, or from before the episode, is `stale`. A tick more than one period behind
  schedule restarts the schedule from now (`overruns`) instead of bursting to catch up.
- watchdog (both modes): no valid action within watchdog_timeout wall seconds applies the
  safe action (FLAG_WATCHDOG, counted `watchdog`); lockstep never waits longer. Held
  after that until a valid action comes.
- dropped observation (drop_prob): not published; its step applies the held action (the
  last one applied, or the safe action at an episode's start), FLAG_DROPPED, `dropped`.
- bad actions, by the rule in core.py: wrong length, NaN or Inf: rejected (counted,
  logged at most once a second), the bridge keeps waiting; out of bounds: clipped to the
  bounds, applied, FLAG_CLIPPED, counted. Nothing non-finite reaches MuJoCo.
- exit (episodes done, or SIGINT/SIGTERM): the last bridge_status, then a wait of at most
  ros_process.EXIT_ACK_S (8 s) until every reader has acknowledged every message of every topic:
  a recorder that missed a message (descheduled, its queue full) holds the rest of that topic
  back until this writer repairs the hole after its next heartbeat, and a bridge that exited
  first lost the recording's tail (ros_process.wait_until_acked). With Fast DDS's default 3 s
  heartbeat the wait takes 0.6-3 s; the opt-in profile ros_process.DDS_PROFILES_FILE (100 ms) makes
  it ~0.1 s; the bridge logs how long it took.

## Parameters (all changeable at runtime unless marked; a bad value is refused with the reason)
<!-- params:begin (written from sim_bridge/params.py by `python -m sim_bridge.params`; tests/test_core_params.py keeps it equal) -->
| parameter | type | default | meaning |
|---|---|---|---|
| `env` | string | `--env` | Gymnasium env id (read-only) |
| `max_episode_steps` | int | 0 | time limit in steps, 0 = the env's own (read-only) |
| `env_kwargs` | string | `--env-kwargs` | the env's options as a JSON object, e.g. `{"include_cfrc_ext_in_observation": false}` (`qmlp sim` passes the policy card's; read-only) |
| `mode` | string | lockstep | `lockstep`: publish an observation, wait for the action answering it, step (deterministic). `realtime`: step every env dt x rate_factor wall seconds with the latest action (zero-order hold). |
| `interface` | string | qmlp | `qmlp`: /qmlp/observation out, /qmlp/action in. `robot`: the bridge plays a robot: /joint_states (and /odom for a free base) out, one stamp per step, std_msgs/Float64MultiArray commands in on /effort_controller/commands, each paired with the state it answers by its label `stamp_ns=<ns>`; the stepping rules are the same (read-only) |
| `command_interface` | string | effort | robot interface: what a command's data holds, in the env's actuator order: `effort` (N m or N; the bridge divides by the actuator gear) or `normalized` (the action, the env's units) (read-only) |
| `seed` | int | 0 | seed of the next episode; episode i after it is seeded seed + i (setting it restarts the sequence) |
| `episodes` | int | 0 | exit (status 0) after this many complete episodes; 0 = run forever |
| `rate_factor` | double | 1.0 | realtime: wall seconds per env step = env dt x rate_factor (1 = real time, 0.1 = 10x faster) |
| `watchdog_timeout` | double | 0.5 | wall seconds without a valid action before the safe action is applied (both modes) |
| `safe_action` | double[] | [] | action applied by the watchdog, at episode start under action latency, and for dropped observations with nothing to hold; within the bounds; empty = zeros (clipped into the bounds) |
| `action_noise` | double | 0.0 | sigma of the paper's action noise: a' = clip(a + clip(N(0, sigma), -0.5, 0.5), low, high) |
| `obs_noise` | double | 0.0 | sigma of the paper's observation noise: s' = s + clip(N(0, sigma), -0.5, 0.5) |
| `obs_latency_steps` | int | 0 | observation latency in env steps: the observation sent after step t is the one from step t - k |
| `action_latency_steps` | int | 0 | action latency in env steps: the action applied at step t is the one chosen at step t - k |
| `obs_latency_ms` | double | 0.0 | more observation latency, in ms of sim time, rounded to whole env steps |
| `action_latency_ms` | double | 0.0 | more action latency, in ms of sim time, rounded to whole env steps |
| `drop_prob` | double | 0.0 | probability that an observation message is lost (not published); its step holds the last action |
| `period_jitter` | double | 0.0 | realtime: each tick moves by U(-j, j) periods from its nominal time, j in [0, 0.5) |
| `mass_scale` | double[2] | [1.0, 1.0] | [lo, hi]: body masses and inertias scaled by U(lo, hi), drawn per episode at reset (MuJoCo envs) |
| `friction_scale` | double[2] | [1.0, 1.0] | [lo, hi]: geom friction scaled by U(lo, hi), drawn per episode at reset (MuJoCo envs) |
| `gear_scale` | double[2] | [1.0, 1.0] | [lo, hi]: actuator gear (strength) scaled by U(lo, hi), drawn per episode at reset (MuJoCo envs) |
| `perturb_seed` | int | 0 | seed of the perturbation draws (dynamics, drops, jitter), combined with each episode's seed |
| `pause_step_count` | int | 1 | steps that one /qmlp/step_once call advances while paused |
| `wait_for_policy` | bool | true | at start, wait until /qmlp/observation has a subscriber and /qmlp/action a publisher (both modes), so the first observations are not lost to DDS discovery; interface robot: /joint_states (and /odom) a subscriber, /effort_controller/commands a publisher, and a policy node that publishes /qmlp/policy_status in state active |
| `wait_for_recorder` | bool | false | at start, also wait until every per-step topic (/clock, /joint_states, /qmlp/observation, /qmlp/step; robot: /odom for /qmlp/observation) has a subscriber besides the policy: set by `qmlp sim` when it records, so the recording starts with the first message |
| `wait_for_event_subscribers` | int | 0 | at start, also wait until /qmlp/episode has this many subscribers: `qmlp sim` sets it so that its own monitor (and the recorder) hear every episode event of a short run |
<!-- params:end -->
Noise sigmas, latency, drop and jitter act from the next step; dynamics ranges and
perturb_seed from the next reset; mode and rate_factor restart the realtime schedule.
`qmlp sim` starts the bridge with some of these set otherwise (qmlp_ros/launcher.py, SIM_BRIDGE).

## Services (std_srvs)
| name            | type    | what |
|-----------------|---------|------|
| /qmlp/reset     | Trigger | end the episode now (reason "reset") and start the next, seeded by the `seed` sequence; works while paused |
| /qmlp/pause     | SetBool | data=true pauses stepping (the clock stops), false resumes |
| /qmlp/step_once | Trigger | while paused: advance `pause_step_count` steps (lockstep: each waits for its action) |
Plus the standard parameter services (`/sim_bridge/set_parameters`, ...). To start an
episode with seed s: pause (so that no episode ends meanwhile), set `seed` to s, call
/qmlp/reset, resume; the reset's response names the seed.

## Exit
0 after `episodes` complete episodes (a launcher can wait on it) or on SIGINT/SIGTERM, with
a last bridge_status (state done or stopped); 2 with a one-line reason for a bad env or
parameter at start.
"""

from __future__ import annotations

import array
import contextlib
import json
import math
import time
from typing import Any, cast

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger

from . import cdr
from . import topics as T
from .core import SimCore, episode_seed
from .diagnostics import Reporter, Window
from .diagnostics_msg import diagnostic_array
from .envs import EnvError, parse_env_kwargs
from .joints import joint_reader
from .odometry import free_base_odometry
from .params import (
    FIELDS,
    READ_ONLY,
    START_PARAMS,
    BridgeConfig,
    EnvLimits,
    config_from_values,
    effective_latency,
    problems,
)
from .ros_process import (
    EXIT_ACK_S,
    Pump,
    RosArgsError,
    run_node,
    serve_ready,
    set_wakeup_preemption,
    wait_until_acked,
)
from .sim_state import mujoco_state_reader
from .stepper import NO_STAMP, Decision, Kind, Stepper, Verdict

NODE_NAME = "sim_bridge"
HOUSEKEEPING_S = 0.02
"""wall seconds between services of the executor (services, parameters) inside the loop"""
HOUSEKEEPING_BURST = 4
"""at most this many ready executor callbacks (requests) run per housekeeping"""
SPIN_S = 0.0015
"""realtime: the last 1.5 ms before a tick are busy-polled instead of slept (costs CPU, buys
the schedule: sleeping wakes up to a few ms late on a busy 2-core machine)"""
STATUS_PERIOD_S = 1.0
LOG_THROTTLE_S = 1.0
SETTLE_S = 0.2
"""lockstep start: wall seconds between seeing the policy's endpoints and the first observation"""


DIAGNOSTIC_PROBLEMS = ("rejected", "stale", "unstamped", "watchdog", "late", "missing", "overruns")
"""bridge counters whose growth makes /diagnostics WARN (dropped and clipped are perturbations and the
action rule at work, reported but not warned of)"""


class BridgeError(ValueError):
    """A bad env or parameter at start: the message says what and what to do."""


def _stamp(msg_stamp, ns: int) -> None:
    msg_stamp.sec, msg_stamp.nanosec = divmod(ns, 1_000_000_000)


def _doubles(values) -> array.array:
    """A float64[] field's value: the same numbers as an array.array, which the message setters take as is."""
    return array.array("d", np.asarray(values, dtype=np.float64).tobytes())


class BridgeNode(Node):
    """The sim bridge; `run(executor)` is its loop (see the module docstring for the manual).

    The stepping rules (which action is taken, stale, late, missing; the watchdog; the hold;
    the realtime schedule) are `self.stepper`'s (sim_bridge/stepper.py); the node declares the
    parameters, moves messages between DDS and the stepper, steps the core and publishes.
    """

    def __init__(self, env_id: str, max_episode_steps: int = 0, env_kwargs: str = "", **node_kwargs) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        # --- the env: read-only parameters, then the core ---------------------------------
        doc = {p.name: p.doc for p in START_PARAMS}
        try:
            env_id = self.declare_parameter("env", env_id, ParameterDescriptor(
                read_only=True, description=doc["env"])).value
            max_steps = self.declare_parameter("max_episode_steps", int(max_episode_steps), ParameterDescriptor(
                read_only=True, description=doc["max_episode_steps"])).value
            kwargs_text = self.declare_parameter("env_kwargs", env_kwargs or "", ParameterDescriptor(
                read_only=True, description=doc["env_kwargs"])).value
        except InvalidParameterTypeException as e:
            raise BridgeError(f"{e}: env is a string, max_episode_steps an integer, env_kwargs a JSON string") from None

        try:
            self.env_kwargs = parse_env_kwargs(kwargs_text)
            make_kwargs = self.env_kwargs | ({"max_episode_steps": max_steps} if max_steps else {})
            self.core = SimCore(env_id, env_kwargs=make_kwargs or None)
        except EnvError as e:
            raise BridgeError(str(e)) from None
        except TypeError as e:  # an option the env does not take
            raise BridgeError(f"env {env_id!r} does not take the options {kwargs_text}: {e}") from None
        info = self.core.info
        if not info.dt:
            raise BridgeError(f"env {env_id!r} does not report its dt; the bridge needs it for the sim clock")
        self.dt_ns = int(round(info.dt * 1e9))
        self.limits = EnvLimits.of(info)

        # --- parameters ---------------------------------------------------------------------
        self.cfg = self._declare_config()
        bad = problems(self.cfg, self.limits)
        if bad:
            raise BridgeError("; ".join(bad))
        self._seed_base, self._seed_index = self.cfg.seed, 0
        self._apply(self.cfg)
        self.robot = self.cfg.interface == "robot"
        self.layout = self._robot_layout(env_id) if self.robot else None
        try:
            self.stepper = Stepper(self.core, info.dt, self.cfg, time.monotonic(),
                                   gears=self.layout.gears if self.layout else None)
        except ValueError as e:
            raise BridgeError(str(e)) from None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)

        # --- entities -----------------------------------------------------------------------
        # All loop topics are reliable (topics.qos): lockstep must not lose an observation or
        # an action, and the recorder needs every step. Episode events and perturbations are
        # transient-local so that a recorder that starts late still gets them.
        self.pub_clock = self.create_publisher(Clock, T.CLOCK, T.qos("clock"))
        self.pub_joints = self.create_publisher(JointState, T.JOINT_STATES, T.qos("loop"))
        # the robot interface (self.robot): /odom for a free base, commands in; no /qmlp/observation or /qmlp/action
        self.odometry = free_base_odometry(self.core.env.unwrapped.model, self.core.env.unwrapped.data) \
            if self.robot else None
        self.pub_odom = self.create_publisher(Odometry, T.ODOM, T.qos("loop")) if self.odometry else None
        self.pub_obs = None if self.robot else self.create_publisher(JointState, T.OBSERVATION, T.qos("loop"))
        self.pub_step = self.create_publisher(JointState, T.STEP, T.qos("loop"))
        self.pub_state = self.create_publisher(JointState, T.SIM_STATE, T.qos("loop"))
        self.pub_episode = self.create_publisher(String, T.EPISODE, T.qos("events"))
        self.pub_perturb = self.create_publisher(String, T.PERTURBATIONS, T.qos("latched"))
        self.pub_status = self.create_publisher(String, T.BRIDGE_STATUS, T.qos("latched"))
        self.pub_diag = self.create_publisher(DiagnosticArray, T.DIAGNOSTICS, T.qos("diagnostics"))
        if self.robot:  # forward_command_controller's QoS (the policy node's command writer); taken raw and read by
            # sim_bridge.cdr (rclpy's conversion of a Float64MultiArray with its layout into Python objects costs more)
            self.sub_action = self.create_subscription(Float64MultiArray, T.EFFORT_COMMANDS, self._on_command,
                                                       T.robot_qos("command"), raw=True)
            self._policy_state = ""  # the robot policy node's lifecycle state, from /qmlp/policy_status
            self.sub_policy_status = self.create_subscription(String, T.POLICY_STATUS, self._on_policy_status,
                                                              T.qos("latched"))
        else:
            self.sub_action = self.create_subscription(JointState, T.ACTION, self._on_action,
                                                       T.qos("loop", reader=True))
        self.create_service(Trigger, T.SRV_RESET, self._on_reset)
        self.create_service(SetBool, T.SRV_PAUSE, self._on_pause)
        self.create_service(Trigger, T.SRV_STEP, self._on_step_once)
        self.pump = Pump(self, [self.sub_action])

        # --- preallocated messages ----------------------------------------------------------
        self.joints = joint_reader(self.core.env)
        self.msg_obs = JointState()
        self._episode_start = False
        self._joints_marked = False  # interface robot: /joint_states' frame_id is EPISODE_START (an episode's first)
        self.msg_step = JointState(name=list(T.STEP_FIELDS))
        self.msg_joints = JointState(name=list(self.joints.names))
        self.msg_clock = Clock()
        self.msg_odom = Odometry()
        if self.odometry is not None:
            self.msg_odom.header.frame_id = self.odometry.frame_id
            self.msg_odom.child_frame_id = self.odometry.child_frame_id
        self.state_reader = mujoco_state_reader(self.core.env)  # None for a Box2D env: no /qmlp/sim_state
        self.msg_state = JointState(name=self.state_reader.names if self.state_reader else [])

        # --- run state (the stepping state is the stepper's) ----------------------------------
        self.t_ns = 0  # sim time of the latest message
        self.episode = -1
        self.episode_seed = 0
        self.paused = False
        self.steps_allowed = 0
        self.reset_pending = False
        self.stop_requested = False
        self.done = False
        self.executor_ref: Any = None  # the executor run() was given: services and parameters are spun on it
        self._next_housekeeping = 0.0
        self._next_status = 0.0
        self._status_since = (0, time.monotonic())  # (core steps, wall) at the last published status
        self._started_wall: float | None = None  # when the first episode began
        self._perturb_json: str | None = None
        # --- diagnostics: the valid answers taken, and how long after its state each came -------
        self.answers = 0
        self._sent: tuple[int, float] = (NO_STAMP, 0.0)  # (stamp, perf_counter) of the latest state published
        self._answer_latency = Window()
        self._reporter = Reporter(f"{self.get_name()}: bridge", "commands" if self.robot else "actions", "steps",
                                  DIAGNOSTIC_PROBLEMS, hardware_id=env_id, idle="not stepping", fallback="watchdog")

    # --- parameters ------------------------------------------------------------------------
    def _declare_config(self) -> BridgeConfig:
        from qmlp_common.field_docs import field_docs

        docs = field_docs(BridgeConfig)
        safe_default = [float(x) for x in self.core.safe_action]
        values = {}
        for name, f in FIELDS.items():
            default = list(f.default) if isinstance(f.default, tuple) else f.default
            if name == "safe_action":
                default = safe_default
            # dynamic_typing: `-p rate_factor:=1` (an integer) is accepted and converted by
            # params.convert, which names the expected type when a value does not fit.
            d = ParameterDescriptor(description=docs.get(name, ""), dynamic_typing=True, read_only=name in READ_ONLY)
            values[name] = self.declare_parameter(name, default, d).value
        try:
            return config_from_values(values)
        except ValueError as e:
            raise BridgeError(str(e)) from None

    def _on_set_parameters(self, params) -> SetParametersResult:
        try:
            cfg = config_from_values({p.name: p.value for p in params}, self.cfg)
        except ValueError as e:
            return SetParametersResult(successful=False, reason=str(e))
        bad = problems(cfg, self.limits)
        if bad:
            return SetParametersResult(successful=False, reason="; ".join(bad))
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params) -> None:
        old = self.cfg
        self.cfg = config_from_values({p.name: p.value for p in params}, old)
        self._apply(self.cfg, old)

    def _apply(self, cfg: BridgeConfig, old: BridgeConfig | None = None) -> None:
        core = self.core
        core.action_noise.sigma = cfg.action_noise
        core.obs_noise.sigma = cfg.obs_noise
        obs_k, act_k = effective_latency(cfg, self.limits.dt)
        core.set_latency(obs_k, act_k)
        core.set_safe_action(cfg.safe_action or np.clip(np.zeros(self.limits.act_dim), core.low, core.high))
        core.set_dynamics(cfg.dynamics)
        core.perturb_seed = cfg.perturb_seed
        if old is None or cfg.mode != old.mode:  # lockstep waits for its answer anyway; realtime must wake on time
            set_wakeup_preemption(cfg.mode != "lockstep")
        if old is None:  # at start: the stepper is made with cfg
            return
        self.stepper.configure(cfg, time.monotonic())
        if cfg.seed != old.seed:
            self._seed_base, self._seed_index = cfg.seed, 0
        self._publish_perturbations()

    def _robot_layout(self, env_id: str):
        """The env's layout (sim_bridge.layouts): its action joints and gears, as the policy node reads them."""
        from policies.layout import LayoutError

        from .layouts import derive_layout

        try:
            return derive_layout(self.core.env, env_id, self.env_kwargs)
        except LayoutError as e:
            raise BridgeError(f"interface robot: {e}") from None

    # --- callbacks: actions and services -----------------------------------------------------
    def _on_command(self, raw: bytes) -> None:
        """A command's bytes (raw subscription): its label and data, by sim_bridge.cdr (or rclpy, as a fallback)."""
        now = time.monotonic()
        got = cdr.command(raw)
        if got is None:
            msg = deserialize_message(raw, Float64MultiArray)
            got = (msg.layout.dim[0].label if msg.layout.dim else "", msg.data)
        label, data = got
        r = self.stepper.on_command(label, data, now)
        if r.verdict is Verdict.TAKEN:
            self._answered(r.stamp_ns)
        if r.verdict is Verdict.UNSTAMPED:
            self.get_logger().info(f"command ignored: {r.reason}", throttle_duration_sec=LOG_THROTTLE_S)
        elif r.verdict is Verdict.STALE:
            self.get_logger().info(f"stale command ({label}; current state {self.stepper.obs_ns} ns): ignored",
                                   throttle_duration_sec=LOG_THROTTLE_S)
        elif r.verdict is Verdict.REJECTED:
            self.get_logger().warning(f"rejected command ({label}): {r.reason}", throttle_duration_sec=LOG_THROTTLE_S)
        elif r.clipped:
            self.get_logger().info("command outside the action bounds: clipped", throttle_duration_sec=LOG_THROTTLE_S)

    def _answered(self, stamp_ns: int) -> None:
        """A valid answer to `stamp_ns` was taken: counted, and timed if it answers the latest state sent."""
        self.answers += 1
        sent_ns, sent_t = self._sent
        if stamp_ns == sent_ns:
            self._answer_latency.add(time.perf_counter() - sent_t)

    def _on_policy_status(self, msg: String) -> None:
        with contextlib.suppress(ValueError, AttributeError):  # not a qmlp policy status: keep the last
            self._policy_state = str(json.loads(msg.data).get("state", ""))

    def _on_action(self, msg: JointState) -> None:
        ns = T.stamp_to_ns(msg.header.stamp)
        r = self.stepper.on_action(ns, msg.effort, time.monotonic())
        if r.verdict is Verdict.TAKEN:
            self._answered(ns)
        if r.verdict is Verdict.STALE:
            self.get_logger().info(f"stale action (stamp {ns / 1e9:.3f} s; current observation "
                                   f"{self.stepper.obs_ns / 1e9:.3f} s): ignored", throttle_duration_sec=LOG_THROTTLE_S)
        elif r.verdict is Verdict.REJECTED:
            hint = " (actions go in JointState.effort)" if len(msg.effort) == 0 else ""
            self.get_logger().warning(f"rejected action answering {ns / 1e9:.3f} s: {r.reason}{hint}",
                                      throttle_duration_sec=LOG_THROTTLE_S)
        elif r.clipped:
            self.get_logger().info("action outside the bounds: clipped", throttle_duration_sec=LOG_THROTTLE_S)

    def _on_reset(self, request, response):
        self.reset_pending = True
        response.success = True
        response.message = f"episode {self.episode + 1} starts with seed {self._next_seed()}"
        return response

    def _on_pause(self, request, response):
        self.paused = bool(request.data)
        self.steps_allowed = 0
        if not self.paused:
            self.stepper.restart(time.monotonic())
        response.success = True
        response.message = f"{'paused' if self.paused else 'resumed'} at sim time {self.t_ns / 1e9:.3f} s"
        self._publish_status()
        return response

    def _on_step_once(self, request, response):
        if not self.paused:
            response.success = False
            response.message = "not paused: call /qmlp/pause with data=true first"
            return response
        self.steps_allowed += self.cfg.pause_step_count
        self.stepper.restart(time.monotonic())
        response.success = True
        response.message = f"advancing {self.cfg.pause_step_count} step(s)"
        return response

    # --- the loop ------------------------------------------------------------------------------
    def run(self, executor) -> int:
        """Step until `episodes` are done or a stop is requested; returns the exit status.

        The loop is ours rather than an executor's timer: lockstep must step as soon as its
        action arrives, and realtime must tick on an absolute schedule. Actions come through
        `Pump` (a wait set on the action subscription alone); services and parameters through
        `serve_ready(executor, HOUSEKEEPING_BURST)` every HOUSEKEEPING_S. In lockstep its threads do not preempt
        on wake-up (ros_process.set_wakeup_preemption: the policy node publishing the command it waits for keeps
        its CPU until it blocks).
        """
        self.executor_ref = executor
        if self.cfg.wait_for_policy:
            self._wait_for_policy()
        while not (self.done or self.stop_requested) and self.context.ok():
            self._housekeeping()
            if self.reset_pending or self.core.done:
                self._begin_episode()
                continue
            if self.paused and self.steps_allowed <= 0:
                self.pump.pump(HOUSEKEEPING_S)
                continue
            stepped = self._lockstep_step() if self.cfg.mode == "lockstep" else self._realtime_tick()
            if stepped and self.paused:  # a step already under way when the pause came counts as none
                self.steps_allowed = max(0, self.steps_allowed - 1)
        return 0

    def _wait_for_policy(self) -> None:
        """Publish the first observation only once a policy can hear it and answer.

        Without this the first observation goes out before DDS discovery has matched the
        policy, and the first step waits for the watchdog.
        """
        logged = False
        state_pub = self.pub_joints if self.robot else self.pub_obs
        assert state_pub is not None
        state_pubs = [state_pub] + ([self.pub_odom] if self.pub_odom else [])
        while not (self.stop_requested or self.done) and self.context.ok():
            ready = all(p.get_subscription_count() for p in state_pubs) and self.sub_action.get_publisher_count()
            if ready and self.robot:  # a qmlp policy node (it publishes its status) must be active first
                ready = not self.count_publishers(T.POLICY_STATUS) or self._policy_state == "active"
            if ready and self.cfg.wait_for_recorder:
                ready = all(p.get_subscription_count() >= 2 for p in state_pubs) and all(
                    p.get_subscription_count() for p in (self.pub_clock, self.pub_joints, self.pub_step)
                    + ((self.pub_state,) if self.state_reader else ()))
            if ready and self.cfg.wait_for_event_subscribers:
                ready = self.pub_episode.get_subscription_count() >= self.cfg.wait_for_event_subscribers
            if ready:
                break
            if not logged:
                self.get_logger().info(f"waiting for a policy (a subscriber of {state_pub.topic_name} and a "
                                       f"publisher of {self.sub_action.topic_name}"
                                       f"{', in state active' if self.robot else ''})")
                logged = True
            self._housekeeping()
            time.sleep(HOUSEKEEPING_S)
        settle = time.monotonic() + SETTLE_S
        while time.monotonic() < settle:  # let the other direction of discovery complete too
            self._housekeeping()
            self.pump.pump(0.01)

    def _interrupted(self) -> bool:
        return (self.stop_requested or self.reset_pending or (self.paused and self.steps_allowed <= 0)
                or not self.context.ok())

    def _housekeeping(self) -> None:
        now = time.monotonic()
        if now < self._next_housekeeping:
            return
        self._next_housekeeping = now + HOUSEKEEPING_S
        serve_ready(self.executor_ref, HOUSEKEEPING_BURST)  # one wait when nothing is ready
        if now >= self._next_status:
            self._next_status = now + STATUS_PERIOD_S
            self._publish_status()

    def _lockstep_step(self) -> bool:
        st = self.stepper
        st.start_wait(time.monotonic())
        while True:
            now = time.monotonic()
            d = st.lockstep_decision(now)
            if d is not None and d.kind is not Kind.WATCHDOG:
                break  # the answer (or a dropped observation's hold) steps at once
            if self._interrupted():
                return False  # a pause, reset or stop comes before the watchdog
            if d is not None:
                break
            self.pump.pump(min(st.deadline - now, HOUSEKEEPING_S))
            self._housekeeping()
        return self._take(d)

    def _realtime_tick(self) -> bool:
        st = self.stepper
        st.next_tick(time.monotonic())
        while True:
            now = time.monotonic()
            remaining = st.due - now
            if remaining <= 0:
                break
            if self._interrupted():
                return False
            if remaining > SPIN_S:
                self.pump.pump(min(remaining - SPIN_S, HOUSEKEEPING_S))
                self._housekeeping()
            else:  # the last SPIN_S are polled: an OS timer wake-up can be a millisecond late
                self.pump.pump(0)
            if not st.scheduled:  # mode or rate_factor changed meanwhile: start over
                return False
        stepped = self._take(st.tick(now))
        st.schedule_next(time.monotonic())
        return stepped

    def _take(self, d: Decision) -> bool:
        """Apply the stepper's decision: one env step."""
        if d.kind is Kind.WATCHDOG:
            self.get_logger().warning(f"no valid action within {self.cfg.watchdog_timeout:g} s: safe action applied",
                                      throttle_duration_sec=LOG_THROTTLE_S)
        self.stepper.commit(d)
        return self._step(d.action, d.answers_ns, d.flags)

    # --- one env step and what it publishes ----------------------------------------------------
    def _step(self, action: np.ndarray, answers_ns: int, flags: int) -> bool:
        r = self.core.step(action, tag=(answers_ns, flags), checked=True)
        tag = cast("tuple[int, int] | None", r.applied_tag)  # the (answers_ns, flags) given to core.step
        applied_ns, applied_flags = tag if tag is not None else (NO_STAMP, 0)
        self.t_ns += self.dt_ns
        ns = self.t_ns
        done = r.terminated or r.truncated
        if self.robot:
            self._publish_robot_state(ns, terminal=done)
        else:
            self._publish_observation(r.obs, ns, terminal=done)
        m = self.msg_step
        _stamp(m.header.stamp, ns)
        m.position = [r.reward, float(r.terminated), float(r.truncated), float(self.episode),
                      float(self.core.episode_length), applied_ns / 1e9 if applied_ns != NO_STAMP else math.nan,
                      float(applied_flags)]
        m.effort = _doubles(r.applied_action)
        self.pub_step.publish(m)
        if self.robot:
            self._publish_sim_state(ns)
        else:
            self._publish_joints_and_clock(ns)
        if done:
            self._end_episode("terminated" if r.terminated else "truncated")
        return True

    def _publish_robot_state(self, ns: int, terminal: bool = False) -> None:
        """Interface robot: /clock first (a sim-time policy node judges the state's age by it), then the
        state (/odom, /joint_states) with the same stamp, unless it is dropped."""
        # the messages are filled first, so that /clock and the state go out back to back (a policy node woken
        # by /clock then finds the state already there more often: one wake-up per step instead of two)
        if self.odometry is not None:
            m = self.msg_odom
            _stamp(m.header.stamp, ns)
            o = self.odometry.read()
            p, q = m.pose.pose.position, m.pose.pose.orientation
            p.x, p.y, p.z = o.position
            q.x, q.y, q.z, q.w = o.orientation_xyzw
            v, w = m.twist.twist.linear, m.twist.twist.angular
            v.x, v.y, v.z = o.linear
            w.x, w.y, w.z = o.angular
        self._fill_joints(ns)
        _stamp(self.msg_clock.clock, ns)
        self.pub_clock.publish(self.msg_clock)
        if not self.stepper.observe(ns, terminal):
            return  # dropped: neither message goes out
        if self._episode_start != self._joints_marked:  # set only when it changes (a string setter)
            self.msg_joints.header.frame_id = T.EPISODE_START if self._episode_start else ""  # a history restarts
            self._joints_marked = self._episode_start
        self._episode_start = False
        if self.pub_odom is not None:
            self.pub_odom.publish(self.msg_odom)
        self.pub_joints.publish(self.msg_joints)
        self._sent = (ns, time.perf_counter())

    def _fill_joints(self, ns: int) -> None:
        """/joint_states of the current MuJoCo state, stamped `ns` (as array.array: the message's setters copy
        one without a Python loop over its elements, which they run for a numpy array)."""
        j = self.msg_joints
        _stamp(j.header.stamp, ns)
        j.position, j.velocity, j.effort = (_doubles(a) for a in self.joints.read())

    def _publish_observation(self, obs: np.ndarray, ns: int, terminal: bool = False) -> None:
        if not self.stepper.observe(ns, terminal):
            return  # dropped
        assert self.pub_obs is not None
        m = self.msg_obs
        _stamp(m.header.stamp, ns)
        m.header.frame_id = T.EPISODE_START if self._episode_start else ""  # a history policy starts again here
        self._episode_start = False
        m.position = _doubles(obs)
        self.pub_obs.publish(m)
        self._sent = (ns, time.perf_counter())

    def _publish_joints_and_clock(self, ns: int) -> None:
        self._fill_joints(ns)
        self.pub_joints.publish(self.msg_joints)
        _stamp(self.msg_clock.clock, ns)
        self.pub_clock.publish(self.msg_clock)
        self._publish_sim_state(ns)

    def _publish_sim_state(self, ns: int) -> None:
        if self.state_reader is not None:
            m = self.msg_state
            _stamp(m.header.stamp, ns)
            m.position = _doubles(self.state_reader.read())
            self.pub_state.publish(m)

    # --- episodes --------------------------------------------------------------------------------
    def _next_seed(self) -> int:
        return episode_seed(self._seed_base, self._seed_index)

    def _begin_episode(self) -> None:
        if self.reset_pending and not self.core.done:
            self._end_episode("reset")
        self.reset_pending = False
        if self.done:
            return
        self.episode += 1
        if self._started_wall is None:
            self._started_wall = time.monotonic()
        self.episode_seed = self._next_seed()
        self._seed_index += 1
        obs = self.core.reset(seed=self.episode_seed)
        self.t_ns += self.dt_ns
        ns = self.t_ns
        self.stepper.begin_episode(ns, time.monotonic(), self.cfg.perturb_seed, self.episode_seed)
        self._episode_start = True  # the episode's first published observation says so (topics.EPISODE_START)
        self._publish_event({"event": "start", "episode": self.episode, "seed": self.episode_seed,
                             "stamp": ns / 1e9, "dynamics": self.core.scales.as_dict()})
        self._publish_perturbations()
        if self.robot:
            self._publish_robot_state(ns)
            self._publish_sim_state(ns)
        else:
            self._publish_observation(obs, ns)
            self._publish_joints_and_clock(ns)

    def _end_episode(self, reason: str) -> None:
        core = self.core
        self._publish_event({"event": "end", "episode": self.episode, "seed": self.episode_seed,
                             "stamp": self.t_ns / 1e9, "return": core.episode_return,
                             "length": core.episode_length, "terminated": reason == "terminated",
                             "truncated": reason == "truncated", "reason": reason})
        core.done = True
        if self.stepper.end_episode(reason):
            self.done = True

    def _publish_event(self, event: dict) -> None:
        self.pub_episode.publish(String(data=json.dumps(event)))

    def _publish_perturbations(self) -> None:
        cfg = self.cfg
        obs_k, act_k = effective_latency(cfg, self.limits.dt)
        d = {"action_noise": cfg.action_noise, "obs_noise": cfg.obs_noise,
             "obs_latency_steps": obs_k, "action_latency_steps": act_k,
             "obs_latency_ms": cfg.obs_latency_ms, "action_latency_ms": cfg.action_latency_ms,
             "drop_prob": cfg.drop_prob, "period_jitter": cfg.period_jitter,
             "mass_scale_range": list(cfg.mass_scale), "friction_scale_range": list(cfg.friction_scale),
             "gear_scale_range": list(cfg.gear_scale), "perturb_seed": cfg.perturb_seed,
             "episode": self.episode, "dynamics": self.core.scales.as_dict()}
        text = json.dumps(d)
        if text == self._perturb_json:
            return
        self._perturb_json = text
        d["stamp"] = self.t_ns / 1e9
        self.pub_perturb.publish(String(data=json.dumps(d)))

    # --- status and exit ---------------------------------------------------------------------------
    def status(self, state: str | None = None, now: float | None = None) -> dict:
        """The /qmlp/bridge_status JSON (module docstring) at wall time `now`; changes nothing."""
        c, n = self.core.counters, self.stepper.n
        now = time.monotonic() if now is None else now
        steps0, wall0 = self._status_since
        rate = (c.steps - steps0) / max(now - wall0, 1e-9)
        if state is None:
            state = "done" if self.done else "paused" if self.paused else "running"
        d = {"state": state, "mode": self.cfg.mode, "interface": self.cfg.interface, "sim_time": self.t_ns / 1e9, "episode": self.episode,
             "steps": c.steps, "episodes": n.episodes, "interrupted": n.interrupted, "rejected": c.rejected,
             "clipped": c.clipped, "watchdog": n.watchdog, "late": n.late, "missing": n.missing,
             "dropped": n.dropped, "stale": n.stale, "overruns": n.overruns, "unstamped": n.unstamped,
             "steps_per_s": round(rate, 1),
             "elapsed_s": round(now - self._started_wall, 3) if self._started_wall else 0.0}
        period_error = self.stepper.period_error_ms()
        if period_error:
            d["period_error_ms"] = period_error
        return d

    def _publish_status(self, state: str | None = None) -> None:
        """Publish the status and /diagnostics; the status's steps_per_s counts from the previous one."""
        now = time.monotonic()
        st = self.status(state, now)
        self.pub_status.publish(String(data=json.dumps(st)))
        self._status_since = (self.core.counters.steps, now)
        self.pub_diag.publish(diagnostic_array(self.diagnostics(st, now), self.t_ns))

    def diagnostics(self, status: dict, now: float):
        """The /diagnostics Report (module docstring) for `status` (self.status()'s) at wall time `now`."""
        state = "waiting" if self._started_wall is None and status["state"] == "running" else status["state"]
        answers = "commands" if self.robot else "actions"
        counts = {k: status[k] for k in ("steps", "episodes", "interrupted", "rejected", "clipped", "watchdog", "late",
                                         "missing", "dropped", "stale", "overruns", "unstamped")}
        counts[answers] = self.answers
        extra: dict[str, object] = {"mode": self.cfg.mode, "interface": self.cfg.interface}
        if self.robot:
            extra["command_interface"] = self.cfg.command_interface
        extra |= {"env": self.core.env_id, "sim_time": status["sim_time"], "episode": status["episode"]}
        latency = {"answer_latency_ms": self._answer_latency.percentiles()}
        period = status.get("period_error_ms")
        if period:
            extra["within_1ms"] = period["within_1ms"]
            latency["period_error_ms"] = {q: period[q] for q in ("p50", "p90", "p99", "max")}
        return self._reporter.report(now, state, state == "running", counts, extra, latency)

    def finish(self) -> None:
        """Publish the last status, then wait until every reader has acknowledged every message of every
        topic (at most ros_process.EXIT_ACK_S): a recorder that missed a message then still gets it, and
        the rest of that topic, before this process's writers are gone (ros_process.wait_until_acked)."""
        self._publish_status("done" if self.done else "stopped")
        t0 = time.monotonic()
        late = wait_until_acked((self.pub_clock, self.pub_odom, self.pub_joints, self.pub_obs, self.pub_step,
                                 self.pub_state, self.pub_episode, self.pub_perturb, self.pub_status, self.pub_diag))
        if late:
            self.get_logger().warning(f"at exit, not acknowledged by every reader within {EXIT_ACK_S:g} s: "
                                      f"{', '.join(late)} (a reader that lags, or was killed: its copy may lack "
                                      "the last messages)")
        else:
            self.get_logger().info(f"at exit, every reader acknowledged every message after "
                                   f"{time.monotonic() - t0:.3f} s")

    def close(self) -> None:
        self.core.close()


def main(env_id: str, max_episode_steps: int = 0, ros_args: list[str] | None = None, env_kwargs: str = "") -> int:
    """Run the bridge until done; returns the exit status. Raises BridgeError for a bad start.

    The one node idiom (sim_bridge.ros_process.run_node): SIGINT/SIGTERM set `stop_requested`,
    the loop spins the executor itself between steps, the last status goes out before close.
    """

    def run(node: BridgeNode, executor) -> int:
        rc = node.run(executor)
        node.finish()
        return rc

    argv = ["qmlp-bridge", "--ros-args", *ros_args] if ros_args else ["qmlp-bridge"]
    try:
        return run_node(lambda: BridgeNode(env_id, max_episode_steps, env_kwargs), run, argv=argv, executor="caller",
                        close=BridgeNode.close)
    except RosArgsError as e:
        raise BridgeError(str(e)) from None

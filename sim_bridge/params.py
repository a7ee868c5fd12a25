"""The bridge's parameters: one typed, frozen config, converted and checked here (no ROS).

`BridgeConfig` is the only definition of a bridge setting: its name, type, default and
meaning (the docstring under the field). Everything else is derived from it:
- the node declares one ROS parameter per field, with the docstring as its description,
  converts what `--ros-args -p` or a SetParameters call gives with `config_from_values`,
  and refuses a change whose `problems` list is not empty;
- `qmlp sim` has one flag per field (qmlp_ros/cli/sim_cmd.py), checked by the same `problems`;
- the parameter tables of the node's docstring and of README.md are `markdown_table()`
  (`python -m sim_bridge.params` prints it; tests keep both equal to it).
Numbers are accepted as int or float (`-p rate_factor:=1` works).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .perturb import DynamicsRanges, check_jitter, check_probability, check_range, latency_steps

Mode = Literal["lockstep", "realtime"]
MODES: tuple[str, ...] = typing.get_args(Mode)
Interface = Literal["qmlp", "robot"]
INTERFACES: tuple[str, ...] = typing.get_args(Interface)
CommandInterface = Literal["effort", "normalized"]
COMMAND_INTERFACES: tuple[str, ...] = typing.get_args(CommandInterface)


@dataclass(frozen=True)
class BridgeConfig:
    mode: Mode = "lockstep"
    """`lockstep`: publish an observation, wait for the action answering it, step (deterministic).
    `realtime`: step every env dt x rate_factor wall seconds with the latest action (zero-order hold)."""
    interface: Interface = "qmlp"
    """`qmlp`: /qmlp/observation out, /qmlp/action in. `robot`: the bridge plays a robot: /joint_states (and
    /odom for a free base) out, one stamp per step, std_msgs/Float64MultiArray commands in on
    /effort_controller/commands, each paired with the state it answers by its label `stamp_ns=<ns>`; the
    stepping rules are the same (read-only)"""
    command_interface: CommandInterface = "effort"
    """robot interface: what a command's data holds, in the env's actuator order: `effort` (N m or N; the bridge
    divides by the actuator gear) or `normalized` (the action, the env's units) (read-only)"""
    seed: int = 0
    """seed of the next episode; episode i after it is seeded seed + i (setting it restarts the sequence)"""
    episodes: int = 0
    """exit (status 0) after this many complete episodes; 0 = run forever"""
    rate_factor: float = 1.0
    """realtime: wall seconds per env step = env dt x rate_factor (1 = real time, 0.1 = 10x faster)"""
    watchdog_timeout: float = 0.5
    """wall seconds without a valid action before the safe action is applied (both modes)"""
    safe_action: tuple[float, ...] = ()
    """action applied by the watchdog, at episode start under action latency, and for dropped
    observations with nothing to hold; within the bounds; empty = zeros (clipped into the bounds)"""
    action_noise: float = 0.0
    """sigma of the paper's action noise: a' = clip(a + clip(N(0, sigma), -0.5, 0.5), low, high)"""
    obs_noise: float = 0.0
    """sigma of the paper's observation noise: s' = s + clip(N(0, sigma), -0.5, 0.5)"""
    obs_latency_steps: int = 0
    """observation latency in env steps: the observation sent after step t is the one from step t - k"""
    action_latency_steps: int = 0
    """action latency in env steps: the action applied at step t is the one chosen at step t - k"""
    obs_latency_ms: float = 0.0
    """more observation latency, in ms of sim time, rounded to whole env steps"""
    action_latency_ms: float = 0.0
    """more action latency, in ms of sim time, rounded to whole env steps"""
    drop_prob: float = 0.0
    """probability that an observation message is lost (not published); its step holds the last action"""
    period_jitter: float = 0.0
    """realtime: each tick moves by U(-j, j) periods from its nominal time, j in [0, 0.5)"""
    mass_scale: tuple[float, float] = (1.0, 1.0)
    """[lo, hi]: body masses and inertias scaled by U(lo, hi), drawn per episode at reset (MuJoCo envs)"""
    friction_scale: tuple[float, float] = (1.0, 1.0)
    """[lo, hi]: geom friction scaled by U(lo, hi), drawn per episode at reset (MuJoCo envs)"""
    gear_scale: tuple[float, float] = (1.0, 1.0)
    """[lo, hi]: actuator gear (strength) scaled by U(lo, hi), drawn per episode at reset (MuJoCo envs)"""
    perturb_seed: int = 0
    """seed of the perturbation draws (dynamics, drops, jitter), combined with each episode's seed"""
    pause_step_count: int = 1
    """steps that one /qmlp/step_once call advances while paused"""
    wait_for_policy: bool = True
    """at start, wait until /qmlp/observation has a subscriber and /qmlp/action a publisher
    (both modes), so the first observations are not lost to DDS discovery; interface robot: /joint_states
    (and /odom) a subscriber, /effort_controller/commands a publisher, and a policy node that publishes
    /qmlp/policy_status in state active"""
    wait_for_recorder: bool = False
    """at start, also wait until every per-step topic (/clock, /joint_states, /qmlp/observation,
    /qmlp/step; robot: /odom for /qmlp/observation) has a subscriber besides the policy: set by `qmlp sim`
    when it records, so the recording starts with the first message"""
    wait_for_event_subscribers: int = 0
    """at start, also wait until /qmlp/episode has this many subscribers: `qmlp sim` sets it so
    that its own monitor (and the recorder) hear every episode event of a short run"""

    @property
    def dynamics(self) -> DynamicsRanges:
        return DynamicsRanges(self.mass_scale, self.friction_scale, self.gear_scale)


FIELDS = {f.name: f for f in dataclasses.fields(BridgeConfig)}
READ_ONLY = ("interface", "command_interface")
"""BridgeConfig fields fixed at start (the node declares them read-only)"""
OBSERVATION_PERTURBATIONS = ("obs_noise", "obs_latency_steps", "obs_latency_ms")
"""perturbations of /qmlp/observation's vector, which the robot interface does not publish"""
PERTURBATIONS = ("action_noise", "obs_noise", "obs_latency_steps", "action_latency_steps", "obs_latency_ms",
                 "action_latency_ms", "drop_prob", "period_jitter", "mass_scale", "friction_scale", "gear_scale",
                 "perturb_seed")
"""the sim-to-real fields (published on /qmlp/perturbations; `qmlp sim`'s "perturbations" flags and run metadata)"""
TRAIN_PERTURBATIONS = ("action_noise", "obs_noise", "obs_latency_steps", "action_latency_steps", "drop_prob",
                       "mass_scale", "friction_scale", "gear_scale", "perturb_seed")
"""the perturbations an in-process run takes (`qmlp train`, evaluation under them): PERTURBATIONS but for
period_jitter (wall time: the realtime bridge's alone) and the *_latency_ms (the same latency in other units)"""
LATENCY_RANGES = ("obs_latency_steps", "action_latency_steps")
"""fixed in the bridge; in training a range [lo, hi] too, drawn per episode at reset (one number k = [k, k])"""


@dataclass(frozen=True)
class StartParam:
    """A read-only bridge parameter that is not a BridgeConfig field: it chooses the env at start."""

    name: str
    type: str
    default: str
    doc: str


START_PARAMS = (
    StartParam("env", "string", "`--env`", "Gymnasium env id (read-only)"),
    StartParam("max_episode_steps", "int", "0", "time limit in steps, 0 = the env's own (read-only)"),
    StartParam("env_kwargs", "string", "`--env-kwargs`", "the env's options as a JSON object, e.g. "
               "`{\"include_cfrc_ext_in_observation\": false}` (`qmlp sim` passes the policy card's; read-only)"),
)


def perturbations(cfg: BridgeConfig) -> dict:
    """The perturbation fields of `cfg` that differ from the bridge's defaults, JSON-ready (lists for ranges)."""
    base = BridgeConfig()
    return {k: list(v) if isinstance(v, tuple) else v for k in PERTURBATIONS
            if (v := getattr(cfg, k)) != getattr(base, k)}


def check_train_perturbations(values: dict, env: EnvLimits | None = None) -> dict:
    """Training's perturbations (TRAIN_PERTURBATIONS names; latencies a number or [lo, hi]) as the card and
    config.json keep them: only those off their defaults, JSON-ready (lists for ranges, latencies as
    [lo, hi]). Raises ValueError listing every problem, as `problems` words it (with `env`, the env's too)."""
    unknown = sorted(set(values) - set(TRAIN_PERTURBATIONS))
    if unknown:
        raise ValueError(f"unknown perturbation {', '.join(unknown)}; training takes {', '.join(TRAIN_PERTURBATIONS)}")
    from .perturb import check_delay_range

    out: list[str] = []
    lat: dict = {}
    scalar: dict = {}
    for k, v in values.items():
        try:
            if k in LATENCY_RANGES:
                lat[k] = check_delay_range(v[0] if isinstance(v, list | tuple) and len(v) == 1 else v, k)
            else:
                scalar[k] = convert(k, v)
        except ValueError as e:
            out.append(str(e))
    # the bridge's checks, on the config with each latency at its range's top
    cfg = dataclasses.replace(BridgeConfig(), **scalar, **{k: r[1] for k, r in lat.items()})
    limits = env or EnvLimits(act_dim=0, low=(), high=(), dt=None, mujoco=True)
    out += [p for p in problems(cfg, limits) if env is not None or "safe_action" not in p]
    if out:
        raise ValueError("; ".join(out))
    base = BridgeConfig()
    d: dict = {}
    for k in TRAIN_PERTURBATIONS:
        if k in lat and lat[k] != (0, 0):
            d[k] = list(lat[k])
        elif k in scalar and scalar[k] != getattr(base, k):
            d[k] = list(scalar[k]) if isinstance(scalar[k], tuple) else scalar[k]
    return d


def core_settings(perturbations: dict) -> dict:
    """sim_bridge.core.SimCore's keyword arguments for training's perturbations (check_train_perturbations' form)."""
    from .perturb import DynamicsRanges

    p = perturbations
    return {"action_noise": float(p.get("action_noise", 0.0)), "obs_noise": float(p.get("obs_noise", 0.0)),
            "obs_latency_steps": tuple(p.get("obs_latency_steps", (0, 0))),
            "action_latency_steps": tuple(p.get("action_latency_steps", (0, 0))),
            "drop_prob": float(p.get("drop_prob", 0.0)), "perturb_seed": int(p.get("perturb_seed", 0)),
            "dynamics": DynamicsRanges(*(tuple(p.get(k, (1.0, 1.0))) for k in ("mass_scale", "friction_scale",
                                                                                 "gear_scale")))}


def outside_training(cfg: BridgeConfig, trained: dict | None, dt: float | None) -> list[str]:
    """Where a bridge run's perturbations lie outside what a policy was trained for (its card's
    `train_perturbations`, None or {}: none), one phrase each; [] when they all lie within.

    A latency is compared in whole steps (the *_ms added), a range by its ends, a noise sigma or drop
    probability by its value; perturb_seed is not a perturbation, and period_jitter has no training
    counterpart: any jitter lies outside.
    """
    t = trained or {}
    out = []
    obs_k, act_k = effective_latency(cfg, dt)
    for name, k in (("obs_latency_steps", obs_k), ("action_latency_steps", act_k)):
        lo, hi = t.get(name, (0, 0))
        if not lo <= k <= hi:
            out.append(f"{name.replace('_steps', '')} {k} steps (trained: {lo}-{hi})")
    for name in ("action_noise", "obs_noise", "drop_prob"):
        v, top = getattr(cfg, name), float(t.get(name, 0.0))
        if v > top:
            out.append(f"{name} {v:g} (trained: {top:g})")
    for name in ("mass_scale", "friction_scale", "gear_scale"):
        lo, hi = getattr(cfg, name)
        tlo, thi = t.get(name, (1.0, 1.0))
        if lo < tlo or hi > thi:
            out.append(f"{name} [{lo:g}, {hi:g}] (trained: [{tlo:g}, {thi:g}])")
    if cfg.period_jitter > 0:
        out.append(f"period_jitter {cfg.period_jitter:g} (trained: none; training has no wall clock)")
    return out


def changed(cfg: BridgeConfig, base: BridgeConfig | None = None) -> dict:
    """The fields of `cfg` that differ from `base` (default: the bridge's defaults), in field order."""
    base = base or BridgeConfig()
    return {k: getattr(cfg, k) for k in FIELDS if getattr(cfg, k) != getattr(base, k)}


# --- the parameter table -----------------------------------------------------------------------
def ros_type(name: str) -> str:
    """The ROS parameter type of a field, as the tables write it."""
    tp = typing.get_type_hints(BridgeConfig)[name]
    if typing.get_origin(tp) is Literal:
        return "string"
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        return "double[]" if args[-1] is Ellipsis else f"double[{len(args)}]"
    return {bool: "bool", int: "int", float: "double", str: "string"}[tp]


def format_default(value) -> str:
    """A default as the tables (and `-p name:=value`) write it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return "[" + ", ".join(format_default(v) for v in value) + "]"
    return str(value)


def markdown_table() -> str:
    """The bridge's parameter table (node docstring, README), written from START_PARAMS and BridgeConfig."""
    from qmlp_common.field_docs import field_docs

    docs = field_docs(BridgeConfig)
    rows = ["| parameter | type | default | meaning |", "|---|---|---|---|"]
    rows += [f"| `{p.name}` | {p.type} | {p.default} | {p.doc} |" for p in START_PARAMS]
    rows += [f"| `{name}` | {ros_type(name)} | {format_default(f.default)} | {docs[name]} |"
             for name, f in FIELDS.items()]
    return "\n".join(rows)


@dataclass(frozen=True)
class EnvLimits:
    """What validation needs to know about the env."""

    act_dim: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    dt: float | None
    mujoco: bool

    @classmethod
    def of(cls, info) -> EnvLimits:
        """From a sim_bridge.envs.EnvInfo."""
        return cls(info.act_dim, tuple(info.action_low), tuple(info.action_high), info.dt, info.mujoco)


def _kind(v) -> str:
    return type(v).__name__


def _number(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{name} must be a number, got {v!r} ({_kind(v)})")
    return float(v)


def _integer(name: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{name} must be an integer, got {v!r} ({_kind(v)})")
    return int(v)


def _numbers(name: str, v) -> tuple[float, ...]:
    if isinstance(v, str | bytes) or not hasattr(v, "__iter__"):
        raise ValueError(f"{name} must be a list of numbers, got {v!r} ({_kind(v)})")
    return tuple(_number(f"{name}[{i}]", x) for i, x in enumerate(v))


def convert(name: str, value):
    """One parameter value as its BridgeConfig field type; ValueError names what was wrong."""
    if name not in FIELDS:
        raise ValueError(f"unknown parameter {name!r}")
    default = FIELDS[name].default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r} ({_kind(value)})")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r} ({_kind(value)})")
        return value
    if isinstance(default, int):
        return _integer(name, value)
    if isinstance(default, float):
        return _number(name, value)
    return _numbers(name, value)


def config_from_values(values: dict, base: BridgeConfig | None = None) -> BridgeConfig:
    """`base` with the given parameter values replaced (unknown names ignored, for ROS's own)."""
    base = base or BridgeConfig()
    changes = {k: convert(k, v) for k, v in values.items() if k in FIELDS}
    return dataclasses.replace(base, **changes)


def problems(cfg: BridgeConfig, env: EnvLimits) -> list[str]:
    """Everything wrong with `cfg` for this env, each as a sentence saying what to do."""
    out: list[str] = []

    def check(fn, *args):
        try:
            fn(*args)
        except ValueError as e:
            out.append(str(e))

    if cfg.mode not in MODES:
        out.append(f"mode must be one of {', '.join(MODES)}, got {cfg.mode!r}")
    if cfg.interface not in INTERFACES:
        out.append(f"interface must be one of {', '.join(INTERFACES)}, got {cfg.interface!r}")
    if cfg.command_interface not in COMMAND_INTERFACES:
        out.append(f"command_interface must be one of {', '.join(COMMAND_INTERFACES)}, got {cfg.command_interface!r}")
    if cfg.interface == "robot":
        on = [k for k in OBSERVATION_PERTURBATIONS if getattr(cfg, k)]
        if on:
            out.append(f"{', '.join(on)} perturb /qmlp/observation's vector, which interface robot does not "
                       "publish (it publishes the true state on /joint_states and /odom): leave them at 0 with it")
    if cfg.episodes < 0:
        out.append(f"episodes must be >= 0 (0 = forever), got {cfg.episodes}")
    if not (math.isfinite(cfg.rate_factor) and cfg.rate_factor > 0):
        out.append(f"rate_factor must be a number > 0, got {cfg.rate_factor:g}")
    if not (math.isfinite(cfg.watchdog_timeout) and cfg.watchdog_timeout > 0):
        out.append(f"watchdog_timeout must be seconds > 0, got {cfg.watchdog_timeout:g}")
    if cfg.safe_action:
        a = np.asarray(cfg.safe_action)
        if a.size != env.act_dim:
            out.append(f"safe_action has {a.size} values, the env expects {env.act_dim} (or [] for zeros)")
        elif not np.all(np.isfinite(a)):
            out.append("safe_action must be finite")
        else:
            bad = np.flatnonzero((a < np.asarray(env.low)) | (a > np.asarray(env.high)))
            if bad.size:
                i = int(bad[0])
                out.append(f"safe_action[{i}] = {a[i]:g} lies outside the action bounds "
                           f"[{env.low[i]:g}, {env.high[i]:g}]")
    for name in ("action_noise", "obs_noise"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v >= 0):
            out.append(f"{name} must be a sigma >= 0, got {v:g}")
    for name in ("obs_latency_steps", "action_latency_steps", "wait_for_event_subscribers"):
        if getattr(cfg, name) < 0:
            out.append(f"{name} must be >= 0, got {getattr(cfg, name)}")
    for name in ("obs_latency_ms", "action_latency_ms"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v >= 0):
            out.append(f"{name} must be >= 0 ms, got {v:g}")
        elif v > 0:
            check(latency_steps, 0, v, env.dt)
    check(check_probability, cfg.drop_prob, "drop_prob")
    check(check_jitter, cfg.period_jitter)
    ranges_ok = True
    for name in ("mass_scale", "friction_scale", "gear_scale"):
        try:
            check_range(getattr(cfg, name), name)
        except ValueError as e:
            out.append(str(e))
            ranges_ok = False
    if ranges_ok and not env.mujoco and not cfg.dynamics.nominal:
        out.append("mass_scale, friction_scale and gear_scale need a MuJoCo env; leave them at [1.0, 1.0]")
    if cfg.pause_step_count < 1:
        out.append(f"pause_step_count must be >= 1, got {cfg.pause_step_count}")
    return out


def effective_latency(cfg: BridgeConfig, dt: float | None) -> tuple[int, int]:
    """(observation, action) latency in whole env steps."""
    return (latency_steps(cfg.obs_latency_steps, cfg.obs_latency_ms, dt),
            latency_steps(cfg.action_latency_steps, cfg.action_latency_ms, dt))


if __name__ == "__main__":
    print(markdown_table())

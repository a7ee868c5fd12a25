"""Observation layouts of the supported envs, derived from the env itself (no ROS).

One definition per supported env (`RULES`): which Gymnasium v5 env it is, the velocity clip
its `_get_obs` applies, and which simulator-only observation terms exist and which env
option removes each. Everything else is read from the env: the MuJoCo model's joints and
their qpos/qvel addresses, `observation_structure` (skipped qpos, the extra terms and their
sizes), the actuators' joints and gears, and dt. Nothing is typed per policy.

How a v5 locomotion env's observation `qpos[skipped:], clip(qvel)` maps onto ROS topics:

| model state                       | source                                     |
|-----------------------------------|--------------------------------------------|
| qpos of a slide/hinge joint J     | `joint_states.position[J]`                 |
| qvel of a slide/hinge joint J     | `joint_states.velocity[J]`                 |
| free joint qpos[0:3] (world xyz)  | `odom.pose.position.x/y/z`                 |
| free joint qpos[3:7] (w, x, y, z) | `odom.pose.orientation.w/x/y/z`            |
| free joint qvel[0:3]              | `odom.twist.linear.x/y/z@odom`             |
| free joint qvel[3:6]              | `odom.twist.angular.x/y/z`                 |

MuJoCo's free-joint velocity is the body origin's linear velocity in the world frame followed
by the angular velocity in the body's own frame (checked numerically in
tests/test_layouts.py against mj_objectVelocity). nav_msgs/Odometry carries its twist in the
child (body) frame, so the linear part is rotated back into the odom frame (`@odom`) and the
angular part is taken as is. `sim_bridge.odometry` publishes exactly this convention: odom
frame = MuJoCo's world frame, base_link = the free joint's body.

Envs outside RULES, and envs whose observation needs simulator-only quantities (contact
forces, COM inertias and velocities, actuator forces, lidar), get LayoutRefused, naming the
terms and the env options that remove them.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from policies.layout import ActionTerm, LayoutError, ObservationLayout, ObsTerm

from .joints import MJ_HINGE, MJ_SLIDE

MJ_FREE, MJ_BALL = 0, 1
MJ_TRN_JOINT, MJ_DYN_NONE, MJ_GAIN_FIXED, MJ_BIAS_NONE = 0, 0, 0, 0


class LayoutRefused(LayoutError):
    """An env with no layout for standard ROS topics; the message names why and what to change."""

    def __init__(self, env_id: str, message: str, terms: tuple[str, ...] = (), options: tuple[str, ...] = ()) -> None:
        self.env_id, self.terms, self.options = env_id, terms, options
        super().__init__(message)


@dataclass(frozen=True)
class SimTerm:
    """An observation term a robot does not sense: what it is and the env option that removes it."""

    what: str
    option: str | None
    """env keyword that, set to False, leaves the term out; None: nothing removes it"""


@dataclass(frozen=True)
class EnvRule:
    """The part of an env's observation rule that its model does not show."""

    velocity_clip: float | None = None
    """_get_obs clips every qvel element to [-c, c] (Hopper-v5, Walker2d-v5: 10)"""
    sim_terms: Mapping[str, SimTerm] = field(default_factory=dict)
    """observation_structure keys that are simulator-only"""


_CFRC_EXT = SimTerm("external contact forces of each body (MuJoCo cfrc_ext)", "include_cfrc_ext_in_observation")

RULES: dict[str, EnvRule] = {
    "HalfCheetah-v5": EnvRule(),
    "Hopper-v5": EnvRule(velocity_clip=10.0),
    "Walker2d-v5": EnvRule(velocity_clip=10.0),
    "Ant-v5": EnvRule(sim_terms={"cfrc_ext": _CFRC_EXT}),
    "Humanoid-v5": EnvRule(sim_terms={
        "cinert": SimTerm("COM-based inertia of each body (cinert)", "include_cinert_in_observation"),
        "cvel": SimTerm("COM-based velocity of each body (cvel)", "include_cvel_in_observation"),
        "qfrc_actuator": SimTerm("actuator forces (qfrc_actuator)", "include_qfrc_actuator_in_observation"),
        "cfrc_ext": _CFRC_EXT,
    }),
}
"""Envs with a layout: the planar ones from /joint_states alone, Ant and Humanoid with a free base
from /odom once their simulator-only terms are switched off."""

NOT_SENSED: dict[str, tuple[tuple[str, ...], str]] = {
    "BipedalWalker-v3": (("lidar (10 rangefinder fractions from Box2D ray casts)", "the legs' ground-contact flags"),
                         "no env option removes them (and its joints are Box2D's, not a MuJoCo model's)"),
}
"""Envs whose observation is simulator-only whatever the options: the terms, and why."""


# --- derivation --------------------------------------------------------------------------


def derive_layout(env: Any, env_id: str | None = None, env_kwargs: Mapping[str, Any] | None = None) -> ObservationLayout:
    """The layout of a made env (gymnasium.make(env_id, **env_kwargs)); LayoutRefused if it has none.

    Reads the model and the env's options; does not step or reset the env.
    """
    u = env.unwrapped
    env_id = env_id or getattr(getattr(env, "spec", None), "id", None) or type(u).__name__
    kwargs = dict(env_kwargs or {})
    rule = _rule(env_id)
    if not (hasattr(u, "model") and hasattr(u, "data") and hasattr(u, "observation_structure")):
        raise LayoutRefused(env_id, f"{env_id} is not a Gymnasium v5 MuJoCo env with observation_structure; "
                            "no layout can be derived")
    import mujoco

    m = u.model
    structure = dict(u.observation_structure)
    extra = {k: int(v) for k, v in structure.items() if k not in ("skipped_qpos", "qpos", "qvel") and int(v)}
    if extra:
        terms = tuple(extra)
        unknown = [k for k in terms if k not in rule.sim_terms]
        if unknown:
            raise LayoutRefused(env_id, f"{env_id}'s observation holds {', '.join(unknown)}, which this layout "
                                "derivation does not know; no robot layout", terms)
        opts = tuple(o for o in dict.fromkeys(rule.sim_terms[k].option for k in terms) if o)
        what = "; ".join(f"{k} ({extra[k]} values): {rule.sim_terms[k].what}" for k in terms)
        fix = ", ".join(f"{o}=False" for o in opts)
        raise LayoutRefused(env_id, f"{env_id}'s observation needs simulator-only quantities a robot does not "
                            f"sense: {what}. Make the env with {fix} (and train the policy on that env) to use "
                            "standard ROS topics", terms, opts)

    def name(obj: int, i: int, fallback: str) -> str:
        return mujoco.mj_id2name(m, obj, i) or fallback

    qpos_src: dict[int, str] = {}
    qvel_src: dict[int, str] = {}
    base_body = None
    for j in range(m.njnt):
        t, qa, va = int(m.jnt_type[j]), int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
        jname = name(mujoco.mjtObj.mjOBJ_JOINT, j, f"joint{j}")  # as sim_bridge.joints names them
        if t in (MJ_SLIDE, MJ_HINGE):
            qpos_src[qa] = f"joint_states.position[{jname}]"
            qvel_src[va] = f"joint_states.velocity[{jname}]"
        elif t == MJ_FREE:
            body = int(m.jnt_bodyid[j])
            if base_body is not None or int(m.body_parentid[body]) != 0:
                raise LayoutRefused(env_id, f"{env_id}: free joint {jname!r} is not the one floating base of the "
                                    "model; /odom describes one base")
            base_body = name(mujoco.mjtObj.mjOBJ_BODY, body, f"body{body}")
            for k, c in enumerate("xyz"):
                qpos_src[qa + k] = f"odom.pose.position.{c}"
                qvel_src[va + k] = f"odom.twist.linear.{c}@odom"  # MuJoCo: world frame
                qvel_src[va + 3 + k] = f"odom.twist.angular.{c}"  # MuJoCo: body frame
            for k, c in enumerate("wxyz"):  # MuJoCo quaternions are (w, x, y, z)
                qpos_src[qa + 3 + k] = f"odom.pose.orientation.{c}"
        else:
            raise LayoutRefused(env_id, f"{env_id}: ball joint {jname!r} has no sensor_msgs/JointState form")
    skipped = int(structure.get("skipped_qpos", 0))
    clip = None if rule.velocity_clip is None else (-rule.velocity_clip, rule.velocity_clip)
    obs = tuple(ObsTerm(qpos_src[i]) for i in range(skipped, m.nq)) + tuple(ObsTerm(qvel_src[i], clip)
                                                                            for i in range(m.nv))
    n_obs = int(env.observation_space.shape[0])
    if len(obs) != n_obs or int(structure.get("qpos", -1)) != m.nq - skipped or int(structure.get("qvel", -1)) != m.nv:
        raise LayoutError(f"{env_id}: derived {len(obs)} observation elements from the model (nq {m.nq} - "
                          f"{skipped} skipped + nv {m.nv}), the env has {n_obs}; its observation rule changed")
    act = []
    for i in range(m.nu):
        jid = int(m.actuator_trnid[i, 0])
        plain = (int(m.actuator_trntype[i]) == MJ_TRN_JOINT and int(m.actuator_dyntype[i]) == MJ_DYN_NONE
                 and int(m.actuator_gaintype[i]) == MJ_GAIN_FIXED and float(m.actuator_gainprm[i, 0]) == 1.0
                 and int(m.actuator_biastype[i]) == MJ_BIAS_NONE and int(m.jnt_type[jid]) in (MJ_SLIDE, MJ_HINGE))
        if not plain:
            aname = name(mujoco.mjtObj.mjOBJ_ACTUATOR, i, f"actuator {i}")
            raise LayoutRefused(env_id, f"{env_id}: {aname} is not a motor on a hinge or slide joint "
                                "(effort = action x gear does not hold)")
        act.append(ActionTerm(name(mujoco.mjtObj.mjOBJ_JOINT, jid, f"joint{jid}"), float(m.actuator_gear[i, 0])))
    dt = getattr(u, "dt", None)
    return ObservationLayout(env_id, obs, tuple(act), None if dt is None else float(dt), kwargs, base_body)


def _rule(env_id: str) -> EnvRule:
    if env_id in RULES:
        return RULES[env_id]
    if env_id in NOT_SENSED:
        terms, why = NOT_SENSED[env_id]
        raise LayoutRefused(env_id, f"{env_id}'s observation needs simulator-only quantities a robot does not "
                            f"sense: {', '.join(terms)}; {why}", terms)
    raise LayoutRefused(env_id, f"no observation layout is defined for {env_id}; envs with one: "
                        f"{', '.join(RULES)} (Ant-v5 with include_cfrc_ext_in_observation=False, Humanoid-v5 with "
                        "its include_*_in_observation options False)")


def _key(env_kwargs: Mapping[str, Any] | None) -> str:
    try:
        return json.dumps(dict(env_kwargs or {}), sort_keys=True)
    except TypeError as e:
        raise LayoutError(f"env options must be JSON values to go into a layout: {e}") from None


def layout_for(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> ObservationLayout:
    """The layout of env_id made with env_kwargs (makes the env once per process; cached).

    Before it is returned, the layout is checked against the env's own observation on a reset
    state and on one with large velocities (the clip), so a Gymnasium whose observation rule
    differs fails here and not on a robot. Raises LayoutRefused, LayoutError or EnvError.
    """
    return _layout_for(env_id, _key(env_kwargs))


@functools.lru_cache(maxsize=32)
def _layout_for(env_id: str, key: str) -> ObservationLayout:
    _rule(env_id)  # refuse before making an env we cannot use
    from .envs import make_env
    from .joints import MujocoJoints
    from .odometry import free_base_odometry

    kwargs = json.loads(key)
    env = make_env(env_id, **kwargs)
    try:
        layout = derive_layout(env, env_id, kwargs)
        u = env.unwrapped
        env.reset(seed=0)
        joints, odom = MujocoJoints(u.model, u.data), free_base_odometry(u.model, u.data)
        build = layout.builder()
        rng = np.random.default_rng(0)
        for scale in (1.0, 30.0):  # 30: velocities far past Hopper's and Walker2d's clip of 10
            u.set_state(u.data.qpos.copy(), scale * (u.data.qvel + rng.standard_normal(u.model.nv)))
            pos, vel, _ = joints.read()
            got = build(joints.names, pos, vel, odom.read() if odom else None)
            want = u._get_obs()  # the env's own observation of this state (what step() returns)
            if got.shape != want.shape or not np.allclose(got, want, rtol=0, atol=1e-9):
                worst = int(np.argmax(np.abs(got - want))) if got.shape == want.shape else -1
                raise LayoutError(f"{env_id}: the derived layout does not reproduce the env's observation "
                                  f"(element {worst}: {layout.observation[worst].source}); its observation rule "
                                  "differs from RULES")
        return layout
    finally:
        env.close()


# --- policy cards ------------------------------------------------------------------------


def card_layout(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
    """The layout to store in a new policy card (`PolicyCard(..., layout=card_layout(env_id, env_kwargs))`):
    JSON-able data, or None for an env without one (its refusal is reported where a layout is needed)."""
    try:
        return layout_for(env_id, env_kwargs).to_dict()
    except LayoutRefused:
        return None


def policy_layout(card: Any) -> tuple[ObservationLayout, str]:
    """The layout of a policy card and where it came from ('card' or 'env id').

    Files written before layouts (format version 1) get it from their env id, as made with
    the env's default options. Raises LayoutRefused / LayoutError when there is none, or
    when the derived one does not fit the policy's dims.
    """
    if card.layout is not None:
        return ObservationLayout.from_dict(card.layout), "card"
    layout = layout_for(card.env_id)
    if (layout.obs_dim, layout.act_dim) != (card.obs_dim, card.act_dim):
        raise LayoutError(f"the policy has obs_dim {card.obs_dim}, act_dim {card.act_dim} but {card.env_id} with "
                          f"default options gives {layout.obs_dim}, {layout.act_dim}; its card has no layout and "
                          "does not say which env options it was trained with")
    return layout, "env id"

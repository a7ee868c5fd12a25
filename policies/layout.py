"""The observation layout: how a policy's observation is made from standard ROS 2 state topics,
and what each action element drives. Pure numpy: no Gymnasium, no MuJoCo, no ROS.

A layout lists, for each observation element, its **source** and any clipping the env
applies; and for each action element, the joint it drives and its actuator gear. It is
plain JSON-able data (`ObservationLayout.to_dict`) and travels in the policy file's card.
`sim_bridge.layouts` derives it from an env; this module reads it and builds observations.

Sources (the names follow the ROS messages' own fields):

| source                                | message field                          | frame / unit            |
|---------------------------------------|----------------------------------------|-------------------------|
| `joint_states.position[NAME]`         | sensor_msgs/JointState `position`      | rad or m                |
| `joint_states.velocity[NAME]`         | sensor_msgs/JointState `velocity`      | rad/s or m/s            |
| `odom.pose.position.{x,y,z}`          | nav_msgs/Odometry `pose.pose.position` | header.frame_id (odom), m |
| `odom.pose.orientation.{x,y,z,w}`     | `pose.pose.orientation` (geometry_msgs/Quaternion: x, y, z, w) | base in odom |
| `odom.twist.linear.{x,y,z}`           | `twist.twist.linear`                   | child_frame_id (base), m/s |
| `odom.twist.angular.{x,y,z}`          | `twist.twist.angular`                  | child_frame_id (base), rad/s |
| `odom.twist.linear.{x,y,z}@odom`      | `twist.twist.linear` rotated into odom | header.frame_id (odom), m/s |
| `odom.twist.angular.{x,y,z}@odom`     | `twist.twist.angular` rotated into odom | header.frame_id (odom), rad/s |

nav_msgs/Odometry (REP 105): the pose is the child frame (`base_link`) in `header.frame_id`
(`odom`, fixed to the world, z up); the twist is in the child frame. `@odom` means the
message's twist vector rotated by the pose's orientation, v_odom = R(q) v_base, so an env whose
observation holds a world-frame velocity (MuJoCo's free-joint linear velocity) is fed from a
standard Odometry message. The quaternion is used as published (q and -q are the same
rotation but different observations; MuJoCo's integrated quaternion is continuous and may
have w < 0).

Joint states are matched by name: any order, extra joints ignored. A missing joint, a
duplicated needed joint, arrays whose length is not the number of names, a non-finite value
the observation uses, a missing Odometry for a free-base layout, or an orientation that is
far from a unit quaternion raise ObservationInputError, whose `kind` names the problem (for
counting) and whose message says what was expected and what came.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

LAYOUT_VERSION = 1
"""Version of the layout's JSON form (the `layout_version` key)."""
QUAT_NORM_RANGE = (0.5, 1.5)
"""|q| outside this range refuses an Odometry orientation (a zeroed or garbage quaternion). It is not
tighter because the env's own first observation is not a unit quaternion: Ant-v5 and Humanoid-v5
add uniform reset noise to every qpos element (Ant: +-0.1, |q| 0.8-1.2), and MuJoCo normalises the
quaternion only when it steps. The builder passes the orientation through as the env would and
rotates with the normalised quaternion, as the bridge does when it publishes."""


class LayoutError(ValueError):
    """A layout that cannot be read or made: an unknown source, a malformed dict, an env without one."""


class ObservationInputError(ValueError):
    """State messages that do not fit the layout. `kind` is one of KINDS (for counting)."""

    KINDS = ("missing_joint", "duplicate_joint", "length", "non_finite", "no_odom", "bad_quaternion")

    def __init__(self, kind: str, message: str) -> None:
        assert kind in self.KINDS, kind
        self.kind = kind
        super().__init__(message)


# --- the data type -----------------------------------------------------------------------


@dataclass(frozen=True)
class ObsTerm:
    """One observation element: where it comes from and the clipping the env applies."""

    source: str
    """e.g. `joint_states.position[rootz]`, `odom.pose.orientation.w` (see the module docstring)"""
    clip: tuple[float, float] | None = None
    """(low, high) the env clips this element to (np.clip), or None"""


@dataclass(frozen=True)
class ActionTerm:
    """One action element: the joint its actuator drives and the gear (effort = action x gear)."""

    joint: str
    gear: float
    """N m per action unit (hinge) or N per action unit (slide)"""


@dataclass(frozen=True)
class ObservationLayout:
    """How the observation is built from /joint_states (and /odom), and what the action drives."""

    env_id: str
    observation: tuple[ObsTerm, ...]
    action: tuple[ActionTerm, ...]
    dt: float | None = None
    """control period: seconds of simulated time per env step"""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """the env options the layout was derived for (JSON values)"""
    base_body: str | None = None
    """free-base envs: the model body whose frame is Odometry's child frame (base_link); None: planar"""

    def __post_init__(self) -> None:
        for t in self.observation:
            parse_source(t.source)  # raises LayoutError on an unknown source
            if t.clip is not None and not (len(t.clip) == 2 and t.clip[0] <= t.clip[1]):
                raise LayoutError(f"clip of {t.source} is {t.clip}; expected (low, high) with low <= high")
        if self.needs_odom and self.base_body is None:
            raise LayoutError(f"{self.env_id} layout reads odom.* but names no base_body")

    @property
    def obs_dim(self) -> int:
        return len(self.observation)

    @property
    def act_dim(self) -> int:
        return len(self.action)

    @property
    def needs_odom(self) -> bool:
        return any(t.source.startswith("odom.") for t in self.observation)

    @property
    def joints(self) -> list[str]:
        """Joints the observation reads from /joint_states, in first-use order."""
        out: dict[str, None] = {}
        for t in self.observation:
            s = parse_source(t.source)
            if s.topic == "joint_states":
                out[s.key] = None
        return list(out)

    @property
    def action_joints(self) -> list[str]:
        return [a.joint for a in self.action]

    @property
    def gears(self) -> np.ndarray:
        return np.array([a.gear for a in self.action], dtype=np.float64)

    def effort(self, action: Sequence[float] | np.ndarray) -> np.ndarray:
        """Joint efforts (N m or N) for an action in the env's units: action x gear, in action_joints order."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.act_dim,):
            raise ValueError(f"action has shape {a.shape}, the layout drives {self.act_dim} joints")
        return a * self.gears

    def builder(self) -> ObservationBuilder:
        return ObservationBuilder(self)

    def summary(self) -> str:
        """One line: where the observation comes from and what the action drives."""
        topics = "/joint_states and /odom" if self.needs_odom else "/joint_states"
        clips = sorted({t.clip for t in self.observation if t.clip is not None})
        clip_txt = "".join(f", {sum(t.clip == c for t in self.observation)} clipped to [{c[0]:g}, {c[1]:g}]"
                           for c in clips)
        acts = ", ".join(f"{a.joint} x{a.gear:g}" for a in self.action)
        return f"{self.obs_dim} obs from {topics}{clip_txt}; action -> {acts}"

    # --- JSON form ---------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able data, as stored in the policy card's `layout`."""
        return {
            "layout_version": LAYOUT_VERSION,
            "env_id": self.env_id,
            "env_kwargs": dict(self.env_kwargs),
            "dt": self.dt,
            "base_body": self.base_body,
            "observation": [{"source": t.source} | ({"clip": list(t.clip)} if t.clip else {}) for t in self.observation],
            "action": [{"joint": a.joint, "gear": a.gear} for a in self.action],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ObservationLayout:
        """The inverse of to_dict; raises LayoutError naming what is wrong."""
        if not isinstance(d, Mapping):
            raise LayoutError(f"layout is {type(d).__name__}, expected a JSON object")
        v = d.get("layout_version")
        if v != LAYOUT_VERSION:
            raise LayoutError(f"layout_version is {v!r}; this qmlp-ros reads layout version {LAYOUT_VERSION}")
        try:
            obs = tuple(ObsTerm(str(t["source"]), None if t.get("clip") is None
                                else (float(t["clip"][0]), float(t["clip"][1]))) for t in d["observation"])
            act = tuple(ActionTerm(str(a["joint"]), float(a["gear"])) for a in d["action"])
            dt = None if d.get("dt") is None else float(d["dt"])
            return cls(str(d["env_id"]), obs, act, dt, dict(d.get("env_kwargs") or {}), d.get("base_body"))
        except (KeyError, TypeError, IndexError, AttributeError) as e:
            raise LayoutError(f"layout is malformed ({type(e).__name__}: {e}); expected the form "
                              "ObservationLayout.to_dict writes") from None


# --- sources -----------------------------------------------------------------------------


class Source(NamedTuple):
    """A parsed source: topic 'joint_states' (field position|velocity, key = joint name) or
    'odom' (field pose.position|pose.orientation|twist.linear|twist.angular, key = x|y|z|w,
    frame 'odom' for a twist rotated into the odom frame, else '')."""

    topic: str
    field: str
    key: str
    frame: str = ""


_JOINT_RE = re.compile(r"joint_states\.(position|velocity)\[(.+)\]")
_ODOM_RE = re.compile(r"odom\.(pose\.position|pose\.orientation|twist\.linear|twist\.angular)\.([xyzw])(@odom)?")


def parse_source(source: str) -> Source:
    if m := _JOINT_RE.fullmatch(source):
        return Source("joint_states", m[1], m[2])
    if (m := _ODOM_RE.fullmatch(source)) and (m[2] != "w" or m[1] == "pose.orientation") \
            and (not m[3] or m[1].startswith("twist")):
        return Source("odom", m[1], m[2], "odom" if m[3] else "")
    raise LayoutError(f"unknown observation source {source!r}; expected joint_states.position[JOINT], "
                      "joint_states.velocity[JOINT], odom.pose.position.x|y|z, odom.pose.orientation.x|y|z|w, "
                      "odom.twist.linear|angular.x|y|z (base frame) or the same with @odom (odom frame)")


# --- Odometry input ----------------------------------------------------------------------


class OdomState(NamedTuple):
    """The content of a nav_msgs/Odometry the layout reads, in the message's own frames.

    position: (x, y, z) of base_link in the odom frame, m. orientation_xyzw: base_link's
    orientation in the odom frame as geometry_msgs/Quaternion orders it (x, y, z, w).
    linear, angular: the twist in the child frame (base_link), m/s and rad/s.
    """

    position: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float]
    linear: tuple[float, float, float]
    angular: tuple[float, float, float]

    @classmethod
    def from_msg(cls, msg: Any) -> OdomState:
        """From a nav_msgs/msg/Odometry (or anything shaped like one)."""
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
        return cls((p.x, p.y, p.z), (o.x, o.y, o.z, o.w), (lin.x, lin.y, lin.z), (ang.x, ang.y, ang.z))


def quat_to_matrix(xyzw: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix R (3x3) of a quaternion given as (x, y, z, w), normalised first:
    v_parent = R @ v_child. The one definition the bridge (publishing) and the builder use."""
    x, y, z, w = (float(c) for c in xyzw)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# Slots of the odom block: the 13 message values, then the twist rotated into the odom frame.
_ODOM_SLOTS = {
    **{("pose.position", k, ""): i for i, k in enumerate("xyz")},
    **{("pose.orientation", k, ""): 3 + i for i, k in enumerate("xyzw")},
    **{("twist.linear", k, ""): 7 + i for i, k in enumerate("xyz")},
    **{("twist.angular", k, ""): 10 + i for i, k in enumerate("xyz")},
    **{("twist.linear", k, "odom"): 13 + i for i, k in enumerate("xyz")},
    **{("twist.angular", k, "odom"): 16 + i for i, k in enumerate("xyz")},
}
_N_ODOM = 19
_ODOM_PARTS = {"pose.position": 3, "pose.orientation": 4, "twist.linear": 3, "twist.angular": 3}  # OdomState's order


# --- the builder -------------------------------------------------------------------------


class ObservationBuilder:
    """Builds the policy's observation (float64, the env's order) from joint states and odometry.

    Joint-name lookups are cached for the last name list seen (a driver publishes the same
    order every time), so a call is a few numpy gathers (~5 us planar, ~20 us with odometry on
    this 2-core machine). It reuses one scratch array: one builder per thread.
    """

    def __init__(self, layout: ObservationLayout) -> None:
        self.layout = layout
        srcs = [parse_source(t.source) for t in layout.observation]
        self.pos_joints = list(dict.fromkeys(s.key for s in srcs if s.topic == "joint_states" and s.field == "position"))
        self.vel_joints = list(dict.fromkeys(s.key for s in srcs if s.topic == "joint_states" and s.field == "velocity"))
        n_p, n_v = len(self.pos_joints), len(self.vel_joints)
        self._odom_at = n_p + n_v
        self.needs_odom = layout.needs_odom
        self._rotates = {s.field for s in srcs if s.frame == "odom"}
        self._uses_orientation = bool(self._rotates) or any(s.field == "pose.orientation" for s in srcs)
        perm = []
        for s in srcs:
            if s.topic == "joint_states":
                perm.append(self.pos_joints.index(s.key) if s.field == "position" else n_p + self.vel_joints.index(s.key))
            else:
                perm.append(self._odom_at + _ODOM_SLOTS[(s.field, s.key, s.frame)])
        self._perm = np.array(perm, dtype=np.intp)
        self._src = np.zeros(self._odom_at + (_N_ODOM if self.needs_odom else 0))
        lo = [t.clip[0] if t.clip else -np.inf for t in layout.observation]
        hi = [t.clip[1] if t.clip else np.inf for t in layout.observation]
        self._lo, self._hi = np.array(lo), np.array(hi)
        self._clips = any(t.clip for t in layout.observation)
        self._names: list[str] | None = None
        self._pos_idx = self._vel_idx = np.zeros(0, dtype=np.intp)

    def from_msgs(self, joint_state: Any, odom: Any = None) -> np.ndarray:
        """From a sensor_msgs/JointState (name, position, velocity) and a nav_msgs/Odometry or OdomState."""
        if odom is not None and not isinstance(odom, OdomState):
            odom = OdomState.from_msg(odom)
        return self(joint_state.name, joint_state.position, joint_state.velocity, odom)

    def __call__(self, names: Sequence[str], position: Sequence[float] | np.ndarray,
                 velocity: Sequence[float] | np.ndarray, odom: OdomState | None = None) -> np.ndarray:
        """The observation for one state. names/position/velocity as in sensor_msgs/JointState."""
        src = self._src
        if self.pos_joints or self.vel_joints:
            self._index(names)
            n = len(names)
            if self.pos_joints:
                src[: len(self.pos_joints)] = self._array("position", position, n)[self._pos_idx]
            if self.vel_joints:
                src[len(self.pos_joints): self._odom_at] = self._array("velocity", velocity, n)[self._vel_idx]
        if self.needs_odom:
            self._odom(odom)
        obs = src[self._perm]
        if not np.all(np.isfinite(obs)):
            bad = [f"{t.source} = {obs[i]}" for i, t in enumerate(self.layout.observation) if not math.isfinite(obs[i])]
            raise ObservationInputError("non_finite", f"non-finite state: {', '.join(bad)}; the observation needs "
                                        "finite values (a twist @odom is also non-finite when the orientation is)")
        if self._clips:
            np.clip(obs, self._lo, self._hi, out=obs)
        return obs

    def _index(self, names: Sequence[str]) -> None:
        if self._names is not None and len(names) == len(self._names) and list(names) == self._names:
            return
        names = list(names)
        where: dict[str, int] = {}
        dup = set()
        for i, nm in enumerate(names):
            if nm in where:
                dup.add(nm)
            where[nm] = i
        need = list(dict.fromkeys(self.pos_joints + self.vel_joints))
        missing = [j for j in need if j not in where]
        if missing:
            raise ObservationInputError(
                "missing_joint", f"joint_states lacks {', '.join(missing)}; the {self.layout.env_id} policy's "
                f"observation needs joints {', '.join(need)}; the message has {', '.join(names) or 'no joints'}")
        if dup & set(need):
            raise ObservationInputError("duplicate_joint", f"joint_states names {', '.join(sorted(dup & set(need)))} "
                                        "more than once; each joint must appear once")
        self._pos_idx = np.array([where[j] for j in self.pos_joints], dtype=np.intp)
        self._vel_idx = np.array([where[j] for j in self.vel_joints], dtype=np.intp)
        self._names = names

    @staticmethod
    def _array(what: str, values: Sequence[float] | np.ndarray, n: int) -> np.ndarray:
        a = np.asarray(values, dtype=np.float64)
        if a.shape != (n,):
            raise ObservationInputError("length", f"joint_states has {n} names and {a.size} {what} values; "
                                        f"the policy needs one {what} per name")
        return a

    def _odom(self, odom: OdomState | None) -> None:
        if odom is None:
            raise ObservationInputError("no_odom", f"the {self.layout.env_id} policy has a free base "
                                        f"({self.layout.base_body}) and needs /odom (nav_msgs/Odometry); none came")
        block = self._src[self._odom_at:]
        at = 0
        for name, values in zip(_ODOM_PARTS, odom, strict=True):
            n = _ODOM_PARTS[name]
            if len(values) != n:
                raise ObservationInputError("length", f"odom.{name} has {len(values)} values, expected {n}")
            block[at: at + n] = values
            at += n
        if self._uses_orientation:
            x, y, z, w = (float(c) for c in odom.orientation_xyzw)
            norm = math.sqrt(x * x + y * y + z * z + w * w)
            lo, hi = QUAT_NORM_RANGE
            if math.isfinite(norm) and not lo <= norm <= hi:
                raise ObservationInputError(
                    "bad_quaternion", f"odom.pose.orientation (x, y, z, w) = ({x}, {y}, {z}, {w}) has norm "
                    f"{norm:.6g}; a unit quaternion is expected")
        if self._rotates:
            if math.isfinite(norm):
                r = quat_to_matrix((x, y, z, w))
                if "twist.linear" in self._rotates:
                    block[13:16] = r @ block[7:10]
                if "twist.angular" in self._rotates:
                    block[16:19] = r @ block[10:13]
            else:
                block[13:19] = np.nan

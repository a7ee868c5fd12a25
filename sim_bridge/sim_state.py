"""The simulator's full state as one flat vector: what `/qmlp/sim_state` carries, and how to set a model back to it.

No ROS here: the bridge node publishes `StateReader.read()` as a sensor_msgs/JointState
(`name` = `StateLayout.names`, once per message; `position` = the values; velocity and effort
empty), the way `/qmlp/step` carries named values; `qmlp bag render` reads it back and calls
`set_state`. MuJoCo envs only: a Box2D env (BipedalWalker) has no such state vector, the
bridge publishes no `/qmlp/sim_state` for it (a bag of it is replayed from its actions).

Layout, in order (n = 1 + nq + nv + na values):

| name                              | value                     | count |
|-----------------------------------|---------------------------|-------|
| `time`                            | MjData.time (s)           | 1     |
| `qpos/<joint>`                    | MjData.qpos (rad or m)    | nq    |
| `qvel/<joint>`                    | MjData.qvel (rad/s or m/s)| nv    |
| `act/<actuator>`                  | MjData.act                | na    |

A hinge or slide joint has one entry, `qpos/<joint>` and `qvel/<joint>`; a free joint has
`qpos/<joint>/x y z qw qx qy qz` and `qvel/<joint>/vx vy vz wx wy wz` (MuJoCo's order: the
linear velocity in the world frame, the angular one in the body frame); a ball joint
`qpos/<joint>/qw qx qy qz` and `qvel/<joint>/wx wy wz`. Unnamed joints are `joint<i>`,
unnamed actuators `actuator<i>`; `act` is empty for the paper's envs (no stateful actuators).

What it is enough for: MuJoCo's *physics state* (mjSTATE_PHYSICS plus time), so `set_state`
followed by `mj_forward` reproduces every position, velocity and contact of the step, and so
every rendered frame. Not included: the solver's warm start (qacc_warmstart), so continuing
to *simulate* from a set state agrees with the original run to solver tolerance, not bit for
bit; and the model itself (a dynamics perturbation scales masses, frictions and gears per
episode: those are in the episode's `/qmlp/episode` start event, not here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_MJ_FREE, _MJ_BALL = 0, 1  # mjtJoint; slide (2) and hinge (3) have one qpos and one dof
_QPOS_PARTS = {_MJ_FREE: ("x", "y", "z", "qw", "qx", "qy", "qz"), _MJ_BALL: ("qw", "qx", "qy", "qz")}
_QVEL_PARTS = {_MJ_FREE: ("vx", "vy", "vz", "wx", "wy", "wz"), _MJ_BALL: ("wx", "wy", "wz")}


class StateError(ValueError):
    """A state vector that does not fit the model: the message says expected vs received."""


@dataclass(frozen=True)
class StateLayout:
    """Names and sizes of a model's state vector (the table in the module docstring)."""

    names: tuple[str, ...]
    nq: int
    nv: int
    na: int

    @property
    def size(self) -> int:
        return 1 + self.nq + self.nv + self.na


def layout_of(model) -> StateLayout:
    """The state layout of an MjModel."""
    import mujoco

    def name(obj, i: int, default: str) -> str:
        return mujoco.mj_id2name(model, obj, i) or f"{default}{i}"

    qpos: list[str] = []
    qvel: list[str] = []
    for j in range(model.njnt):
        jname, kind = name(mujoco.mjtObj.mjOBJ_JOINT, j, "joint"), int(model.jnt_type[j])
        qpos += [f"qpos/{jname}/{p}" for p in _QPOS_PARTS[kind]] if kind in _QPOS_PARTS else [f"qpos/{jname}"]
        qvel += [f"qvel/{jname}/{p}" for p in _QVEL_PARTS[kind]] if kind in _QVEL_PARTS else [f"qvel/{jname}"]
    # act belongs to the actuators with state (dyntype != none), in actuator order
    act = [f"act/{name(mujoco.mjtObj.mjOBJ_ACTUATOR, i, 'actuator')}" for i in range(model.nu)
           if int(model.actuator_actadr[i]) >= 0 for _ in range(int(model.actuator_actnum[i]))]
    if len(qpos) != model.nq or len(qvel) != model.nv or len(act) != model.na:
        raise StateError(f"state layout of the model: {len(qpos)} qpos, {len(qvel)} qvel, {len(act)} act names for "
                         f"nq={model.nq}, nv={model.nv}, na={model.na}")
    return StateLayout(("time", *qpos, *qvel, *act), int(model.nq), int(model.nv), int(model.na))


class StateReader:
    """Reads an MjData's state vector; `read()` is the per-step call (a few microseconds)."""

    def __init__(self, model, data) -> None:
        self.data = data
        self.layout = layout_of(model)
        self.names = list(self.layout.names)

    def read(self) -> np.ndarray:
        """[time, qpos..., qvel..., act...], float64, a new array each call (safe to publish)."""
        d = self.data
        return np.concatenate(((d.time,), d.qpos, d.qvel, d.act))


def mujoco_state_reader(env) -> StateReader | None:
    """A StateReader of a MuJoCo env's model and data, None for any other env."""
    u = env.unwrapped
    if not (hasattr(u, "model") and hasattr(u, "data")):
        return None
    return StateReader(u.model, u.data)


def set_state(model, data, values, names=None) -> None:
    """Put `values` (a state vector of `layout_of(model)`) into `data` and run mj_forward.

    `names`, if given (a recording's JointState.name), must equal the model's layout: a state
    recorded from another model (another env or version) is refused rather than drawn wrong.
    """
    import mujoco

    lay = layout_of(model)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if names is not None and tuple(names) and tuple(names) != lay.names:
        diff = next((i for i, (a, b) in enumerate(zip(names, lay.names, strict=False)) if a != b),
                    min(len(names), len(lay.names)))
        got = list(names)[diff] if diff < len(names) else "(end)"
        want = lay.names[diff] if diff < len(lay.names) else "(end)"
        raise StateError(f"the recorded state's names differ from this model's at index {diff}: got {got!r}, "
                         f"expected {want!r}; was the bag recorded with another env or version?")
    if v.shape[0] != lay.size:
        raise StateError(f"state vector has {v.shape[0]} values, this model expects {lay.size} "
                         f"(1 time + nq {lay.nq} + nv {lay.nv} + na {lay.na})")
    data.time = v[0]
    data.qpos[:] = v[1:1 + lay.nq]
    data.qvel[:] = v[1 + lay.nq:1 + lay.nq + lay.nv]
    if lay.na:
        data.act[:] = v[1 + lay.nq + lay.nv:]
    mujoco.mj_forward(model, data)

"""Joint states of the simulated robot: names from the model, read without per-step allocation.

MuJoCo envs: every hinge and slide joint, named as in the MJCF model; position = qpos (rad
or m), velocity = qvel (rad/s or m/s), effort = the actuator force on that joint's dof
(qfrc_actuator, N m or N). Free and ball joints (Ant's and Humanoid's floating root) have
no single position, so they are left out; their state is in the observation.
Box2D envs (BipedalWalker): the revolute joints, `leg<i>_hip`, `leg<i>_knee` for the
walker, position = angle (rad), velocity = speed (rad/s), effort empty.
Other envs: no joints (names empty).
"""

from __future__ import annotations

import numpy as np

MJ_SLIDE, MJ_HINGE = 2, 3  # mjtJoint values of the joints with one position and one dof


class JointReader:
    names: list[str]

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, effort), float64."""
        raise NotImplementedError


class MujocoJoints(JointReader):
    def __init__(self, model, data) -> None:
        import mujoco

        self.data = data
        ids = [i for i in range(model.njnt) if int(model.jnt_type[i]) in (MJ_SLIDE, MJ_HINGE)]
        self.names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i) or f"joint{i}" for i in ids]
        self.qpos_idx = np.array([model.jnt_qposadr[i] for i in ids], dtype=np.intp)
        self.dof_idx = np.array([model.jnt_dofadr[i] for i in ids], dtype=np.intp)

    def read(self):
        d = self.data
        return d.qpos[self.qpos_idx], d.qvel[self.dof_idx], d.qfrc_actuator[self.dof_idx]


class Box2DJoints(JointReader):
    def __init__(self, env) -> None:
        self.env = env
        n = len(env.unwrapped.joints)
        if n == 4:  # BipedalWalker: [hip, knee] per leg
            self.names = [f"leg{leg}_{j}" for leg in (0, 1) for j in ("hip", "knee")]
        else:
            self.names = [f"joint{i}" for i in range(n)]
        self._empty = np.zeros(0)

    def read(self):
        js = self.env.unwrapped.joints
        return (np.array([j.angle for j in js]), np.array([j.speed for j in js]), self._empty)


class NoJoints(JointReader):
    def __init__(self) -> None:
        self.names = []
        self._empty = np.zeros(0)

    def read(self):
        return self._empty, self._empty, self._empty


def joint_reader(env) -> JointReader:
    u = env.unwrapped
    if hasattr(u, "model") and hasattr(u, "data"):
        return MujocoJoints(u.model, u.data)
    if isinstance(getattr(u, "joints", None), list):
        return Box2DJoints(env)
    return NoJoints()

"""Odometry of a free-base MuJoCo robot, in nav_msgs/Odometry's frames (no ROS here).

What the bridge publishes on /odom for free-base envs (Ant, Humanoid), one message per step
with the step's stamp:

| field                         | value                                    | frame                    |
|-------------------------------|------------------------------------------|--------------------------|
| header.frame_id               | `odom` = MuJoCo's world frame (z up)     |                          |
| child_frame_id                | `base_link` = the free joint's body (Ant: `torso`) |                |
| pose.pose.position            | qpos[0:3] of the free joint, m           | odom                     |
| pose.pose.orientation         | qpos[3:7] reordered (w, x, y, z) -> (x, y, z, w), as integrated (sign kept) | odom |
| twist.twist.linear            | R^T qvel[0:3] (MuJoCo gives it in the world frame), m/s | base_link |
| twist.twist.angular           | qvel[3:6] (MuJoCo gives it in the body frame), rad/s    | base_link |

R is the base's orientation (policies.layout.quat_to_matrix, the same function the policy's
observation builder uses to rotate the linear twist back into the odom frame). The values are
read from qpos/qvel, not xpos/xquat: after mj_step those hold the kinematics of the state
before the last integration, while the env's observation is qpos/qvel.
Covariances are left to the message's defaults (zeros: unknown is not claimed).
"""

from __future__ import annotations

import numpy as np

from policies.layout import OdomState, quat_to_matrix

ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
MJ_FREE = 0


class FreeBaseOdometry:
    """Reads the odometry of a model's one free joint from its data."""

    def __init__(self, model, data, joint: int) -> None:
        import mujoco

        self.data = data
        self.qpos_adr, self.dof_adr = int(model.jnt_qposadr[joint]), int(model.jnt_dofadr[joint])
        body = int(model.jnt_bodyid[joint])
        self.body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or f"body{body}"
        self.frame_id, self.child_frame_id = ODOM_FRAME, BASE_FRAME

    def read(self) -> OdomState:
        q = self.data.qpos[self.qpos_adr: self.qpos_adr + 7]
        v = self.data.qvel[self.dof_adr: self.dof_adr + 6]
        xyzw = (float(q[4]), float(q[5]), float(q[6]), float(q[3]))
        lin_base = quat_to_matrix(xyzw).T @ np.asarray(v[0:3], dtype=np.float64)
        return OdomState((float(q[0]), float(q[1]), float(q[2])), xyzw,
                         (float(lin_base[0]), float(lin_base[1]), float(lin_base[2])),
                         (float(v[3]), float(v[4]), float(v[5])))


def free_base_odometry(model, data) -> FreeBaseOdometry | None:
    """The odometry reader of a model whose root body has a free joint; None for planar and fixed models."""
    free = [j for j in range(model.njnt) if int(model.jnt_type[j]) == MJ_FREE]
    if not free:
        return None
    if len(free) > 1:
        raise ValueError(f"model has {len(free)} free joints; /odom describes one floating base")
    return FreeBaseOdometry(model, data, free[0])

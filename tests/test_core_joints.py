"""Joint states read from the model, without ROS: names, sizes, values."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.core import SimCore
from sim_bridge.joints import joint_reader


@pytest.mark.parametrize("env_id, names", [
    ("HalfCheetah-v5", ["rootx", "rootz", "rooty", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]),
    ("Ant-v5", ["hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4"]),  # free root left out
    ("BipedalWalker-v3", ["leg0_hip", "leg0_knee", "leg1_hip", "leg1_knee"]),
])
def test_joint_names_and_sizes(env_id, names):
    core = SimCore(env_id)
    core.reset(seed=0)
    core.step(core.safe_action)
    j = joint_reader(core.env)
    assert j.names == names
    pos, vel, eff = j.read()
    assert pos.shape == vel.shape == (len(names),) and np.all(np.isfinite(pos))
    assert eff.shape in ((0,), (len(names),))


def test_mujoco_joint_positions_are_the_models_qpos():
    core = SimCore("HalfCheetah-v5")
    core.reset(seed=0)
    for _ in range(5):
        core.step(np.full(6, 0.5))
    pos, vel, eff = joint_reader(core.env).read()
    d = core.env.unwrapped.data
    np.testing.assert_array_equal(pos, d.qpos)  # HalfCheetah: 9 one-dof joints, qpos in order
    np.testing.assert_array_equal(vel, d.qvel)
    assert np.any(eff[3:] != 0)  # the actuated joints carry the actuator force

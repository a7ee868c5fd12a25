"""sim_bridge/sim_state.py: the state vector of /qmlp/sim_state, read from MuJoCo and set back (no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.envs import make_env
from sim_bridge.sim_state import StateError, layout_of, mujoco_state_reader, set_state


def _stepped(env_id: str, steps: int, seed: int = 0):
    env = make_env(env_id)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(env.action_space.low, env.action_space.high))
    return env


def test_layout_names_hinges_and_free_joint():
    cheetah = make_env("HalfCheetah-v5").unwrapped.model
    lay = layout_of(cheetah)
    assert (lay.nq, lay.nv, lay.na, lay.size) == (9, 9, 0, 19)
    assert lay.names[:4] == ("time", "qpos/rootx", "qpos/rootz", "qpos/rooty")
    assert lay.names[10] == "qvel/rootx" and lay.names[-1] == "qvel/ffoot"

    ant = layout_of(make_env("Ant-v5").unwrapped.model)  # a free root: 7 qpos, 6 dofs
    assert (ant.nq, ant.nv) == (15, 14) and len(ant.names) == ant.size == 30
    assert ant.names[1:8] == tuple(f"qpos/root/{p}" for p in ("x", "y", "z", "qw", "qx", "qy", "qz"))
    assert ant.names[16:22] == tuple(f"qvel/root/{p}" for p in ("vx", "vy", "vz", "wx", "wy", "wz"))
    assert len(set(ant.names)) == ant.size


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Ant-v5"])
def test_set_state_puts_back_every_position_and_velocity(env_id):
    src = _stepped(env_id, 25)
    reader = mujoco_state_reader(src)
    v = reader.read()
    d = src.unwrapped.data
    assert v[0] == d.time > 0
    np.testing.assert_array_equal(v[1:1 + d.qpos.size], d.qpos)

    dst = make_env(env_id)
    dst.reset(seed=99)  # another state entirely
    u = dst.unwrapped
    set_state(u.model, u.data, v, reader.names)
    assert u.data.time == d.time
    np.testing.assert_array_equal(u.data.qpos, d.qpos)
    np.testing.assert_array_equal(u.data.qvel, d.qvel)
    # mj_forward ran: the bodies are where qpos puts them. (After env.step, MjData's positions are
    # those of the last substep's start, one timestep behind qpos, until a mj_forward.)
    import mujoco

    mujoco.mj_forward(src.unwrapped.model, d)
    np.testing.assert_array_equal(u.data.xpos, d.xpos)
    np.testing.assert_array_equal(u.data.geom_xmat, d.geom_xmat)


def test_read_is_a_new_array_each_call():
    env = _stepped("HalfCheetah-v5", 1)
    r = mujoco_state_reader(env)
    a = r.read()
    env.step(env.action_space.high)
    assert not np.array_equal(a, r.read())


def test_set_state_refuses_another_models_state():
    cheetah, hopper = make_env("HalfCheetah-v5"), make_env("Hopper-v5")
    hopper.reset(seed=0)
    v = mujoco_state_reader(cheetah).read()
    u = hopper.unwrapped
    with pytest.raises(StateError, match="has 19 values, this model expects 13"):
        set_state(u.model, u.data, v)
    with pytest.raises(StateError, match=r"differ from this model's at index 4: got 'qpos/bthigh', expected "
                                         r"'qpos/thigh_joint'"):
        set_state(u.model, u.data, v[:13], mujoco_state_reader(cheetah).names[:13])


def test_no_state_reader_for_box2d():
    assert mujoco_state_reader(make_env("BipedalWalker-v3")) is None

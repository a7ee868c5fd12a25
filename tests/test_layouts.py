"""Observation layouts (#13 item 2): the builder gives the env's own observation from what the
bridge publishes on /joint_states and /odom, by joint name; bad input is refused with a clear
error; envs with simulator-only terms are refused; the layout travels in the policy card."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from policies.layout import LayoutError, ObservationInputError, ObservationLayout, OdomState, quat_to_matrix
from policies.policy_file import PolicyCard, PolicyFileError, load_policy, save_policy
from policies.shipped import shipped_policies
from sim_bridge.envs import make_env
from sim_bridge.joints import MujocoJoints
from sim_bridge.layouts import LayoutRefused, card_layout, derive_layout, layout_for, policy_layout
from sim_bridge.odometry import BASE_FRAME, ODOM_FRAME, free_base_odometry

ANT = ("Ant-v5", {"include_cfrc_ext_in_observation": False})
HUMANOID = ("Humanoid-v5", {f"include_{t}_in_observation": False for t in ("cinert", "cvel", "qfrc_actuator", "cfrc_ext")})
SUPPORTED = [("HalfCheetah-v5", {}), ("Hopper-v5", {}), ("Walker2d-v5", {}), ANT, HUMANOID,
             ("HalfCheetah-v5", {"exclude_current_positions_from_observation": False}),
             ("Ant-v5", {"include_cfrc_ext_in_observation": False, "exclude_current_positions_from_observation": False})]
EXTRA = ["gripper_finger", "camera_pan", "wheel_left"]


def published_state(env, rng):
    """/joint_states as the bridge publishes it (sim_bridge.joints), shuffled, with extra joints
    (one of them NaN: a joint the policy does not read may be unknown), and /odom's content."""
    u = env.unwrapped
    joints = MujocoJoints(u.model, u.data)
    pos, vel, _ = joints.read()
    names = list(joints.names) + EXTRA
    pos = np.concatenate([pos, [0.3, np.nan, 1.0]])
    vel = np.concatenate([vel, [0.0, 2.0, -1.0]])
    order = rng.permutation(len(names))
    odom = free_base_odometry(u.model, u.data)
    return [names[i] for i in order], pos[order], vel[order], (odom.read() if odom else None)


@pytest.mark.parametrize(("env_id", "kwargs"), SUPPORTED, ids=lambda x: x if isinstance(x, str) else
                         ",".join(f"{k}={v}" for k, v in x.items()) or "defaults")
def test_builder_gives_the_envs_observation(env_id, kwargs):
    env = make_env(env_id, **kwargs)
    layout = derive_layout(env, env_id, kwargs)
    assert layout == layout_for(env_id, kwargs)
    build = layout.builder()
    rng = np.random.default_rng(1)
    env.action_space.seed(1)
    obs, _ = env.reset(seed=1)
    free = layout.base_body is not None
    worst = 0.0
    for step in range(400):
        got = build(*published_state(env, rng))
        assert got.shape == obs.shape == (layout.obs_dim,)
        if free:  # the linear twist goes through base_link and back: rounding only
            worst = max(worst, float(np.max(np.abs(got - obs))))
        else:
            assert np.array_equal(got, obs), (step, got - obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset(seed=step)
    assert worst <= 1e-12, worst
    if env_id in ("Hopper-v5", "Walker2d-v5"):  # the clip, on a state far past it
        u = env.unwrapped
        u.set_state(u.data.qpos.copy(), np.full(u.model.nv, 50.0))
        want = u._get_obs()
        assert np.array_equal(build(*published_state(env, rng)), want) and np.sum(want == 10.0) == u.model.nv
    env.close()


def test_free_joint_frames_and_odometry_convention():
    """MuJoCo's free-joint qvel is (world-frame linear velocity of the body origin, body-frame
    angular velocity); /odom's twist is both in base_link, as nav_msgs/Odometry says."""
    env = make_env(*ANT[:1], **ANT[1])
    env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(30):
        env.step(env.action_space.sample())
    u = env.unwrapped
    m, d = u.model, u.data
    mujoco.mj_forward(m, d)  # kinematics of the current qpos (mj_step leaves them one step behind)
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
    world, local = np.zeros(6), np.zeros(6)  # [angular, linear] at the body origin
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, torso, world, 0)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, torso, local, 1)
    np.testing.assert_allclose(d.qvel[0:3], world[3:], atol=1e-9)  # linear: world frame
    np.testing.assert_allclose(d.qvel[3:6], local[:3], atol=1e-9)  # angular: body frame
    odom = free_base_odometry(m, d)
    assert (odom.frame_id, odom.child_frame_id, odom.body) == (ODOM_FRAME, BASE_FRAME, "torso")
    o = odom.read()
    np.testing.assert_allclose(o.position, d.xpos[torso], atol=1e-12)
    w, x, y, z = d.xquat[torso]
    np.testing.assert_allclose(o.orientation_xyzw, (x, y, z, w), atol=1e-12)
    np.testing.assert_allclose(o.linear, local[3:], atol=1e-9)  # twist in the child frame
    np.testing.assert_allclose(o.angular, local[:3], atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(o.orientation_xyzw), d.xmat[torso].reshape(3, 3), atol=1e-12)
    env.close()
    planar = make_env("Hopper-v5")
    assert free_base_odometry(planar.unwrapped.model, planar.unwrapped.data) is None
    planar.close()


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Ant-v5"])
def test_effort_is_action_times_gear_on_each_actions_joint(env_id):
    kwargs = ANT[1] if env_id == "Ant-v5" else {}
    env = make_env(env_id, **kwargs)
    env.reset(seed=0)
    layout = layout_for(env_id, kwargs)
    u = env.unwrapped
    m, d = u.model, u.data
    a = np.random.default_rng(0).uniform(-1, 1, layout.act_dim)
    d.ctrl[:] = a
    mujoco.mj_forward(m, d)
    dof = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in layout.action_joints]
    np.testing.assert_allclose(d.qfrc_actuator[dof], layout.effort(a), rtol=1e-12)
    if env_id == "Ant-v5":  # actuator order is not joint order: the layout says which is which
        assert layout.action_joints[:2] == ["hip_4", "ankle_4"]
    assert layout.dt == pytest.approx(u.dt)
    env.close()


# --- bad input -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hopper():
    return layout_for("Hopper-v5").builder()


@pytest.fixture(scope="module")
def ant():
    return layout_for(*ANT).builder()


def hopper_state():
    names = ["rootx", "rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint"]
    return names, np.arange(6.0), np.arange(6.0) + 10


def refused(kind, fn, *args):
    with pytest.raises(ObservationInputError) as e:
        fn(*args)
    assert e.value.kind == kind and "\n" not in str(e.value)
    return str(e.value)


def test_missing_joint(hopper):
    names, pos, vel = hopper_state()
    msg = refused("missing_joint", hopper, names[:4] + ["elbow"], pos[:5], vel[:5])
    assert "lacks leg_joint, foot_joint" in msg and "needs joints rootz" in msg and "has rootx" in msg and "elbow" in msg


def test_wrong_lengths(hopper, ant):
    names, pos, vel = hopper_state()
    assert "6 names and 5 position values" in refused("length", hopper, names, pos[:5], vel)
    assert "6 names and 0 velocity values" in refused("length", hopper, names, pos, [])
    names, pos, vel, odom = published_ant()
    bad = odom._replace(orientation_xyzw=(0.0, 0.0, 1.0))
    assert "odom.pose.orientation has 3 values, expected 4" in refused("length", ant, names, pos, vel, bad)


def test_non_finite(hopper, ant):
    names, pos, vel = hopper_state()
    vel[3] = np.nan
    msg = refused("non_finite", hopper, names, pos, vel)
    assert "joint_states.velocity[thigh_joint] = nan" in msg
    pos2, vel2 = pos.copy(), np.arange(6.0)
    pos2[0] = np.inf  # rootx's position is not in Hopper's observation: ignored
    assert np.all(np.isfinite(hopper(names, pos2, vel2)))
    names, pos, vel, odom = published_ant()
    msg = refused("non_finite", ant, names, pos, vel, odom._replace(orientation_xyzw=(np.nan, 0.0, 0.0, 1.0)))
    assert "odom.pose.orientation.x = nan" in msg and "odom.twist.linear.x@odom = nan" in msg
    ant(names, pos, vel, odom._replace(position=(np.nan, np.nan, odom.position[2])))  # x, y unused: fine


def test_odom_missing_and_bad_quaternion(ant):
    names, pos, vel, odom = published_ant()
    assert "needs /odom" in refused("no_odom", ant, names, pos, vel, None)
    assert "has norm 0" in refused("bad_quaternion", ant, names, pos, vel, odom._replace(orientation_xyzw=(0, 0, 0, 0)))


def test_duplicate_joint_and_name_cache(hopper):
    names, pos, vel = hopper_state()
    assert "rootz more than once" in refused("duplicate_joint", hopper, names + ["rootz"], np.r_[pos, 0], np.r_[vel, 0])
    a = hopper(names, pos, vel)
    b = hopper(names[::-1], pos[::-1], vel[::-1])  # a new order after a cached one
    assert np.array_equal(a, b) and np.array_equal(a, np.r_[pos[1:], np.clip(vel, -10, 10)])


def published_ant():
    env = make_env(*ANT[:1], **ANT[1])
    env.reset(seed=0)
    state = published_state(env, np.random.default_rng(0))
    env.close()
    return state


def test_from_real_ros_messages(ant):
    """The builder reads sensor_msgs/JointState and nav_msgs/Odometry as rclpy builds them (no DDS)."""
    js_mod = pytest.importorskip("sensor_msgs.msg")
    nav = pytest.importorskip("nav_msgs.msg")
    names, pos, vel, o = published_ant()
    js = js_mod.JointState(name=names, position=list(pos), velocity=list(vel))
    msg = nav.Odometry()
    msg.header.frame_id, msg.child_frame_id = ODOM_FRAME, BASE_FRAME
    p, q, lin, ang = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist.linear, msg.twist.twist.angular
    p.x, p.y, p.z = o.position
    q.x, q.y, q.z, q.w = o.orientation_xyzw
    lin.x, lin.y, lin.z = o.linear
    ang.x, ang.y, ang.z = o.angular
    assert np.array_equal(ant.from_msgs(js, msg), ant(names, pos, vel, o))
    ns = SimpleNamespace(pose=SimpleNamespace(pose=SimpleNamespace(position=p, orientation=q)),
                         twist=SimpleNamespace(twist=SimpleNamespace(linear=lin, angular=ang)))
    assert OdomState.from_msg(ns) == OdomState.from_msg(msg)


# --- refusals ------------------------------------------------------------------------------


def test_refusals_name_the_terms_and_the_options():
    with pytest.raises(LayoutRefused) as e:
        layout_for("Ant-v5")
    assert e.value.terms == ("cfrc_ext",) and "include_cfrc_ext_in_observation=False" in str(e.value)
    with pytest.raises(LayoutRefused) as e:
        layout_for("Humanoid-v5")
    assert e.value.terms == ("cinert", "cvel", "qfrc_actuator", "cfrc_ext")
    for opt in HUMANOID[1]:
        assert f"{opt}=False" in str(e.value)
    with pytest.raises(LayoutRefused) as e:  # one option left on: only its term is named
        layout_for("Humanoid-v5", {**HUMANOID[1], "include_cvel_in_observation": True})
    assert e.value.terms == ("cvel",) and e.value.options == ("include_cvel_in_observation",)
    with pytest.raises(LayoutRefused) as e:
        layout_for("BipedalWalker-v3")
    assert "lidar" in str(e.value) and "no env option removes them" in str(e.value) and e.value.options == ()
    with pytest.raises(LayoutRefused, match="no observation layout is defined for Swimmer-v5; envs with one: "
                       "HalfCheetah-v5, Hopper-v5"):
        layout_for("Swimmer-v5")
    assert card_layout("Ant-v5") is None and card_layout("Hopper-v5") is not None


def test_layout_json_form():
    lay = layout_for(*ANT)
    d = lay.to_dict()
    assert json.loads(json.dumps(d)) == d and ObservationLayout.from_dict(d) == lay
    assert d["layout_version"] == 1 and d["base_body"] == "torso" and d["env_kwargs"] == ANT[1]
    assert d["observation"][0] == {"source": "odom.pose.position.z"}
    assert d["observation"][13] == {"source": "odom.twist.linear.x@odom"}
    assert layout_for("Hopper-v5").to_dict()["observation"][5] == {"source": "joint_states.velocity[rootx]",
                                                                    "clip": [-10.0, 10.0]}
    with pytest.raises(LayoutError, match="unknown observation source 'odom.pose.position.w'"):
        ObservationLayout.from_dict({**d, "observation": [{"source": "odom.pose.position.w"}]})
    with pytest.raises(LayoutError, match="layout_version is 9"):
        ObservationLayout.from_dict({**d, "layout_version": 9})
    with pytest.raises(LayoutError, match="malformed"):
        ObservationLayout.from_dict({**d, "action": [{"joint": "hip_1"}]})


def test_layout_module_needs_no_gymnasium_mujoco_ros_or_torch(tmp_path):
    """What a robot runs: load a policy, read its layout, build an observation; nothing heavy is imported."""
    p = tmp_path / "p.safetensors"
    save_card_file(p, "Hopper-v5", layout=card_layout("Hopper-v5"))
    code = f"""
import sys
from policies.policy_file import load_policy
from policies.layout import ObservationLayout
pol = load_policy({str(p)!r})
b = ObservationLayout.from_dict(pol.card.layout).builder()
names = ["foot_joint", "leg_joint", "thigh_joint", "rooty", "rootz", "rootx", "extra"]
obs = b(names, [1.0] * 7, [20.0] * 7)
assert list(obs) == [1.0] * 5 + [10.0] * 6, obs
heavy = [m for m in ("gymnasium", "mujoco", "rclpy", "torch", "sim_bridge", "training", "qmlp_ros") if m in sys.modules]
assert not heavy, heavy
"""
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# --- the policy card -----------------------------------------------------------------------


def save_card_file(path, env_id, obs=11, act=3, layout=None):
    from policies.arch import ActorSpec
    from policies.networks import make_actor

    spec = ActorSpec.build("qmlp", obs, act, 16, kappa=1.0, algo="td3")
    actor = make_actor(spec, np.full(act, -1.0), np.full(act, 1.0), seed=0)
    save_policy(path, PolicyCard(env_id, spec, [-1.0] * act, [1.0] * act, layout=layout), actor.state_dict())


def test_card_round_trip_and_format_version(tmp_path):
    p = tmp_path / "p.safetensors"
    save_card_file(p, "Ant-v5", 27, 8, layout=card_layout(*ANT))
    pol = load_policy(p)
    lay, where = policy_layout(pol.card)
    assert where == "card" and lay == layout_for(*ANT)
    from safetensors import safe_open

    with safe_open(p, "np") as f:
        assert f.metadata()["format_version"] == "2"
    q = tmp_path / "edited.safetensors"  # a layout that does not fit the actor is refused at load
    save_card_file(q, "Hopper-v5", 11, 3, layout=card_layout("Walker2d-v5"))
    with pytest.raises(PolicyFileError, match="layout has 17 observation and 6 action elements, the actor 11 and 3"):
        load_policy(q)


def format_version(path) -> str:
    """A policy file's format version, read from its safetensors header."""
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8:8 + n])["__metadata__"]["format_version"]


def test_old_files_get_the_layout_from_their_env_id(tmp_path):
    old = [p for p in shipped_policies() if format_version(p) == "1"]  # written before layouts
    assert old
    for path in old:
        pol = load_policy(path)
        assert pol.card.layout is None
        lay, where = policy_layout(pol.card)
        assert where == "env id" and lay == layout_for(pol.card.env_id)
        assert (lay.obs_dim, lay.act_dim) == (pol.card.obs_dim, pol.card.act_dim)
    p = tmp_path / "ant-default.safetensors"  # an Ant policy with cfrc_ext: refused, and says why
    save_card_file(p, "Ant-v5", 105, 8)
    with pytest.raises(LayoutRefused, match="include_cfrc_ext_in_observation=False"):
        policy_layout(load_policy(p).card)
    q = tmp_path / "cheetah-with-x.safetensors"  # trained with an option the card does not record
    save_card_file(q, "HalfCheetah-v5", 18, 6)
    with pytest.raises(LayoutError, match="obs_dim 18, act_dim 6 but HalfCheetah-v5 with default options gives 17"):
        policy_layout(load_policy(q).card)


def test_policy_info_shows_the_layout(tmp_path, capsys):
    from qmlp_ros.cli.policy_cmd import run_info

    shipped = next(p for p in shipped_policies() if "Hopper" in str(p))
    run_info(SimpleNamespace(file=str(shipped), json=False, layout=True))
    out = capsys.readouterr().out
    assert "layout: 11 obs from /joint_states, 6 clipped to [-10, 10]; action -> thigh_joint x200" in out
    assert "(from the env id)" in out and "joint_states.velocity[rootx]  clip [-10, 10]" in out
    p = tmp_path / "ant.safetensors"
    save_card_file(p, "Ant-v5", 27, 8, layout=card_layout(*ANT))
    run_info(SimpleNamespace(file=str(p), json=True, layout=False))
    d = json.loads(capsys.readouterr().out)
    assert d["layout_source"] == "card" and d["layout"]["observation"][13]["source"] == "odom.twist.linear.x@odom"
    q = tmp_path / "ant-default.safetensors"
    save_card_file(q, "Ant-v5", 105, 8)
    run_info(SimpleNamespace(file=str(q), json=False, layout=False))
    assert "layout: none: Ant-v5's observation needs simulator-only quantities" in capsys.readouterr().out

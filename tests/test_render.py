"""`qmlp bag render` on bags recorded by `qmlp sim` over real DDS: frame counts, frames that move, and a
replayed frame equal to the frame the live env renders at the same step (MuJoCo from /qmlp/sim_state,
BipedalWalker from its recorded actions). Small frames and short episodes keep it fast."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import subprocess
from pathlib import Path

import imageio_ffmpeg
import mujoco
import numpy as np
import pytest
from PIL import Image

from qmlp_ros.bag.reader import iter_messages, message_counts
from qmlp_ros.bag.render import RenderError, Replayer, gl_backend, read_recording, render_bag, select
from qmlp_ros.testing import leased_domain, random_policy
from sim_bridge import topics as T
from sim_bridge.envs import make_env
from sim_bridge.perturb import DynamicsScales, MujocoDynamics
from sim_bridge.ros_process import child_env
from sim_bridge.sim_state import layout_of
from tests.cli_inprocess import qmlp
from tests.ros_helpers import qmlp_cmd, stop_by_pid

pytestmark = [pytest.mark.ros]
STEPS, W, H = 6, 64, 48  # per episode; pixels
SIMS = {"HalfCheetah-v5": (2, ("--gear-scale", "0.7", "1.3")), "BipedalWalker-v3": (1, ("--seed", "5"))}
"""the bags' `qmlp sim` runs: env -> (episodes, more arguments). The cheetah's gear scales are drawn per
episode: the action replay below must apply each episode's draw."""


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    """env -> the bag of its SIMS run. Both run at once, each in a ROS domain of its own (lockstep: what they
    record does not depend on what else runs); one after the other, the module waited for two start-ups."""
    with contextlib.ExitStack() as leases:
        started = {}
        try:
            for env_id, (episodes, extra) in SIMS.items():
                domain = leases.enter_context(leased_domain())
                tmp = tmp_path_factory.mktemp(env_id)
                pol = random_policy(tmp / "p.safetensors", env=env_id, seed=1)
                with open(tmp / "out.log", "wb") as log:
                    p = subprocess.Popen(qmlp_cmd("sim", "--env", env_id, "--policy", str(pol), "--episodes",
                                                  str(episodes), "--max-episode-steps", str(STEPS), "--bag",
                                                  str(tmp / "bag"), "--json", *extra),
                                         stdout=log, stderr=subprocess.STDOUT,
                                         env=child_env(domain, PYTHONUNBUFFERED="1"), cwd=tmp)
                started[env_id] = (p, tmp)
            for p, _ in started.values():
                p.wait(timeout=240)
        finally:
            for p, _ in started.values():  # a run that failed to end: stopped by PID (qmlp sim stops its parts)
                stop_by_pid(p, 30)
    for p, tmp in started.values():
        assert p.returncode == 0, (tmp / "out.log").read_text()
    return {env_id: tmp / "bag" for env_id, (_, tmp) in started.items()}


@pytest.fixture(scope="module", autouse=True)
def headless_gl():
    """MUJOCO_GL chosen as qmlp bag render chooses it (EGL, else OSMesa), for the live envs here too:
    unset, Gymnasium tries GLFW first, which fails without a display."""
    gl_backend()


@pytest.fixture(scope="module")
def cheetah_bag(bags):
    return bags["HalfCheetah-v5"]


@pytest.fixture(scope="module")
def walker_bag(bags):
    return bags["BipedalWalker-v3"]


def _live_frames(env_id: str, rec, episode: int, camera_name: str | None = "track"):
    """The live env, reset with the episode's seed and dynamics draw and stepped with the recorded actions,
    rendered after the reset and after every step: (frames, states)."""
    kwargs = {"width": W, "height": H, "camera_name": camera_name} if camera_name else {}
    env = make_env(env_id, render_mode="rgb_array", **kwargs)
    start = rec.episodes[episode]
    u = env.unwrapped
    if hasattr(u, "data"):
        MujocoDynamics(u.model).apply(DynamicsScales(**start.dynamics))
    env.reset(seed=start.seed)
    actions = [np.asarray(m.msg.effort) for m in iter_messages(rec.bag, topics=[T.STEP])
               if int(m.msg.position[T.STEP_FIELDS.index("episode")]) == episode]
    frames, states = [env.render()], []
    for a in actions:
        env.step(a)
        if hasattr(u, "data"):
            # Gymnasium draws what MjData holds after mj_step: the positions of the last substep's start,
            # one timestep behind qpos. mj_forward brings them to qpos (it changes no state: the steps
            # that follow are the same, checked by the states compared below).
            mujoco.mj_forward(u.model, u.data)
            states.append(np.concatenate(([u.data.time], u.data.qpos, u.data.qvel, u.data.act)))
        frames.append(env.render())
    env.close()
    return frames, states


@pytest.fixture(scope="module")
def cheetah_live(cheetah_bag):
    """_live_frames of the cheetah bag's episodes 0 and 1, made once for the tests that compare with them
    (each episode's env rendered from its recording: ~3 s apiece in software GL)."""
    rec = read_recording(cheetah_bag)
    return {ep: _live_frames("HalfCheetah-v5", rec, ep) for ep in (0, 1)}


# --- what the bridge recorded ----------------------------------------------------------------------
def test_bag_holds_the_state_of_every_step_and_reset(cheetah_bag):
    counts = message_counts(cheetah_bag)
    assert counts[T.SIM_STATE] == counts[T.OBSERVATION] == 2 * (STEPS + 1)
    msgs = list(iter_messages(cheetah_bag, topics=[T.SIM_STATE, T.STEP, T.EPISODE]))
    states = [m for m in msgs if m.topic == T.SIM_STATE]
    assert tuple(states[0].msg.name) == layout_of(make_env("HalfCheetah-v5").unwrapped.model).names
    stamps = {m.topic: set() for m in msgs}
    for m in msgs:
        if m.topic != T.EPISODE:
            stamps[m.topic].add(T.stamp_to_ns(m.msg.header.stamp))
    starts = {round(json.loads(m.msg.data)["stamp"] * 1e9) for m in msgs if m.topic == T.EPISODE
              and json.loads(m.msg.data)["event"] == "start"}
    assert stamps[T.SIM_STATE] == stamps[T.STEP] | starts  # one state per step and one per reset, same stamps
    assert states[0].msg.position[0] == 0.0  # MuJoCo time at the reset


def test_recorded_states_are_the_live_envs(cheetah_bag, cheetah_live):
    rec = read_recording(cheetah_bag)
    for ep in (0, 1):
        _, live = cheetah_live[ep]
        recorded = [f.state for f in rec.frames if f.episode == ep and f.step > 0]
        assert len(recorded) == len(live) == STEPS
        for a, b in zip(recorded, live, strict=True):
            np.testing.assert_array_equal(a, b)  # bit for bit


# --- frames -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("source", ["state", "actions"])
def test_replayed_frames_equal_the_live_envs(cheetah_bag, cheetah_live, source):
    rec = read_recording(cheetah_bag, source=source)
    assert rec.episodes[0].dynamics != rec.episodes[1].dynamics  # each episode its own gear draw
    with Replayer(rec, W, H) as rp:
        replayed = {(f.episode, f.step): img for f, img in rp.frames(rec.frames)}
        assert rp.diverged is None
    for ep in (0, 1):
        live, _ = cheetah_live[ep]  # from the bag's own (state) reading: the same seed and draw for either source
        for k, img in enumerate(live):
            np.testing.assert_array_equal(replayed[(ep, k)], img, err_msg=f"episode {ep} step {k}")
    # the robot moves: the last frame of an episode is not its first
    assert np.abs(replayed[(0, STEPS)].astype(int) - replayed[(0, 0)]).mean() > 1.0


def test_mp4_has_one_frame_per_state_at_real_time(cheetah_bag, tmp_path):
    out = tmp_path / "run.mp4"
    rc, stdout, stderr = qmlp("bag", "render", str(cheetah_bag), "--out", str(out), "--width", str(W), "--height",
                              str(H), "--fast", "--json")
    assert rc == 0, stdout + stderr
    res = json.loads(stdout)
    n = 2 * (STEPS + 1)
    assert res["frames"] == n and res["source"] == "state" and res["fps"] == pytest.approx(20.0)  # 1 / 0.05 s
    assert imageio_ffmpeg.count_frames_and_secs(str(out)) == (n, pytest.approx(n / 20.0))
    gen = imageio_ffmpeg.read_frames(str(out))
    meta = next(gen)
    assert tuple(meta["size"]) == (W, H)
    frames = [np.frombuffer(b, np.uint8).reshape(H, W, 3).astype(int) for b in gen]
    assert len(frames) == n
    diffs = [np.abs(a - b).mean() for a, b in zip(frames, frames[1:], strict=False)]
    assert min(diffs) > 0.1 and max(diffs) > 1.0  # every frame differs from the one before, some by a lot


def test_gif_stride_episode_and_speed(cheetah_bag, tmp_path):
    res = render_bag(cheetah_bag, tmp_path / "ep1.gif", episode=1, stride=3, speed=2.0, width=W, height=H,
                     fast=True, progress=False)
    n = math.ceil((STEPS + 1) / 3)
    assert res.frames == n and res.fps == pytest.approx(2.0 / (0.05 * 3))
    with Image.open(tmp_path / "ep1.gif") as im:
        assert (im.n_frames, im.size) == (n, (W, H))
        assert im.info["duration"] == pytest.approx(1000 / res.fps, abs=10)  # GIF delays are in 10 ms


def test_png_is_one_frame_and_choices_are_checked(cheetah_bag, tmp_path):
    res = render_bag(cheetah_bag, tmp_path / "f.png", episode=0, at=STEPS, width=W, height=H, fast=True)
    with Image.open(tmp_path / "f.png") as im:
        assert res.frames == 1 and im.size == (W, H)
    rec = read_recording(cheetah_bag)
    assert [f.step for f in select(rec.frames, episode=1, at=3)] == [3]
    with pytest.raises(RenderError, match=r"episode 7 is not in the bag; it holds episodes \[0, 1\]"):
        select(rec.frames, episode=7)
    with pytest.raises(RenderError, match="a .png holds one frame and 14 are chosen"):
        render_bag(cheetah_bag, tmp_path / "g.png", width=W, height=H)
    with pytest.raises(RenderError, match="even width and height"):
        render_bag(cheetah_bag, tmp_path / "odd.mp4", width=W + 1, height=H)
    with pytest.raises(RenderError, match="cameras are track"):
        render_bag(cheetah_bag, tmp_path / "c.mp4", width=W, height=H, camera="nope")
    assert not (tmp_path / "c.mp4").exists()


def test_floor_edge_is_reported_and_can_be_drawn_further(cheetah_bag):
    rec = read_recording(cheetah_bag)
    start, far = rec.frames[0], dataclasses.replace(rec.frames[1], state=rec.frames[1].state.copy())
    far.state[1] = 50.0  # qpos/rootx: past the 40 m that Gymnasium's HalfCheetah floor is drawn
    with Replayer(rec, W, H) as rp:
        assert [half for _, half in rp.floors] == [40.0]
        rp.advance(start)
        assert rp.off_floor is None
        rp.advance(far)
        assert rp.off_floor == (far.episode, far.step)
        edge = rp.image()
    with Replayer(rec, W, H, floor=1000.0) as rp:
        assert [half for _, half in rp.floors] == [1000.0]
        rp.advance(start)
        rp.advance(far)
        assert rp.off_floor is None
        extended = rp.image()
    assert np.abs(edge[H // 2:].astype(int) - extended[H // 2:]).mean() > 10  # the floor under the robot now


def test_overlay_shows_the_flags_of_the_step():
    from qmlp_ros.bag.render import Frame, overlay

    img = np.full((H * 3, W * 3, 3), 128, np.uint8)
    plain = overlay(img, Frame(0, 0, 5, 1.0, 3.0, 0), "HalfCheetah-v5", 0.05)
    flagged = overlay(img, Frame(0, 0, 5, 1.0, 3.0, T.FLAG_WATCHDOG | T.FLAG_CLIPPED), "HalfCheetah-v5", 0.05)
    red = (flagged[..., 0] > 200) & (flagged[..., 1] < 120)
    assert red.sum() > 20 and ((plain[..., 0] > 200) & (plain[..., 1] < 120)).sum() == 0
    assert not np.array_equal(plain, img)


# --- Box2D: replayed from the recorded actions -----------------------------------------------------
def test_bipedal_walker_replays_from_its_actions(walker_bag, tmp_path):
    rec = read_recording(walker_bag)
    assert rec.source == "actions" and T.SIM_STATE not in message_counts(walker_bag)
    assert rec.episodes[0].seed == 5
    with Replayer(rec, 120, 80) as rp:
        replayed = [img for _, img in rp.frames(rec.frames)]
        assert rp.diverged is None  # every replayed reward is the recorded one
    live, _ = _live_frames("BipedalWalker-v3", rec, 0, camera_name=None)
    assert len(replayed) == len(live) == STEPS + 1
    for k, (a, b) in enumerate(zip(replayed, live, strict=True)):
        expect = np.asarray(Image.fromarray(b).resize((120, 80), Image.Resampling.BILINEAR))
        np.testing.assert_array_equal(a, expect, err_msg=f"step {k}")
    res = render_bag(walker_bag, tmp_path / "w.mp4", width=120, height=80)
    assert res.frames == STEPS + 1 and res.fps == pytest.approx(50.0) and res.gl == "pygame"


# --- headless OpenGL ---------------------------------------------------------------------------------
def test_no_gl_backend_says_what_to_install(monkeypatch):
    from qmlp_ros.bag import render

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render, "_probe", lambda backend: f"cannot open {backend}")
    with pytest.raises(RenderError) as e:
        render.gl_backend()
    msg = str(e.value)
    assert "egl: cannot open egl; osmesa: cannot open osmesa" in msg
    assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri" in msg and "apt-get install libosmesa6" in msg


def test_a_backend_that_fails_at_the_first_frame_names_its_package(cheetah_bag, tmp_path):
    from qmlp_ros.bag.render import _probe

    if not _probe("osmesa"):
        pytest.skip("OSMesa works on this machine: nothing fails")
    r = subprocess.run(qmlp_cmd("bag", "render", str(cheetah_bag), "--out", str(tmp_path / "x.mp4"), "--width",
                                str(W), "--height", str(H)), capture_output=True, text=True, timeout=120,
                       env=child_env(None, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa"))
    assert r.returncode != 0
    assert "MuJoCo could not render with MUJOCO_GL=osmesa" in r.stderr and "libosmesa6" in r.stderr, r.stderr
    assert not (tmp_path / "x.mp4").exists()

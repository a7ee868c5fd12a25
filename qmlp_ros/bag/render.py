"""`qmlp bag render`: a video (MP4 or GIF) or one frame (PNG) of a recorded run, rebuilt from its bag.

    rec = read_recording("bags/run1")                 # env, episodes, one Frame per recorded state
    with Replayer(rec, width=480, height=320) as rp:  # the env, rebuilt, rendering offscreen
        for f, image in rp.frames(rec.frames): ...    # image: (height, width, 3) uint8, no overlay
    render_bag("bags/run1", "run.mp4")                # all of it: select, replay, overlay, encode

## What is replayed
| env                         | source    | each frame                                                         |
|-----------------------------|-----------|--------------------------------------------------------------------|
| MuJoCo, bag has /qmlp/sim_state | `state`   | the recorded state (time, qpos, qvel, act) set into the model and mj_forward (sim_bridge.sim_state.set_state): exactly the simulator's positions at that step |
| Box2D (BipedalWalker), or a MuJoCo bag without /qmlp/sim_state | `actions` | the env reset with the episode's seed (its `/qmlp/episode` start event), then stepped with each step's applied action (`/qmlp/step` effort: what the simulator received, after clipping, latency and action noise) |

An action replay is checked as it goes: each replayed reward is compared with the recorded
one, and the first step where they differ by more than `REWARD_TOL` is reported (frames after
it are not the run's). Box2D is deterministic for the same seed and actions, and every
BipedalWalker, the bridge's and the replayer's, resets in a new Box2D world
(sim_bridge.box2d_world), so a BipedalWalker bag replays exactly, any episode on its own
(tests/test_render.py checks it).

Dynamics perturbations (`mass_scale`, `friction_scale`, `gear_scale`) scale the model per
episode; the episode's draw (its start event's `dynamics`) is applied to the model before its
frames, as the bridge did (sim_bridge.perturb.MujocoDynamics). For a state replay this changes
nothing that is drawn (masses, frictions and gears move no geometry and change no colour: the
positions come from the recorded state); an action replay needs it to reproduce the run.

The floor: a MuJoCo plane is infinite to the physics but drawn only `size` metres each way
(Gymnasium's HalfCheetah, Walker2d, Hopper: 40 m, which a trained HalfCheetah passes after
about 6 s); past it the robot runs over the grey background. The render says where that first
happens; `floor` (--floor M) draws every finite plane M metres each way, its checker squares
the same size (the frames then differ slightly from the live env's, lit over a larger plane).

## The picture
Rendered by the env's own `rgb_array` path (Gymnasium's MujocoRenderer, or Box2D's pygame
surface, resized to --width x --height), so a replayed frame is the frame the live env renders
at that step. One difference, on purpose: right after `env.step`, MjData's body positions are
those MuJoCo computed at the start of the step's last substep (mj_step integrates qpos after
computing them), one physics timestep behind qpos; the replay draws the bodies where the
step's qpos puts them (mj_forward, which changes no state). The live env's frame after an
mj_forward is the replayed frame, pixel for pixel (tests/test_render.py). MuJoCo's camera: `track` (the model's camera that follows the body; every paper
env has one) unless --camera names another (a model camera name or id, or `free` for
Gymnasium's default free camera, which stays where the first frame put it). The overlay (top
left): env, episode, step, return so far, time in the episode, and the step's flags from
/qmlp/step (LATE, WATCHDOG, CLIPPED, DROPPED, in red).

Frame rate: the env's real time (1 / dt) times --speed, divided by --stride (every N-th frame
is rendered, so the video still runs at --speed). A state is recorded after every reset and
every step, so an episode of n steps gives n + 1 frames before --stride.

## Headless rendering
MuJoCo renders offscreen through OpenGL: MUJOCO_GL as the user set it, else EGL (Mesa's
software renderer is enough), else OSMesa; if neither works the error says what to install
(`gl_backend`). In software rendering most of a frame's time is the shadow map (4096 x 4096
in Gymnasium's models, whatever the frame size) and the floor's reflection: `fast` (--fast)
turns both off in the replay's model, measured 12 ms instead of 210 ms a frame at 240x160
(HalfCheetah, 2 busy cores); the bodies, floor and camera are unchanged. Encoding goes through the ffmpeg
binary of the imageio-ffmpeg wheel: no system ffmpeg is needed.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge import topics as T

from .reader import BagError, iter_messages, read_run_metadata

REWARD_TOL = 1e-9
"""an action replay's reward may differ from the recorded one by this much (relative, plus absolute)"""
FORMATS = (".mp4", ".gif", ".png")
GL_BACKENDS = ("egl", "osmesa")
GL_INSTALL = {
    "egl": "EGL with Mesa: `apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri` (Debian/Ubuntu)",
    "osmesa": "OSMesa: `apt-get install libosmesa6` (Debian/Ubuntu)",
}
FLAG_NAMES = ((T.FLAG_LATE, "LATE"), (T.FLAG_WATCHDOG, "WATCHDOG"), (T.FLAG_CLIPPED, "CLIPPED"),
              (T.FLAG_DROPPED, "DROPPED"))


class RenderError(BagError):
    """A bag that cannot be rendered, or rendering that cannot work here: the message says what to do."""


# --- what the bag holds ----------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeStart:
    episode: int
    seed: int
    stamp_ns: int
    dynamics: dict[str, float]


@dataclass(frozen=True)
class Frame:
    """One recorded moment: right after a reset (step 0) or after a step."""

    stamp_ns: int
    episode: int
    step: int
    """index within the episode, from 1; 0 for the state right after the reset"""
    reward: float
    """this step's recorded reward (0 at the reset)"""
    return_so_far: float
    flags: int
    """topics.FLAG_* of this step (0 at the reset)"""
    state: np.ndarray | None = None
    """the recorded /qmlp/sim_state values (source `state`)"""
    action: np.ndarray | None = None
    """the applied action of this step (source `actions`; None at the reset)"""


@dataclass
class Recording:
    bag: Path
    env: str
    source: str
    """`state` or `actions` (module docstring)"""
    frames: list[Frame]
    episodes: dict[int, EpisodeStart]
    state_names: tuple[str, ...] = ()
    run: dict[str, Any] = field(default_factory=dict)
    """the bag's qmlp_run metadata"""


def flag_names(flags: int) -> list[str]:
    return [name for bit, name in FLAG_NAMES if int(flags) & bit]


def read_recording(bag: Path | str, env: str | None = None, source: str = "auto") -> Recording:
    """The frames of a bag: its states (or its actions, source `actions`), steps and episode starts.

    `env` overrides the bag's run metadata; `source`: `auto` (state where the bag has
    /qmlp/sim_state, else actions), `state` or `actions`.
    """
    import json

    if source not in ("auto", "state", "actions"):
        raise RenderError(f"source must be auto, state or actions, got {source!r}")
    run = read_run_metadata(bag)
    env_id = env or run.get("env")
    if not env_id:
        raise RenderError(f"{bag}: the run metadata names no env (a bag not recorded by qmlp sim?); give --env")
    starts: dict[int, EpisodeStart] = {}
    steps: list[tuple[int, list[float], list[float]]] = []
    states: dict[int, np.ndarray] = {}
    names: tuple[str, ...] = ()
    for m in iter_messages(bag, topics=[T.STEP, T.EPISODE, T.SIM_STATE]):
        if m.topic == T.EPISODE:
            try:
                e = json.loads(m.msg.data)
            except ValueError:
                continue
            if isinstance(e, dict) and e.get("event") == "start" and "episode" in e:
                starts[int(e["episode"])] = EpisodeStart(int(e["episode"]), int(e.get("seed", 0)),
                                                         int(round(float(e.get("stamp", 0.0)) * 1e9)),
                                                         dict(e.get("dynamics") or {}))
        elif m.topic == T.STEP:
            steps.append((T.stamp_to_ns(m.msg.header.stamp), list(m.msg.position), list(m.msg.effort)))
        else:
            if not names:
                names = tuple(m.msg.name)
            states[T.stamp_to_ns(m.msg.header.stamp)] = np.asarray(m.msg.position, dtype=np.float64)
    if source == "auto":
        source = "state" if states else "actions"
    if source == "state" and not states:
        raise RenderError(f"{bag}: no {T.SIM_STATE} messages (recorded before the bridge published it, or a "
                          f"Box2D env); render it with --source actions (replays the recorded actions)")
    if not steps and not states:
        raise RenderError(f"{bag}: neither {T.STEP} nor {T.SIM_STATE} messages: nothing to render")

    field_index = {k: i for i, k in enumerate(T.STEP_FIELDS)}

    def value(pos: list[float], key: str) -> float:
        i = field_index[key]
        return pos[i] if i < len(pos) else math.nan

    by_stamp = {ns: (pos, eff) for ns, pos, eff in steps}
    frames: list[Frame] = []
    returns: dict[int, float] = {}
    if source == "state":
        start_at = {s.stamp_ns: s for s in starts.values()}
        episode = -1
        for ns in sorted(states):
            if ns in start_at:
                episode = start_at[ns].episode
                returns[episode] = 0.0
                frames.append(Frame(ns, episode, 0, 0.0, 0.0, 0, state=states[ns]))
                continue
            if ns in by_stamp:
                pos, _ = by_stamp[ns]
                episode = int(value(pos, "episode"))
                r = float(value(pos, "reward"))
                returns[episode] = returns.get(episode, 0.0) + r
                frames.append(Frame(ns, episode, int(value(pos, "step")), r, returns[episode],
                                    int(value(pos, "flags")), state=states[ns]))
            else:  # a state whose step message is not in the bag (recording started late): drawn, unlabelled
                frames.append(Frame(ns, episode, -1, 0.0, returns.get(episode, 0.0), 0, state=states[ns]))
    else:
        per_episode: dict[int, list[tuple[int, int, list[float], list[float]]]] = {}
        for ns, pos, eff in steps:
            per_episode.setdefault(int(value(pos, "episode")), []).append((int(value(pos, "step")), ns, pos, eff))
        for ep in sorted(per_episode):
            if ep not in starts:
                raise RenderError(f"{bag}: no {T.EPISODE} start event for episode {ep}: its seed is unknown, so "
                                  f"its actions cannot be replayed")
            s = starts[ep]
            frames.append(Frame(s.stamp_ns, ep, 0, 0.0, 0.0, 0))
            ret = 0.0
            for k, ns, pos, eff in sorted(per_episode[ep]):
                r = float(value(pos, "reward"))
                ret += r
                frames.append(Frame(ns, ep, k, r, ret, int(value(pos, "flags")),
                                    action=np.asarray(eff, dtype=np.float64)))
    return Recording(Path(bag), str(env_id), source, frames, starts, names, run)


def select(frames: list[Frame], episode: int | None = None, at: int | None = None, stride: int = 1) -> list[Frame]:
    """The frames to draw: those of `episode` (all if None), only step `at` of each (if given), every `stride`-th."""
    if stride < 1:
        raise RenderError(f"--stride must be >= 1, got {stride}")
    out = [f for f in frames if episode is None or f.episode == episode]
    if episode is not None and not out:
        have = sorted({f.episode for f in frames})
        raise RenderError(f"episode {episode} is not in the bag; it holds episodes {have}")
    if at is not None:
        out = [f for f in out if f.step == at]
        if not out:
            raise RenderError(f"no frame of step {at} in the chosen episode(s) (step 0 is the reset)")
    return out[::stride]


# --- OpenGL for MuJoCo, headless ---------------------------------------------------------------
def _probe(backend: str) -> str:
    """'' if MuJoCo can open an offscreen `backend` context here, else why not (tried in a child process:
    PyOpenGL binds one platform per process, so a failed try would spoil the next)."""
    code = (f"from mujoco.{backend} import GLContext\n"
            "c = GLContext(16, 16)\nc.make_current()\nc.free()\n")
    env = os.environ | {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    except (OSError, subprocess.SubprocessError) as e:
        return str(e)
    if r.returncode == 0:
        return ""
    lines = [ln for ln in (r.stderr or r.stdout).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit status {r.returncode}"


def gl_backend() -> str:
    """The OpenGL backend MuJoCo renders with, set in MUJOCO_GL (and PYOPENGL_PLATFORM) for this process.

    MUJOCO_GL as the user set it; else the first of EGL and OSMesa that opens a context here.
    Raises RenderError naming what to install when none does.
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen  # the user's choice; a failure to open it is reported when the first frame is rendered
    errors = {}
    for b in GL_BACKENDS:
        err = _probe(b)
        if not err:
            os.environ["MUJOCO_GL"] = b
            os.environ.setdefault("PYOPENGL_PLATFORM", b)
            return b
        errors[b] = err
    tried = "; ".join(f"{b}: {e}" for b, e in errors.items())
    raise RenderError("MuJoCo cannot render offscreen here (tried " + tried + "). Install one of: "
                      + "; or ".join(GL_INSTALL.values()) + ". Then run again (or set MUJOCO_GL to a backend "
                      "that works: egl, osmesa, glfw with a display).")


# --- replaying ---------------------------------------------------------------------------------
class Replayer:
    """The bag's env, rebuilt with an rgb_array renderer, driven through the recorded frames."""

    def __init__(self, rec: Recording, width: int = 480, height: int = 320, camera: str | None = "track",
                 fast: bool = False, floor: float = 0.0) -> None:
        from sim_bridge.envs import EnvError, make_env
        from sim_bridge.perturb import MujocoDynamics, mujoco_model

        if width < 16 or height < 16:
            raise RenderError(f"--width and --height must be >= 16 pixels, got {width}x{height}")
        self.rec, self.width, self.height = rec, int(width), int(height)
        try:
            probe = make_env(rec.env)
        except EnvError as e:
            raise RenderError(str(e)) from None
        self.is_mujoco = mujoco_model(probe) is not None
        self.dt = float(getattr(probe.unwrapped, "dt", 0.0) or 1.0 / probe.unwrapped.metadata.get("render_fps", 50))
        kwargs: dict[str, Any] = {"render_mode": "rgb_array"}
        self.camera = "-"
        if self.is_mujoco:
            self.backend = gl_backend()
            kwargs |= {"width": self.width, "height": self.height}
            kwargs |= self._camera_kwargs(mujoco_model(probe), camera)
        else:
            self.backend = "pygame"
            if rec.source == "state":
                raise RenderError(f"{rec.env} is not a MuJoCo env: its bag is replayed from its actions "
                                  f"(--source actions)")
        probe.close()
        self.env = make_env(rec.env, **kwargs)
        model = mujoco_model(self.env)
        self.model = model
        self.data = self.env.unwrapped.data if model is not None else None
        self.dynamics = MujocoDynamics(model) if model is not None else None
        if fast and model is not None:  # before the first frame makes the render context
            model.vis.quality.shadowsize = 0  # no shadow map: most of a software-rendered frame's time
            model.mat_reflectance[:] = 0.0  # no mirrored floor: a second pass of the scene
        self.floors = self._floors(model, floor) if model is not None else []
        self.off_floor: tuple[int, int] | None = None
        """(episode, step) of the first frame where a body is past the drawn floor's edge"""
        self.episode: int | None = None
        self.diverged: tuple[int, int, float, float] | None = None
        """action replay: (episode, step, recorded reward, replayed reward) of the first difference"""
        self.rendered = 0
        self.render_s = 0.0

    def _camera_kwargs(self, model, camera: str | None) -> dict[str, Any]:
        import mujoco

        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) or str(i) for i in range(model.ncam)]
        if camera is None or camera == "free":
            self.camera = "free"
            return {}
        if camera.isdigit():
            if int(camera) >= model.ncam:
                raise RenderError(f"--camera {camera}: {self.rec.env} has {model.ncam} cameras: "
                                  f"{', '.join(names) or 'none'} (or free)")
            self.camera = camera
            return {"camera_id": int(camera)}
        if camera not in names:
            if camera == "track":  # the default, where a model has no such camera
                self.camera = "free"
                return {}
            raise RenderError(f"--camera {camera!r}: {self.rec.env}'s cameras are {', '.join(names) or 'none'} "
                              f"(a name or an id), or free")
        self.camera = camera
        return {"camera_name": camera}

    @staticmethod
    def _floors(model, floor: float) -> list[tuple[int, float]]:
        """(geom id, drawn half-extent) of each finite plane; with `floor` > 0, each is drawn that far
        (its texture repeated as often per metre as before, so the squares keep their size)."""
        import mujoco

        out = []
        for g in range(model.ngeom):
            if int(model.geom_type[g]) != mujoco.mjtGeom.mjGEOM_PLANE or model.geom_size[g, 0] <= 0:
                continue  # size 0: MuJoCo draws the plane without end
            half = float(min(model.geom_size[g, 0], model.geom_size[g, 1]))
            if floor > half:
                k = floor / half
                model.geom_size[g, :2] *= k
                mat = int(model.geom_matid[g])
                if mat >= 0 and not model.mat_texuniform[mat]:
                    model.mat_texrepeat[mat] *= k
                half = floor
            out.append((g, half))
        return out

    def _check_floor(self, f: Frame) -> None:
        if self.off_floor is not None or not self.floors:
            return
        d = self.data
        assert d is not None  # floors are found in MuJoCo models only
        bodies = d.xpos[1:, :2]  # body 0 is the world
        for g, half in self.floors:
            if np.abs(bodies - d.geom_xpos[g, :2]).max() > half:
                self.off_floor = (f.episode, f.step)
                return

    def __enter__(self) -> Replayer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.env.close()

    # --- one frame -------------------------------------------------------------------------------
    def _begin_episode(self, ep: int) -> None:
        from sim_bridge.perturb import DynamicsScales

        start = self.rec.episodes.get(ep)
        if self.dynamics is not None:
            d = (start.dynamics if start else {}) or {}
            self.dynamics.apply(DynamicsScales(**{k: float(v) for k, v in d.items()
                                                  if k in ("mass_scale", "friction_scale", "gear_scale")}))
        # reset with the episode's seed: an action replay starts from it; a state replay overwrites the
        # state, but the env must have been reset before it renders (Gymnasium's order enforcing)
        self.env.reset(seed=start.seed if start else None)
        self.episode = ep

    def advance(self, f: Frame) -> None:
        """Bring the simulator to frame `f` (the next one in bag order)."""
        from sim_bridge.sim_state import StateError, set_state

        if f.episode != self.episode or (self.rec.source == "actions" and f.step == 0):
            self._begin_episode(f.episode)
        if self.rec.source == "state":
            try:
                set_state(self.model, self.data, f.state, self.rec.state_names)
            except StateError as e:
                raise RenderError(f"{self.rec.bag}: {e}") from None
        elif f.action is not None:
            _, r, *_ = self.env.step(f.action)
            if self.diverged is None and abs(float(r) - f.reward) > REWARD_TOL * (1.0 + abs(f.reward)):
                self.diverged = (f.episode, f.step, f.reward, float(r))
            if self.model is not None:  # positions up to qpos, as a state replay draws them (changes no state)
                import mujoco

                mujoco.mj_forward(self.model, self.data)
        if self.model is not None:
            self._check_floor(f)

    def image(self) -> np.ndarray:
        """The current state rendered: (height, width, 3) uint8."""
        import gymnasium

        t0 = time.perf_counter()
        try:
            img = self.env.render()
        except gymnasium.error.Error:
            raise
        except Exception as e:
            # the first frame opens the OpenGL context: its failures come as many types (ImportError,
            # RuntimeError, PyOpenGL's errors), each gets the install hint; later errors are not GL's
            if not self.is_mujoco or self.rendered:
                raise
            raise RenderError(f"MuJoCo could not render with MUJOCO_GL={self.backend}: {type(e).__name__}: {e}. "
                              f"Install {GL_INSTALL.get(self.backend, 'an OpenGL backend')}, or unset MUJOCO_GL to "
                              f"let qmlp try EGL and OSMesa") from None
        img = np.asarray(img, dtype=np.uint8)
        if img.shape[:2] != (self.height, self.width):  # Box2D draws at its own size
            from PIL import Image

            img = np.asarray(Image.fromarray(img).resize((self.width, self.height), Image.Resampling.BILINEAR))
        self.render_s += time.perf_counter() - t0
        self.rendered += 1
        return img

    def frames(self, all_frames: list[Frame], chosen: list[Frame] | None = None) -> Iterator[tuple[Frame, np.ndarray]]:
        """(frame, image) for each of `chosen` (default: all), replaying every frame of `all_frames` on the way.

        A state replay jumps straight to each chosen frame; an action replay must step through
        every frame of an episode up to the chosen ones.
        """
        chosen = all_frames if chosen is None else chosen
        want = {id(f) for f in chosen}
        if self.rec.source == "state":
            for f in chosen:
                self.advance(f)
                yield f, self.image()
            return
        last = max((i for i, f in enumerate(all_frames) if id(f) in want), default=-1)
        episodes = {f.episode for f in chosen}
        for f in all_frames[:last + 1]:
            if f.episode not in episodes:
                continue
            self.advance(f)
            if id(f) in want:
                yield f, self.image()


# --- overlay -------------------------------------------------------------------------------------
def overlay(img: np.ndarray, f: Frame, env: str, dt: float) -> np.ndarray:
    """A copy of `img` with the frame's step, episode, return, time and flags drawn top left."""
    from PIL import Image, ImageDraw, ImageFont

    h = img.shape[0]
    size = max(9, h // 22)
    font = ImageFont.load_default(size=size)
    im = Image.fromarray(img).convert("RGBA")
    layer = Image.new("RGBA", im.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    step = f"step {f.step}" if f.step >= 0 else "step ?"
    lines = [(f"{env}  episode {f.episode}  {step}", (255, 255, 255)),
             (f"return {f.return_so_far:.1f}  t {max(f.step, 0) * dt:.2f} s", (255, 255, 255))]
    names = flag_names(f.flags)
    lines.append((" ".join(names) if names else "flags: none", (255, 70, 70) if names else (170, 170, 170)))
    pad, gap = max(2, size // 3), max(1, size // 5)
    widths = [draw.textlength(text, font=font) for text, _ in lines]
    box_h = pad * 2 + len(lines) * size + (len(lines) - 1) * gap
    draw.rectangle((0, 0, int(max(widths)) + 2 * pad, box_h), fill=(0, 0, 0, 150))
    for i, (text, color) in enumerate(lines):
        draw.text((pad, pad + i * (size + gap)), text, font=font, fill=(*color, 255))
    return np.asarray(Image.alpha_composite(im, layer).convert("RGB"))


# --- encoding ------------------------------------------------------------------------------------
class VideoWriter:
    """MP4 (H.264) or GIF through imageio-ffmpeg's own ffmpeg; `write(image)` per frame, `close()` at the end."""

    def __init__(self, path: Path, fps: float, width: int, height: int) -> None:
        import imageio_ffmpeg

        self.path, self.count = Path(path), 0
        self.check(self.path, width, height)
        if self.path.suffix.lower() == ".mp4":
            opts: dict[str, Any] = {"codec": "libx264", "pix_fmt_out": "yuv420p", "quality": 8,
                                    "output_params": ["-movflags", "+faststart"]}
        else:
            # one palette for the whole clip (palettegen), so colours do not flicker between frames
            opts = {"codec": "gif", "pix_fmt_out": "pal8", "quality": None,
                    "output_params": ["-filter_complex", "split[a][b];[a]palettegen=stats_mode=full[p];"
                                      "[b][p]paletteuse=dither=bayer", "-loop", "0"]}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._gen = imageio_ffmpeg.write_frames(str(self.path), (width, height), fps=fps, macro_block_size=1,
                                                ffmpeg_log_level="error", **opts)
        self._gen.send(None)

    @staticmethod
    def check(path: Path, width: int, height: int) -> None:
        """Raise RenderError for a file this writer cannot make (before any frame is rendered)."""
        suffix = Path(path).suffix.lower()
        if suffix not in (".mp4", ".gif"):
            raise RenderError(f"--out must end with .mp4 or .gif for a video, got {Path(path).name}")
        if suffix == ".mp4" and (width % 2 or height % 2):
            raise RenderError(f"an MP4 (H.264, yuv420p) needs an even width and height, got {width}x{height}")

    def write(self, img: np.ndarray) -> None:
        self._gen.send(np.ascontiguousarray(img, dtype=np.uint8))
        self.count += 1

    def close(self) -> None:
        self._gen.close()


@dataclass
class RenderResult:
    out: Path
    env: str
    source: str
    frames: int
    fps: float
    width: int
    height: int
    camera: str
    gl: str
    render_s: float
    total_s: float
    diverged: tuple[int, int, float, float] | None
    off_floor: tuple[int, int] | None = None
    """(episode, step) where the robot first left the drawn floor (see --floor)"""

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.total_s if self.total_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("env", "source", "frames", "fps", "width", "height", "camera", "gl",
                                           "render_s", "total_s")}
        d["out"] = str(self.out)
        d["duration_s"] = self.frames / self.fps if self.fps else 0.0
        d["frames_per_s"] = self.frames_per_s
        d["off_floor"] = None if self.off_floor is None else dict(zip(("episode", "step"), self.off_floor,
                                                                         strict=True))
        d["diverged"] = (None if self.diverged is None else
                         dict(zip(("episode", "step", "recorded_reward", "replayed_reward"), self.diverged,
                                  strict=True)))
        return d


def render_bag(bag: Path | str, out: Path | str, *, speed: float = 1.0, stride: int = 1, episode: int | None = None,
               at: int | None = None, width: int = 480, height: int = 320, camera: str | None = "track",
               env: str | None = None, source: str = "auto", overlay_text: bool = True, fast: bool = False,
               floor: float = 0.0, progress: bool | None = None) -> RenderResult:
    """Render a bag to `out` (.mp4, .gif, or .png for one frame); `progress` None: a bar when stderr is a terminal."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise RenderError(f"--out must end with {', '.join(FORMATS)}, got {out.name}")
    if not (speed > 0 and math.isfinite(speed)):
        raise RenderError(f"--speed must be > 0, got {speed}")
    rec = read_recording(bag, env=env, source=source)
    chosen = select(rec.frames, episode, at, stride)
    if out.suffix.lower() == ".png" and len(chosen) != 1:
        raise RenderError(f"a .png holds one frame and {len(chosen)} are chosen: pick one with --episode K --at STEP")
    if not (floor >= 0 and math.isfinite(floor)):
        raise RenderError(f"--floor must be >= 0 metres, got {floor}")
    with Replayer(rec, width, height, camera, fast, floor) as rp:
        fps = speed / (rp.dt * stride)
        is_png = out.suffix.lower() == ".png"
        if not is_png:
            VideoWriter.check(out, width, height)
        writer: VideoWriter | None = None  # opened at the first frame: a failure before leaves no file
        bar = tqdm(total=len(chosen), unit="frame", desc=f"render {out.name}", file=sys.stderr,
                   disable=(not sys.stderr.isatty()) if progress is None else not progress)
        ok = False
        try:
            for f, img in rp.frames(rec.frames, chosen):
                if overlay_text:
                    img = overlay(img, f, rec.env, rp.dt)
                if is_png:
                    from PIL import Image

                    out.parent.mkdir(parents=True, exist_ok=True)
                    Image.fromarray(img).save(out)
                else:
                    writer = writer or VideoWriter(out, fps, width, height)
                    writer.write(img)
                bar.update(1)
            ok = True
        finally:
            bar.close()
            if writer is not None:
                writer.close()
            if not ok:
                out.unlink(missing_ok=True)  # no half-written video left behind
        return RenderResult(out, rec.env, rec.source, len(chosen), fps, width, height, rp.camera, rp.backend,
                            rp.render_s, time.perf_counter() - t0, rp.diverged, rp.off_floor)

"""Making Gymnasium envs, with errors that say what to do."""

from __future__ import annotations

import contextlib
import difflib
import functools
import json
import sys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .perturb import mujoco_model

PAPER_ENVS = ("Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "Walker2d-v5", "BipedalWalker-v3")


class EnvError(ValueError):
    """An env id that cannot be used here; the message says why and what to try."""


@dataclass(frozen=True)
class EnvInfo:
    env_id: str
    obs_dim: int
    act_dim: int
    action_low: list[float]
    action_high: list[float]
    dt: float | None
    """seconds of simulated time per env step (MuJoCo: frame_skip * timestep), if known"""
    max_episode_steps: int | None
    mujoco: bool = False
    """a MuJoCo env (dynamics perturbations apply)"""


@contextlib.contextmanager
def _mujoco_warnings_without_settotalmass():
    """MuJoCo >= 4 warns that the `settotalmass` compiler attribute of Gymnasium's own model files
    (HalfCheetah, Hopper, Walker2d, ...) is deprecated, on every env made: nothing a user can act
    on. While the block runs that one warning is dropped; any other MuJoCo warning is printed."""
    try:
        import mujoco
    except ImportError:
        yield
        return
    previous = mujoco.get_mju_user_warning()

    def handler(msg: str) -> None:
        if "settotalmass" not in msg:
            print(f"MuJoCo WARNING: {msg}", file=sys.stderr)

    mujoco.set_mju_user_warning(handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def make_env(env_id: str, **kwargs):
    """gymnasium.make(env_id) for an env with a 1-D Box observation and a bounded Box action."""
    import gymnasium as gym

    with warnings.catch_warnings(), _mujoco_warnings_without_settotalmass():
        warnings.simplefilter("ignore")  # Gymnasium's deprecation notices and similar noise
        try:
            env = gym.make(env_id, **kwargs)
        except gym.error.Error as e:
            ids = list(gym.registry)
            close = difflib.get_close_matches(env_id, ids, n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else f"; the paper's envs are {', '.join(PAPER_ENVS)}"
            raise EnvError(f"cannot make env {env_id!r}: {e}{hint}") from None
    a, o = env.action_space, env.observation_space
    if not isinstance(a, gym.spaces.Box) or len(a.shape) != 1:
        env.close()
        raise EnvError(f"env {env_id!r} has action space {a}; qmlp needs a continuous (1-D Box) action space")
    if not isinstance(o, gym.spaces.Box) or len(o.shape) != 1:
        env.close()
        raise EnvError(f"env {env_id!r} has observation space {o}; qmlp needs a flat (1-D Box) observation")
    import numpy as np

    if not (np.all(np.isfinite(a.low)) and np.all(np.isfinite(a.high))):
        env.close()
        raise EnvError(f"env {env_id!r} has unbounded actions; qmlp's actors scale tanh to finite bounds")
    from .box2d_world import FreshBox2DWorld, needs_fresh_world

    return FreshBox2DWorld(env) if needs_fresh_world(env) else env


def info_of(env, env_id: str) -> EnvInfo:
    u = env.unwrapped
    dt = getattr(u, "dt", None)
    if dt is None and hasattr(u, "metadata"):
        fps = u.metadata.get("render_fps")
        dt = 1.0 / fps if fps else None
    spec = getattr(env, "spec", None)
    return EnvInfo(
        env_id,
        int(env.observation_space.shape[0]),
        int(env.action_space.shape[0]),
        [float(x) for x in env.action_space.low],
        [float(x) for x in env.action_space.high],
        float(dt) if dt else None,
        getattr(spec, "max_episode_steps", None),
        mujoco_model(env) is not None,
    )


def env_info(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> EnvInfo:
    """Dims, bounds and dt of an env made with `env_kwargs` (a policy card's env options; made once and closed)."""
    return _env_info(env_id, json.dumps(dict(env_kwargs or {}), sort_keys=True))


@functools.lru_cache(maxsize=32)
def _env_info(env_id: str, kwargs_json: str) -> EnvInfo:
    env = make_env(env_id, **json.loads(kwargs_json))
    try:
        return info_of(env, env_id)
    finally:
        env.close()


def parse_env_kwargs(text: str | None, what: str = "env_kwargs") -> dict[str, Any]:
    """Env options given as a JSON object (`{"include_cfrc_ext_in_observation": false}`); '' or None: none.
    Raises EnvError saying what was wrong."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError as e:
        raise EnvError(f"{what} must be a JSON object, e.g. '{{\"include_cfrc_ext_in_observation\": false}}': "
                       f"{e}") from None
    if not isinstance(value, dict):
        raise EnvError(f"{what} must be a JSON object (keyword -> value), got {type(value).__name__} {text!r}")
    return value

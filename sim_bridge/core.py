"""The plain-Python simulation core: one Gymnasium env, seeded, with sim-to-real perturbations.

No ROS here. The bridge node wraps a SimCore; `qmlp eval` and training's evaluations run a
SimCore in-process. Same seed, same actions: same observations, whichever runs it.

Episode seeding: `reset(seed)` seeds the env (gymnasium `reset(seed=...)`) and every
perturbation stream from that one number, so each episode is reproducible on its own.
Callers that run episodes 0..n-1 of a run seeded `s` use `episode_seed(s, i) = s + i`.

Action rule (documented for the bridge and the README): an action of the wrong length or
with NaN/Inf is rejected (ActionRejected; nothing reaches MuJoCo); finite values outside
the bounds are clipped to the bounds and counted as `clipped`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .envs import info_of, make_env
from .noise import ActionNoise, ObservationNoise


class ActionRejected(ValueError):
    """An action that must not reach the simulator; the message says why."""


def episode_seed(run_seed: int, episode: int) -> int:
    return int(run_seed) + int(episode)


@dataclass
class StepResult:
    obs: np.ndarray
    """what the policy sees next (after observation noise)"""
    reward: float
    terminated: bool
    """a true terminal state (no bootstrapping past it)"""
    truncated: bool
    """the episode was cut (time limit); not a terminal state"""
    raw_obs: np.ndarray
    """the env's observation before noise"""
    applied_action: np.ndarray
    """the action MuJoCo received (after clipping and action noise)"""
    info: dict = field(default_factory=dict)


@dataclass
class Counters:
    steps: int = 0
    episodes: int = 0
    clipped: int = 0
    rejected: int = 0


class SimCore:
    """A Gymnasium env with perturbations; `reset(seed)` then `step(action)` until done."""

    def __init__(self, env_id: str, *, action_noise: float = 0.0, obs_noise: float = 0.0, seed: int = 0,
                 env_kwargs: dict | None = None) -> None:
        self.env_id = env_id
        self.env = make_env(env_id, **(env_kwargs or {}))
        self.info = info_of(self.env, env_id)
        self.low = np.asarray(self.info.action_low, np.float64)
        self.high = np.asarray(self.info.action_high, np.float64)
        self.action_noise = ActionNoise(action_noise, self.low, self.high, seed)
        self.obs_noise = ObservationNoise(obs_noise, seed)
        self.counters = Counters()
        self.episode_return = 0.0
        self.episode_length = 0
        self.done = True

    # --- episodes ---------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; with `seed`, the env and the noise streams are seeded from it."""
        if seed is not None:
            self.action_noise.reseed(seed)
            self.obs_noise.reseed(seed)
        raw, _ = self.env.reset(seed=seed)
        self.episode_return, self.episode_length, self.done = 0.0, 0, False
        return self.obs_noise(np.asarray(raw, np.float64))

    def check_action(self, action) -> np.ndarray:
        """Validate by the action rule above: reject wrong length / non-finite, clip to bounds."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.info.act_dim:
            self.counters.rejected += 1
            raise ActionRejected(f"action has {a.shape[0]} values, {self.env_id} expects {self.info.act_dim}")
        if not np.all(np.isfinite(a)):
            self.counters.rejected += 1
            raise ActionRejected(f"action holds NaN or Inf at index {int(np.flatnonzero(~np.isfinite(a))[0])}")
        if np.any(a < self.low) or np.any(a > self.high):
            self.counters.clipped += 1
            a = np.clip(a, self.low, self.high)
        return a

    def step(self, action) -> StepResult:
        """One env step with `action` (checked, then action noise); raises ActionRejected."""
        if self.done:
            raise RuntimeError("step() after the episode ended: call reset() first")
        a = self.action_noise(self.check_action(action))
        raw, reward, terminated, truncated, info = self.env.step(a)
        raw = np.asarray(raw, np.float64)
        self.counters.steps += 1
        self.episode_return += float(reward)
        self.episode_length += 1
        if terminated or truncated:
            self.done = True
            self.counters.episodes += 1
        return StepResult(self.obs_noise(raw), float(reward), bool(terminated), bool(truncated), raw, a, info)

    def close(self) -> None:
        self.env.close()

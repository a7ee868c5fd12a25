"""The plain-Python simulation core: one Gymnasium env, seeded, with sim-to-real perturbations.

No ROS here. The bridge node wraps a SimCore; `qmlp eval` and training's evaluations run a
SimCore in-process. Same seed, same actions: same observations, whichever runs it.

Episode seeding: `reset(seed)` seeds the env (gymnasium `reset(seed=...)`) and every
perturbation stream from that one number, so each episode is reproducible on its own.
Callers that run episodes 0..n-1 of a run seeded `s` use `episode_seed(s, i) = s + i`.

Action rule (documented for the bridge and the README): an action of the wrong length or
with NaN/Inf is rejected (ActionRejected; nothing reaches MuJoCo); finite values outside
the bounds are clipped to the bounds and counted as `clipped`.

Perturbations the core applies (all off by default; `sim_bridge.perturb` defines them):
- action and observation noise, the paper's semantics (`sim_bridge.noise`);
- latency: `obs_latency_steps = k` makes the observation returned after step t the one the
  env produced after step t - k (the reset observation until then); `action_latency_steps
  = k` makes the action MuJoCo receives at step t the one given at step t - k (the safe
  action until then). Order: check, delay, action noise, env; env, obs noise, delay.
- dynamics at reset (MuJoCo envs): body mass, friction and actuator gear scales drawn per
  episode from seeded ranges, `DynamicsRanges`.
Message drop and realtime period jitter are the bridge node's (they concern messages and
wall time), drawn from the same kind of seeded streams.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .envs import info_of, make_env
from .noise import ActionNoise, ObservationNoise
from .perturb import (
    DYNAMICS_STREAM,
    DelayLine,
    DynamicsRanges,
    DynamicsScales,
    MujocoDynamics,
    draw_scales,
    episode_rng,
    mujoco_model,
)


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
    """the env's observation before noise and latency"""
    applied_action: np.ndarray
    """the action MuJoCo received (after clipping, action latency and action noise)"""
    info: dict = field(default_factory=dict)
    applied_tag: object = None
    """the `tag` given with the applied action (with action latency: k steps ago); None for
    the safe action that fills the latency line at the start of an episode"""


@dataclass
class Counters:
    steps: int = 0
    episodes: int = 0
    clipped: int = 0
    rejected: int = 0


class SimCore:
    """A Gymnasium env with perturbations; `reset(seed)` then `step(action)` until done."""

    def __init__(self, env_id: str, *, action_noise: float = 0.0, obs_noise: float = 0.0, seed: int = 0,
                 env_kwargs: dict | None = None, safe_action=None, obs_latency_steps: int = 0,
                 action_latency_steps: int = 0, dynamics: DynamicsRanges | None = None,
                 perturb_seed: int = 0) -> None:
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
        self.safe_action = self.check_safe_action(np.clip(np.zeros(self.info.act_dim), self.low, self.high)
                                                  if safe_action is None else safe_action)
        self._obs_line = DelayLine(obs_latency_steps)
        self._act_line = DelayLine(action_latency_steps)
        model = mujoco_model(self.env)
        self._dynamics = MujocoDynamics(model) if model is not None else None
        self.perturb_seed = int(perturb_seed)
        self.dynamics = DynamicsRanges()
        self.set_dynamics(dynamics or DynamicsRanges())
        self._dyn_rng = episode_rng(self.perturb_seed, seed, DYNAMICS_STREAM)
        self.scales = DynamicsScales()  # this episode's dynamics draw

    # --- perturbations, changeable between steps ---------------------------------------------
    @property
    def obs_latency_steps(self) -> int:
        return self._obs_line.delay

    @property
    def action_latency_steps(self) -> int:
        return self._act_line.delay

    def set_latency(self, obs_steps: int | None = None, action_steps: int | None = None) -> None:
        """Change latencies at once (see DelayLine.set_delay for what happens to queued items)."""
        if obs_steps is not None:
            self._obs_line.set_delay(obs_steps)
        if action_steps is not None:
            self._act_line.set_delay(action_steps)

    def set_dynamics(self, ranges: DynamicsRanges) -> None:
        """New ranges, drawn from at the next reset; raises ValueError for a non-MuJoCo env."""
        if not ranges.nominal and self._dynamics is None:
            raise ValueError(f"dynamics perturbations need a MuJoCo env; {self.env_id} is not one: "
                             "leave mass_scale, friction_scale and gear_scale at [1.0, 1.0]")
        self.dynamics = ranges

    def check_safe_action(self, action) -> np.ndarray:
        """A safe action must have the right length, be finite and lie within the bounds."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.info.act_dim:
            raise ValueError(f"safe_action has {a.shape[0]} values, {self.env_id} expects {self.info.act_dim}")
        if not np.all(np.isfinite(a)):
            raise ValueError("safe_action must be finite")
        bad = np.flatnonzero((a < self.low) | (a > self.high))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"safe_action[{i}] = {a[i]:g} lies outside the action bounds "
                             f"[{self.low[i]:g}, {self.high[i]:g}]")
        return a

    def set_safe_action(self, action) -> None:
        self.safe_action = self.check_safe_action(action)

    # --- episodes ---------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; with `seed`, the env and the noise streams are seeded from it."""
        if seed is not None:
            self.action_noise.reseed(seed)
            self.obs_noise.reseed(seed)
            self._dyn_rng = episode_rng(self.perturb_seed, seed, DYNAMICS_STREAM)
        self.scales = draw_scales(self.dynamics, self._dyn_rng)
        if self._dynamics is not None:
            self._dynamics.apply(self.scales)
        raw, _ = self.env.reset(seed=seed)
        self.episode_return, self.episode_length, self.done = 0.0, 0, False
        obs = self.obs_noise(np.asarray(raw, np.float64))
        self._obs_line.reset(obs)
        self._act_line.reset((self.safe_action, None))
        return obs

    def check_action(self, action) -> np.ndarray:
        """Validate by the action rule above: reject wrong length / non-finite, clip to bounds."""
        return self.validate_action(action)[0]

    def validate_action(self, action) -> tuple[np.ndarray, bool]:
        """check_action that also says whether the action was clipped."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.info.act_dim:
            self.counters.rejected += 1
            raise ActionRejected(f"action has {a.shape[0]} values, {self.env_id} expects {self.info.act_dim}")
        if not np.all(np.isfinite(a)):
            self.counters.rejected += 1
            raise ActionRejected(f"action holds NaN or Inf at index {int(np.flatnonzero(~np.isfinite(a))[0])}")
        if np.any(a < self.low) or np.any(a > self.high):
            self.counters.clipped += 1
            return np.clip(a, self.low, self.high), True
        return a, False

    def reject_if_bad(self, action) -> bool:
        """True, and counted `rejected`, for an action `validate_action` would reject (wrong length,
        NaN or Inf); for one that is never applied (the bridge: an answer to a terminal observation)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        bad = a.shape[0] != self.info.act_dim or not np.all(np.isfinite(a))
        self.counters.rejected += bad
        return bool(bad)

    def step(self, action, *, tag=None, checked: bool = False) -> StepResult:
        """One env step with `action` (checked, delayed, action noise); raises ActionRejected.

        `tag` travels with the action through the latency line and comes back as
        `StepResult.applied_tag`; `checked=True` skips the check for an action that already
        passed `validate_action` (so it is not counted twice).
        """
        if self.done:
            raise RuntimeError("step() after the episode ended: call reset() first")
        a, tag = self._act_line.push((action if checked else self.check_action(action), tag))
        a = self.action_noise(a)
        raw, reward, terminated, truncated, info = self.env.step(a)
        raw = np.asarray(raw, np.float64)
        self.counters.steps += 1
        self.episode_return += float(reward)
        self.episode_length += 1
        if terminated or truncated:
            self.done = True
            self.counters.episodes += 1
        obs = self._obs_line.push(self.obs_noise(raw))
        return StepResult(obs, float(reward), bool(terminated), bool(truncated), raw, a, info, tag)

    def close(self) -> None:
        self.env.close()

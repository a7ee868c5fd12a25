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
  Either may be a range `(lo, hi)`: each episode's latency is drawn at reset, uniform over
  the whole steps lo..hi (`perturb.draw_latency`, its own seeded stream); the bridge takes
  fixed latencies, training a range.
- dynamics at reset (MuJoCo envs): body mass, friction and actuator gear scales drawn per
  episode from seeded ranges, `DynamicsRanges`.
- drops (`drop_prob`, for in-process runs: training and `qmlp eval`): each observation, the
  reset's included, is lost with probability p, drawn from the stream the bridge draws its
  drops from, and the step after a lost one applies the held action (the last one given, the
  safe action at an episode's start) whatever it is given, as the bridge does
  (`obs_dropped` says so; `evaluate.run_episodes` then does not ask the policy, as the
  policy node never hears of a dropped observation). The bridge node leaves it at 0 and
  drops messages itself (sim_bridge.stepper), with the same draws.
Realtime period jitter is the bridge node's (it concerns wall time).

Seeding without the env: `reset(streams_seed=s)` seeds every perturbation stream (noise,
dynamics, latency, drops) from s and lets the env's own RNG run on: training resets its
episodes so (its env seeded once, each episode's perturbations seeded from the episode's
index), which keeps a run reproducible and resumable at any episode boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .envs import info_of, make_env
from .noise import ActionNoise, ObservationNoise, check_sigma
from .perturb import (
    DYNAMICS_STREAM,
    LATENCY_STREAM,
    Bernoulli,
    DelayLine,
    DynamicsRanges,
    DynamicsScales,
    MujocoDynamics,
    StepRange,
    check_delay_range,
    check_probability,
    draw_latency,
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
    dropped: bool = False
    """`obs` was lost (drop_prob): the next step applies the held action"""


@dataclass
class Counters:
    steps: int = 0
    episodes: int = 0
    clipped: int = 0
    rejected: int = 0


class SimCore:
    """A Gymnasium env with perturbations; `reset(seed)` then `step(action)` until done."""

    def __init__(self, env_id: str, *, action_noise: float = 0.0, obs_noise: float = 0.0, seed: int = 0,
                 env_kwargs: dict | None = None, safe_action=None, obs_latency_steps: int | StepRange = 0,
                 action_latency_steps: int | StepRange = 0, dynamics: DynamicsRanges | None = None,
                 perturb_seed: int = 0, drop_prob: float = 0.0) -> None:
        self.env_id = env_id
        self.env = make_env(env_id, **(env_kwargs or {}))
        self.info = info_of(self.env, env_id)
        self.low = np.asarray(self.info.action_low, np.float64)
        self.high = np.asarray(self.info.action_high, np.float64)
        self._finite_bounds = bool(np.isfinite(self.low).all() and np.isfinite(self.high).all())
        self.action_noise = ActionNoise(action_noise, self.low, self.high, seed)
        self.obs_noise = ObservationNoise(obs_noise, seed)
        self.counters = Counters()
        self.episode_return = 0.0
        self.episode_length = 0
        self.done = True
        self.safe_action = self.check_safe_action(np.clip(np.zeros(self.info.act_dim), self.low, self.high)
                                                  if safe_action is None else safe_action)
        self.obs_latency_range = check_delay_range(obs_latency_steps, "obs_latency_steps")
        self.action_latency_range = check_delay_range(action_latency_steps, "action_latency_steps")
        self._obs_line = DelayLine(self.obs_latency_range[0])
        self._act_line = DelayLine(self.action_latency_range[0])
        self.privileged_latency = self.action_latency_range[1]
        """the action latency privileged_state() has room for (fixed at construction: its width must not change)"""
        self._lat_rng = episode_rng(perturb_seed, seed, LATENCY_STREAM)
        self.drop = Bernoulli(drop_prob)
        self.drop.reseed(perturb_seed, seed)
        self.obs_dropped = False
        """the observation last returned was lost: the next step applies `held_action`"""
        self._held = self.safe_action
        model = mujoco_model(self.env)
        self._dynamics = MujocoDynamics(model) if model is not None else None
        self.perturb_seed = int(perturb_seed)
        self.dynamics = DynamicsRanges()
        self.set_dynamics(dynamics or DynamicsRanges())
        self._dyn_rng = episode_rng(self.perturb_seed, seed, DYNAMICS_STREAM)
        self.scales = DynamicsScales()  # this episode's dynamics draw
        self._raw = np.zeros(self.info.obs_dim)  # the env's last observation, before latency and noise

    # --- perturbations, changeable between steps ---------------------------------------------
    @property
    def obs_latency_steps(self) -> int:
        return self._obs_line.delay

    @property
    def action_latency_steps(self) -> int:
        return self._act_line.delay

    def set_latency(self, obs_steps: int | None = None, action_steps: int | None = None) -> None:
        """Fixed latencies, at once (see DelayLine.set_delay for what happens to queued items)."""
        if obs_steps is not None:
            self._obs_line.set_delay(obs_steps)
            self.obs_latency_range = (self._obs_line.delay, self._obs_line.delay)
        if action_steps is not None:
            self._act_line.set_delay(action_steps)
            self.action_latency_range = (self._act_line.delay, self._act_line.delay)

    def set_dynamics(self, ranges: DynamicsRanges) -> None:
        """New ranges, drawn from at the next reset; raises ValueError for a non-MuJoCo env."""
        if not ranges.nominal and self._dynamics is None:
            raise ValueError(f"dynamics perturbations need a MuJoCo env; {self.env_id} is not one: "
                             "leave mass_scale, friction_scale and gear_scale at [1.0, 1.0]")
        self.dynamics = ranges

    def set_perturbations(self, *, action_noise: float, obs_noise: float, obs_latency_steps: int | StepRange,
                          action_latency_steps: int | StepRange, dynamics: DynamicsRanges, drop_prob: float,
                          perturb_seed: int | None = None) -> None:
        """New perturbations (the constructor's keywords), taking effect at the next reset: its draws come
        from these (training's perturbation ramp sets them before each episode). `perturb_seed` is taken so that
        sim_bridge.params.core_settings' dict can be passed whole, and ignored: the streams keep their seed."""
        self.action_noise.sigma = check_sigma(action_noise, "action noise")
        self.obs_noise.sigma = check_sigma(obs_noise, "observation noise")
        self.obs_latency_range = check_delay_range(obs_latency_steps, "obs_latency_steps")
        act_range = check_delay_range(action_latency_steps, "action_latency_steps")
        if act_range[1] > self.privileged_latency:
            raise ValueError(f"action_latency_steps up to {act_range[1]} exceeds the {self.privileged_latency} this "
                             "SimCore was built for (its privileged state's width): build it with the largest range")
        self.action_latency_range = act_range
        # a range of one value is not drawn at reset: the lines take it here
        self._obs_line.set_delay(self.obs_latency_range[0])
        self._act_line.set_delay(self.action_latency_range[0])
        self.drop.p = check_probability(drop_prob, "drop probability")
        self.set_dynamics(dynamics)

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

    @property
    def held_action(self) -> np.ndarray:
        """What a step after a dropped observation applies: the last action given, the safe action at first."""
        return self._held

    def set_safe_action(self, action) -> None:
        self.safe_action = self.check_safe_action(action)

    # --- episodes ---------------------------------------------------------------------
    def reset(self, seed: int | None = None, *, streams_seed: int | None = None) -> np.ndarray:
        """Start an episode; with `seed`, the env and every perturbation stream are seeded from it;
        with `streams_seed`, the perturbation streams from that instead (without `seed`: the env's RNG runs on)."""
        s = streams_seed if streams_seed is not None else seed
        if s is not None:
            self.action_noise.reseed(s)
            self.obs_noise.reseed(s)
            self._dyn_rng = episode_rng(self.perturb_seed, s, DYNAMICS_STREAM)
            self._lat_rng = episode_rng(self.perturb_seed, s, LATENCY_STREAM)
            self.drop.reseed(self.perturb_seed, s)
        self.scales = draw_scales(self.dynamics, self._dyn_rng)
        if self._dynamics is not None:
            self._dynamics.apply(self.scales)
        if self.obs_latency_range[0] < self.obs_latency_range[1] or \
                self.action_latency_range[0] < self.action_latency_range[1]:
            k_obs, k_act = draw_latency(self.obs_latency_range, self.action_latency_range, self._lat_rng)
            self._obs_line.set_delay(k_obs)
            self._act_line.set_delay(k_act)
        raw, _ = self.env.reset(seed=seed)
        self._raw = np.asarray(raw, np.float64)
        self.episode_return, self.episode_length, self.done = 0.0, 0, False
        obs = self.obs_noise(np.asarray(raw, np.float64))
        self._obs_line.reset(obs)
        self._act_line.reset((self.safe_action, None))
        self._held = self.safe_action
        self.obs_dropped = self.drop.draw()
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
        # the common case first, in two comparisons (NaN compares False, and +-Inf lies outside finite bounds,
        # so either goes on to the checks below): an evaluation step costs ~7 us less
        if self._finite_bounds and (a >= self.low).all() and (a <= self.high).all():
            return a, False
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
        if self.obs_dropped:  # the policy never saw the observation: the held action, as the bridge applies
            action, checked = self._held, True
        elif action is None:
            raise ValueError("step(None) is for a step after a dropped observation (obs_dropped)")
        given = np.array(action) if checked else self.check_action(action)  # a copy: the latency line keeps it
        self._held = given
        a, tag = self._act_line.push((given, tag))
        a = self.action_noise(a)
        raw, reward, terminated, truncated, info = self.env.step(a)
        raw = self._raw = np.asarray(raw, np.float64)
        self.counters.steps += 1
        self.episode_return += float(reward)
        self.episode_length += 1
        if terminated or truncated:
            self.done = True
            self.counters.episodes += 1
        obs = self._obs_line.push(self.obs_noise(raw))
        self.obs_dropped = self.drop.draw()
        return StepResult(obs, float(reward), bool(terminated), bool(truncated), raw, a, info, tag, self.obs_dropped)

    # --- what only the simulator knows (training's privileged critic) -------------------------
    PRIVILEGED_SCALARS = ("obs_latency_steps", "action_latency_steps", "mass_scale", "friction_scale", "gear_scale")

    @property
    def privileged_dim(self) -> int:
        """The length of `privileged_state()`: obs_dim + act_dim x the largest action latency of the range the
        core was built with (privileged_latency) + 5."""
        return self.info.obs_dim + self.info.act_dim * self.privileged_latency + len(self.PRIVILEGED_SCALARS)

    def privileged_state(self) -> np.ndarray:
        """What the policy cannot see and the simulator knows, after reset() or step():

            [the env's observation now (before latency and noise),
             the actions in the action-latency line, oldest first (the next ones MuJoCo applies),
             padded with zeros to the largest action latency of the range built with,
             observation latency, action latency (steps), mass, friction, gear scales]

        With the policy's own input beside it, a critic sees a Markov state under delay and
        randomized dynamics (the delayed observations are in the policy's history)."""
        A, n = self.info.act_dim, self.privileged_latency
        out = np.zeros(self.privileged_dim)
        out[: self.info.obs_dim] = self._raw
        for i, (a, _tag) in enumerate(self._act_line.pending()[:n]):
            out[self.info.obs_dim + i * A : self.info.obs_dim + (i + 1) * A] = a
        out[self.info.obs_dim + n * A :] = (self._obs_line.delay, self._act_line.delay, self.scales.mass_scale,
                                            self.scales.friction_scale, self.scales.gear_scale)
        return out

    def close(self) -> None:
        self.env.close()

"""Sim-to-real perturbations other than noise: latency, message drop, period jitter, dynamics.

Latency is a whole number of env steps (DelayLine), fixed, or drawn per episode from a range
`[lo, hi]` (`draw_latency`, uniform over lo..hi, on its own stream LATENCY_STREAM): training
takes ranges (sim_bridge.params.LATENCY_RANGES), the bridge fixed latencies.

No ROS here; SimCore and the bridge node use these. Every random draw comes from a numpy
Generator seeded from `(perturb_seed, episode_seed, stream)`, so each episode's perturbations
are reproducible on their own and independent of the noise streams (`sim_bridge.noise`).

Dynamics perturbations (MuJoCo envs only), drawn once per episode at reset, each a scale
`s ~ U(lo, hi)` of the model's nominal values:

| name           | what is scaled                                           |
|----------------|----------------------------------------------------------|
| mass_scale     | every body's mass and rotational inertia (same density change) |
| friction_scale | every geom's friction (sliding, torsional, rolling)      |
| gear_scale     | every actuator's gear, i.e. its strength                  |

A range `[1, 1]` leaves the model exactly nominal.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

# Stream ids beside noise.ACTION_STREAM (1) and noise.OBS_STREAM (2).
DYNAMICS_STREAM, DROP_STREAM, JITTER_STREAM, LATENCY_STREAM = 3, 4, 5, 6

Range = tuple[float, float]
NOMINAL: Range = (1.0, 1.0)


def episode_rng(perturb_seed: int, episode_seed: int, stream: int) -> np.random.Generator:
    """The Generator of one perturbation stream for one episode."""
    return np.random.default_rng([int(perturb_seed) & 0xFFFFFFFF, int(episode_seed) & 0xFFFFFFFF, stream])


def check_range(value, name: str) -> Range:
    """`[lo, hi]` with 0 < lo <= hi, both finite; raises ValueError saying what was received."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list [lo, hi] of two numbers, got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"{name} must be [lo, hi] with 0 < lo <= hi, got [{lo:g}, {hi:g}] "
                         f"(e.g. [0.8, 1.2]; [1.0, 1.0] for none)")
    return lo, hi


# --- latency ---------------------------------------------------------------------------
class DelayLine:
    """A FIFO that returns what was pushed `delay` pushes ago (padded with `fill` at first).

    `push(x)` with delay 0 returns x itself. Changing `delay` mid-stream takes effect at
    once: a longer delay repeats the next item to come out, a shorter one drops the oldest.
    """

    def __init__(self, delay: int = 0) -> None:
        self._q: collections.deque = collections.deque()
        self.delay = check_delay(delay, "delay")
        self._fill = None

    def reset(self, fill) -> None:
        """Empty the line and fill it with `delay` copies of `fill`."""
        self._fill = fill
        self._q.clear()
        self._q.extend([fill] * self.delay)

    def set_delay(self, delay: int) -> None:
        delay = check_delay(delay, "delay")
        while len(self._q) > delay:
            self._q.popleft()
        while len(self._q) < delay:
            self._q.appendleft(self._q[0] if self._q else self._fill)
        self.delay = delay

    def pending(self) -> list:
        """What is in the line, oldest first: the next `delay` items `push` will return."""
        return list(self._q)

    def push(self, item):
        if self.delay == 0:
            return item
        self._q.append(item)
        return self._q.popleft()


StepRange = tuple[int, int]


def check_delay_range(value, name: str) -> StepRange:
    """A latency as `[lo, hi]` whole steps (0 <= lo <= hi), or one number k for `[k, k]`; ValueError otherwise."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        value = (value, value)
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of steps or a range [lo, hi], got {value!r}") from None
    lo, hi = check_delay(lo, name), check_delay(hi, name)
    if hi < lo:
        raise ValueError(f"{name} range [{lo}, {hi}] has hi < lo; give [lo, hi] with lo <= hi")
    return lo, hi


def draw_latency(obs: StepRange, action: StepRange, rng: np.random.Generator) -> tuple[int, int]:
    """One episode's (observation, action) latency, each uniform over the whole steps of its range
    (always two draws, to keep the stream aligned whatever the ranges)."""
    u = rng.random(2)
    return obs[0] + int(u[0] * (obs[1] - obs[0] + 1)), action[0] + int(u[1] * (action[1] - action[0] + 1))


def check_delay(k, name: str) -> int:
    if isinstance(k, bool) or int(k) != k or k < 0:
        raise ValueError(f"{name} must be an integer number of steps >= 0, got {k!r}")
    return int(k)


def latency_steps(steps: int, ms: float, dt: float | None) -> int:
    """Total latency in env steps: `steps` plus `ms` of sim time rounded to whole steps."""
    if ms == 0:
        return int(steps)
    if not dt:
        raise ValueError("latency in ms needs the env's dt, which this env does not report; give it in steps")
    return int(steps) + int(round(ms / 1000.0 / dt))


# --- message drop, period jitter --------------------------------------------------------
class Bernoulli:
    """Seeded coin: `draw()` is True with probability `p` (p may change at any time)."""

    def __init__(self, p: float = 0.0) -> None:
        self.p = check_probability(p, "drop probability")
        self.rng = np.random.default_rng(0)

    def reseed(self, perturb_seed: int, episode_seed: int, stream: int = DROP_STREAM) -> None:
        self.rng = episode_rng(perturb_seed, episode_seed, stream)

    def draw(self) -> bool:
        # Draw even when p == 0 so that changing p mid-run keeps the sequence aligned.
        return bool(self.rng.random() < self.p)


def check_probability(p, name: str) -> float:
    p = float(p)
    if not (0.0 <= p <= 1.0):
        raise ValueError(f"{name} must be in [0, 1], got {p:g}")
    return p


class Jitter:
    """Period jitter: each realtime tick is moved by U(-j, j) periods from its nominal time."""

    def __init__(self, fraction: float = 0.0) -> None:
        self.fraction = check_jitter(fraction)
        self.rng = np.random.default_rng(0)

    def reseed(self, perturb_seed: int, episode_seed: int) -> None:
        self.rng = episode_rng(perturb_seed, episode_seed, JITTER_STREAM)

    def offset(self) -> float:
        """The next tick's offset, in periods."""
        u = self.rng.uniform(-1.0, 1.0)
        return self.fraction * u


def check_jitter(j) -> float:
    j = float(j)
    if not (0.0 <= j < 0.5):
        raise ValueError(f"period_jitter must be a fraction of the period in [0, 0.5), got {j:g}")
    return j


# --- dynamics ---------------------------------------------------------------------------
@dataclass(frozen=True)
class DynamicsRanges:
    mass_scale: Range = NOMINAL
    friction_scale: Range = NOMINAL
    gear_scale: Range = NOMINAL

    def __post_init__(self) -> None:
        for name in ("mass_scale", "friction_scale", "gear_scale"):
            object.__setattr__(self, name, check_range(getattr(self, name), name))

    @property
    def nominal(self) -> bool:
        return self.mass_scale == NOMINAL and self.friction_scale == NOMINAL and self.gear_scale == NOMINAL


@dataclass(frozen=True)
class DynamicsScales:
    """One episode's draw."""

    mass_scale: float = 1.0
    friction_scale: float = 1.0
    gear_scale: float = 1.0

    def as_dict(self) -> dict:
        return {"mass_scale": self.mass_scale, "friction_scale": self.friction_scale, "gear_scale": self.gear_scale}


def draw_scales(ranges: DynamicsRanges, rng: np.random.Generator) -> DynamicsScales:
    """One scale per quantity, uniform in its range (always three draws, to keep streams aligned)."""
    u = rng.random(3)
    lo = np.array([ranges.mass_scale[0], ranges.friction_scale[0], ranges.gear_scale[0]])
    hi = np.array([ranges.mass_scale[1], ranges.friction_scale[1], ranges.gear_scale[1]])
    s = lo + u * (hi - lo)
    return DynamicsScales(float(s[0]), float(s[1]), float(s[2]))


class MujocoDynamics:
    """Applies DynamicsScales to a MuJoCo model, always relative to its nominal values."""

    def __init__(self, model) -> None:
        self.model = model
        self.mass = model.body_mass.copy()
        self.inertia = model.body_inertia.copy()
        self.friction = model.geom_friction.copy()
        self.gear = model.actuator_gear.copy()
        self.current = DynamicsScales()

    def apply(self, s: DynamicsScales) -> None:
        if s == self.current:
            return
        m = self.model
        m.body_mass[:] = self.mass * s.mass_scale
        m.body_inertia[:] = self.inertia * s.mass_scale
        m.geom_friction[:] = self.friction * s.friction_scale
        m.actuator_gear[:] = self.gear * s.gear_scale
        self.current = s


def mujoco_model(env):
    """The env's MjModel, or None for a non-MuJoCo env."""
    return getattr(env.unwrapped, "model", None) if hasattr(env.unwrapped, "data") else None

"""The perturbation ramp: a curriculum that grows the training env's perturbations from none to the run's.

With `TrainConfig.perturbation_ramp = R > 0`, a training episode that starts at step t draws its
perturbations from the run's ones (sim_bridge.params.core_settings) scaled by f = min(1, t / R):

- a latency range [lo, hi] becomes [lo, lo + round(f (hi - lo))]: [0, 2] is [0, 0] for f < 1/4,
  [0, 1] up to f = 3/4, then [0, 2];
- a dynamics range [lo, hi] moves toward the nominal 1: [1 + f (lo - 1), 1 + f (hi - 1)];
- noise sigmas and the drop probability are multiplied by f.

f depends on the episode's start step alone, so a resumed run (which replays the episode in progress
from its start) draws what an uninterrupted one draws. Evaluations under perturbations use the full
ones, whatever the ramp. A policy that takes off in an easy world first and then meets the delay is
the idea (curriculum domain randomization); a ramp of 0 is the run's perturbations from step 0.
"""

from __future__ import annotations

import math

from sim_bridge.perturb import DynamicsRanges


def ramp_fraction(start_step: int, ramp: int) -> float:
    """f for an episode starting at `start_step`: min(1, start_step / ramp); 1 without a ramp."""
    return 1.0 if ramp <= 0 else min(1.0, max(0, start_step) / ramp)


def ramped(settings: dict, f: float) -> dict:
    """core_settings' form (SimCore keyword arguments) scaled by f in [0, 1] as the module docstring says."""
    if f >= 1.0:
        return dict(settings)

    def latency(r: tuple[int, int]) -> tuple[int, int]:
        lo, hi = r
        return lo, lo + math.floor(f * (hi - lo) + 0.5)

    def toward_one(r: tuple[float, float]) -> tuple[float, float]:
        return 1.0 + f * (r[0] - 1.0), 1.0 + f * (r[1] - 1.0)

    d: DynamicsRanges = settings["dynamics"]
    return {**settings, "action_noise": f * settings["action_noise"], "obs_noise": f * settings["obs_noise"],
            "drop_prob": f * settings["drop_prob"],
            "obs_latency_steps": latency(settings["obs_latency_steps"]),
            "action_latency_steps": latency(settings["action_latency_steps"]),
            "dynamics": DynamicsRanges(toward_one(d.mass_scale), toward_one(d.friction_scale),
                                       toward_one(d.gear_scale))}

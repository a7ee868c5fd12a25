"""The paper's noise models, written once: training evaluation, `qmlp eval` and the bridge use these.

Paper (the authors' robustness code), with sigma not scaled by the action bound:
    action:      a' = clip(a + clip(N(0, sigma), -0.5, 0.5), low, high)
    observation: s' = s + clip(N(0, sigma), -0.5, 0.5), on every observation the policy sees
Each model owns a seeded numpy Generator, so noise is reproducible and independent of
every other random stream.
"""

from __future__ import annotations

import numpy as np

NOISE_CLIP = 0.5
"""the paper clips each noise sample to [-0.5, 0.5] before adding it"""

PAPER_ACTION_NOISE = (0.05, 0.1, 0.15, 0.2, 0.25)
PAPER_OBS_NOISE = (0.01, 0.02, 0.03, 0.04, 0.05)

# Stream ids keep the noise generators of one seed apart from each other.
ACTION_STREAM, OBS_STREAM = 1, 2


def clipped_gaussian(rng: np.random.Generator, sigma: float, size: int, clip: float = NOISE_CLIP) -> np.ndarray:
    """clip(N(0, sigma), -clip, clip), float64, `size` samples."""
    return np.clip(rng.normal(0.0, sigma, size), -clip, clip)


class ActionNoise:
    """a' = clip(a + clip(N(0, sigma), -0.5, 0.5), low, high). sigma may change at any time."""

    def __init__(self, sigma: float, low, high, seed: int = 0) -> None:
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self.sigma = check_sigma(sigma, "action noise")
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng([int(seed), ACTION_STREAM])

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if self.sigma == 0:
            return action
        noisy = action + clipped_gaussian(self.rng, self.sigma, action.shape[-1])
        return np.clip(noisy, self.low, self.high).astype(action.dtype, copy=False)


class ObservationNoise:
    """s' = s + clip(N(0, sigma), -0.5, 0.5). sigma may change at any time."""

    def __init__(self, sigma: float, seed: int = 0) -> None:
        self.sigma = check_sigma(sigma, "observation noise")
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng([int(seed), OBS_STREAM])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.sigma == 0:
            return obs
        return (obs + clipped_gaussian(self.rng, self.sigma, obs.shape[-1])).astype(obs.dtype, copy=False)


def check_sigma(sigma: float, what: str) -> float:
    sigma = float(sigma)
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"{what} sigma must be a finite number >= 0, got {sigma}")
    return sigma

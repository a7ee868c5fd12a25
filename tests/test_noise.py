"""The paper's noise models: sample statistics, clipping at +-0.5 and at the bounds, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.noise import NOISE_CLIP, ActionNoise, ObservationNoise, clipped_gaussian

N = 200_000


def clipped_normal_std(sigma: float, c: float = NOISE_CLIP) -> float:
    """Std of clip(N(0, sigma), -c, c): E[x^2; |x| < c] + c^2 P(|x| >= c), in closed form."""
    z = c / sigma
    p_in = math.erf(z / math.sqrt(2))
    phi = math.exp(-z * z / 2) / math.sqrt(2 * math.pi)
    return sigma * math.sqrt(p_in - 2 * z * phi + z * z * (1 - p_in))


def test_clipped_gaussian_mean_std_and_clip():
    rng = np.random.default_rng(0)
    x = clipped_gaussian(rng, 0.1, N)
    assert abs(x.mean()) < 4 * 0.1 / np.sqrt(N)
    assert x.std() == pytest.approx(0.1, rel=0.01)  # +-0.5 is 5 sigma: clipping is negligible
    # sigma 1: the clip at +-0.5 is hit often, and nothing lies beyond it
    y = clipped_gaussian(rng, 1.0, N)
    assert y.std() == pytest.approx(clipped_normal_std(1.0), rel=0.01)
    assert y.min() == -NOISE_CLIP and y.max() == NOISE_CLIP
    assert np.mean(np.abs(y) == NOISE_CLIP) == pytest.approx(0.617, abs=0.01)  # P(|N(0,1)| > 0.5)


def test_observation_noise_statistics_and_no_bound_clipping():
    noise = ObservationNoise(0.05, seed=3)
    s = np.full((N // 10, 10), 100.0)  # far outside any action bound: observations are never clipped
    out = np.stack([noise(row) for row in s])
    d = out - 100.0
    assert abs(d.mean()) < 4 * 0.05 / np.sqrt(d.size)
    assert d.std() == pytest.approx(0.05, rel=0.01)
    assert out.dtype == s.dtype


def test_action_noise_clips_to_bounds():
    low, high = np.array([-1.0, -0.4]), np.array([1.0, 0.4])
    noise = ActionNoise(0.25, low, high, seed=0)
    a = np.array([0.0, 0.35])
    out = np.stack([noise(a) for _ in range(20_000)])
    assert out[:, 0].min() >= -0.5 and out[:, 0].max() <= 0.5  # the +-0.5 clip, within the bounds
    assert out[:, 1].max() == 0.4 and out[:, 1].min() == pytest.approx(0.35 - 0.5)  # the bound; the noise clip
    assert np.mean(out[:, 1] == 0.4) == pytest.approx(0.42, abs=0.02)  # P(N(0, .25) > 0.05)
    assert out[:, 0].std() == pytest.approx(clipped_normal_std(0.25), rel=0.02)  # 0.24: clipped at 2 sigma
    # sigma is not scaled by the action bound: the same sigma on bounds +-10 has the same spread
    wide = ActionNoise(0.25, [-10.0], [10.0], seed=0)
    assert np.std([wide(np.zeros(1))[0] for _ in range(20_000)]) == pytest.approx(clipped_normal_std(0.25), rel=0.02)


def test_noise_is_seeded():
    def draws(cls_args, seed):
        n = ActionNoise(0.1, [-1.0] * 3, [1.0] * 3, seed) if cls_args == "a" else ObservationNoise(0.1, seed)
        return np.stack([n(np.zeros(3)) for _ in range(5)])

    for kind in ("a", "o"):
        np.testing.assert_array_equal(draws(kind, 7), draws(kind, 7))
        assert not np.allclose(draws(kind, 7), draws(kind, 8))
    # reseed restarts the stream; action and observation streams of one seed differ
    n = ObservationNoise(0.1, 5)
    first = n(np.zeros(3))
    n.reseed(5)
    np.testing.assert_array_equal(n(np.zeros(3)), first)
    assert not np.allclose(draws("a", 5), draws("o", 5))


def test_zero_sigma_is_identity_and_bad_sigma_is_refused():
    a = np.array([0.3, -0.2])
    assert ActionNoise(0.0, [-1, -1], [1, 1])(a) is a
    with pytest.raises(ValueError, match="finite number >= 0, got -0.1"):
        ObservationNoise(-0.1)
    with pytest.raises(ValueError, match="got nan"):
        ActionNoise(float("nan"), [-1], [1])

"""SimCore perturbations without ROS: noise statistics, latency, drops, dynamics, the action rule."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.core import ActionRejected, SimCore
from sim_bridge.noise import NOISE_CLIP, ActionNoise, ObservationNoise
from sim_bridge.perturb import Bernoulli, DelayLine, DynamicsRanges, Jitter, latency_steps

ENV = "HalfCheetah-v5"  # 17 obs, 6 actions in [-1, 1], dt 0.05


# --- noise: the paper's semantics ------------------------------------------------------------
@pytest.mark.parametrize("sigma", [0.05, 0.2])
def test_observation_noise_has_configured_mean_and_std(sigma):
    core = SimCore(ENV, obs_noise=sigma, seed=1)
    core.reset(seed=1)
    diffs = []
    for _ in range(300):
        r = core.step(np.zeros(6))
        diffs.append(r.obs - r.raw_obs)
    d = np.concatenate(diffs)  # 5,100 samples
    assert abs(d.mean()) < 4 * sigma / np.sqrt(d.size)
    assert d.std() == pytest.approx(sigma, rel=0.05)  # clipping at 0.5 is > 2.5 sigma away here


def test_observation_noise_is_clipped_at_half():
    noise = ObservationNoise(1.0, seed=0)
    d = noise(np.zeros(100_000))
    assert d.max() == NOISE_CLIP and d.min() == -NOISE_CLIP
    # P(|N(0, 1)| > 0.5) = 0.617: that share of samples sits exactly on the clip
    assert np.mean(np.abs(d) == NOISE_CLIP) == pytest.approx(0.617, abs=0.01)


def test_action_noise_mean_std_and_bounds():
    low, high = -np.ones(6), np.ones(6)
    noise = ActionNoise(0.1, low, high, seed=0)
    d = np.concatenate([noise(np.zeros(6)) for _ in range(5000)])
    assert abs(d.mean()) < 4 * 0.1 / np.sqrt(d.size)
    assert d.std() == pytest.approx(0.1, rel=0.05)
    at_bound = np.concatenate([noise(np.ones(6)) for _ in range(2000)])
    assert at_bound.max() <= 1.0 and at_bound.min() >= 1.0 - NOISE_CLIP
    big = ActionNoise(5.0, low, high, seed=0)
    d = np.concatenate([big(np.zeros(6)) for _ in range(2000)])
    assert np.abs(d).max() == NOISE_CLIP  # each sample clipped to 0.5 before it is added


def test_core_action_noise_applied_after_clipping():
    core = SimCore(ENV, action_noise=0.1, seed=0)
    core.reset(seed=0)
    r = core.step(np.full(6, 3.0))  # clipped to 1, then noise, then clipped to the bounds again
    assert np.all(r.applied_action <= 1.0) and np.all(r.applied_action >= 0.5)
    assert core.counters.clipped == 1


# --- latency ------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [0, 1, 3])
def test_observation_latency_delays_by_exactly_k_steps(k):
    core = SimCore(ENV, obs_latency_steps=k)
    first = core.reset(seed=0)
    raws, seen = [], []
    rng = np.random.default_rng(0)
    for _ in range(20):
        r = core.step(rng.uniform(-1, 1, 6))
        raws.append(r.raw_obs)
        seen.append(r.obs)
    for t in range(20):
        expected = raws[t - k] if t >= k else first
        np.testing.assert_array_equal(seen[t], expected)


@pytest.mark.parametrize("k", [0, 1, 4])
def test_action_latency_delays_by_exactly_k_steps(k):
    safe = np.full(6, 0.25)
    core = SimCore(ENV, action_latency_steps=k, safe_action=safe)
    core.reset(seed=0)
    rng = np.random.default_rng(0)
    sent = [rng.uniform(-1, 1, 6) for _ in range(15)]
    for t, a in enumerate(sent):
        r = core.step(a, tag=t)
        if t >= k:
            assert r.applied_tag == t - k
            np.testing.assert_array_equal(r.applied_action, sent[t - k])
        else:
            assert r.applied_tag is None
            np.testing.assert_array_equal(r.applied_action, safe)


def test_delay_line_changes_delay_mid_stream():
    line = DelayLine(2)
    line.reset("fill")
    assert [line.push(i) for i in range(4)] == ["fill", "fill", 0, 1]
    line.set_delay(4)  # longer: the next item to come out is repeated
    assert [line.push(i) for i in range(4, 8)] == [2, 2, 2, 3]
    line.set_delay(1)  # shorter: the oldest are dropped
    assert [line.push(i) for i in range(8, 10)] == [7, 8]


def test_latency_in_ms_rounds_to_steps():
    assert latency_steps(1, 100.0, 0.05) == 3
    assert latency_steps(0, 74.0, 0.05) == 1
    with pytest.raises(ValueError, match="dt"):
        latency_steps(0, 10.0, None)


# --- drops, jitter ----------------------------------------------------------------------------------
@pytest.mark.parametrize("p", [0.0, 0.1, 0.5])
def test_drop_rate_within_tolerance(p):
    coin = Bernoulli(p)
    coin.reseed(3, 0)
    n = 20_000
    rate = np.mean([coin.draw() for _ in range(n)])
    assert abs(rate - p) <= 4 * np.sqrt(p * (1 - p) / n) + 1e-12


def test_drops_and_jitter_are_seeded_per_episode():
    a, b = Bernoulli(0.3), Bernoulli(0.3)
    a.reseed(1, 5)
    b.reseed(1, 5)
    assert [a.draw() for _ in range(50)] == [b.draw() for _ in range(50)]
    j = Jitter(0.2)
    j.reseed(0, 0)
    offsets = np.array([j.offset() for _ in range(5000)])
    assert offsets.min() >= -0.2 and offsets.max() <= 0.2 and offsets.std() == pytest.approx(0.2 / np.sqrt(3), rel=0.05)


# --- dynamics -------------------------------------------------------------------------------------
def test_dynamics_scales_drawn_per_episode_and_applied():
    ranges = DynamicsRanges(mass_scale=(0.5, 2.0), friction_scale=(0.8, 1.2), gear_scale=(0.9, 1.1))
    core = SimCore(ENV, dynamics=ranges, perturb_seed=7)
    m = core.env.unwrapped.model
    mass0, fric0, gear0 = core._dynamics.mass.copy(), core._dynamics.friction.copy(), core._dynamics.gear.copy()
    draws = []
    for ep_seed in (0, 1, 0):
        core.reset(seed=ep_seed)
        s = core.scales
        draws.append(s)
        assert 0.5 <= s.mass_scale <= 2.0 and 0.8 <= s.friction_scale <= 1.2 and 0.9 <= s.gear_scale <= 1.1
        np.testing.assert_allclose(m.body_mass, mass0 * s.mass_scale)
        np.testing.assert_allclose(m.geom_friction, fric0 * s.friction_scale)
        np.testing.assert_allclose(m.actuator_gear, gear0 * s.gear_scale)
    assert draws[0] == draws[2] and draws[0] != draws[1]  # seeded by the episode's seed
    core.set_dynamics(DynamicsRanges())
    core.reset(seed=0)
    np.testing.assert_array_equal(m.body_mass, mass0)  # back to nominal exactly


def test_gear_scale_changes_the_motion():
    def run(scale):
        core = SimCore(ENV, dynamics=DynamicsRanges(gear_scale=(scale, scale)))
        core.reset(seed=0)
        for _ in range(20):
            r = core.step(np.full(6, 0.5))
        return r.raw_obs

    assert not np.allclose(run(1.0), run(2.0))


def test_dynamics_need_mujoco():
    core = SimCore("BipedalWalker-v3")
    with pytest.raises(ValueError, match="MuJoCo env"):
        core.set_dynamics(DynamicsRanges(mass_scale=(0.9, 1.1)))
    with pytest.raises(ValueError, match="0 < lo <= hi"):
        DynamicsRanges(mass_scale=(1.2, 0.8))


# --- the action rule ----------------------------------------------------------------------------------
def test_action_rule_rejects_and_clips():
    core = SimCore(ENV)
    core.reset(seed=0)
    with pytest.raises(ActionRejected, match="expects 6"):
        core.validate_action(np.zeros(5))
    with pytest.raises(ActionRejected, match="NaN or Inf at index 2"):
        core.validate_action([0, 0, np.nan, 0, 0, 0])
    with pytest.raises(ActionRejected):
        core.validate_action([0, 0, 0, 0, np.inf, 0])
    a, clipped = core.validate_action([2, -3, 0, 0, 0, 0.5])
    assert clipped and a.tolist() == [1, -1, 0, 0, 0, 0.5]
    assert (core.counters.rejected, core.counters.clipped) == (3, 1)
    with pytest.raises(ValueError, match=r"safe_action\[0\] = 2"):
        core.set_safe_action([2, 0, 0, 0, 0, 0])


def test_same_seed_same_episode_with_every_perturbation():
    def run():
        core = SimCore(ENV, action_noise=0.1, obs_noise=0.02, obs_latency_steps=1, action_latency_steps=2,
                       dynamics=DynamicsRanges(mass_scale=(0.8, 1.2)), perturb_seed=3)
        out = [core.reset(seed=4)]
        rng = np.random.default_rng(0)
        out += [core.step(rng.uniform(-1, 1, 6)).obs for _ in range(30)]
        return np.array(out)

    np.testing.assert_array_equal(run(), run())

"""SAC against its definition (Haarnoja et al. 2018): the squashed Gaussian's log-probability,
the temperature's direction, and log_std's clamp to [-20, 2].

The log-probability is checked against torch.distributions (Normal, then TanhTransform, then
the affine map to the action bounds), on the policy-file Actor and on the training fast path's
StackedActor; the clamp on both and on SAC's numpy exploration path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

from policies.arch import ActorSpec
from policies.networks import Actor, make_actor
from tests.rl_helpers import make_agent, random_batch
from training.config import TrainConfig
from training.sac import SAC
from training.stacked import StackedActor

LOW, HIGH = np.array([-3.0, 0.0, -1.0]), np.array([1.0, 1.0, 2.0])  # scale [2, 0.5, 1.5], offset [-1, 0.5, 0.5]


def reference_log_prob(mean: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor, low, high):
    """(action, log pi(action)) of a = scale * tanh(u) + offset, u ~ N(mean, exp(log_std)), by torch.distributions."""
    scale = torch.as_tensor((high - low) / 2, dtype=mean.dtype)
    offset = torch.as_tensor((high + low) / 2, dtype=mean.dtype)
    dist = TransformedDistribution(Normal(mean, log_std.exp()),
                                   [TanhTransform(cache_size=1), AffineTransform(offset, scale, cache_size=1)])
    u = mean + log_std.exp() * eps
    a = dist.transforms[1](dist.transforms[0](u))
    return a, dist.log_prob(a).sum(-1, keepdim=True)  # the cached inverses give back u exactly


def assert_log_prob_close(logp, want_logp, want_a, low, high) -> None:
    """logp within float32 noise of the exact log-probability, but for the code's guard against log(0):
    log(scale (1 - y^2) + 1e-6) exceeds log(scale (1 - y^2)) by at most 1e-6 / (scale (1 - y^2)) per dimension."""
    scale = torch.as_tensor((high - low) / 2, dtype=want_a.dtype)
    y = (want_a - torch.as_tensor((high + low) / 2, dtype=want_a.dtype)) / scale
    guard = (1e-6 / (scale * (1 - y * y))).sum(-1, keepdim=True)
    excess = want_logp - logp.to(want_logp.dtype)  # the guard makes the code's log-probability smaller
    worst = float((excess.abs() - guard).max())
    assert worst <= 2e-5, f"log-probability off the definition by {worst:.3g} beyond the guard's share"


def test_actor_log_prob_is_normal_then_tanh_then_scale():
    spec = ActorSpec.build("qmlp", 5, 3, 16, kappa=1.0, algo="sac")
    a = make_actor(spec, LOW, HIGH, seed=0)
    g = torch.Generator().manual_seed(1)
    x, eps = 0.3 * torch.randn(64, 5, generator=g), 0.7 * torch.randn(64, 3, generator=g)
    with torch.no_grad():
        act, logp = a.sample(x, eps)
        pre = a.pre_tanh(x)
    assert pre["log_std"].abs().max() < 2, "inside the clamp: this test is about the transform"
    want_a, want_logp = reference_log_prob(pre["mu"], pre["log_std"], eps, LOW, HIGH)
    torch.testing.assert_close(act, want_a, rtol=1e-6, atol=1e-6)
    assert_log_prob_close(logp, want_logp, want_a, LOW, HIGH)


def test_stacked_actor_log_prob_is_normal_then_tanh_then_scale():
    """The fast path, two seeds of different weights, each against its own distribution."""
    spec = ActorSpec.build("qmlp", 5, 3, 16, kappa=1.0, algo="sac")
    actors = [make_actor(spec, LOW, HIGH, seed=s) for s in (0, 1)]
    s = StackedActor(spec, 2, LOW, HIGH)
    for k, a in enumerate(actors):
        s.set_member(k, a.state_dict())
    g = torch.Generator().manual_seed(2)
    x, eps = 0.3 * torch.randn(2, 64, 5, generator=g), 0.7 * torch.randn(2, 64, 3, generator=g)
    with torch.no_grad():
        act, logp, _ = s.sample(s.flat.p, x, eps)
    for k, a in enumerate(actors):
        with torch.no_grad():
            pre = a.pre_tanh(x[k])
        assert pre["log_std"].abs().max() < 2, "inside the clamp: this test is about the transform"
        want_a, want_logp = reference_log_prob(pre["mu"], pre["log_std"], eps[k], LOW, HIGH)
        torch.testing.assert_close(act[k], want_a, rtol=1e-5, atol=1e-5)
        assert_log_prob_close(logp[k], want_logp, want_a, LOW, HIGH)


@pytest.mark.parametrize("target, direction", [(50.0, +1), (-50.0, -1)])
def test_alpha_moves_toward_the_target_entropy(target, direction):
    """J(alpha) = E[-alpha (log pi + H_target)]: a policy whose entropy is below the target raises alpha.

    A 1-d squashed Gaussian's entropy lies far inside (-50, 50), so target +50 must raise log(alpha) and
    -50 lower it; Adam's first step moves it by the learning rate, 3e-4.
    """
    agent = make_agent("sac", target_entropy=target)
    before = float(agent.state_dict()["log_alpha"]["log_alpha"][0])
    agent.update(random_batch())
    after = float(agent.state_dict()["log_alpha"]["log_alpha"][0])
    assert after - before == pytest.approx(direction * 3e-4, rel=1e-3)


# --- log_std's clamp -------------------------------------------------------------------------
RAW = [-25.0, -20.5, -19.5, 1.5, 2.5, 5.0]  # the log_std heads' output before the clamp
CLAMPED = [-20.0, -20.0, -19.5, 1.5, 2.0, 2.0]
EPS = [1.0, 1.0, 1.0, 0.5, 0.05, 0.05]  # small where std is large, so tanh does not saturate
MEAN = 0.1
CLAMP_LOW, CLAMP_HIGH = np.full(6, -1.0), np.full(6, 3.0)  # scale 2, offset 1


def clamp_actor(log_std) -> Actor:
    """An actor whose mean is 0.1 and whose log_std head outputs `log_std`, for every observation."""
    a = Actor(ActorSpec("qmlp", obs_dim=2, act_dim=6, hidden=4, n_f=1, algo="sac"), CLAMP_LOW, CLAMP_HIGH)
    with torch.no_grad():
        for p in a.parameters():
            p.zero_()
        a.mlp_heads["mu"].bias.fill_(MEAN)
        a.mlp_heads["log_std"].bias.copy_(torch.tensor(log_std))
    return a


def test_log_std_is_clamped_at_exactly_minus_20_and_2():
    x, eps = torch.zeros(1, 2), torch.tensor([EPS])
    want_a, want_logp = reference_log_prob(torch.full((1, 6), MEAN, dtype=torch.float64),
                                           torch.tensor([CLAMPED], dtype=torch.float64), eps.double(),
                                           CLAMP_LOW, CLAMP_HIGH)
    a = clamp_actor(RAW)
    s = StackedActor(a.spec, 1, CLAMP_LOW, CLAMP_HIGH)
    s.set_member(0, a.state_dict())
    with torch.no_grad():
        got = {"Actor.sample": a.sample(x, eps), "StackedActor.sample": s.sample(s.flat.p, x[None], eps[None])[:2]}
    for where, (act, logp) in got.items():
        torch.testing.assert_close(act.reshape(1, 6).double(), want_a, rtol=1e-5, atol=1e-5, msg=where)
        torch.testing.assert_close(logp.reshape(1, 1).double(), want_logp, rtol=0, atol=1e-3, msg=where)


def test_sac_exploration_clamps_log_std_at_2():
    """SAC.act (numpy): the same noise gives the same action for raw log_std 5.0 and 2.5 as for 2.0."""
    cfg = TrainConfig(env="Pendulum-v1", algo="sac", actor="qmlp", hidden=4, critic_hidden=4).resolved()
    gen = torch.Generator().manual_seed(0)
    agent = SAC(cfg, clamp_actor(RAW).spec, CLAMP_LOW, CLAMP_HIGH, [gen])
    actions = {}
    for name, log_std in (("raw", RAW), ("clamped", CLAMPED), ("inside", [v - 0.2 for v in CLAMPED])):
        agent.actor.set_member(0, clamp_actor(log_std).state_dict())
        gen.manual_seed(7)  # the same noise each time
        actions[name] = agent.act(np.zeros((1, 2), np.float32))[0]
    np.testing.assert_array_equal(actions["raw"], actions["clamped"])
    assert not np.allclose(actions["inside"][3:], actions["clamped"][3:]), "the noise shows in the action"
    assert math.isfinite(float(actions["raw"].sum()))

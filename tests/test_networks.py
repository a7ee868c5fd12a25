"""The actor family: exact quadratic branch, bounds, inits, and numpy/torch agreement."""

import numpy as np
import pytest
import torch

from policies.arch import ACTOR_KINDS, ActorSpec
from policies.networks import make_actor
from policies.numpy_actor import NumpyActor


def actor(kind="qmlp", algo="td3", init="auto", low=-1.0, high=1.0, obs=11, act=3, seed=0):
    spec = ActorSpec.build(kind, obs, act, 32, kappa=1.0, algo=algo)
    return make_actor(spec, np.full(act, low), np.full(act, high), init, seed=seed)


def test_quadratic_branch_is_exactly_quadratic():
    a = actor()
    x = torch.randn(64, 11, dtype=torch.float64)
    A = a.double()
    for t in (-3.0, 0.5, 2.0, 7.0):
        assert torch.allclose(A.quadratic_features(t * x), t**2 * A.quadratic_features(x), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ACTOR_KINDS)
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_outputs_within_bounds(kind, algo):
    a = actor(kind, algo, low=-0.4, high=0.4)
    x = 1e3 * torch.randn(256, 11)  # large inputs saturate tanh
    with torch.no_grad():
        out = a(x)
        assert out.abs().max() <= 0.4 + 1e-6
        if algo == "sac":
            s, logp = a.sample(x, torch.randn(256, 3))
            assert s.abs().max() <= 0.4 + 1e-6
            assert torch.isfinite(logp).all()


def test_asymmetric_bounds():
    spec = ActorSpec.build("qmlp", 4, 2, 16, kappa=1.0)
    a = make_actor(spec, [0.0, -2.0], [1.0, 0.0], seed=0)
    with torch.no_grad():
        out = a(100 * torch.randn(500, 4))
    assert (out[:, 0] >= 0).all() and (out[:, 0] <= 1).all()
    assert (out[:, 1] >= -2).all() and (out[:, 1] <= 0).all()


def test_sac_log_std_clamped():
    a = actor("qmlp", "sac")
    with torch.no_grad():
        for h in (a.mlp_heads["log_std"], a.W["log_std"]):
            h.bias.fill_(50.0)
        pre = a.pre_tanh(torch.zeros(1, 11))
    assert pre["log_std"].min() > 2
    eps = torch.zeros(1, 3)
    _, logp_hi = a.sample(torch.zeros(1, 11), eps)
    # clamped: log_std = 2 exactly enters log_prob
    assert torch.isfinite(logp_hi).all()


def one_step_grads(a):
    x = torch.randn(32, 11)
    loss = a(x).pow(2).sum() + (a(x) - 0.3).abs().sum()
    loss.backward()
    return {n: p.grad.clone() if p.grad is not None else torch.zeros_like(p) for n, p in a.named_parameters()}


def test_zeros_init_freezes_quadratic_branch_zero_output_learns():
    """The paper's Humanoid `zeros` init: A, B, W get no gradient, ever; `zero-output` moves them."""
    for init, frozen in (("zeros", True), ("zero-output", False)):
        a = actor(init=init, seed=1)
        before = {n: p.detach().clone() for n, p in a.named_parameters()}
        opt = torch.optim.SGD(a.parameters(), lr=0.1)
        for _ in range(3):  # a few steps, so A and B move too once W has (zero-output)
            opt.zero_grad()
            one_step_grads(a)
            opt.step()
        for name in ("A.weight", "B.weight", "W.mu.weight"):
            moved = not torch.equal(before[name], dict(a.named_parameters())[name])
            assert moved != frozen, f"{init}: {name} {'moved' if moved else 'did not move'}"
        assert not torch.equal(before["W.mu.bias"], a.W["mu"].bias)  # the bias b learns in both


def test_zeros_init_one_gradient_step():
    a = actor(init="zeros")
    g = one_step_grads(a)
    assert g["A.weight"].abs().max() == 0 and g["B.weight"].abs().max() == 0 and g["W.mu.weight"].abs().max() == 0
    b = actor(init="zero-output")
    g = one_step_grads(b)
    assert g["W.mu.weight"].abs().max() > 0


def test_xavier_is_sac_default():
    a = actor(algo="sac")
    assert torch.count_nonzero(a.l1.bias) == 0 and torch.count_nonzero(a.W["mu"].bias) == 0
    t = actor(algo="td3")
    assert torch.count_nonzero(t.l1.bias) > 0


@pytest.mark.parametrize("kind", ["mlp", "lmlp"])
@pytest.mark.parametrize("init", ["zeros", "zero-output"])
def test_init_needs_quadratic_branch(kind, init):
    with pytest.raises(ValueError, match=f"^init '{init}' acts on the quadratic branch; a {kind} actor has none$"):
        actor(kind, init=init)


@pytest.mark.parametrize("kind", ACTOR_KINDS)
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_numpy_actor_matches_torch(kind, algo):
    a = actor(kind, algo, low=-0.4, high=0.4)
    n = NumpyActor(a.spec, {k: v.detach().numpy() for k, v in a.state_dict().items()})
    x = np.random.default_rng(0).normal(size=(20, 11)).astype(np.float32)
    with torch.no_grad():
        ref = a(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(n(x), ref, atol=1e-5)
    np.testing.assert_allclose(n(x[0]), ref[0], atol=1e-5)

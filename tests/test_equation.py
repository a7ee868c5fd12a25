"""The paper's actor equation with hand-set numbers, on every path that computes it.

    a = scale * tanh( MLP(x) + W((A x) * (B x)) + b ) + offset          (TD3; SAC's mean)
    log_std = MLP_log_std(x) + W_log_std q                             (SAC)

The weights below are small numbers chosen so that every part shows in the result (a ReLU
that cuts, q = (Ax)*(Bx) with a negative entry, two action dimensions with different bounds);
the expected pre-tanh values are worked out by hand in the comments, not by any code under
test. Checked: policies.networks.Actor (TD3 and SAC heads), NumpyActor (what evaluation and
the ROS policy node run), and the training fast path's StackedActor (torch forward and the
numpy exploration path pre_tanh_np, two seeds side by side), and TD3's exploration action.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policies.arch import ActorSpec
from policies.networks import Actor
from policies.numpy_actor import NumpyActor
from training.config import TrainConfig
from training.stacked import StackedActor
from training.td3 import TD3

X = [1.0, 2.0]
LOW, HIGH = [-3.0, 0.0], [1.0, 1.0]  # scale = (high - low) / 2 = [2, 0.5], offset = (high + low) / 2 = [-1, 0.5]
SCALE, OFFSET = [2.0, 0.5], [-1.0, 0.5]

# MLP: l1 x + b1 = [1 + 0.5, -2 + 0.5] = [1.5, -1.5] -> relu [1.5, 0]
#      l2 h + b2 = [1.5 + 0, -1.5 + 0.25] -> relu [1.5, 0]
#      mu head:  [0.2 * 1.5 + 0.1, -0.4 * 1.5 + 0] = [0.4, -0.6]
# quadratic: A x = [1, 1 + 2] = [1, 3];  B x = [2, 1 - 2] = [2, -1];  q = [2, -3]
#      W q + b = [0.1 * 2 + 0.2 * -3 - 0.05, 0.05 * 2 + 0.1 * -3 + 0.3] = [-0.45, 0.1]
PRE_MU = [0.4 - 0.45, -0.6 + 0.1]  # [-0.05, -0.5]
# SAC's log_std: MLP head [-0.1 * 1.5 + 0.2, 0 - 0.1] = [0.05, -0.1];
#      W_log_std q + b = [0.3 * 2 + 0.1 * -3 + 0, 0 + 0.5 * -3 + 0.1] = [0.3, -1.4]
PRE_LOG_STD = [0.05 + 0.3, -0.1 - 1.4]  # [0.35, -1.5]
# L-MLP's linear branch: L x + c = [0.5 - 0.5 + 0.05, 0.1 * 2 + 0] = [0.05, 0.2]
PRE_LIN = [0.05, 0.2]

WEIGHTS = {
    "l1.weight": [[1.0, 0.0], [0.0, -1.0]], "l1.bias": [0.5, 0.5],
    "l2.weight": [[1.0, 1.0], [-1.0, 0.0]], "l2.bias": [0.0, 0.25],
    "mlp_heads.mu.weight": [[0.2, 0.3], [-0.4, 0.1]], "mlp_heads.mu.bias": [0.1, 0.0],
    "mlp_heads.log_std.weight": [[-0.1, 0.4], [0.0, 1.0]], "mlp_heads.log_std.bias": [0.2, -0.1],
    "A.weight": [[1.0, 0.0], [1.0, 1.0]], "B.weight": [[0.0, 1.0], [1.0, -1.0]],
    "W.mu.weight": [[0.1, 0.2], [0.05, 0.1]], "W.mu.bias": [-0.05, 0.3],
    "W.log_std.weight": [[0.3, 0.1], [0.0, 0.5]], "W.log_std.bias": [0.0, 0.1],
    "L.mu.weight": [[0.5, -0.25], [0.0, 0.1]], "L.mu.bias": [0.05, 0.0],
    "L.log_std.weight": [[0.0, 0.0], [0.0, 0.0]], "L.log_std.bias": [0.0, 0.0],
}
CASES = [("qmlp", "td3"), ("qmlp", "sac"), ("lqmlp", "td3"), ("lmlp", "td3")]


def spec_of(kind: str, algo: str) -> ActorSpec:
    return ActorSpec(kind, obs_dim=2, act_dim=2, hidden=2, n_f=2 if kind in ("qmlp", "lqmlp") else 0, algo=algo)


def expected_pre_mu(kind: str) -> list[float]:
    mlp = [0.4, -0.6]
    quad = [p - m for p, m in zip(PRE_MU, mlp, strict=True)]
    out = list(mlp)
    if kind in ("qmlp", "lqmlp"):
        out = [o + q for o, q in zip(out, quad, strict=True)]
    if kind in ("lmlp", "lqmlp"):
        out = [o + lin for o, lin in zip(out, PRE_LIN, strict=True)]
    return out


def expected_action(kind: str) -> np.ndarray:
    return np.array([s * math.tanh(p) + o for s, p, o in zip(SCALE, expected_pre_mu(kind), OFFSET, strict=True)])


def hand_actor(kind: str, algo: str) -> Actor:
    """An Actor holding the hand-set weights; its scale and offset are its own, from LOW and HIGH."""
    a = Actor(spec_of(kind, algo), LOW, HIGH)
    own = a.state_dict()
    state = {k: torch.tensor(v) for k, v in WEIGHTS.items() if k in own}
    assert set(state) == set(own) - {"action_scale", "action_offset"}, "every weight is hand-set"
    a.load_state_dict(state, strict=False)
    return a


@pytest.mark.parametrize("kind, algo", CASES)
def test_torch_actor_is_the_equation(kind, algo):
    a = hand_actor(kind, algo)
    with torch.no_grad():
        got = a(torch.tensor([X]))[0].numpy()
        pre = a.pre_tanh(torch.tensor([X]))
    np.testing.assert_allclose(got, expected_action(kind), rtol=1e-6, atol=1e-7)
    if algo == "sac":
        np.testing.assert_allclose(pre["log_std"][0].numpy(), PRE_LOG_STD, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("kind, algo", CASES)
def test_numpy_actor_is_the_equation(kind, algo):
    a = hand_actor(kind, algo)
    n = NumpyActor(a.spec, {k: v.numpy() for k, v in a.state_dict().items()})
    np.testing.assert_allclose(n(np.array(X, np.float32)), expected_action(kind), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("kind, algo", CASES)
def test_stacked_actor_is_the_equation_seed_by_seed(kind, algo):
    """Two seeds: seed 1's MLP head bias is 1 higher, so its pre-tanh is 1 higher and seed 0's unchanged."""
    a = hand_actor(kind, algo)
    s = StackedActor(a.spec, 2, LOW, HIGH)
    s.set_member(0, a.state_dict())
    other = dict(a.state_dict())
    other["mlp_heads.mu.bias"] = other["mlp_heads.mu.bias"] + 1.0
    s.set_member(1, other)
    pre0 = expected_pre_mu(kind)
    want_pre = np.array([pre0, [p + 1.0 for p in pre0]])
    x = np.array([X, X], np.float32)
    pre_np = s.pre_tanh_np(x)  # the exploration path: numpy on views of the training weights
    np.testing.assert_allclose(pre_np[:, :2], want_pre, rtol=1e-6, atol=1e-7)
    if algo == "sac":
        np.testing.assert_allclose(pre_np[:, 2:], [PRE_LOG_STD, PRE_LOG_STD], rtol=1e-6, atol=1e-7)
    xt = torch.from_numpy(x)[:, None, :]
    with torch.no_grad():  # the update's torch path: TD3's action, SAC's sample with zero noise (its mean)
        if algo == "td3":
            act = s.forward(s.flat.p, xt)[:, 0].numpy()
        else:
            act = s.sample(s.flat.p, xt, torch.zeros(2, 1, 2))[0][:, 0].numpy()
    want_act = np.array(SCALE) * np.tanh(want_pre) + np.array(OFFSET)
    np.testing.assert_allclose(act, want_act, rtol=1e-6, atol=1e-7)


def test_td3_exploration_action_is_the_equation_without_noise():
    """TD3.act with expl_noise 0 is the deterministic action of the equation (then clipped to the bounds)."""
    cfg = TrainConfig(env="Pendulum-v1", algo="td3", actor="qmlp", hidden=2, critic_hidden=4, expl_noise=0.0)
    spec = spec_of("qmlp", "td3")
    agent = TD3(cfg, spec, np.array(LOW), np.array(HIGH), [torch.Generator().manual_seed(0)])
    agent.actor.set_member(0, hand_actor("qmlp", "td3").state_dict())
    got = agent.act(np.array([X], np.float32), [np.random.default_rng(0)])[0]
    np.testing.assert_allclose(got, expected_action("qmlp"), rtol=1e-6, atol=1e-7)

"""The fast TD3/SAC updates equal the plain reference updates, parameter by parameter.

Same initial weights, same batches, same torch.Generator state: after the updates every
parameter (actors, critics, their targets, log_alpha) agrees to 1e-5. The seed-batched agent
(K = 2) is checked against two single-seed agents the same way.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.oracles.reference import ReferenceSAC, ReferenceTD3
from training.buffer import Batch
from training.config import TrainConfig
from training.trainer import actor_spec, make_agent

OBS, ACT = 17, 6
LOW, HIGH = -np.ones(ACT, np.float32), np.ones(ACT, np.float32) * 2  # offset != 0, scale != 1
TOL = 1e-5


def batches(n: int, K: int = 1, B: int = 100, seed: int = 0) -> list[Batch]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        nd = (torch.rand(K, B, 1, generator=g) > 0.1).float()
        act = torch.rand(K, B, ACT, generator=g) * 3 - 1
        out.append(Batch(torch.randn(K, B, OBS, generator=g), act, torch.randn(K, B, 1, generator=g),
                         torch.randn(K, B, OBS, generator=g), nd))
    return out


def config(algo: str, actor: str) -> TrainConfig:
    return TrainConfig(algo=algo, actor=actor, hidden=64, kappa=0.5, critic_hidden=64, init_alpha=0.5).resolved()


def fast_agent(cfg, seed: int = 0, K: int = 1):
    torch.manual_seed(seed)
    gens = [torch.Generator().manual_seed(seed + 100 + k) for k in range(K)]
    return make_agent(cfg, actor_spec(cfg, OBS, ACT), LOW, HIGH, gens, [seed + k for k in range(K)])


def close(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    err = (a - b).abs().max().item()
    assert err < TOL, f"{what}: max abs difference {err:.2e}"


def compare_critics(fast, k, q1, q2, target: bool) -> None:
    p = fast.critic_target.p if target else fast.critic.flat.p
    for j, ref in enumerate((q1, q2)):
        lin = [m for m in ref if isinstance(m, torch.nn.Linear)]
        for n, ((w, b), m) in enumerate(zip(fast.critic.member_linear_layers(2 * k + j, p), lin, strict=True)):
            close(w, m.weight, f"critic{j + 1}{' target' if target else ''} layer {n} weight")
            close(b, m.bias, f"critic{j + 1}{' target' if target else ''} layer {n} bias")


def compare_actor(sd: dict, module, what: str) -> None:
    for name, v in module.state_dict().items():
        close(sd[name], v, f"{what} {name}")


def seed_batch(b: Batch, k: int) -> Batch:
    return Batch(*(t[k] for t in b))


@pytest.mark.parametrize("actor", ["qmlp", "mlp", "lqmlp"])
def test_td3_fast_equals_reference(actor):
    cfg = config("td3", actor)
    fast = fast_agent(cfg)
    ref = ReferenceTD3(cfg, fast, torch.Generator().manual_seed(100))
    for b in batches(4):  # policy_delay 2: two actor updates, target updates, Adam bias correction at steps 1, 2
        fast.update(b)
        ref.update(seed_batch(b, 0))
    compare_actor(fast.actor_state_dict(0), ref.actor, "actor")
    compare_actor(fast.actor.member_state_dict(0, fast.actor_target.p), ref.actor_target, "actor target")
    compare_critics(fast, 0, ref.q1, ref.q2, target=False)
    compare_critics(fast, 0, ref.q1_target, ref.q2_target, target=True)


@pytest.mark.parametrize("actor", ["qmlp", "mlp", "lqmlp"])
def test_sac_fast_equals_reference(actor):
    cfg = config("sac", actor)
    fast = fast_agent(cfg)
    ref = ReferenceSAC(cfg, fast, torch.Generator().manual_seed(100))
    for b in batches(3):
        fast.update(b)
        ref.update(seed_batch(b, 0))
    compare_actor(fast.actor_state_dict(0), ref.actor, "actor")
    compare_critics(fast, 0, ref.q1, ref.q2, target=False)
    compare_critics(fast, 0, ref.q1_target, ref.q2_target, target=True)
    close(fast.log_alpha, ref.log_alpha.detach(), "log_alpha")


def test_the_check_can_fail():
    """A reference that differs (actor lr 1e-3 for 3e-4) is caught: the comparison is not vacuous."""
    cfg = config("td3", "qmlp")
    fast = fast_agent(cfg)
    ref = ReferenceTD3(TrainConfig(**{**cfg.__dict__, "actor_lr": 1e-3}), fast, torch.Generator().manual_seed(100))
    for b in batches(2):
        fast.update(b)
        ref.update(seed_batch(b, 0))
    with pytest.raises(AssertionError):
        compare_actor(fast.actor_state_dict(0), ref.actor, "actor")


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_seed_batched_equals_single_seeds(algo):
    """Seed k of a K = 2 agent evolves as a K = 1 agent with that seed, generator and batches."""
    cfg = config(algo, "qmlp")
    both = fast_agent(cfg, seed=3, K=2)
    singles = []
    for k in range(2):
        torch.manual_seed(3 + k)
        singles.append(make_agent(cfg, actor_spec(cfg, OBS, ACT), LOW, HIGH,
                                  [torch.Generator().manual_seed(103 + k)], [3 + k]))
    for b in batches(4, K=2):
        both.update(b)
        for k, s in enumerate(singles):
            s.update(Batch(*(t[k : k + 1] for t in b)))
    for k, s in enumerate(singles):
        got, want = both.state_dict(k), s.state_dict()
        for net in ("actor", "critic", "critic_target"):
            for name in want[net]:
                close(got[net][name], want[net][name], f"seed {k} {net} {name}")


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_first_format_checkpoints_still_load(algo):
    """Agent states of the first fast path (nn.Module critics, torch.optim Adam) load into this layout."""
    from policies.networks import Actor

    cfg = config(algo, "lqmlp")
    src = fast_agent(cfg, seed=1)
    for b in batches(3):
        src.update(b)
    new = src.state_dict()
    keys = [n for n, _ in Actor(src.spec, src.actor.low, src.actor.high).named_parameters()]

    def actor_sd(p):
        return src.actor.member_state_dict(0, p)

    def critic_sd(p):
        return {f"weights.{j}": p[f"W{j}"] for j in range(3)} | {f"biases.{j}": p[f"b{j}"] for j in range(3)}

    def adam(opt, named, order):
        return {"state": {i: {"step": opt["step"].reshape(1), "exp_avg": named(opt["exp_avg"])[k],
                              "exp_avg_sq": named(opt["exp_avg_sq"])[k]} for i, k in enumerate(order)},
                "param_groups": [{"params": list(range(len(order)))}]}

    ck = [f"weights.{j}" for j in range(3)] + [f"biases.{j}" for j in range(3)]
    old = {"actor": actor_sd(new["actor"]), "critic": critic_sd(new["critic"]),
           "critic_target": critic_sd(new["critic_target"]), "updates": new["updates"],
           "actor_opt": adam(new["actor_opt"], actor_sd, keys), "critic_opt": adam(new["critic_opt"], critic_sd, ck)}
    if algo == "td3":
        old["actor_target"] = actor_sd(new["actor_target"])
    else:
        old["log_alpha"] = new["log_alpha"]["log_alpha"]
        old["alpha_opt"] = adam(new["alpha_opt"], lambda x: {"log_alpha": x["log_alpha"]}, ["log_alpha"])
    dst = fast_agent(cfg, seed=2)
    dst.load_state_dict(old)
    got = dst.state_dict()
    for net in new:
        if isinstance(new[net], dict):
            for name, v in new[net].items():
                if isinstance(v, dict):
                    for n2, v2 in v.items():
                        close(got[net][name][n2], v2, f"{net} {name} {n2}")
                else:
                    close(got[net][name], v, f"{net} {name}")

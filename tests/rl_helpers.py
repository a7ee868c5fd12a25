"""Helpers for the RL-semantics tests: a small TD3/SAC agent, hand-set critics, a hand-made batch.

The agent's networks are set through its checkpoint state (`state_dict` / `load_state_dict`,
format 2: each network's parameters by name, seed-major), so the tests read and write only
what a checkpoint holds. Critics are W0 (2, obs+act, h), b0 (2, 1, h), W1 (2, h, h),
b1 (2, 1, h), W2 (2, h, 1), b2 (2, 1, 1): Q_i(s, a) = W2 relu(W1 relu(W0 [s, a] + b0) + b1) + b2.
"""

from __future__ import annotations

import numpy as np
import torch

from policies.arch import ActorSpec
from training.buffer import Batch
from training.config import TrainConfig
from training.sac import SAC
from training.td3 import TD3

OBS, ACT = 3, 1
LOW, HIGH = np.array([-2.0], np.float32), np.array([2.0], np.float32)  # scale 2, offset 0 (Pendulum's)


def make_agent(algo: str, seed: int = 0, **cfg) -> TD3 | SAC:
    """A one-seed agent for obs 3, action 1 in [-2, 2], tiny networks; cfg overrides TrainConfig fields."""
    c = TrainConfig(env="Pendulum-v1", algo=algo, actor="qmlp", hidden=8, critic_hidden=8, **cfg).resolved()
    spec = ActorSpec.build("qmlp", OBS, ACT, c.hidden, kappa=1.0, algo=algo)
    torch.manual_seed(seed)
    return (TD3 if algo == "td3" else SAC)(c, spec, LOW, HIGH, [torch.Generator().manual_seed(seed)])


def constant_critics(c1: float, c2: float, like: dict) -> dict:
    """Critic parameters (as in a checkpoint) with Q_1 = c1 and Q_2 = c2 everywhere."""
    out = {k: torch.zeros_like(v) for k, v in like.items()}
    out["b2"][0, 0, 0], out["b2"][1, 0, 0] = c1, c2
    return out


def action_critics(like: dict) -> dict:
    """Critic parameters with Q_1(s, a) = Q_2(s, a) = a (for |a| < 10): the target reveals the action."""
    out = {k: torch.zeros_like(v) for k, v in like.items()}
    out["W0"][:, OBS, 0] = 1.0  # hidden unit 0 reads the action ...
    out["b0"][:, 0, 0] = 10.0  # ... shifted to stay on relu's linear side
    out["W1"][:, 0, 0] = 1.0
    out["W2"][:, 0, 0] = 1.0
    out["b2"][:, 0, 0] = -10.0
    return out


def set_nets(agent, **nets: dict) -> None:
    """Replace some networks of the agent's checkpoint state (e.g. critic=..., critic_target=...)."""
    d = agent.state_dict()
    d.update(nets)
    agent.load_state_dict(d)


def zeros_like(net: dict) -> dict:
    return {k: torch.zeros_like(v) for k, v in net.items()}


def hand_batch(reward, not_done, seed: int = 0) -> Batch:
    """A (1, B) batch with the given rewards and not_done flags; observations and actions random."""
    g = torch.Generator().manual_seed(seed)
    B = len(reward)
    return Batch(torch.randn(1, B, OBS, generator=g), torch.rand(1, B, ACT, generator=g) * 4 - 2,
                 torch.tensor(reward, dtype=torch.float32).view(1, B, 1), torch.randn(1, B, OBS, generator=g),
                 torch.tensor(not_done, dtype=torch.float32).view(1, B, 1))


def random_batch(B: int = 32, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return hand_batch(torch.randn(B, generator=g).tolist(), [1.0] * B, seed)

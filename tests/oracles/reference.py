"""The plain reference updates of TD3 and SAC: what the fast path must equal.

Written the way the textbook implementations are (Fujimoto's TD3, the SAC authors' code,
Stable-Baselines3): the policies.networks.Actor module, two separate nn.Sequential critics,
plain torch.optim.Adam (neither fused nor foreach), a Python-loop Polyak update and autograd
through everything. Random draws come from the same torch.Generator in the same order as
the fast path (TD3: target noise; SAC: next-action noise, then actor noise), so the same
batch, initial weights and generator state give the same parameters after an update.
A test oracle (tests/test_speed_equivalence.py), not part of the package.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from policies.networks import Actor
from training.buffer import Batch
from training.config import TrainConfig


def make_critic(layers: list[tuple[torch.Tensor, torch.Tensor]]) -> nn.Sequential:
    """An nn.Sequential critic with the given (weight (out, in), bias) per layer."""
    lin = [nn.Linear(w.shape[1], w.shape[0]) for w, _ in layers]
    with torch.no_grad():
        for m, (w, b) in zip(lin, layers, strict=True):
            m.weight.copy_(w)
            m.bias.copy_(b)
    return nn.Sequential(lin[0], nn.ReLU(), lin[1], nn.ReLU(), lin[2])


def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for tp, p in zip(target.parameters(), source.parameters(), strict=True):
            tp.mul_(1 - tau).add_(tau * p)


def plain_adam(params, lr: float) -> torch.optim.Adam:
    return torch.optim.Adam(params, lr=lr, foreach=False, fused=False)


def q_of(critic: nn.Module, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return critic(torch.cat([obs, action], dim=-1))


class ReferenceTD3:
    """TD3 with the initial weights of a fast TD3 agent (seed 0 of it)."""

    def __init__(self, cfg: TrainConfig, fast, generator: torch.Generator) -> None:
        self.cfg, self.g = cfg, generator
        self.actor = Actor(fast.spec, fast.actor.low, fast.actor.high)
        self.actor.load_state_dict(fast.actor_state_dict(0))
        self.actor_target = copy.deepcopy(self.actor)
        self.q1 = make_critic(fast.critic.member_linear_layers(0))
        self.q2 = make_critic(fast.critic.member_linear_layers(1))
        self.q1_target, self.q2_target = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.actor_opt = plain_adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = plain_adam([*self.q1.parameters(), *self.q2.parameters()], cfg.critic_lr)
        self.scale, self.offset = self.actor.action_scale, self.actor.action_offset
        self.updates = 0

    def update(self, b: Batch) -> None:
        cfg = self.cfg
        with torch.no_grad():
            noise = (torch.randn(b.action.shape, generator=self.g) * cfg.target_noise * self.scale)
            noise = torch.max(torch.min(noise, cfg.noise_clip * self.scale), -cfg.noise_clip * self.scale)
            next_a = torch.max(torch.min(self.actor_target(b.next_obs) + noise, self.offset + self.scale),
                               self.offset - self.scale)
            q_next = torch.min(q_of(self.q1_target, b.next_obs, next_a), q_of(self.q2_target, b.next_obs, next_a))
            y = b.reward + b.not_done * cfg.gamma * q_next
        critic_loss = F.mse_loss(q_of(self.q1, b.obs, b.action), y) + F.mse_loss(q_of(self.q2, b.obs, b.action), y)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.updates += 1
        if self.updates % cfg.policy_delay == 0:
            actor_loss = -q_of(self.q1, b.obs, self.actor(b.obs)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            polyak(self.actor_target, self.actor, cfg.tau)
            polyak(self.q1_target, self.q1, cfg.tau)
            polyak(self.q2_target, self.q2, cfg.tau)


class ReferenceSAC:
    """SAC with automatic entropy tuning, with the initial weights of a fast SAC agent (seed 0)."""

    def __init__(self, cfg: TrainConfig, fast, generator: torch.Generator) -> None:
        self.cfg, self.g = cfg, generator
        self.actor = Actor(fast.spec, fast.actor.low, fast.actor.high)
        self.actor.load_state_dict(fast.actor_state_dict(0))
        self.q1 = make_critic(fast.critic.member_linear_layers(0))
        self.q2 = make_critic(fast.critic.member_linear_layers(1))
        self.q1_target, self.q2_target = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.tensor([math.log(cfg.init_alpha)], requires_grad=True)
        self.target_entropy = -float(fast.spec.act_dim) if cfg.target_entropy is None else cfg.target_entropy
        self.actor_opt = plain_adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = plain_adam([*self.q1.parameters(), *self.q2.parameters()], cfg.critic_lr)
        self.alpha_opt = plain_adam([self.log_alpha], cfg.alpha_lr)

    def update(self, b: Batch) -> None:
        cfg = self.cfg
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_a, next_logp = self.actor.sample(b.next_obs, torch.randn(b.action.shape, generator=self.g))
            q_next = torch.min(q_of(self.q1_target, b.next_obs, next_a), q_of(self.q2_target, b.next_obs, next_a))
            y = b.reward + b.not_done * cfg.gamma * (q_next - alpha * next_logp)
        critic_loss = F.mse_loss(q_of(self.q1, b.obs, b.action), y) + F.mse_loss(q_of(self.q2, b.obs, b.action), y)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        a, logp = self.actor.sample(b.obs, torch.randn(b.action.shape, generator=self.g))
        actor_loss = (alpha * logp - torch.min(q_of(self.q1, b.obs, a), q_of(self.q2, b.obs, a))).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()  # also leaves gradients on the critics; zeroed before their next step
        self.actor_opt.step()

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()

        polyak(self.q1_target, self.q1, cfg.tau)
        polyak(self.q2_target, self.q2, cfg.tau)

"""SAC (Haarnoja et al. 2018) with automatic entropy tuning and any actor of the family.

The update reads top to bottom: critic, actor, temperature, targets (the order of the
authors' SAC code). The same mathematics as `training.reference.reference_sac_update`.
"""

from __future__ import annotations

import copy
import math

import torch

from policies.arch import ActorSpec
from policies.networks import make_actor

from .buffer import Batch
from .config import TrainConfig
from .critics import StackedCritics, make_adam, polyak_update


class SAC:
    def __init__(self, cfg: TrainConfig, spec: ActorSpec, low, high, generator: torch.Generator) -> None:
        self.cfg, self.g = cfg, generator
        self.actor = make_actor(spec, low, high, cfg.init)
        self.critic = StackedCritics(spec.obs_dim, spec.act_dim, cfg.critic_hidden, 2, init="xavier")
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        self.critic_target_params = list(self.critic_target.parameters())
        self.log_alpha = torch.tensor([math.log(cfg.init_alpha)], requires_grad=True)
        self.target_entropy = -float(spec.act_dim) if cfg.target_entropy is None else cfg.target_entropy
        self.actor_opt = make_adam(self.actor_params, cfg.actor_lr)
        self.critic_opt = make_adam(self.critic_params, cfg.critic_lr)
        self.alpha_opt = make_adam([self.log_alpha], cfg.alpha_lr)
        self.act_dim = spec.act_dim
        self.updates = 0
        self.last = {}

    def act(self, obs: torch.Tensor, rng) -> torch.Tensor:
        """Exploration action: a sample of the squashed Gaussian policy."""
        with torch.inference_mode():
            eps = torch.randn((*obs.shape[:-1], self.act_dim), generator=self.g)
            return self.actor.sample(obs, eps)[0]

    def update(self, b: Batch) -> None:
        cfg = self.cfg
        alpha = self.log_alpha.detach().exp()
        # --- critic: y = r + gamma (1 - terminal) (min_i Q'_i(s', a') - alpha log pi(a'|s')) ---
        with torch.no_grad():
            next_a, next_logp = self.actor.sample(b.next_obs, torch.randn(b.action.shape, generator=self.g))
            q_next = self.critic_target(b.next_obs, next_a).amin(0) - alpha * next_logp
            y = b.reward + b.not_done * cfg.gamma * q_next
        q = self.critic(b.obs, b.action)
        critic_loss = (q - y).pow(2).mean(dim=(1, 2)).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        # --- actor: minimise alpha log pi(a|s) - min_i Q_i(s, a), a ~ pi(.|s) reparameterised ---
        a, logp = self.actor.sample(b.obs, torch.randn(b.action.shape, generator=self.g))
        actor_loss = (alpha * logp - self.critic(b.obs, a).amin(0)).mean()
        grads = torch.autograd.grad(actor_loss, self.actor_params)
        for p, g in zip(self.actor_params, grads, strict=True):
            p.grad = g
        self.actor_opt.step()
        # --- temperature: alpha tracks the target entropy ---
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
        # --- targets ---
        with torch.no_grad():
            polyak_update(self.critic_target_params, self.critic_params, cfg.tau)
        self.updates += 1
        self.last.update(critic_loss=critic_loss.detach(), actor_loss=actor_loss.detach(), alpha=alpha)

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "alpha_opt": self.alpha_opt.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(), "updates": self.updates}

    def load_state_dict(self, d: dict) -> None:
        for k in ("actor", "critic", "critic_target", "actor_opt", "critic_opt", "alpha_opt"):
            getattr(self, k).load_state_dict(d[k])
        with torch.no_grad():
            self.log_alpha.copy_(d["log_alpha"])
        self.updates = int(d["updates"])

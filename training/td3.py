"""TD3 (Fujimoto et al. 2018) with any actor of the family; the fast update path.

The update reads top to bottom: critic, then every `policy_delay` updates the actor and
the targets. The same mathematics as `training.reference.reference_td3_update`, which
a test checks parameter by parameter.
"""

from __future__ import annotations

import copy

import torch

from policies.arch import ActorSpec
from policies.networks import make_actor

from .buffer import Batch
from .config import TrainConfig
from .critics import StackedCritics, make_adam, polyak_update


class TD3:
    def __init__(self, cfg: TrainConfig, spec: ActorSpec, low, high, generator: torch.Generator) -> None:
        self.cfg, self.g = cfg, generator
        self.actor = make_actor(spec, low, high, cfg.init)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic = StackedCritics(spec.obs_dim, spec.act_dim, cfg.critic_hidden, 2, init="torch")
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        self.actor_target_params = list(self.actor_target.parameters())
        self.critic_target_params = list(self.critic_target.parameters())
        self.actor_opt = make_adam(self.actor_params, cfg.actor_lr)
        self.critic_opt = make_adam(self.critic_params, cfg.critic_lr)
        scale = self.actor.action_scale
        self.noise_std, self.noise_clip = cfg.target_noise * scale, cfg.noise_clip * scale
        self.low, self.high = self.actor.action_offset - scale, self.actor.action_offset + scale
        self.updates = 0
        self.last = {}

    def act(self, obs: torch.Tensor, rng) -> torch.Tensor:
        """Exploration action: actor + N(0, expl_noise * scale), clipped to the bounds."""
        with torch.inference_mode():
            a = self.actor(obs)
        noise = torch.from_numpy(rng.normal(0.0, self.cfg.expl_noise, a.shape[-1]).astype("float32"))
        return torch.clamp(a + noise * self.actor.action_scale, self.low, self.high)

    def update(self, b: Batch) -> None:
        cfg = self.cfg
        # --- critic: y = r + gamma (1 - terminal) min_i Q'_i(s', pi'(s') + clipped noise) ---
        with torch.no_grad():
            noise = torch.randn(b.action.shape, generator=self.g) * self.noise_std
            noise = torch.maximum(torch.minimum(noise, self.noise_clip), -self.noise_clip)
            next_a = torch.clamp(self.actor_target(b.next_obs) + noise, self.low, self.high)
            y = b.reward + b.not_done * cfg.gamma * self.critic_target(b.next_obs, next_a).amin(0)
        q = self.critic(b.obs, b.action)
        critic_loss = (q - y).pow(2).mean(dim=(1, 2)).sum()  # mse(Q1, y) + mse(Q2, y)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.updates += 1
        self.last["critic_loss"] = critic_loss.detach()
        if self.updates % cfg.policy_delay:
            return
        # --- actor: maximise Q1(s, pi(s)); gradients for the actor's parameters only ---
        actor_loss = -self.critic(b.obs, self.actor(b.obs), members=slice(0, 1)).mean()
        grads = torch.autograd.grad(actor_loss, self.actor_params)
        for p, g in zip(self.actor_params, grads, strict=True):
            p.grad = g
        self.actor_opt.step()
        self.last["actor_loss"] = actor_loss.detach()
        # --- targets ---
        with torch.no_grad():
            polyak_update(self.actor_target_params, self.actor_params, cfg.tau)
            polyak_update(self.critic_target_params, self.critic_params, cfg.tau)

    # --- checkpoints ---------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "actor_target": self.actor_target.state_dict(),
                "critic": self.critic.state_dict(), "critic_target": self.critic_target.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "updates": self.updates}

    def load_state_dict(self, d: dict) -> None:
        for k in ("actor", "actor_target", "critic", "critic_target", "actor_opt", "critic_opt"):
            getattr(self, k).load_state_dict(d[k])
        self.updates = int(d["updates"])

"""TD3 (Fujimoto et al. 2018) with any actor of the family; the fast update path.

The update reads top to bottom: critic, then every `policy_delay` updates the actor and
the targets. It runs K seeds at once (K = 1 for a single run): every tensor has a leading
seed dimension, each seed has its own networks, optimiser entries and torch.Generator, and
the seeds' losses are summed, which leaves each seed's gradient its own. The same
mathematics as the plain ReferenceTD3 of tests/oracles/reference.py, which a test checks parameter by
parameter.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from policies.arch import ActorSpec

from .buffer import Batch
from .config import TrainConfig
from .critics import StackedCritics, critic_input, members
from .optim import Scratch, polyak_update
from .stacked import StackedAgent

Q = StackedCritics


class TD3(StackedAgent):
    critic_init = "torch"

    def __init__(self, cfg: TrainConfig, spec: ActorSpec, low, high, generators: list[torch.Generator],
                 seeds: list[int] | None = None, critic_obs_dim: int | None = None) -> None:
        super().__init__(cfg, spec, low, high, generators, seeds, critic_obs_dim)
        self.actor_target = self.actor.flat.clone()
        scale = self.actor.scale
        self.noise_std, self.noise_clip = cfg.target_noise * scale, cfg.noise_clip * scale
        self._neg_noise_clip = -self.noise_clip
        self.nets = {"actor": self.actor.flat, "actor_target": self.actor_target, "critic": self.critic.flat,
                     "critic_target": self.critic_target}
        self.opts = {"actor_opt": (self.actor_opt, self.actor.flat), "critic_opt": (self.critic_opt, self.critic.flat)}
        self._scale_np, self._offset_np = self.actor.scale.numpy(), self.actor.offset.numpy()
        self._low_np, self._high_np = self.actor.low.numpy(), self.actor.high.numpy()
        self._q1p = members(self.critic.flat.p, slice(0, None, 2))  # the first critic of every seed (views)
        self._scratch: Scratch = {}
        """the tensors `update` writes its intermediate results into (training.optim.scratch)"""
        self._dq1: Tensor | None = None
        """d(-mean Q1)/dQ1 = -1/B everywhere, the same every update"""

    def act(self, obs: np.ndarray, rngs: list[np.random.Generator]) -> np.ndarray:
        """Exploration actions (K, act): actor + N(0, expl_noise * scale), clipped to the bounds."""
        # in place, in float32, in the order scale * tanh(pre) + offset + noise * scale: one array each
        a = np.tanh(self.actor.pre_tanh_np(obs))
        a *= self._scale_np
        a += self._offset_np
        noise = np.empty((len(rngs), self.act_dim), np.float32)
        for k, rng in enumerate(rngs):
            noise[k] = rng.normal(0.0, self.cfg.expl_noise, self.act_dim)
        noise *= self._scale_np
        noise += a
        return np.clip(noise, self._low_np, self._high_np, out=noise)

    def losses(self) -> dict[str, Tensor]:
        """The last update's losses per seed (K,): critic mse(Q1, y) + mse(Q2, y), actor -mean Q1(s, pi(s))."""
        out = {}
        if "critic" in self._for_losses:
            diff, B = self._for_losses["critic"]
            out["critic_loss"] = diff.mul(B / 2.0).square().mean(dim=(2, 3)).sum(1)
        if "actor" in self._for_losses:
            out["actor_loss"] = -self._for_losses["actor"].mean(dim=(1, 2))
        return out

    @torch.inference_mode()
    def update(self, b: Batch) -> None:
        cfg, K, B = self.cfg, self.K, b.obs.shape[1]
        actor, pc, ws = self.actor, self.critic.flat.p, self._scratch
        # --- critic: y = r + gamma (1 - terminal) min_i Q'_i(s', pi'(s') + clipped noise) ---
        noise = self.randn(B).mul_(self.noise_std)
        noise = torch.maximum(torch.minimum(noise, self.noise_clip, out=noise), self._neg_noise_clip, out=noise)
        next_a = actor.forward(self.actor_target.p, self.actor_obs(b.next_obs), ws)
        next_a = torch.clamp(next_a.add_(noise), actor.low, actor.high, out=next_a)
        q_next, _ = Q.forward(self.critic_target.p, critic_input(b.next_obs, next_a, 2, ws),
                              ws)
        y = torch.addcmul(b.reward, b.not_done, q_next.view(K, 2, B, 1).amin(1), value=cfg.gamma)
        q, saved = Q.forward(pc, critic_input(b.obs, b.action, 2, ws), ws)
        diff = q.view(K, 2, B, 1) - y.unsqueeze(1)
        Q.backward(pc, saved, diff.mul_(2.0 / B).view(2 * K, B, 1), self.critic.flat.g,
                   bufs=ws)  # d loss / d Q
        self.critic_opt.step()
        self.updates += 1
        self._for_losses["critic"] = (diff, B)  # diff now holds (2 / B) (Q - y)
        if self.updates % cfg.policy_delay:
            return
        # --- actor: maximise Q1(s, pi(s)); backpropagate through Q1 to the action, then the actor ---
        pa = actor.flat.p
        a, a_saved = actor.forward_train(pa, self.actor_obs(b.obs), ws)
        q1p = self._q1p
        q1, saved = Q.forward(q1p, critic_input(b.obs, a, 1, ws), ws)
        if self._dq1 is None or self._dq1.shape != q1.shape:
            self._dq1 = torch.full_like(q1, -1.0 / B)
        dx = Q.backward(q1p, saved, self._dq1, None, need_input_grad=True, bufs=ws)
        assert dx is not None
        actor.backward_action(pa, a_saved, dx[..., self.obs_dim:], actor.flat.g, ws)
        self.actor_opt.step()
        self._for_losses["actor"] = q1.clone()  # q1 is a scratch tensor, which the next update overwrites
        # --- targets ---
        polyak_update(self.actor_target, self.actor.flat, cfg.tau)
        polyak_update(self.critic_target, self.critic.flat, cfg.tau)

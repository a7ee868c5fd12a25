"""SAC (Haarnoja et al. 2018) with automatic entropy tuning and any actor of the family.

The update reads top to bottom: critic, actor, temperature, targets (the order of the
authors' SAC code). Like TD3 it runs K seeds at once (K = 1 for a single run), each with its
own networks, log_alpha and torch.Generator. The same mathematics as the plain ReferenceSAC of
tests/oracles/reference.py, which a test checks parameter by parameter.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from policies.arch import ActorSpec
from policies.networks import LOG_STD_MAX, LOG_STD_MIN

from .buffer import Batch
from .config import TrainConfig
from .critics import StackedCritics, critic_input
from .optim import Adam, FlatParams, Scratch, polyak_update
from .stacked import StackedAgent

Q = StackedCritics


class SAC(StackedAgent):
    critic_init = "xavier"

    def __init__(self, cfg: TrainConfig, spec: ActorSpec, low, high, generators: list[torch.Generator],
                 seeds: list[int] | None = None, critic_obs_dim: int | None = None) -> None:
        super().__init__(cfg, spec, low, high, generators, seeds, critic_obs_dim)
        self.alpha_flat = FlatParams({"log_alpha": (self.K,)})
        self.alpha_flat.data.fill_(math.log(cfg.init_alpha))
        self.log_alpha = self.alpha_flat.p["log_alpha"]
        self.target_entropy = -float(spec.act_dim) if cfg.target_entropy is None else cfg.target_entropy
        self.alpha_opt = Adam(self.alpha_flat, cfg.alpha_lr)
        self.nets = {"actor": self.actor.flat, "critic": self.critic.flat, "critic_target": self.critic_target,
                     "log_alpha": self.alpha_flat}
        self.opts = {"actor_opt": (self.actor_opt, self.actor.flat), "critic_opt": (self.critic_opt, self.critic.flat),
                     "alpha_opt": (self.alpha_opt, self.alpha_flat)}
        self._scale_np, self._offset_np = self.actor.scale.numpy(), self.actor.offset.numpy()
        self._scratch: Scratch = {}
        """the tensors `update` writes its intermediate results into (training.optim.scratch)"""

    def act(self, obs: np.ndarray, rngs=None) -> np.ndarray:
        """Exploration actions (K, act): a sample of the squashed Gaussian policy (noise from seed k's generator)."""
        eps = self.randn(1)[:, 0].numpy()
        pre = self.actor.pre_tanh_np(obs)
        # in place, in float32: tanh(mean + exp(log_std) eps) * scale + offset
        a = np.clip(pre[:, self.act_dim :], LOG_STD_MIN, LOG_STD_MAX)
        np.exp(a, out=a)
        a *= eps
        a += pre[:, : self.act_dim]
        np.tanh(a, out=a)
        a *= self._scale_np
        a += self._offset_np
        return a

    @torch.inference_mode()
    def update(self, b: Batch) -> None:
        cfg, K, B = self.cfg, self.K, b.obs.shape[1]
        actor, pc, ws = self.actor, self.critic.flat.p, self._scratch
        alpha = self.log_alpha.exp().view(K, 1, 1)
        # --- critic: y = r + gamma (1 - terminal) (min_i Q'_i(s', a') - alpha log pi(a'|s')) ---
        pa = actor.flat.p
        next_a, next_logp, _ = actor.sample(pa, self.actor_obs(b.next_obs), self.randn(B), ws)
        q_next, _ = Q.forward(self.critic_target.p, critic_input(b.next_obs, next_a, 2, ws),
                              ws)
        soft_next = torch.addcmul(q_next.view(K, 2, B, 1).amin(1), alpha, next_logp, value=-1.0)
        y = torch.addcmul(b.reward, b.not_done, soft_next, value=cfg.gamma)
        q, saved = Q.forward(pc, critic_input(b.obs, b.action, 2, ws), ws)
        diff = q.view(K, 2, B, 1) - y.unsqueeze(1)
        Q.backward(pc, saved, diff.mul_(2.0 / B).view(2 * K, B, 1), self.critic.flat.g, bufs=ws)
        self.critic_opt.step()
        # --- actor: minimise alpha log pi(a|s) - min_i Q_i(s, a), a ~ pi(.|s) reparameterised ---
        a, logp, a_saved = actor.sample(pa, self.actor_obs(b.obs), self.randn(B), ws)
        q, saved = Q.forward(pc, critic_input(b.obs, a, 2, ws), ws)
        q = q.view(K, 2, B, 1)
        q_min = q.amin(1, keepdim=True)
        is_min = (q == q_min).float()  # amin's gradient: shared evenly between tied critics
        dq = is_min.div_(is_min.sum(1, keepdim=True)).mul_(-1.0 / B)
        dx = Q.backward(pc, saved, dq.view(2 * K, B, 1), None, need_input_grad=True, bufs=ws)
        assert dx is not None
        da = dx[..., self.obs_dim:].reshape(K, 2, B, self.act_dim).sum(1)
        actor.backward_sample(pa, a_saved, alpha / B, da, actor.flat.g, ws)
        self.actor_opt.step()
        # --- temperature: alpha tracks the target entropy; d/dlog_alpha of -log_alpha (log pi + H) ---
        torch.mean(logp + self.target_entropy, dim=(1, 2), out=self.alpha_flat.g["log_alpha"]).neg_()
        self.alpha_opt.step()
        # --- targets ---
        polyak_update(self.critic_target, self.critic.flat, cfg.tau)
        self.updates += 1
        self._for_losses = {"diff": diff, "B": B, "alpha": alpha, "logp": logp, "q_min": q_min}

    def losses(self) -> dict[str, Tensor]:
        """The last update's losses per seed (K,): critic mse(Q1, y) + mse(Q2, y), actor, and alpha."""
        if not self._for_losses:
            return {}
        f = self._for_losses
        return {"critic_loss": f["diff"].mul(f["B"] / 2.0).square().mean(dim=(2, 3)).sum(1),
                "actor_loss": (f["alpha"] * f["logp"]).mean(dim=(1, 2)) - f["q_min"].mean(dim=(1, 2, 3)),
                "alpha": f["alpha"].view(self.K)}

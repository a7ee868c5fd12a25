"""The actor family as torch modules: MLP, Q-MLP, L-MLP, LQ-MLP; deterministic or Gaussian.

    Q-MLP (TD3):  a = scale * tanh( MLP(x) + W((A x) * (B x)) + b ) + offset
    Q-MLP (SAC):  mean    = MLP_mu(x)      + W_mu q,      q = (A x) * (B x)
                  log_std = MLP_log_std(x) + W_log_std q, clamped to [-20, 2]
                  a = scale * tanh(mean + std * eps) + offset;  deterministic: tanh(mean)

A and B are bias-free linear maps N -> n_f; each W head has a bias. The L-MLP adds
`L x + c` instead, the LQ-MLP both. tanh is applied once, to the sum (paper section IV).
`scale` and `offset` map (-1, 1) to the env's action bounds and are buffers of the module,
so they travel with the weights.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .arch import ActorSpec, has_linear, has_quadratic

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
INITS = ("auto", "torch", "xavier", "zeros", "zero-output")
"""auto: the paper's per algorithm (TD3: torch defaults, SAC: Xavier for MLP and heads);
torch / xavier: force that base; zeros: the paper's Humanoid init (A, B and b zero, which
freezes the quadratic branch: see init_actor); zero-output: W = 0 so the branch starts at
zero output but still learns."""


class Actor(nn.Module):
    """One actor of the family; which branches exist follows `spec.kind`."""

    def __init__(self, spec: ActorSpec, action_low, action_high) -> None:
        super().__init__()
        self.spec = spec
        N, n_h, act = spec.input_dim, spec.hidden, spec.act_dim  # obs_dim, or more with an observation history
        self.l1 = nn.Linear(N, n_h)
        self.l2 = nn.Linear(n_h, n_h)
        self.mlp_heads = nn.ModuleDict({h: nn.Linear(n_h, act) for h in spec.heads})
        if has_quadratic(spec.kind):
            self.A = nn.Linear(N, spec.n_f, bias=False)
            self.B = nn.Linear(N, spec.n_f, bias=False)
            self.W = nn.ModuleDict({h: nn.Linear(spec.n_f, act) for h in spec.heads})
        if has_linear(spec.kind):
            self.L = nn.ModuleDict({h: nn.Linear(N, act) for h in spec.heads})
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(act)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(act)
        if not torch.all(torch.isfinite(low) & torch.isfinite(high) & (high > low)):
            raise ValueError(f"action bounds must be finite with high > low, got low={low.tolist()} high={high.tolist()}")
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_offset", (high + low) / 2)

    def quadratic_features(self, x: Tensor) -> Tensor:
        """q = (A x) * (B x), element-wise; exactly quadratic in x (no bias, no activation)."""
        return self.A(x) * self.B(x)

    def pre_tanh(self, x: Tensor) -> dict[str, Tensor]:
        """Each head's value before tanh: MLP head + quadratic head + linear head."""
        z = torch.relu(self.l2(torch.relu(self.l1(x))))
        out = {h: self.mlp_heads[h](z) for h in self.spec.heads}
        if has_quadratic(self.spec.kind):
            q = self.quadratic_features(x)
            out = {h: out[h] + self.W[h](q) for h in out}
        if has_linear(self.spec.kind):
            out = {h: out[h] + self.L[h](x) for h in out}
        return out

    def forward(self, x: Tensor) -> Tensor:
        """The deterministic action: scale * tanh(mean) + offset (TD3 and SAC alike)."""
        return self.action_scale * torch.tanh(self.pre_tanh(x)["mu"]) + self.action_offset

    def sample(self, x: Tensor, eps: Tensor) -> tuple[Tensor, Tensor]:
        """SAC's reparameterised sample with noise `eps` ~ N(0, 1): (action, log_prob (B, 1)).

        log_prob includes the tanh and scale change of variables,
        log pi(a|s) = log N(u; mean, std) - sum log(scale * (1 - tanh(u)^2) + 1e-6).
        """
        pre = self.pre_tanh(x)
        mean, log_std = pre["mu"], pre["log_std"].clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        u = mean + std * eps
        y = torch.tanh(u)
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob = log_prob - torch.log(self.action_scale * (1 - y.pow(2)) + 1e-6).sum(-1, keepdim=True)
        return self.action_scale * y + self.action_offset, log_prob


def init_actor(actor: Actor, init: str = "auto") -> Actor:
    """Apply an initialisation in place and return the actor.

    - torch (the paper's TD3): PyTorch defaults, Kaiming-uniform, everywhere.
    - xavier (the paper's SAC): Xavier-uniform, zero bias, for the MLP and the W and L heads;
      A and B keep PyTorch defaults, as in the authors' code.
    - auto: torch for TD3, xavier for SAC.
    - zeros (the paper's Humanoid runs): on top of auto, A = B = 0 and the W biases = 0.
      This freezes the quadratic branch for good: q = (Ax)*(Bx) = 0, so dL/dW = 0, and
      dL/dA = (W^T g) * (B x) x^T = 0 because B x = 0 (and likewise for B). Only the W
      biases learn. Kept because it is what the paper ran; prefer zero-output.
    - zero-output: on top of auto, W = 0 (weights and biases). The branch outputs 0 at
      first, dL/dW = g q^T is non-zero, and A and B get gradient once W has moved.
    """
    if init not in INITS:
        raise ValueError(f"init {init!r} unknown; expected one of {', '.join(INITS)}")
    base = init if init in ("torch", "xavier") else ("xavier" if actor.spec.algo == "sac" else "torch")
    if base == "xavier":
        layers = [actor.l1, actor.l2, *actor.mlp_heads.values()]
        layers += list(actor.W.values()) if has_quadratic(actor.spec.kind) else []
        layers += list(actor.L.values()) if has_linear(actor.spec.kind) else []
        for layer in layers:
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
    if init in ("zeros", "zero-output"):
        if not has_quadratic(actor.spec.kind):
            raise ValueError(f"init {init!r} acts on the quadratic branch; a {actor.spec.kind} actor has none")
        with torch.no_grad():
            if init == "zeros":
                actor.A.weight.zero_()
                actor.B.weight.zero_()
                for w in actor.W.values():
                    w.bias.zero_()
            else:
                for w in actor.W.values():
                    w.weight.zero_()
                    w.bias.zero_()
    return actor


def make_actor(spec: ActorSpec, action_low, action_high, init: str = "auto", seed: int | None = None) -> Actor:
    """A freshly initialised actor; `seed` makes the initialisation reproducible on its own."""
    if seed is None:
        return init_actor(Actor(spec, action_low, action_high), init)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return init_actor(Actor(spec, action_low, action_high), init)

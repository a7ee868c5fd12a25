"""The twin critics as one stacked network: both Q-functions in each batched matmul.

Critic networks are never quadratic (paper): two ReLU layers of `hidden` units, input
(obs, action), output Q. Stacking the two critics (and, for seed-batched training, the
critics of several seeds) along a leading dimension turns 2 x 3 small matmuls into 3
batched ones; the mathematics is that of independent critics.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class StackedCritics(nn.Module):
    """`n` independent MLP critics Q_i(s, a); forward returns (n, B, 1)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, n: int = 2, init: str = "torch") -> None:
        super().__init__()
        self.n = n
        dims = [obs_dim + act_dim, hidden, hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims, dims[1:], strict=False):
            w = torch.empty(n, fan_in, fan_out)
            b = torch.empty(n, 1, fan_out)
            if init == "torch":  # nn.Linear's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias
                bound = 1 / math.sqrt(fan_in)
                nn.init.uniform_(w, -bound, bound)
                nn.init.uniform_(b, -bound, bound)
            elif init == "xavier":
                bound = math.sqrt(6 / (fan_in + fan_out))
                nn.init.uniform_(w, -bound, bound)
                nn.init.zeros_(b)
            else:
                raise ValueError(f"critic init {init!r} unknown; expected torch or xavier")
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def forward(self, obs: Tensor, action: Tensor, members: slice = slice(None)) -> Tensor:
        """Q-values of the critics in `members` (default all): shape (len(members), B, 1)."""
        x = torch.cat([obs, action], dim=-1)
        w0, b0 = self.weights[0][members], self.biases[0][members]
        h = torch.relu(torch.baddbmm(b0, x.expand(w0.shape[0], *x.shape), w0))
        h = torch.relu(torch.baddbmm(self.biases[1][members], h, self.weights[1][members]))
        return torch.baddbmm(self.biases[2][members], h, self.weights[2][members])

    def member_linear_layers(self, i: int) -> list[tuple[Tensor, Tensor]]:
        """(weight (out, in), bias (out,)) of critic i's layers, as nn.Linear stores them."""
        return [(w[i].T.contiguous(), b[i, 0].clone()) for w, b in zip(self.weights, self.biases, strict=True)]


def polyak_update(target: list[Tensor], source: list[Tensor], tau: float) -> None:
    """target <- (1 - tau) target + tau source, for all tensors in one fused call."""
    torch._foreach_lerp_(target, source, tau)


def make_adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused CPU kernel where this torch has it (same update rule)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, foreach=True)

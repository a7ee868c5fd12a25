"""The critics of the fast path: stacked twin critics with forward and backward by hand.

Critic networks are never quadratic (paper): two ReLU layers of `hidden` units, input
(obs, action), output Q. All critics of a run (the twin critics, and for seed-batched
training the twins of every seed: 2K critics, seed-major) are one stacked network, so each
layer is one batched matmul. Its forward and backward are written out by hand: the three
layers' backward is nine batched matmuls and a few reductions, with none of autograd's
per-op bookkeeping (measured: see benchmarks/README.md). The mathematics is that of
independent nn.Linear critics; tests/oracles/reference.py holds that plain version and a
test compares the two parameter by parameter. Their parameters are one
`training.optim.FlatParams`, so Adam and Polyak are one kernel each over all of them.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .optim import FlatParams, Scratch, relu_backward_, scratch


def critic_init(obs_dim: int, act_dim: int, hidden: int, init: str) -> list[tuple[Tensor, Tensor]]:
    """One critic's (weight (in, out), bias (out,)) per layer, drawn as nn.Linear would.

    torch: nn.Linear's default, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias
    (the weight drawn first, in nn.Linear's (out, in) layout, so the draws match it);
    xavier: Xavier-uniform weight, zero bias.
    """
    dims = [obs_dim + act_dim, hidden, hidden, 1]
    layers = []
    for fan_in, fan_out in zip(dims, dims[1:], strict=False):
        w, b = torch.empty(fan_out, fan_in), torch.empty(fan_out)
        if init == "torch":
            bound = 1 / math.sqrt(fan_in)
            torch.nn.init.uniform_(w, -bound, bound)
            torch.nn.init.uniform_(b, -bound, bound)
        elif init == "xavier":
            torch.nn.init.xavier_uniform_(w)
            torch.nn.init.zeros_(b)
        else:
            raise ValueError(f"critic init {init!r} unknown; expected torch or xavier")
        layers.append((w.T.contiguous(), b))
    return layers


class StackedCritics:
    """`n` independent MLP critics Q_i(s, a) (n = 2 per seed, seed-major), forward and backward by hand.

    Parameters (in `flat`): W0 (n, in, h), b0 (n, 1, h), W1 (n, h, h), b1 (n, 1, h), W2 (n, h, 1), b2 (n, 1, 1).
    """

    NAMES = ("W0", "b0", "W1", "b1", "W2", "b2")

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, n: int) -> None:
        self.n, self.obs_dim, self.act_dim, self.hidden = n, obs_dim, act_dim, hidden
        d_in = obs_dim + act_dim
        self.flat = FlatParams({"W0": (n, d_in, hidden), "b0": (n, 1, hidden), "W1": (n, hidden, hidden),
                                "b1": (n, 1, hidden), "W2": (n, hidden, 1), "b2": (n, 1, 1)}, per_seed=2)

    def set_member(self, i: int, layers: list[tuple[Tensor, Tensor]]) -> None:
        """Critic i's weights from (weight (in, out), bias (out,)) per layer."""
        p = self.flat.p
        for j, (w, b) in enumerate(layers):
            p[f"W{j}"][i].copy_(w)
            p[f"b{j}"][i, 0].copy_(b)

    def member_linear_layers(self, i: int, p: dict[str, Tensor] | None = None) -> list[tuple[Tensor, Tensor]]:
        """(weight (out, in), bias (out,)) of critic i's layers (of `p`, default these critics), as nn.Linear stores them."""
        p = self.flat.p if p is None else p
        return [(p[f"W{j}"][i].T.clone(), p[f"b{j}"][i, 0].clone()) for j in range(3)]

    # --- forward / backward -------------------------------------------------------------
    @staticmethod
    def forward(p: dict[str, Tensor], x: Tensor, bufs: Scratch | None = None
                ) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
        """Q (m, B, 1) of the m critics whose parameters are `p` (views, m <= n), inputs x (m, B, in).

        Returns Q and the activations the backward needs. With `bufs` (one per call site of an
        update) every result is written into tensors kept there, which the next call with the
        same `bufs` overwrites: the same kernels and values, without allocating them each update.
        """
        m, B, h = x.shape[0], x.shape[1], p["W0"].shape[2]
        h1 = torch.bmm(x, p["W0"], out=scratch(bufs, "h1", (m, B, h))).add_(p["b0"]).relu_()
        h2 = torch.bmm(h1, p["W1"], out=scratch(bufs, "h2", (m, B, h))).add_(p["b1"]).relu_()
        # the output layer (h -> 1) as multiply-and-sum: a matmul with one output column is the slow case
        h2w = torch.mul(h2, p["W2"].transpose(1, 2), out=scratch(bufs, "h2w", (m, B, h)))
        q = torch.sum(h2w, -1, keepdim=True, out=scratch(bufs, "q", (m, B, 1))).add_(p["b2"])
        return q, (x, h1, h2)

    @staticmethod
    def backward(p: dict[str, Tensor], saved: tuple[Tensor, Tensor, Tensor], dq: Tensor,
                 g: dict[str, Tensor] | None, need_input_grad: bool = False,
                 bufs: Scratch | None = None) -> Tensor | None:
        """Backpropagate dL/dQ (m, B, 1): weight gradients written into `g` (if given), dL/dx returned if asked.

        ReLU's derivative is taken as autograd takes it: 1 where the output is > 0, else 0
        (threshold_backward, in place on the incoming gradient). `bufs` as in `forward`.
        """
        x, h1, h2 = saved
        if g is not None:
            h2dq = torch.mul(h2, dq, out=scratch(bufs, "h2dq", h2.shape))
            torch.sum(h2dq, 1, keepdim=True, out=g["W2"].transpose(1, 2))  # h2^T dq, one column
            torch.sum(dq, 1, keepdim=True, out=g["b2"])
        # dq (m, B, 1) @ W2^T (m, 1, h) is an outer product: a broadcast multiply, not a K = 1 matmul
        d2 = torch.mul(dq, p["W2"].transpose(1, 2), out=scratch(bufs, "d2", h2.shape))
        relu_backward_(d2, h2)
        if g is not None:
            torch.bmm(h1.transpose(1, 2), d2, out=g["W1"])
            torch.sum(d2, 1, keepdim=True, out=g["b1"])
        d1 = relu_backward_(torch.bmm(d2, p["W1"].transpose(1, 2), out=scratch(bufs, "d1", h1.shape)), h1)
        if g is not None:
            torch.bmm(x.transpose(1, 2), d1, out=g["W0"])
            torch.sum(d1, 1, keepdim=True, out=g["b0"])
        if not need_input_grad:
            return None
        return torch.bmm(d1, p["W0"].transpose(1, 2), out=scratch(bufs, "dx", x.shape))


def critic_input(obs: Tensor, action: Tensor, per_seed: int, bufs: Scratch | None = None) -> Tensor:
    """(K, B, obs+act) inputs repeated for each of a seed's `per_seed` critics: (K * per_seed, B, in).

    `bufs`: the concatenation is written into a tensor kept there (as StackedCritics.forward's)."""
    K, B = obs.shape[0], obs.shape[1]
    x = torch.cat([obs, action], dim=-1, out=scratch(bufs, "x", (K, B, obs.shape[2] + action.shape[2])))
    if per_seed == 1:
        return x
    d = x.shape[2]
    if K == 1:
        return x.expand(per_seed, B, d)  # a view: bmm reads the one copy for both critics
    return x.unsqueeze(1).expand(K, per_seed, B, d).reshape(K * per_seed, B, d)


def members(p: dict[str, Tensor], sl: slice) -> dict[str, Tensor]:
    """The parameters of critics `sl` (e.g. slice(0, None, 2): the first critic of every seed); views."""
    return {k: v[sl] for k, v in p.items()}

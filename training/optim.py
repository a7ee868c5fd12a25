"""The fused optimiser mechanics: parameters in one flat tensor, Adam as one kernel, Polyak as one.

Every network's parameters live in one flat float32 tensor (`FlatParams`), with its gradient
in another, written in full by the hand-written backward passes (training.critics,
training.stacked). Adam and the Polyak update are then one fused kernel each, over all
parameters at once, without torch.optim's per-step Python (measured: benchmarks/README.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor


class FlatParams:
    """Named tensors that are views into one flat `data` tensor, with a flat `grad` beside it.

    `p[name]` is the parameter (a view of `data`); `g[name]` its gradient (a view of `grad`),
    which the hand-written backward passes write in full (out=), so it is never zeroed.
    """

    def __init__(self, shapes: Mapping[str, tuple[int, ...]], per_seed: int = 1) -> None:
        self.shapes = dict(shapes)
        self.per_seed = per_seed
        """entries of the leading dimension per seed (2 for the twin critics)"""
        total = sum(math.prod(s) for s in self.shapes.values())
        self.data = torch.zeros(total)
        self.grad = torch.zeros(total)
        self.p: dict[str, Tensor] = {}
        self.g: dict[str, Tensor] = {}
        o = 0
        for name, shape in self.shapes.items():
            n = math.prod(shape)
            self.p[name] = self.data[o : o + n].view(shape)
            self.g[name] = self.grad[o : o + n].view(shape)
            o += n

    def views_of(self, flat: Tensor) -> dict[str, Tensor]:
        """Named views of any flat tensor laid out like `data` (e.g. Adam's moments)."""
        out, o = {}, 0
        for name, shape in self.shapes.items():
            n = math.prod(shape)
            out[name] = flat[o : o + n].view(shape)
            o += n
        return out

    def clone(self) -> FlatParams:
        c = FlatParams(self.shapes, self.per_seed)
        c.data.copy_(self.data)
        return c


class Adam:
    """torch.optim.Adam's update rule (no weight decay, no amsgrad) on one flat tensor.

    One call of torch's fused CPU Adam kernel per step, without torch.optim's per-step
    Python (param groups, hooks, state lookups): the optimizer that costs 1 kernel, not 20 ops.
    """

    def __init__(self, flat: FlatParams, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.flat, self.lr, self.betas, self.eps = flat, lr, betas, eps
        self.exp_avg = torch.zeros_like(flat.data)
        self.exp_avg_sq = torch.zeros_like(flat.data)
        self.step_t = torch.zeros(())

    def step(self) -> None:
        # torch._fused_adam_ is private: the kernel torch.optim.Adam(fused=True) calls, called directly
        # because the optimizer's per-step Python costs as much as the kernel here (111 vs 222 us per
        # critic step, benchmarks/README.md). tests/test_speed_equivalence.py pins it to torch.optim.Adam's
        # results, so a torch upgrade that changes it fails there.
        self.step_t += 1
        torch._fused_adam_([self.flat.data], [self.flat.grad], [self.exp_avg], [self.exp_avg_sq], [],
                           [self.step_t], amsgrad=False, lr=self.lr, beta1=self.betas[0], beta2=self.betas[1],
                           weight_decay=0.0, eps=self.eps, maximize=False)

    def state_dict(self) -> dict:
        return {"step": self.step_t.clone(), "exp_avg": self.exp_avg.clone(), "exp_avg_sq": self.exp_avg_sq.clone()}

    def load_state_dict(self, d: dict) -> None:
        self.step_t.copy_(d["step"])
        self.exp_avg.copy_(d["exp_avg"])
        self.exp_avg_sq.copy_(d["exp_avg_sq"])


Scratch = dict[tuple[str, tuple[int, ...]], Tensor]
"""Tensors an update writes its intermediate results into (out=), kept from one update to the next, by name and shape."""


def scratch(bufs: Scratch | None, name: str, shape: tuple[int, ...]) -> Tensor | None:
    """The empty float32 tensor (name, shape) of `bufs` (made on first use), for an op's out=; None without `bufs`,
    which lets the op allocate its result as usual. The same kernels run either way, so the values are the same
    bits; what is saved is an allocation per op.

    One Scratch serves a whole update: a forward's activations are read by its backward before the next forward
    of the same shape writes them again (the order of TD3.update and SAC.update), so the update touches the few
    blocks a fresh allocation would have reused, not one set per call site (a bigger footprint than the 2 MB L2:
    slower in the training loop, measured, benchmarks/README.md)."""
    if bufs is None:
        return None
    t = bufs.get((name, shape))
    if t is None:
        t = bufs[(name, shape)] = torch.empty(shape)
    return t


def relu_backward_(grad: Tensor, out: Tensor) -> Tensor:
    """grad where the ReLU's output `out` is > 0, else 0, in place in `grad` (autograd's ReLU derivative: its
    threshold_backward, the out= overload); returns `grad`."""
    return torch.ops.aten.threshold_backward.grad_input(grad, out, 0, grad_input=grad)


def polyak_update(target: FlatParams, source: FlatParams, tau: float) -> None:
    """target <- (1 - tau) target + tau source, all parameters in one kernel."""
    target.data.lerp_(source.data, tau)

"""Deterministic inference in plain numpy: what the policy node and evaluation run.

One observation through a small actor costs ~30 us in numpy against ~100 us in eager torch
(environment.md). Evaluation (`qmlp eval`, training's evaluations) and the ROS policy node use
this same class, so their actions are bit-identical for the same observation.
"""

from __future__ import annotations

import numpy as np

from .arch import ActorSpec, has_linear, has_quadratic


class NumpyActor:
    """`actor(obs) -> action`, float32, the deterministic action scale * tanh(mean) + offset."""

    def __init__(self, spec: ActorSpec, tensors: dict[str, np.ndarray]) -> None:
        f32 = np.float32

        def t(name: str) -> np.ndarray:
            return np.ascontiguousarray(tensors[name].astype(f32).T)

        def b(name: str) -> np.ndarray:
            return tensors[name].astype(f32)

        self.spec = spec
        self.obs_dim, self.act_dim = spec.obs_dim, spec.act_dim
        self._w1, self._b1 = t("l1.weight"), b("l1.bias")
        self._w2, self._b2 = t("l2.weight"), b("l2.bias")
        self._wh, self._bh = t("mlp_heads.mu.weight"), b("mlp_heads.mu.bias")
        self._quad = has_quadratic(spec.kind)
        self._lin = has_linear(spec.kind)
        if self._quad:
            # A and B fused into one (N, 2 n_f) matrix: one matmul, then split.
            self._ab = np.ascontiguousarray(np.concatenate([tensors["A.weight"], tensors["B.weight"]]).astype(f32).T)
            self._n_f = spec.n_f
            self._ww, self._bw = t("W.mu.weight"), b("W.mu.bias")
        if self._lin:
            self._wl, self._bl = t("L.mu.weight"), b("L.mu.bias")
        self.scale = b("action_scale")
        self.offset = b("action_offset")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action for one observation (shape (obs_dim,)) or a batch (shape (B, obs_dim))."""
        x = np.asarray(obs, dtype=np.float32)
        z = np.maximum(x @ self._w1 + self._b1, 0)
        z = np.maximum(z @ self._w2 + self._b2, 0)
        pre = z @ self._wh + self._bh
        if self._quad:
            ab = x @ self._ab
            pre += (ab[..., : self._n_f] * ab[..., self._n_f :]) @ self._ww + self._bw
        if self._lin:
            pre += x @ self._wl + self._bl
        return self.scale * np.tanh(pre) + self.offset

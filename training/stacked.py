"""The actor family for training: K seeds' actors as one stacked network (K = 1 for a single run).

The same functions as `policies.networks.Actor` (which stays what a policy file holds and
what inference runs), laid out for speed:

    u = x @ [l1 | A | B | L]          one matmul for every map that reads the observation
    z = relu(l2(relu(u_l1 + b1)))     the MLP trunk
    pre = z @ W_heads + b_heads       every head (TD3: mu; SAC: mu and log_std) in one matmul
        + (u_A * u_B) @ W_W + b_W     quadratic branch, q = (A x) * (B x)
        + u_L + b_L                   linear branch

Each original parameter keeps its own entries (the biases of the MLP head, of W and of L stay
separate parameters, as in the Actor), so Adam sees the same parameters and the update is
the same mathematics; a test checks it against the plain Actor. Weights are stored (K, in, out)
in one FlatParams; `member_state_dict(k)` gives seed k's weights in the Actor's layout.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from policies.arch import ActorSpec, has_linear, has_quadratic
from policies.networks import LOG_STD_MAX, LOG_STD_MIN

from .optim import Adam, FlatParams, Scratch, relu_backward_, scratch


class StackedActor:
    def __init__(self, spec: ActorSpec, K: int, action_low, action_high) -> None:
        self.spec, self.K = spec, K
        N, n_h, act, n_f = spec.input_dim, spec.hidden, spec.act_dim, spec.n_f
        self.heads = spec.heads
        H = len(self.heads) * act
        self.quad, self.lin = has_quadratic(spec.kind), has_linear(spec.kind)
        # columns of the fused input matmul: l1, then A and B, then L's heads
        self.c_a = n_h
        self.c_b = n_h + n_f if self.quad else n_h
        self.c_l = n_h + 2 * n_f if self.quad else n_h
        c_in = self.c_l + (H if self.lin else 0)
        shapes = {"Win": (K, N, c_in), "b1": (K, 1, n_h), "W2": (K, n_h, n_h), "b2": (K, 1, n_h),
                  "Wh": (K, n_h, H), "bh": (K, 1, H)}
        if self.quad:
            shapes |= {"Ww": (K, n_f, H), "bw": (K, 1, H)}
        if self.lin:
            shapes["bL"] = (K, 1, H)
        self.flat = FlatParams(shapes)
        low = torch.as_tensor(np.asarray(action_low, np.float32)).reshape(act)
        high = torch.as_tensor(np.asarray(action_high, np.float32)).reshape(act)
        self.scale, self.offset = (high - low) / 2, (high + low) / 2
        self.low, self.high = low, high
        # (Actor state_dict key, packed name, first column, last column, is a weight) for every parameter
        self.layout: list[tuple[str, str, int, int, bool]] = [
            ("l1.weight", "Win", 0, n_h, True), ("l1.bias", "b1", 0, n_h, False),
            ("l2.weight", "W2", 0, n_h, True), ("l2.bias", "b2", 0, n_h, False)]
        for i, h in enumerate(self.heads):
            self.layout += [(f"mlp_heads.{h}.weight", "Wh", i * act, (i + 1) * act, True),
                            (f"mlp_heads.{h}.bias", "bh", i * act, (i + 1) * act, False)]
        if self.quad:
            self.layout += [("A.weight", "Win", self.c_a, self.c_b, True), ("B.weight", "Win", self.c_b, self.c_l, True)]
            for i, h in enumerate(self.heads):
                self.layout += [(f"W.{h}.weight", "Ww", i * act, (i + 1) * act, True),
                                (f"W.{h}.bias", "bw", i * act, (i + 1) * act, False)]
        if self.lin:
            for i, h in enumerate(self.heads):
                self.layout += [(f"L.{h}.weight", "Win", self.c_l + i * act, self.c_l + (i + 1) * act, True),
                                (f"L.{h}.bias", "bL", i * act, (i + 1) * act, False)]
        self._np = {k: v.numpy() for k, v in self.flat.p.items()}  # views for acting in numpy

    # --- layout conversions -----------------------------------------------------------------
    def set_member(self, k: int, state: dict[str, Tensor], p: dict[str, Tensor] | None = None) -> None:
        """Seed k's weights (in `p`, default these weights) from an Actor state_dict (weights (out, in))."""
        p = self.flat.p if p is None else p
        with torch.no_grad():
            for key, name, c0, c1, is_w in self.layout:
                v = torch.as_tensor(state[key])
                if is_w:
                    p[name][k, :, c0:c1].copy_(v.T)
                else:
                    p[name][k, 0, c0:c1].copy_(v)

    def member_state_dict(self, k: int, p: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        """Seed k's weights in the Actor's state_dict layout (copies), scale and offset included."""
        p = self.flat.p if p is None else p
        out = {}
        for key, name, c0, c1, is_w in self.layout:
            out[key] = (p[name][k, :, c0:c1].T if is_w else p[name][k, 0, c0:c1]).detach().clone()
        out["action_scale"], out["action_offset"] = self.scale.clone(), self.offset.clone()
        return out

    # --- forward and backward (torch, by hand: no autograd) ----------------------------------
    def pre_tanh(self, p: dict[str, Tensor], x: Tensor, bufs: Scratch | None = None) -> tuple[Tensor, tuple]:
        """Every head's value before tanh, heads side by side: (K, B, heads * act_dim); and what backward needs.

        `bufs` (one per call site of an update): results written into tensors kept there, as in
        training.critics.StackedCritics.forward (the same kernels and values)."""
        K, B = x.shape[0], x.shape[1]
        u = torch.bmm(x, p["Win"], out=scratch(bufs, "u", (K, B, p["Win"].shape[2])))
        z1 = torch.add(u[..., : self.c_a], p["b1"], out=scratch(bufs, "z1", (K, B, self.c_a))).relu_()
        z2 = torch.bmm(z1, p["W2"], out=scratch(bufs, "z2", (K, B, self.c_a))).add_(p["b2"]).relu_()
        pre = torch.bmm(z2, p["Wh"], out=scratch(bufs, "pre", (K, B, p["Wh"].shape[2]))).add_(p["bh"])
        q = None
        if self.quad:
            q = u[..., self.c_a : self.c_b] * u[..., self.c_b : self.c_l]
            pre.baddbmm_(q, p["Ww"]).add_(p["bw"])
        if self.lin:
            pre.add_(u[..., self.c_l :]).add_(p["bL"])
        return pre, (x, u, z1, z2, q)

    def backward(self, p: dict[str, Tensor], saved: tuple, dpre: Tensor, g: dict[str, Tensor],
                 bufs: Scratch | None = None) -> None:
        """Gradients of the loss w.r.t. every parameter, given dL/dpre (K, B, heads * act), written into `g`.

        ReLU's derivative as autograd takes it: 1 where the output is > 0, else 0. `bufs` as in `pre_tanh`.
        """
        x, u, z1, z2, q = saved
        torch.sum(dpre, 1, keepdim=True, out=g["bh"])
        torch.bmm(z2.transpose(1, 2), dpre, out=g["Wh"])
        du = scratch(bufs, "du", u.shape)
        if du is None:
            du = torch.empty_like(u)
        if self.quad:
            g["bw"].copy_(g["bh"])
            torch.bmm(q.transpose(1, 2), dpre, out=g["Ww"])
            dq = torch.bmm(dpre, p["Ww"].transpose(1, 2))
            torch.mul(dq, u[..., self.c_b : self.c_l], out=du[..., self.c_a : self.c_b])  # d(Ax * Bx)/d(Ax)
            torch.mul(dq, u[..., self.c_a : self.c_b], out=du[..., self.c_b : self.c_l])
        if self.lin:
            g["bL"].copy_(g["bh"])
            du[..., self.c_l :].copy_(dpre)
        dz2 = relu_backward_(torch.bmm(dpre, p["Wh"].transpose(1, 2), out=scratch(bufs, "dz2", z2.shape)), z2)
        torch.bmm(z1.transpose(1, 2), dz2, out=g["W2"])
        torch.sum(dz2, 1, keepdim=True, out=g["b2"])
        dz1 = du[..., : self.c_a]
        torch.ops.aten.threshold_backward.grad_input(torch.bmm(dz2, p["W2"].transpose(1, 2),
                                                               out=scratch(bufs, "dz1", z1.shape)),
                                                     z1, 0, grad_input=dz1)
        torch.sum(dz1, 1, keepdim=True, out=g["b1"])
        torch.bmm(x.transpose(1, 2), du, out=g["Win"])

    def forward(self, p: dict[str, Tensor], x: Tensor, bufs: Scratch | None = None) -> Tensor:
        """The deterministic action scale * tanh(mu) + offset: (K, B, act_dim)."""
        return torch.tanh(self.pre_tanh(p, x, bufs)[0]).mul_(self.scale).add_(self.offset)

    def forward_train(self, p: dict[str, Tensor], x: Tensor, bufs: Scratch | None = None) -> tuple[Tensor, tuple]:
        """TD3's deterministic action and what `backward_action` needs."""
        pre, saved = self.pre_tanh(p, x, bufs)
        y = torch.tanh(pre)
        return y * self.scale + self.offset, (saved, y)

    def backward_action(self, p: dict[str, Tensor], saved: tuple, da: Tensor, g: dict[str, Tensor],
                        bufs: Scratch | None = None) -> None:
        """Gradients given dL/da of forward_train's action: through a = scale tanh(pre) + offset."""
        inner, y = saved
        self.backward(p, inner, da * self.scale * (1 - y * y), g, bufs)

    def sample(self, p: dict[str, Tensor], x: Tensor, eps: Tensor,
               bufs: Scratch | None = None) -> tuple[Tensor, Tensor, tuple]:
        """SAC's reparameterised sample (as Actor.sample): action (K, B, act), log_prob (K, B, 1), and what
        `backward_sample` needs. `bufs` as in `pre_tanh`."""
        act = self.spec.act_dim
        pre, inner = self.pre_tanh(p, x, bufs)
        mean, log_std_raw = pre[..., :act], pre[..., act:]
        log_std = log_std_raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        y = torch.tanh(mean + std * eps)
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        jac = self.scale * (1 - y.pow(2)) + 1e-6
        log_prob = log_prob - torch.log(jac).sum(-1, keepdim=True)
        return self.scale * y + self.offset, log_prob, (inner, pre, std, eps, y, jac)

    def backward_sample(self, p: dict[str, Tensor], saved: tuple, c: Tensor, da: Tensor,
                        g: dict[str, Tensor], bufs: Scratch | None = None) -> None:
        """Gradients of L = sum(c * log_prob) + sum(da * action) w.r.t. the parameters (c: (K, 1, 1))."""
        act = self.spec.act_dim
        inner, pre, std, eps, y, jac = saved
        # d/dy: the action's scale * y, and -log(scale (1 - y^2) + 1e-6) in log_prob
        du = (da * self.scale + c * (2 * self.scale) * y / jac) * (1 - y * y)  # through tanh
        dpre = torch.empty_like(pre)
        dpre[..., :act] = du  # d/dmean
        ls = pre[..., act:]
        in_range = (ls >= LOG_STD_MIN) & (ls <= LOG_STD_MAX)  # clamp's derivative, as autograd's
        dpre[..., act:] = (du * eps * std - c) * in_range  # u = mean + exp(log_std) eps; -log_std in log_prob
        self.backward(p, inner, dpre, g, bufs)

    # --- acting: numpy on views of the same weights (no torch dispatch per env step) ---------
    def pre_tanh_np(self, x: np.ndarray) -> np.ndarray:
        """pre_tanh for one observation per seed, x (K, N) -> (K, heads * act)."""
        p = self._np
        u = np.matmul(x[:, None, :], p["Win"])
        z = np.maximum(u[..., : self.c_a] + p["b1"], 0)
        z = np.maximum(np.matmul(z, p["W2"]) + p["b2"], 0)
        pre = np.matmul(z, p["Wh"]) + p["bh"]
        if self.quad:
            pre += np.matmul(u[..., self.c_a : self.c_b] * u[..., self.c_b : self.c_l], p["Ww"]) + p["bw"]
        if self.lin:
            pre += u[..., self.c_l :] + p["bL"]
        return pre[:, 0]


class StackedAgent:
    """What TD3 and SAC share: K seeds' networks built seed by seed, acting, checkpoint state.

    Seed k's networks are drawn after torch.manual_seed(seeds[k]) in the order actor, critic 1,
    critic 2: a seed's initial weights are those of a single run with that seed. Subclasses set
    `nets` (name -> FlatParams) and `opts` (name -> (Adam, FlatParams)) for the checkpoint state.
    """

    critic_init = "torch"
    nets: dict[str, FlatParams]
    opts: dict[str, tuple[Adam, FlatParams]]

    def __init__(self, cfg, spec: ActorSpec, low, high, generators: list[torch.Generator],
                 seeds: list[int] | None, critic_obs_dim: int | None = None) -> None:
        from policies.networks import make_actor

        from .critics import StackedCritics, critic_init

        self.cfg, self.spec, self.gens = cfg, spec, list(generators)
        self.K = K = len(self.gens)
        self.actor = StackedActor(spec, K, low, high)
        # the critics see what the actor sees (with an observation history, the history), and with a
        # privileged critic (critic_obs_dim > the actor's input) the simulator's state after it: a batch's obs
        # columns are [actor input | privileged state], and the actor reads the first spec.input_dim of them
        c_dim = spec.input_dim if critic_obs_dim is None else int(critic_obs_dim)
        if c_dim < spec.input_dim:
            raise ValueError(f"critic_obs_dim must be >= the actor's input ({spec.input_dim}), got {c_dim}")
        self.critic = StackedCritics(c_dim, spec.act_dim, cfg.critic_hidden, 2 * K)
        for k in range(K):
            if seeds is not None:
                torch.manual_seed(seeds[k])
            self.actor.set_member(k, make_actor(spec, low, high, cfg.init).state_dict())
            for j in range(2):
                self.critic.set_member(2 * k + j, critic_init(c_dim, spec.act_dim, cfg.critic_hidden,
                                                              self.critic_init))
        self.critic_target = self.critic.flat.clone()
        self.actor_opt = Adam(self.actor.flat, cfg.actor_lr)
        self.critic_opt = Adam(self.critic.flat, cfg.critic_lr)
        self.obs_dim, self.act_dim = c_dim, spec.act_dim
        """obs_dim: the width of a batch's obs (what the critics read); the actor's input is spec.input_dim"""
        self.actor_in = spec.input_dim
        self.updates = 0
        self._for_losses: dict = {}
        """what the last update leaves for `losses()` (computed only when asked: evaluations)"""

    def actor_obs(self, obs: Tensor) -> Tensor:
        """The actor's columns of a batch's obs (all of them without a privileged critic: the same tensor)."""
        return obs if self.actor_in == self.obs_dim else obs[..., : self.actor_in]

    def randn(self, B: int) -> Tensor:
        """(K, B, act_dim) standard normal draws, seed k's from seed k's generator."""
        if self.K == 1:
            return torch.randn((B, self.act_dim), generator=self.gens[0]).unsqueeze_(0)
        return torch.stack([torch.randn((B, self.act_dim), generator=g) for g in self.gens])

    def actor_state_dict(self, k: int = 0) -> dict[str, Tensor]:
        """Seed k's actor in policies.networks.Actor's layout (for policy files and NumpyActor)."""
        return self.actor.member_state_dict(k)

    # --- checkpoints: the whole stack (k None) or seed k alone, in the layout of a K = 1 agent ---
    def state_dict(self, k: int | None = None) -> dict:
        def part(flat, t=None):
            views = flat.p if t is None else flat.views_of(t)
            sl = slice(None) if k is None else slice(k * flat.per_seed, (k + 1) * flat.per_seed)
            return {n: v[sl].clone() for n, v in views.items()}

        d: dict = {"format": 2, "updates": self.updates}
        for name, flat in self.nets.items():
            d[name] = part(flat)
        for name, (opt, flat) in self.opts.items():
            d[name] = {"step": opt.step_t.clone(), "exp_avg": part(flat, opt.exp_avg),
                       "exp_avg_sq": part(flat, opt.exp_avg_sq)}
        return d

    def load_state_dict(self, d: dict, k: int | None = None) -> None:
        if "format" not in d:
            d = self._from_first_format(d)
        if d["format"] != 2:
            raise ValueError(f"checkpoint agent format {d['format']} unknown (this qmlp reads 2 and the first one)")

        def put(flat, src, t=None):
            views = flat.p if t is None else flat.views_of(t)
            sl = slice(None) if k is None else slice(k * flat.per_seed, (k + 1) * flat.per_seed)
            with torch.no_grad():
                for n, v in views.items():
                    v[sl].copy_(src[n])

        for name, flat in self.nets.items():
            put(flat, d[name])
        for name, (opt, flat) in self.opts.items():
            opt.step_t.copy_(d[name]["step"])
            put(flat, d[name]["exp_avg"], opt.exp_avg)
            put(flat, d[name]["exp_avg_sq"], opt.exp_avg_sq)
        self.updates = int(d["updates"])

    def _from_first_format(self, d: dict) -> dict:
        """A checkpoint of the first fast path (nn.Module StackedCritics, policies' Actor, torch.optim Adam
        states) in this layout, so runs started before it can be resumed. Single-seed only, as those were."""
        from policies.networks import Actor

        actor_keys = [n for n, _ in Actor(self.spec, self.actor.low, self.actor.high).named_parameters()]
        critic_keys = [f"weights.{j}" for j in range(3)] + [f"biases.{j}" for j in range(3)]

        def actor_packed(sd: dict) -> dict:
            out = {n: torch.zeros(1, *shape[1:]) for n, shape in self.actor.flat.shapes.items()}
            self.actor.set_member(0, sd, out)
            return out

        def critic_packed(sd: dict) -> dict:
            return {f"W{j}": sd[f"weights.{j}"].clone() for j in range(3)} | \
                   {f"b{j}": sd[f"biases.{j}"].clone() for j in range(3)}

        def adam(od: dict, keys: list[str], pack, like: dict) -> dict:
            st = od["state"]
            zero = {key: torch.zeros_like(like[key]) for key in keys}
            moment = {m: pack({key: st[i][m] if i in st else zero[key] for i, key in enumerate(keys)})
                      for m in ("exp_avg", "exp_avg_sq")}
            step = st[0]["step"].reshape(()).clone().float() if 0 in st else torch.zeros(())
            return {"step": step, **moment}

        out: dict = {"format": 2, "updates": int(d["updates"])}
        out["actor"] = actor_packed(d["actor"])
        out["actor_opt"] = adam(d["actor_opt"], actor_keys, actor_packed, d["actor"])
        out["critic"], out["critic_target"] = critic_packed(d["critic"]), critic_packed(d["critic_target"])
        out["critic_opt"] = adam(d["critic_opt"], critic_keys, critic_packed, d["critic"])
        if "actor_target" in d:
            out["actor_target"] = actor_packed(d["actor_target"])
        if "log_alpha" in d:
            out["log_alpha"] = {"log_alpha": d["log_alpha"].reshape(1).clone()}
            out["alpha_opt"] = adam(d["alpha_opt"], ["log_alpha"], lambda x: x, {"log_alpha": d["log_alpha"]})
        return out

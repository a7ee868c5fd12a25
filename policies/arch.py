"""The paper's actor architectures as pure functions: sizes and parameter counts.

Paper section IV, eq. (5) and Table V. Nothing here needs torch, so `qmlp arch` answers fast.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

ACTOR_KINDS = ("mlp", "qmlp", "lmlp", "lqmlp")
"""mlp: the baseline; qmlp: MLP + quadratic branch; lmlp: MLP + linear branch (structured
control net); lqmlp: MLP + linear + quadratic branches."""

ALGOS = ("td3", "sac")


def n_features(obs_dim: int, kappa: float) -> int:
    """n_f = int(kappa^2 / 2 * N (N + 1)), paper eq. (5); N is the observation dimension."""
    return int(kappa**2 / 2 * obs_dim * (obs_dim + 1))


def has_quadratic(kind: str) -> bool:
    return kind in ("qmlp", "lqmlp")


def has_linear(kind: str) -> bool:
    return kind in ("lmlp", "lqmlp")


@dataclass(frozen=True)
class ActorSpec:
    """Everything that fixes an actor's shape. It travels in the policy file's card."""

    kind: str
    """one of ACTOR_KINDS"""
    obs_dim: int
    """N, the observation dimension"""
    act_dim: int
    """the action dimension"""
    hidden: int = 256
    """n_h, units in each of the MLP's two hidden layers"""
    n_f: int = 0
    """quadratic features (rows of A and B); 0 for kinds without a quadratic branch"""
    kappa: float | None = None
    """the kappa n_f was derived from, if it was (kept for the record)"""
    algo: str = "td3"
    """td3: deterministic actor (one head); sac: Gaussian actor (mean and log_std heads)"""
    obs_history: int = 1
    """K: the actor sees the last K observations and the last K - 1 actions (policies.history);
    1 = the observation alone. N (obs_dim, and so n_f) stays the env's observation size"""
    heads: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        if self.kind not in ACTOR_KINDS:
            raise ValueError(f"actor kind {self.kind!r} unknown; expected one of {', '.join(ACTOR_KINDS)}")
        if self.algo not in ALGOS:
            raise ValueError(f"algo {self.algo!r} unknown; expected td3 or sac")
        for name in ("obs_dim", "act_dim", "hidden", "obs_history"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if has_quadratic(self.kind) and self.n_f < 1:
            raise ValueError(
                f"a {self.kind} actor needs n_f >= 1, got {self.n_f}"
                + (f" (kappa {self.kappa} gives n_f 0 for obs_dim {self.obs_dim}; raise kappa)" if self.kappa else "")
            )
        if not has_quadratic(self.kind) and self.n_f:
            raise ValueError(f"a {self.kind} actor has no quadratic branch; n_f must be 0, got {self.n_f}")
        object.__setattr__(self, "heads", ("mu",) if self.algo == "td3" else ("mu", "log_std"))

    @property
    def input_dim(self) -> int:
        """The width of the actor's input: K observations and K - 1 actions (obs_dim when K = 1)."""
        return history_input_dim(self.obs_dim, self.act_dim, self.obs_history)

    @classmethod
    def build(
        cls,
        kind: str,
        obs_dim: int,
        act_dim: int,
        hidden: int = 256,
        kappa: float | None = None,
        n_f: int | None = None,
        algo: str = "td3",
        obs_history: int = 1,
    ) -> ActorSpec:
        """Spec from the user's knobs: n_f given directly, or derived from kappa (default 1.0).

        With an observation history (K > 1) n_f still comes from N, the env's observation size:
        the paper's formula and feature count, whatever the input's width."""
        if not has_quadratic(kind):
            return cls(kind, obs_dim, act_dim, hidden, 0, None, algo, obs_history)
        if n_f is None:
            kappa = 1.0 if kappa is None else kappa
            if not (kappa > 0 and math.isfinite(kappa)):
                raise ValueError(f"kappa must be a positive number, got {kappa}")
            n_f = n_features(obs_dim, kappa)
        return cls(kind, obs_dim, act_dim, hidden, int(n_f), kappa, algo, obs_history)

    def to_dict(self) -> dict:
        """JSON-ready; `obs_history` only when K > 1, so a card without history reads as before it existed."""
        d = asdict(self)
        d.pop("heads")
        if self.obs_history == 1:
            d.pop("obs_history")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ActorSpec:
        return cls(**{k: d[k] for k in ("kind", "obs_dim", "act_dim", "hidden", "n_f", "kappa", "algo")},
                   obs_history=int(d.get("obs_history", 1)))


def history_input_dim(obs_dim: int, act_dim: int, k: int) -> int:
    """K observations and K - 1 actions side by side: K N + (K - 1) act_dim."""
    return k * obs_dim + (k - 1) * act_dim


def parameter_counts(spec: ActorSpec) -> dict[str, int]:
    """Trainable parameters per part, in the order of the forward pass, and no others.

    Parts: the MLP trunk (two hidden layers), the MLP's output head(s), the quadratic
    branch's A and B (no bias) and W head(s) (with bias), the linear branch's L head(s).
    """
    N, n_h, act, n_f = spec.input_dim, spec.hidden, spec.act_dim, spec.n_f  # N: the input width
    heads = len(spec.heads)
    counts = {"mlp.hidden": (N * n_h + n_h) + (n_h * n_h + n_h), "mlp.heads": heads * (n_h * act + act)}
    if has_quadratic(spec.kind):
        counts["quadratic.A"] = N * n_f
        counts["quadratic.B"] = N * n_f
        counts["quadratic.W"] = heads * (n_f * act + act)
    if has_linear(spec.kind):
        counts["linear.L"] = heads * (N * act + act)
    return counts


def total_parameters(spec: ActorSpec) -> int:
    return sum(parameter_counts(spec).values())

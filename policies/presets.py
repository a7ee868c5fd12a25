"""The paper's actor settings: its main study (Table V) and its ablation study.

- `paper` (Table V): the Q-MLP's n_h and kappa per environment and algorithm, the settings
  behind Tables I-IV. The paper ran only the MLP and the Q-MLP with them; the L-MLP and
  LQ-MLP get the same values here (a like-for-like size), which the paper did not run.
- `ablation` (section "Ablation Study"): the L-MLP, the LQ-MLP and the Q-MLP they are
  compared with, n_h = 64 and kappa = 1.0 for every env ("For all experiments we choose
  n_h = 64 and kappa = 1.0"), default init; the paper ran it with TD3 on Ant, HalfCheetah
  and Hopper (`configs/ablation.yaml`).

The paper ran the v3 MuJoCo envs; presets are keyed by the env's family name, so they apply
to the v5 envs too (where Ant and Humanoid have other observation sizes: the formula for
n_f, not the number, carries over). The MLP baseline is n_h = 256 everywhere, in both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    hidden: int
    """n_h of the Q-MLP (`paper_preset` gives the L-MLP and LQ-MLP this too; the paper's own runs of them used ABLATION)"""
    kappa: float
    init: str = "auto"
    """'zeros' for the Humanoid rows (the paper's asterisk), 'auto' elsewhere"""


MLP_HIDDEN = 256

# Table V: (family, algo) -> Q-MLP settings.
TABLE_V: dict[tuple[str, str], Preset] = {
    ("Ant", "td3"): Preset(64, 0.1),
    ("Ant", "sac"): Preset(128, 0.1),
    ("BipedalWalker", "td3"): Preset(192, 1.0),
    ("BipedalWalker", "sac"): Preset(192, 1.0),
    ("HalfCheetah", "td3"): Preset(192, 1.0),
    ("HalfCheetah", "sac"): Preset(192, 1.0),
    ("Hopper", "td3"): Preset(128, 1.0),
    ("Hopper", "sac"): Preset(128, 1.0),
    ("Humanoid", "td3"): Preset(192, 0.02, "zeros"),
    ("Humanoid", "sac"): Preset(224, 0.02, "zeros"),
    ("Walker2d", "td3"): Preset(64, 1.0),
    ("Walker2d", "sac"): Preset(128, 1.0),
}

# The paper's Table V parameter counts (thousands) for the v3 dims, to check against.
TABLE_V_DIMS = {
    "Ant": (111, 8),
    "BipedalWalker": (24, 4),
    "HalfCheetah": (17, 6),
    "Hopper": (11, 3),
    "Humanoid": (376, 17),
    "Walker2d": (17, 6),
}
TABLE_V_WEIGHTS_K = {
    # family: (TD3 Q-MLP, TD3 MLP, SAC Q-MLP, SAC MLP)
    "Ant": (26.1, 96.5, 47.7, 98.6),
    "BipedalWalker": (58.2, 73.2, 60.2, 74.2),
    "HalfCheetah": (47.8, 71.9, 49.9, 73.5),
    "Hopper": (20.1, 69.6, 20.6, 70.4),
    "Humanoid": (134.2, 166.7, 164.5, 171.0),
    "Walker2d": (11.8, 71.9, 27.4, 73.5),
}


def env_family(env_id: str) -> str:
    """'HalfCheetah-v5' -> 'HalfCheetah'."""
    return env_id.split("/")[-1].split("-v")[0]


def paper_preset(env_id: str, algo: str, kind: str) -> tuple[int, float | None, str]:
    """(hidden, kappa, init) of Table V for this env, algorithm and actor kind.

    The MLP and Q-MLP as the paper ran them; the L-MLP and LQ-MLP get the Q-MLP's values,
    which the paper never ran (its L-MLP and LQ-MLP runs are `ablation_preset`'s).
    Raises ValueError naming the envs that have a preset when this one has none.
    """
    fam = env_family(env_id)
    if (fam, algo) not in TABLE_V:
        known = sorted({f for f, _ in TABLE_V})
        raise ValueError(f"no paper preset for env {env_id!r}; the paper's envs are {', '.join(known)}")
    if kind == "mlp":
        return MLP_HIDDEN, None, "auto"
    p = TABLE_V[(fam, algo)]
    init = p.init if kind in ("qmlp", "lqmlp") else "auto"
    return p.hidden, (p.kappa if kind in ("qmlp", "lqmlp") else None), init


# The ablation study: one setting for every env and for each actor with a branch beside the MLP.
ABLATION = Preset(64, 1.0)
ABLATION_ENVS = ("Ant", "HalfCheetah", "Hopper")
"""the envs of the paper's ablation figure (TD3 only); the preset itself is the same for any env"""


def ablation_preset(env_id: str, algo: str, kind: str) -> tuple[int, float | None, str]:
    """(hidden, kappa, init) of the paper's ablation study: n_h = 64, kappa = 1.0, default init.

    The same for every env and algorithm (the paper ran TD3 only). The Q-MLP, L-MLP and LQ-MLP
    take n_h = 64 (the L-MLP has no kappa); the MLP baseline keeps n_h = 256.
    """
    if kind == "mlp":
        return MLP_HIDDEN, None, "auto"
    return ABLATION.hidden, (ABLATION.kappa if kind in ("qmlp", "lqmlp") else None), ABLATION.init


PRESETS: dict[str, Callable[[str, str, str], tuple[int, float | None, str]]] = {
    "paper": paper_preset,
    "ablation": ablation_preset,
}
"""`--preset NAME` -> (env_id, algo, kind) -> (hidden, kappa, init)"""

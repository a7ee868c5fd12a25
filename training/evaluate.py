"""Evaluation: deterministic episodes of a policy through the sim_bridge core.

The same function serves training's periodic evaluations, `qmlp eval`, `qmlp robustness`
and parity checks against the ROS loop: episode i of a run seeded `seed` is reset with
`episode_seed(seed, i)`, noise included, so results are reproducible per episode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from policies.history import reset_policy
from sim_bridge.core import SimCore, episode_seed


@dataclass(frozen=True)
class EpisodeResult:
    episode: int
    seed: int
    ret: float
    length: int


@dataclass(frozen=True)
class EvalResult:
    episodes: list[EpisodeResult]

    @property
    def returns(self) -> np.ndarray:
        return np.array([e.ret for e in self.episodes])

    @property
    def mean(self) -> float:
        return float(self.returns.mean())

    @property
    def std(self) -> float:
        return float(self.returns.std())

    @property
    def mean_length(self) -> float:
        return float(np.mean([e.length for e in self.episodes]))

    def to_dict(self) -> dict:
        return {"mean_return": self.mean, "std_return": self.std, "mean_length": self.mean_length,
                "episodes": [asdict(e) for e in self.episodes]}


def run_episodes(act: Callable[[np.ndarray], np.ndarray], core: SimCore, episodes: int, seed: int) -> EvalResult:
    """Run `episodes` episodes of `act` (obs -> action) on `core`, episode i seeded seed + i.

    A policy with an observation history (policies.history.HistoryActor) is reset at each
    episode's start; under drops a lost observation is not shown to it (the step holds the
    last action), as the policy node never receives one.
    """
    out = []
    for i in range(episodes):
        s = episode_seed(seed, i)
        obs = core.reset(seed=s)
        reset_policy(act)
        while True:
            r = core.step(None if core.obs_dropped else act(obs))
            obs = r.obs
            if r.terminated or r.truncated:
                break
        out.append(EpisodeResult(i, s, core.episode_return, core.episode_length))
    return EvalResult(out)


def evaluate(act, env_id: str, episodes: int = 10, seed: int = 0, action_noise: float = 0.0,
             obs_noise: float = 0.0, core: SimCore | None = None, perturbations: dict | None = None,
             env_kwargs: dict | None = None) -> EvalResult:
    """Deterministic evaluation of `act` on `env_id` (a fresh core unless one is passed), made with `env_kwargs`.

    `perturbations`: training's form (sim_bridge.params.check_train_perturbations, e.g. a card's
    `train_perturbations`), on top of which action_noise and obs_noise, when given, are set.
    """
    own = core is None
    if core is None:
        from sim_bridge.params import check_train_perturbations, core_settings

        kw = core_settings(check_train_perturbations(dict(perturbations or {})))
        kw["action_noise"] = action_noise or kw["action_noise"]
        kw["obs_noise"] = obs_noise or kw["obs_noise"]
        core = SimCore(env_id, seed=seed, env_kwargs=dict(env_kwargs or {}) or None, **kw)
    try:
        return run_episodes(act, core, episodes, seed)
    finally:
        if own:
            core.close()


def evaluate_policy_file(path: str | Path, env_id: str | None = None, episodes: int = 10, seed: int = 0,
                         action_noise: float = 0.0, obs_noise: float = 0.0,
                         perturbations: dict | None = None) -> EvalResult:
    """Evaluate a policy file on `env_id` (default: the env on its card), with the paper's noise
    (and `perturbations` as `evaluate` takes them); with its observation history, if it has one; the env
    made with the card's env_kwargs when it is the card's env.

    Raises PolicyFileError for a bad file or one whose dims do not fit the env, EnvError for
    an env that cannot be made, ValueError for a negative noise sigma.
    """
    from policies.policy_file import PolicyFileError, load_policy
    from sim_bridge.envs import env_info

    card = load_policy(path).card
    env_id = env_id or card.env_id
    if not env_id:
        raise PolicyFileError(path, "its card names no env; pass one (--env ID)")
    env_kwargs = dict(card.env_kwargs or {}) if card.env_id == env_id else {}
    info = env_info(env_id, env_kwargs)
    policy = load_policy(path, obs_dim=info.obs_dim, act_dim=info.act_dim, env_id=env_id)
    return evaluate(policy.policy(), env_id, episodes, seed, action_noise=action_noise, obs_noise=obs_noise,
                    perturbations=perturbations, env_kwargs=env_kwargs)

"""The training configuration: one typed, frozen dataclass; its field docstrings are `qmlp train --help`.

Defaults are the paper's hyperparameters (paper appendix; the authors' TD3/SAC scripts).
"""

from __future__ import annotations

import json
import types
import typing
from dataclasses import asdict, dataclass, field, replace


@dataclass(frozen=True)
class TrainConfig:
    env: str = "HalfCheetah-v5"
    """Gymnasium env id with continuous actions (the paper's: Ant-v5, HalfCheetah-v5, Hopper-v5, Humanoid-v5, Walker2d-v5, BipedalWalker-v3)"""
    env_kwargs: dict = field(default_factory=dict)
    """the env's options, gymnasium.make(env, **env_kwargs), e.g. {"include_cfrc_ext_in_observation": false} for an Ant a robot's sensors can feed; recorded on the policy card, from which qmlp eval, qmlp sim and the bridge make the same env. `qmlp train --env-kwargs JSON` sets it"""
    algo: str = "td3"
    """td3 or sac"""
    actor: str = "qmlp"
    """actor kind: mlp, qmlp, lmlp, lqmlp"""
    hidden: int = 256
    """n_h, units per hidden layer of the actor's MLP"""
    kappa: float | None = None
    """n_f = int(kappa^2/2 N(N+1)) for qmlp/lqmlp (default 1.0)"""
    n_f: int | None = None
    """quadratic features given directly (instead of kappa)"""
    init: str = "auto"
    """actor init: auto (paper: TD3 torch defaults, SAC Xavier), torch, xavier, zeros (paper's Humanoid; freezes the quadratic branch), zero-output"""
    steps: int = 1_000_000
    """environment steps to train for"""
    seed: int = 0
    """seed of everything: networks, replay sampling, exploration, the training env"""
    start_steps: int = 10_000
    """env steps of uniform-random actions before the actor acts"""
    learning_starts: int | None = None
    """env steps before updates begin (default: TD3 start_steps, as Fujimoto's TD3; SAC batch_size, as the authors' SAC)"""
    batch_size: int = 100
    """transitions per update"""
    buffer_size: int = 1_000_000
    """replay buffer capacity (transitions)"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """target network Polyak rate"""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor"""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics"""
    critic_hidden: int = 256
    """units per hidden layer of the two critics (two layers, ReLU)"""
    updates_per_step: int = 1
    """gradient updates per environment step"""
    expl_noise: float = 0.1
    """TD3 exploration noise std, times the action scale"""
    policy_delay: int = 2
    """TD3 actor and target update every this many critic updates"""
    target_noise: float = 0.2
    """TD3 target policy smoothing noise std, times the action scale"""
    noise_clip: float = 0.5
    """TD3 target policy noise clip, times the action scale"""
    alpha_lr: float = 3e-4
    """SAC learning rate of log(alpha)"""
    init_alpha: float = 1.0
    """SAC initial entropy temperature (log_alpha starts at log of this; the paper: 0)"""
    target_entropy: float | None = None
    """SAC target entropy (default -action_dim)"""
    eval_every: int = 5_000
    """evaluate every this many env steps (and at step 0)"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation"""
    checkpoint_every: int = 25_000
    """write a resumable training state every this many steps (every seed of a batch at once, mid-episode too)"""
    threads: int = 1
    """torch intra-op threads: 1 suits runs two at a time on 2 cores; 2 makes a lone run on an otherwise idle 2-core machine ~1.4x faster (benchmarks/README.md)"""
    obs_history: int = 1
    """K: the actor and the critics see the last K observations and the last K - 1 actions (policies.history), which lets a policy act under delay; 1 = the observation alone"""
    privileged_critic: bool = False
    """asymmetric actor-critic: the critics also see what only the simulator knows (the current observation before latency and noise, the actions still in the latency line, this episode's latencies and dynamics scales: SimCore.privileged_state); the actor, and so the policy file, sees what it always sees. Makes the value function Markov under delay, the way robot-learning work trains for latency and randomized dynamics; training only, nothing changes at deployment"""
    perturbations: dict = field(default_factory=dict)
    """the training env's perturbations, sim_bridge.params.TRAIN_PERTURBATIONS names (the bridge's settings; latencies also [lo, hi], drawn per episode): experience is collected under them and every evaluation runs once nominal and once under them. `qmlp train` sets it from its perturbation flags"""
    perturbation_ramp: int = 0
    """a curriculum: the training env's perturbations grow from none to the full ones over the first this many steps (an episode starting at step t draws from them scaled by min(1, t / ramp): training.ramp); evaluations always use the full ones. 0 = the full perturbations from step 0"""

    def resolved(self) -> TrainConfig:
        """The config with algorithm-dependent defaults filled in."""
        ls = self.learning_starts
        if ls is None:
            ls = self.start_steps if self.algo == "td3" else self.batch_size
        from sim_bridge.params import check_train_perturbations

        return replace(self, learning_starts=ls, perturbations=check_train_perturbations(self.perturbations))

    def check(self) -> TrainConfig:
        """Raise ValueError naming the first bad value; returns self."""
        if self.algo not in ("td3", "sac"):
            raise ValueError(f"--algo must be td3 or sac, got {self.algo!r}")
        for name in ("steps", "batch_size", "buffer_size", "eval_every", "eval_episodes", "checkpoint_every",
                     "updates_per_step", "policy_delay", "threads", "hidden", "critic_hidden", "obs_history"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("start_steps",):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if isinstance(self.perturbation_ramp, bool) or int(self.perturbation_ramp) != self.perturbation_ramp \
                or self.perturbation_ramp < 0:
            raise ValueError(f"--perturbation-ramp must be a whole number of steps >= 0, got {self.perturbation_ramp!r}")
        if self.perturbation_ramp and not self.perturbations:
            raise ValueError(f"--perturbation-ramp {self.perturbation_ramp} ramps the training perturbations, but none "
                             "is given: add perturbation flags (e.g. --obs-latency-steps 0 2) or leave the ramp at 0")
        if not 0 < self.tau <= 1:
            raise ValueError(f"--tau must be in (0, 1], got {self.tau}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"--gamma must be in [0, 1], got {self.gamma}")
        from sim_bridge.params import check_train_perturbations

        check_train_perturbations(self.perturbations)  # ValueError in the flags' names (qmlp train rewrites them)
        if not isinstance(self.env_kwargs, dict):
            raise ValueError(f"--env-kwargs must be a JSON object (option -> value), got {self.env_kwargs!r}")
        try:
            json.dumps(self.env_kwargs)
        except (TypeError, ValueError) as e:
            raise ValueError(f"--env-kwargs must hold JSON values (they go into config.json and the card): {e}") from None
        return self

    def to_json_dict(self) -> dict:
        """The config as config.json holds it: obs_history, privileged_critic, perturbations, perturbation_ramp and env_kwargs only
        where they are set, so a run without them writes the config.json it wrote before they existed."""
        d = asdict(self)
        if self.obs_history == 1:
            d.pop("obs_history")
        if not self.privileged_critic:
            d.pop("privileged_critic")
        if not self.perturbations:
            d.pop("perturbations")
        if not self.perturbation_ramp:
            d.pop("perturbation_ramp")
        if not self.env_kwargs:  # likewise: a run without env options writes the config.json it wrote before
            d.pop("env_kwargs")
        return d


def preset_settings(preset: str | None, env: str, algo: str, actor: str) -> dict:
    """The TrainConfig fields a preset sets (hidden, kappa, init; policies.presets.PRESETS: 'paper' is the
    paper's Table V, 'ablation' its ablation study); None sets none. Raises ValueError for an unknown
    preset or an env it has no settings for."""
    if preset is None:
        return {}
    from policies.presets import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"preset must be {' or '.join(map(repr, PRESETS))} or none, got {preset!r}")
    hidden, kappa, init = PRESETS[preset](env, algo, actor)
    return {"hidden": hidden, "kappa": kappa, "init": init}


def typed_settings(values: dict) -> dict:
    """TrainConfig settings given as plain values (a YAML sweep config), each made the type of its field,
    as `qmlp train`'s flag of that field parses it (`kappa: 1` is 1.0); None stays None (not given).
    Raises ValueError naming the field of a value that its type cannot take."""
    hints = typing.get_type_hints(TrainConfig)
    out = {}
    for name, v in values.items():
        if name in ("perturbations", "env_kwargs"):  # mappings (the bridge's settings; env options), checked by check
            if v is not None and not isinstance(v, dict):
                raise ValueError(f"{name}: expected a mapping, got {v!r}")
            out[name] = None if v is None else dict(v)
            continue
        tp = hints[name]
        if typing.get_origin(tp) in (typing.Union, types.UnionType):  # X | None
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        try:
            out[name] = None if v is None else tp(str(v))
        except ValueError:
            raise ValueError(f"--{name.replace('_', '-')}: expected {tp.__name__}, got {v!r}") from None
    return out


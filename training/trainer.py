"""The training loop for K >= 1 seeds: act, store, update, evaluate, checkpoint; resumable and deterministic.

`qmlp train` runs one seed (K = 1); `qmlp train --seeds 0-4` runs K seeds of one
configuration in one process. The seeds share nothing but the matmuls: each has its own
initial weights (drawn as a run of that seed alone draws them), replay buffer,
torch.Generator (replay sampling, target noise, SAC samples), numpy RNG (random start
actions, TD3 exploration noise), training env and evaluations. The networks of all seeds are
stacked (K actors, 2K critics: training.stacked), so each layer of an update is one batched
matmul over every seed; the envs are stepped one after the other.

Each seed's run directory holds:
    config.json       the resolved TrainConfig (with that seed)
    progress.csv      one row per evaluation (step 0 and every eval_every steps)
    tb/               TensorBoard event files
    best.safetensors  the actor of the best evaluation so far (the paper's "best checkpoint")
    last.safetensors  the actor at the last checkpoint and at the end
    checkpoint/       the full training state (see training.checkpoint)

Experience is collected in a sim_bridge SimCore with the run's perturbations (cfg.perturbations:
noise, latency, drops, dynamics, as the bridge applies them; latencies and dynamics drawn per
episode at reset). Its env is seeded once, from the run's seed; each training episode's
perturbation streams are seeded from (seed, episode index), `train_streams_seed`, so a resumed
run draws what an uninterrupted one draws. With `perturbation_ramp` R, an episode starting at step
t draws from the perturbations scaled by min(1, t / R) (training.ramp). With perturbations, each
evaluation runs twice: nominal (progress.csv's eval_* columns, the paper's, which also choose
best.safetensors) and under the training perturbations (perturbed_* columns, seeds s + 20_000 + i). With `obs_history` K > 1 the
actor and the critics see policies.history's input (the last K observations, K - 1 actions sent).
With `privileged_critic` the critics also see SimCore.privileged_state() (the observation before
latency and noise, the actions in the latency line, the episode's latencies and dynamics scales):
asymmetric actor-critic. The buffer stores [actor input | privileged state] as one observation.

Same seed, same machine: the same progress.csv (but for the wall-time columns), killed
and resumed or not. Checkpoints are taken every `checkpoint_every` steps, for every seed of a
batch at the same step, wherever their episodes stand, in one format whatever K is. An env's
state cannot be saved mid-episode in general (Box2D's cannot), so a checkpoint holds instead what
rebuilds it: the env RNG's state before the episode's reset and the actions applied since; resume
resets the env from that state and replays those actions (at most one episode, well under a
second), then checks the replayed episode return and observation against the saved ones and
refuses to go on if they differ (an env that is not deterministic). So:

- any one seed's directory can be resumed alone, `qmlp train --resume DIR`;
- a batch resumes as a batch, `qmlp train --seeds ... --resume PARENT`: its seeds' checkpoints
  are at one step. Where they are not (a seed resumed alone further, or checkpoints written
  before this scheme, at each seed's own episode end), Trainer refuses, and
  `qmlp train --seeds ... --resume PARENT` resumes one batch per common step, one after another
  (qmlp_ros.cli.train_cmd.step_groups).

A seed of a batch computes the same mathematics as a run of that seed alone (a test checks
the update seed by seed); its floating-point results can differ from a lone run's in the
last bits, so curves are identical in distribution, not bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.arch import ActorSpec
from policies.history import ObsHistory, with_history
from policies.numpy_actor import NumpyActor
from policies.policy_file import PolicyCard, save_policy
from sim_bridge.core import SimCore
from sim_bridge.params import core_settings

from .buffer import ReplayBuffer
from .checkpoint import load_checkpoint, save_checkpoint
from .config import TrainConfig
from .evaluate import EvalResult, evaluate
from .progress import ProgressLog, record_evaluation
from .ramp import ramp_fraction, ramped
from .runs import run_dir_name

EVAL_SEED_OFFSET = 10_000
"""evaluation episodes of a run seeded s use seeds s + 10_000 + i: apart from training's"""
PERTURBED_EVAL_SEED_OFFSET = 20_000
"""evaluation episodes under the training perturbations use seeds s + 20_000 + i"""


def train_streams_seed(seed: int, episode: int) -> int:
    """The seed of training episode `episode`'s perturbation streams in a run seeded `seed`."""
    return (int(seed) + 1) * 1_000_000 + int(episode)


def card_layout_of(env: str, env_kwargs: dict) -> dict | None:
    """The layout for the run's policy cards (sim_bridge.layouts.card_layout), once per run; None for an env
    without one (refused for robot topics, or one whose layout cannot be derived): training goes on."""
    from policies.layout import LayoutError
    from sim_bridge.layouts import card_layout

    try:
        return card_layout(env, env_kwargs)
    except LayoutError:
        return None


def actor_spec(cfg: TrainConfig, obs_dim: int, act_dim: int) -> ActorSpec:
    return ActorSpec.build(cfg.actor, obs_dim, act_dim, cfg.hidden, kappa=cfg.kappa, n_f=cfg.n_f, algo=cfg.algo,
                           obs_history=cfg.obs_history)


def make_agent(cfg: TrainConfig, spec: ActorSpec, low, high, generators: list[torch.Generator],
               seeds: list[int] | None = None, critic_obs_dim: int | None = None):
    """TD3 or SAC for len(generators) seeds; `seeds` (one per generator) seeds each one's initialisation;
    `critic_obs_dim` (default the actor's input) is what the critics read (a privileged critic: more)."""
    from .sac import SAC
    from .td3 import TD3

    return (TD3 if cfg.algo == "td3" else SAC)(cfg, spec, low, high, generators, seeds, critic_obs_dim)


def numpy_actor_of(agent, k: int = 0) -> NumpyActor:
    """Seed k's actor as the NumpyActor that evaluation and the policy node run."""
    return NumpyActor(agent.spec, {n: v.numpy() for n, v in agent.actor_state_dict(k).items()})


def parse_seeds(text: str) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,2,5' and '0-2,7' too. Raises ValueError naming the bad part."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            lo, _, hi = part.partition("-")
            a, b = int(lo), int(hi or lo)
            if a < 0 or b < a:
                raise ValueError
            seeds += list(range(a, b + 1))
        except ValueError:
            raise ValueError(f"--seeds: {part!r} is not a seed or a range like 0-4 (in {text!r})") from None
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r} names a seed twice")
    return seeds


def seed_dirs(out: str | Path, seeds: list[int], cfg: TrainConfig) -> list[Path]:
    """Run directories: `out` with {seed} replaced, or out/<env>-<algo>-<actor>-s<seed> if it has no {seed}."""
    out = str(out)
    if "{seed}" in out:
        return [Path(out.format(seed=s)) for s in seeds]
    return [Path(out) / run_dir_name(cfg.env, cfg.algo, cfg.actor, s) for s in seeds]


@dataclass
class SeedRun:
    """What belongs to one seed alone."""

    cfg: TrainConfig
    """the run's config, with this seed"""
    run_dir: Path
    core: SimCore
    """the training env, with the run's perturbations"""
    history: ObsHistory
    """what the actor sees (the observation itself when obs_history is 1)"""
    rng: np.random.Generator
    gen: torch.Generator
    progress: ProgressLog = field(init=False)
    """opened by Trainer.run (fresh, or trimmed to the checkpoint's rows)"""
    tb: Any = None
    """its TensorBoard SummaryWriter"""
    episodes: int = 0
    best_return: float = -float("inf")
    last_eval: dict | None = None
    ep_ret: float = 0.0
    ckpt_step: int = -1
    """the step of this seed's latest checkpoint (-1: none yet)"""
    reset_rng: dict | None = None
    """the env RNG's state just before this episode's reset (None: the first episode, reset with the seed)"""
    ep_actions: list = field(default_factory=list)
    """the actions applied in this episode so far: with reset_rng, what a checkpoint needs to rebuild the env"""
    wall_offset: float = 0.0


class Trainer:
    """K seeds of `cfg` trained together, seed k in run_dirs[k]; `run()` trains to cfg.steps, resuming any checkpoint.

    `seeds` None: one run of cfg.seed in `run_dirs` (one directory), reported as a single run
    (a progress bar on a terminal, else a line per evaluation). A list: a seed batch (its own
    seed field ignored), one line per evaluation naming every seed. `on_checkpoint(run_dir, step)`, if
    given, is called once a seed's checkpoint is complete on disk (a sweep copies the run directory there).
    """

    def __init__(self, cfg: TrainConfig, run_dirs: str | Path | list[Path], seeds: list[int] | None = None, *,
                 progress_bar: bool | None = None, log=print,
                 on_checkpoint: Callable[[Path, int], None] | None = None) -> None:
        self.cfg = cfg = cfg.resolved().check()
        self.batch = seeds is not None
        if seeds is None:
            if isinstance(run_dirs, list):
                raise ValueError(f"one run (no seeds) needs one run directory, got {len(run_dirs)}")
            seeds, dirs = [cfg.seed], [Path(run_dirs)]
        else:
            dirs = [Path(d) for d in ([run_dirs] if isinstance(run_dirs, str | Path) else run_dirs)]
        if len(seeds) != len(dirs) or not seeds:
            raise ValueError(f"{len(seeds)} seeds but {len(dirs)} run directories")
        self.seeds, self.K, self.log, self.on_checkpoint = list(seeds), len(seeds), log, on_checkpoint
        self.progress_bar = (not self.batch and sys.stderr.isatty()) if progress_bar is None else progress_bar
        torch.set_num_threads(cfg.threads)
        self.runs: list[SeedRun] = []
        perturb = self.perturb = core_settings(cfg.perturbations)
        env_kwargs = dict(cfg.env_kwargs) or None
        for s, d in zip(self.seeds, dirs, strict=True):
            core = SimCore(cfg.env, seed=s, env_kwargs=env_kwargs, **perturb)  # ValueError: perturbations the env can't take
            d.mkdir(parents=True, exist_ok=True)
            mid = (np.asarray(core.info.action_low) + np.asarray(core.info.action_high)) / 2
            self.runs.append(SeedRun(dataclasses.replace(cfg, seed=s), d, core,
                                     ObsHistory(core.info.obs_dim, core.info.act_dim, cfg.obs_history, mid),
                                     np.random.default_rng(s), torch.Generator().manual_seed(s)))
        self.info = self.runs[0].core.info
        self.spec = actor_spec(cfg, self.info.obs_dim, self.info.act_dim)
        self.low = np.asarray(self.info.action_low, np.float32)
        self.high = np.asarray(self.info.action_high, np.float32)
        gens = [r.gen for r in self.runs]
        self.privileged = bool(cfg.privileged_critic)
        self.obs_width = self.spec.input_dim + (self.runs[0].core.privileged_dim if self.privileged else 0)
        """a stored observation: the actor's input, then (privileged critic) SimCore.privileged_state()"""
        self.agent = make_agent(cfg, self.spec, self.low, self.high, gens, self.seeds, self.obs_width)
        self.buffer = ReplayBuffer(self.obs_width, self.info.act_dim, cfg.buffer_size, gens)
        self.eval_core = SimCore(cfg.env, env_kwargs=env_kwargs)
        self.perturbed_core = SimCore(cfg.env, env_kwargs=env_kwargs, **perturb) if cfg.perturbations else None
        self.layout = card_layout_of(cfg.env, cfg.env_kwargs)
        """the observation layout every policy card of the run carries (None: the env has none)"""
        self.t = 0
        self._evaluated: tuple[int, list[EvalResult], list[EvalResult | None]] | None = None
        """(agent.updates, nominal results, perturbed results) of the last evaluation: unchanged actors need no second one"""

    def _stored(self, r: SeedRun, x: np.ndarray) -> np.ndarray:
        """The observation the buffer stores for the actor input `x`: x itself, or with a privileged critic
        x followed by what the simulator knows now (SimCore.privileged_state)."""
        return np.concatenate([x, r.core.privileged_state()]) if self.privileged else x

    # --- the run --------------------------------------------------------------------
    def run(self) -> list[dict]:
        """Train to cfg.steps; per seed: run_dir, seed, steps, best_return, last_eval."""
        cfg, K = self.cfg, self.K
        learning_starts = cfg.learning_starts
        assert learning_starts is not None, "a resolved config sets learning_starts"
        states = [load_checkpoint(r.run_dir) for r in self.runs]
        resumed = any(s is not None for s in states)
        obs = np.zeros((K, self.obs_width), np.float32)
        if resumed:
            obs = self._restore(states)
        else:
            for k, r in enumerate(self.runs):
                (r.run_dir / "config.json").write_text(json.dumps(r.cfg.to_json_dict(), indent=2))
                r.progress = ProgressLog(r.run_dir / "progress.csv", perturbed=self.perturbed_core is not None)
                obs[k] = self._reset(r, 0)
        from torch.utils.tensorboard import SummaryWriter

        for r in self.runs:
            r.tb = SummaryWriter(str(r.run_dir / "tb"), purge_step=self.t if resumed else None)
        next_ckpt = (self.t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        self.t_start_wall = time.perf_counter() - self.runs[0].wall_offset
        self._mark = (self.t, time.perf_counter())
        if self.t == 0 and self.runs[0].progress.rows == 0:
            self._evaluate()
        bar = self._bar()
        cores, rngs = [r.core for r in self.runs], [r.rng for r in self.runs]
        action = np.zeros((K, self.info.act_dim), np.float32)
        reward = np.zeros(K, np.float32)
        terminated = np.zeros(K, bool)
        next_obs = np.zeros_like(obs)
        try:
            while self.t < cfg.steps:
                # --- act ---------------------------------------------------------------
                if self.t < cfg.start_steps:
                    for k, rng in enumerate(rngs):
                        action[k] = rng.uniform(self.low, self.high)
                else:
                    action = self.agent.act(np.ascontiguousarray(obs[:, : self.spec.input_dim]) if self.privileged
                                            else obs, rngs)
                ends = []
                for k, core in enumerate(cores):
                    if core.obs_dropped:  # the step applies the held action: that is the one stored and recorded
                        action[k] = core.held_action
                    res = core.step(action[k], checked=True)
                    self.runs[k].ep_actions.append(action[k].copy())
                    next_obs[k] = self._stored(self.runs[k], self.runs[k].history.step(action[k], res.obs))
                    reward[k], terminated[k] = res.reward, res.terminated
                    self.runs[k].ep_ret += res.reward
                    if res.terminated or res.truncated:
                        ends.append(k)
                # time-limit truncation is not termination: only `terminated` cuts the bootstrap
                self.buffer.add(obs, action, reward, next_obs, terminated)
                obs[:] = next_obs
                self.t += 1
                # --- learn -------------------------------------------------------------
                if self.t >= learning_starts and len(self.buffer) >= cfg.batch_size:
                    for _ in range(cfg.updates_per_step):
                        self.agent.update(self.buffer.sample(cfg.batch_size, reuse=True))
                # --- evaluate ----------------------------------------------------------
                if self.t % cfg.eval_every == 0:
                    self._evaluate()
                    if bar is not None:
                        bar.set_postfix_str(self._postfix(), refresh=False)
                if bar is not None and self.t % 100 == 0:
                    bar.update(100)
                # --- episode ends ------------------------------------------------------
                for k in ends:
                    r = self.runs[k]
                    r.episodes += 1
                    r.tb.add_scalar("train/episode_return", r.ep_ret, self.t)
                    obs[k] = self._reset(r, self.t)
                # --- checkpoints (every seed at one step) ------------------------------
                if self.t >= next_ckpt:
                    for k in range(K):
                        self._checkpoint(k, obs[k])
                    next_ckpt = (self.t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        finally:
            if bar is not None:
                bar.close()
        for k, r in enumerate(self.runs):
            self._save_actor(k, "last.safetensors", r.last_eval["eval_mean_return"] if r.last_eval else None)
            if r.ckpt_step != self.t:  # where the run ended (resume with a higher --steps goes on from there)
                self._checkpoint(k, obs[k])
            r.tb.close()
        return [{"run_dir": str(r.run_dir), "seed": r.cfg.seed, "steps": self.t, "best_return": r.best_return,
                 "last_eval": r.last_eval} for r in self.runs]

    # --- pieces ---------------------------------------------------------------------
    def _evaluate(self) -> None:
        cfg = self.cfg
        if self._evaluated is not None and self._evaluated[0] == self.agent.updates:
            # no update since the last evaluation: the same actors, the same episodes
            results, perturbed = self._evaluated[1], self._evaluated[2]
        else:
            policies = [self._policy(k) for k in range(self.K)]
            results = [evaluate(policies[k], cfg.env, cfg.eval_episodes, seed=r.cfg.seed + EVAL_SEED_OFFSET,
                                core=self.eval_core) for k, r in enumerate(self.runs)]
            perturbed = [None if self.perturbed_core is None else
                         evaluate(policies[k], cfg.env, cfg.eval_episodes, seed=r.cfg.seed + PERTURBED_EVAL_SEED_OFFSET,
                                  core=self.perturbed_core) for k, r in enumerate(self.runs)]
            self._evaluated = (self.agent.updates, results, perturbed)
        now = time.perf_counter()
        t0, w0 = self._mark
        sps = (self.t - t0) / (now - w0) if self.t > t0 else 0.0  # env steps per second of each seed
        self._mark = (self.t, now)
        losses = {name: v.tolist() for name, v in self.agent.losses().items()}
        for k, (r, res) in enumerate(zip(self.runs, results, strict=True)):
            r.last_eval = record_evaluation(
                r.progress, r.tb, self.t, res, episodes=r.episodes, updates=self.agent.updates,
                wall_s=now - self.t_start_wall, steps_per_s=sps, losses={n: v[k] for n, v in losses.items()},
                perturbed=perturbed[k])
            if res.mean > r.best_return:
                r.best_return = res.mean
                self._save_actor(k, "best.safetensors", res.mean)
        if self.batch:
            returns = "  ".join(f"s{r.cfg.seed} {res.mean:8.1f}" for r, res in zip(self.runs, results, strict=True))
            self.log(f"step {self.t:>9,}  eval {returns}  {sps:6.1f} steps/s per seed, {sps * self.K:7.1f} in all",
                     flush=True)
        elif not self.progress_bar:
            res, r, p = results[0], self.runs[0], perturbed[0]
            under = "" if p is None else f"  perturbed {p.mean:9.1f}"
            self.log(f"step {self.t:>9,}  eval {res.mean:9.1f} +- {res.std:7.1f}  len {res.mean_length:6.1f}{under}  "
                     f"{sps:6.1f} steps/s  best {r.best_return:9.1f}", flush=True)

    def _policy(self, k: int):
        """Seed k's actor as evaluation runs it: observation -> action, with the observation history."""
        return with_history(numpy_actor_of(self.agent, k), self.spec, self.info.action_low, self.info.action_high)

    def _postfix(self) -> str:
        e = self.runs[0].last_eval
        return f"eval {e['eval_mean_return']:.1f} @ {e['step']:,}, {e['steps_per_s']:.0f} steps/s" if e else ""

    def _bar(self):
        if not self.progress_bar:
            return None
        from tqdm import tqdm

        return tqdm(total=self.cfg.steps, initial=self.t, unit="step", dynamic_ncols=True,
                    desc=f"{self.cfg.algo} {self.cfg.actor} {self.cfg.env}", postfix=self._postfix())

    def _save_actor(self, k: int, name: str, eval_return: float | None) -> None:
        r = self.runs[k]
        card = PolicyCard(self.cfg.env, self.spec, self.info.action_low, self.info.action_high, init=self.cfg.init,
                          train_steps=self.t, seed=r.cfg.seed, eval_return=eval_return,
                          train_perturbations=dict(self.cfg.perturbations), layout=self.layout,
                          env_kwargs=dict(self.cfg.env_kwargs))
        save_policy(r.run_dir / name, card, self.agent.actor_state_dict(k))

    def _reset(self, r: SeedRun, start: int) -> np.ndarray:
        """Start seed r's next training episode (index r.episodes) at step `start`; the stored observation to act
        on. The first is seeded with the run's seed, the others go on from the env's RNG (kept, for checkpoints).
        With a perturbation ramp, the episode's perturbations are the run's scaled for `start` (training.ramp)."""
        if self.cfg.perturbation_ramp:
            r.core.set_perturbations(**ramped(self.perturb, ramp_fraction(start, self.cfg.perturbation_ramp)))
        r.ep_actions.clear()
        r.ep_ret = 0.0
        streams = train_streams_seed(r.cfg.seed, r.episodes)
        if r.episodes == 0:
            r.reset_rng = None
            raw = r.core.reset(seed=r.cfg.seed, streams_seed=streams)
        else:
            r.reset_rng = r.core.env.unwrapped.np_random.bit_generator.state
            raw = r.core.reset(streams_seed=streams)
        return self._stored(r, r.history.start(raw))

    def _checkpoint(self, k: int, obs: np.ndarray) -> None:
        """Seed k's full training state, `obs` the stored observation it acts on next (mid-episode or not)."""
        r = self.runs[k]
        self.buffer.save_new(r.run_dir / "checkpoint" / "buffer", k)
        act_dim = self.info.act_dim
        state = {
            "t": self.t, "episodes": r.episodes, "best_return": r.best_return,
            "progress_rows": r.progress.rows, "last_eval": r.last_eval,
            "wall": time.perf_counter() - self.t_start_wall, "buffer_total": self.buffer.total,
            "agent": self.agent.state_dict(k), "torch_gen": r.gen.get_state(),
            "rng": r.rng.bit_generator.state,
            # the episode in progress, to rebuild by replay (see the module docstring)
            "env_rng": r.reset_rng, "episode_actions": torch.from_numpy(
                np.asarray(r.ep_actions, np.float32).reshape(len(r.ep_actions), act_dim)),
            "episode_return": r.ep_ret, "obs": torch.from_numpy(np.array(obs, np.float32)),
            "config": dataclasses.asdict(r.cfg),
        }
        save_checkpoint(r.run_dir, state, self.t)
        r.ckpt_step = self.t
        self._save_actor(k, "last.safetensors", r.last_eval["eval_mean_return"] if r.last_eval else None)
        if self.on_checkpoint is not None:
            self.on_checkpoint(r.run_dir, self.t)

    def _replay(self, r: SeedRun, st: dict) -> np.ndarray:
        """Rebuild seed r's training episode from its checkpoint: reset as it was reset, apply its actions;
        the stored observation to go on from. Checkpoints written before replay existed were taken at an
        episode end, their env_rng the state before the next reset: an episode with no actions yet."""
        if st["env_rng"] is not None:  # past episode 0: make the env usable (its RNG exists), put the RNG back
            r.core.reset(seed=r.cfg.seed)
            r.core.env.unwrapped.np_random.bit_generator.state = st["env_rng"]
        actions = st["episode_actions"].numpy() if "episode_actions" in st else np.zeros((0, self.info.act_dim))
        obs = self._reset(r, self.t - len(actions))  # records that RNG state as the episode's reset_rng, as training did
        for a in actions:
            res = r.core.step(a, checked=True)
            r.ep_actions.append(np.array(a, np.float32))
            r.ep_ret += res.reward
            obs = self._stored(r, r.history.step(a, res.obs))
        obs = np.asarray(obs, np.float32)
        if "episode_actions" in st and (r.ep_ret != st["episode_return"] or not np.array_equal(obs, st["obs"].numpy())):
            raise ValueError(
                f"{r.run_dir}: replaying the episode in progress at the checkpoint ({len(actions)} steps) gave "
                f"return {r.ep_ret!r} and observation {obs[:4]}..., expected {st['episode_return']!r} and "
                f"{st['obs'].numpy()[:4]}...: {self.cfg.env} did not step deterministically here (another "
                "machine or library version?). Resume where the run was trained, or start it again")
        return obs

    def _restore(self, states: list[dict | None]) -> np.ndarray:
        """Every seed from its latest checkpoint (all at one step); the observations to go on from."""
        steps = {r.run_dir: (None if s is None else int(s["t"])) for r, s in zip(self.runs, states, strict=True)}
        if len(set(steps.values())) != 1:
            where = ", ".join(f"{d}: {t if t is not None else 'no checkpoint'}" for d, t in steps.items())
            raise ValueError(f"the seeds' latest checkpoints are at different steps ({where}); a batch resumes only "
                             "from one common step. Resume each seed alone with qmlp train --resume DIR")
        have = [s for s in states if s is not None]  # all of them (one common step, and not "none")
        self.t = int(have[0]["t"])
        obs = np.zeros((self.K, self.obs_width), np.float32)
        for k, (r, st) in enumerate(zip(self.runs, have, strict=True)):
            r.episodes, r.best_return, r.last_eval = int(st["episodes"]), float(st["best_return"]), st["last_eval"]
            r.wall_offset = float(st["wall"])
            self.agent.load_state_dict(st["agent"], k)
            r.gen.set_state(st["torch_gen"])
            r.rng.bit_generator.state = st["rng"]
            r.progress = ProgressLog(r.run_dir / "progress.csv", keep_rows=int(st["progress_rows"]),
                                     perturbed=self.perturbed_core is not None)
            obs[k] = self._replay(r, st)
            r.ckpt_step = self.t
        self.buffer.load([r.run_dir / "checkpoint" / "buffer" for r in self.runs], int(have[0]["buffer_total"]))
        if self.batch:
            who = f"{self.K} seeds" if self.K > 1 else f"seed {self.runs[0].cfg.seed}"
            self.log(f"resumed {who} at step {self.t:,}", flush=True)
        else:
            r = self.runs[0]
            self.log(f"resumed {r.run_dir} at step {self.t:,} ({r.progress.rows} evaluations kept)", flush=True)
        return obs


def done_line(result: dict, *, seed: bool = False) -> str:
    """What `qmlp train` prints at the end of a run (`seed`: of one seed of a batch)."""
    who = f"seed {result['seed']}, " if seed else ""
    return (f"done: {who}{result['steps']:,} steps, best eval return {result['best_return']:.1f}; "
            f"actors in {result['run_dir']}/best.safetensors and last.safetensors")


def train(cfg: TrainConfig, run_dir: str | Path, **kw) -> dict:
    """One run of cfg.seed in run_dir: run_dir, seed, steps, best_return, last_eval."""
    return Trainer(cfg, run_dir, **kw).run()[0]


def train_seeds(cfg: TrainConfig, seeds: list[int], run_dirs: list[Path], **kw) -> list[dict]:
    """A seed batch, seed k in run_dirs[k]; one dict per seed as `train` returns."""
    return Trainer(cfg, run_dirs, seeds, **kw).run()

"""Seed-batched training: K independent seeds of one configuration in one process.

`qmlp train --seeds 0-4` runs the paper's five seeds together. The seeds share nothing but
the matmuls: each has its own initial weights (drawn as a single run with that seed draws
them), replay buffer, torch.Generator (replay sampling, target noise, SAC samples), numpy
RNG (random start actions, TD3 exploration noise), training env and evaluations. The
networks of all seeds are stacked (K actors, 2K critics), so each layer of an update is one
batched matmul over every seed, which is where the time goes; the envs are stepped one after
the other.

Each seed's run directory is written as if it had run alone (the layout of training.loop):
config.json (with its own seed), progress.csv, tb/, best.safetensors, last.safetensors and
checkpoint/. Checkpoints are taken per seed, at that seed's first episode end after every
`checkpoint_every` steps, in the single-run format:

- any one seed's directory can be resumed alone, `qmlp train --resume DIR` (as a single run);
- the batch can be resumed as a batch, `qmlp train --seeds ... --resume PARENT`, when every
  seed's latest checkpoint is at the same step, which is always so for envs whose episodes
  all have the same length (HalfCheetah: 1,000 steps) and otherwise only by chance. Where
  they differ, the error says so and each seed can be resumed alone.

A seed of a batched run computes the same mathematics as a single run with that seed (a test
checks the update seed by seed); its floating-point results can differ from a single run's in
the last bits, so curves are identical in distribution, not bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from policies.policy_file import PolicyCard, save_policy
from sim_bridge.core import SimCore
from sim_bridge.envs import info_of, make_env

from .buffer import ReplayBuffer
from .checkpoint import load_checkpoint, save_checkpoint
from .config import TrainConfig
from .evaluate import evaluate
from .loop import EVAL_SEED_OFFSET, actor_spec, make_agent, numpy_actor_of
from .progress import ProgressLog, record_evaluation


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
    return [Path(out) / f"{cfg.env}-{cfg.algo}-{cfg.actor}-s{s}" for s in seeds]


@dataclass
class SeedRun:
    """What belongs to one seed alone."""

    cfg: TrainConfig
    run_dir: Path
    env: object
    rng: np.random.Generator
    gen: torch.Generator
    progress: ProgressLog | None = None
    tb: object = None
    episodes: int = 0
    best_return: float = -float("inf")
    last_eval: dict | None = None
    ep_ret: float = 0.0
    next_ckpt: int = 0
    ckpt_step: int = -1
    wall_offset: float = 0.0
    extra: dict = field(default_factory=dict)


class BatchedTrainer:
    """K seeds of `cfg` (its own seed field is ignored) in `run_dirs`, one per seed."""

    def __init__(self, cfg: TrainConfig, seeds: list[int], run_dirs: list[Path], *, log=print) -> None:
        if len(seeds) != len(run_dirs) or not seeds:
            raise ValueError(f"{len(seeds)} seeds but {len(run_dirs)} run directories")
        self.cfg = cfg = cfg.resolved().check()
        self.seeds, self.K, self.log = list(seeds), len(seeds), log
        torch.set_num_threads(cfg.threads)
        self.runs: list[SeedRun] = []
        for s, d in zip(seeds, run_dirs, strict=True):
            d = Path(d)
            d.mkdir(parents=True, exist_ok=True)
            self.runs.append(SeedRun(dataclasses.replace(cfg, seed=s), d, make_env(cfg.env),
                                     np.random.default_rng(s), torch.Generator().manual_seed(s)))
        self.info = info_of(self.runs[0].env, cfg.env)
        self.spec = actor_spec(cfg, self.info.obs_dim, self.info.act_dim)
        self.low = np.asarray(self.info.action_low, np.float32)
        self.high = np.asarray(self.info.action_high, np.float32)
        gens = [r.gen for r in self.runs]
        self.agent = make_agent(cfg, self.spec, self.low, self.high, gens, self.seeds)
        self.buffer = ReplayBuffer(self.info.obs_dim, self.info.act_dim, cfg.buffer_size, gens)
        self.eval_core = SimCore(cfg.env)
        self.t = 0

    # --- the run --------------------------------------------------------------------
    def run(self) -> list[dict]:
        cfg, K = self.cfg, self.K
        states = [load_checkpoint(r.run_dir) for r in self.runs]
        obs = np.zeros((K, self.info.obs_dim), np.float32)
        if all(s is None for s in states):
            for k, r in enumerate(self.runs):
                (r.run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(r.cfg), indent=2))
                r.progress = ProgressLog(r.run_dir / "progress.csv")
                obs[k] = r.env.reset(seed=r.cfg.seed)[0]
        else:
            obs = self._restore(states)
        from torch.utils.tensorboard import SummaryWriter

        for r in self.runs:
            r.tb = SummaryWriter(str(r.run_dir / "tb"), purge_step=self.t if self.t else None)
            r.next_ckpt = (self.t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        self.t_start_wall = time.perf_counter() - self.runs[0].wall_offset
        self._mark = (self.t, time.perf_counter())
        if self.t == 0 and self.runs[0].progress.rows == 0:
            self._evaluate()
        envs, rngs = [r.env for r in self.runs], [r.rng for r in self.runs]
        reward = np.zeros(K, np.float32)
        terminated = np.zeros(K, bool)
        next_obs = np.zeros_like(obs)
        while self.t < cfg.steps:
            # --- act ---------------------------------------------------------------
            if self.t < cfg.start_steps:
                action = np.stack([rng.uniform(self.low, self.high).astype(np.float32) for rng in rngs])
            else:
                action = self.agent.act(obs, rngs)
            ends = []
            for k, env in enumerate(envs):
                o, rew, term, trunc, _ = env.step(action[k])
                next_obs[k], reward[k], terminated[k] = o, rew, term
                if term or trunc:
                    ends.append(k)
            # time-limit truncation is not termination: only `terminated` cuts the bootstrap
            self.buffer.add(obs, action, reward, next_obs, terminated)
            obs[:] = next_obs
            self.t += 1
            for k in range(K):
                self.runs[k].ep_ret += float(reward[k])
            # --- learn -------------------------------------------------------------
            if self.t >= cfg.learning_starts and len(self.buffer) >= cfg.batch_size:
                for _ in range(cfg.updates_per_step):
                    self.agent.update(self.buffer.sample(cfg.batch_size))
            # --- evaluate ----------------------------------------------------------
            if self.t % cfg.eval_every == 0:
                self._evaluate()
            # --- episode ends, checkpoints (per seed) -----------------------------
            for k in ends:
                r = self.runs[k]
                r.episodes += 1
                r.tb.add_scalar("train/episode_return", r.ep_ret, self.t)
                if self.t >= r.next_ckpt or self.t >= cfg.steps:
                    self._checkpoint(k)
                    r.next_ckpt = (self.t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
                obs[k] = r.env.reset()[0]
                r.ep_ret = 0.0
        for k, r in enumerate(self.runs):
            self._save_actor(k, "last.safetensors", r.last_eval["eval_mean_return"] if r.last_eval else None)
            if r.ckpt_step != self.t:
                self._checkpoint(k)  # ended mid-episode: as training.loop, resume restarts that episode
            r.tb.close()
        return [{"run_dir": str(r.run_dir), "seed": r.cfg.seed, "steps": self.t, "best_return": r.best_return,
                 "last_eval": r.last_eval} for r in self.runs]

    # --- pieces ---------------------------------------------------------------------
    def _evaluate(self) -> None:
        cfg = self.cfg
        results = [evaluate(numpy_actor_of(self.agent, k), cfg.env, cfg.eval_episodes,
                            seed=r.cfg.seed + EVAL_SEED_OFFSET, core=self.eval_core) for k, r in enumerate(self.runs)]
        now = time.perf_counter()
        t0, w0 = self._mark
        sps = (self.t - t0) / (now - w0) if self.t > t0 else 0.0  # env steps per second of each seed
        self._mark = (self.t, now)
        for k, (r, res) in enumerate(zip(self.runs, results, strict=True)):
            r.last_eval = record_evaluation(
                r.progress, r.tb, self.t, res, episodes=r.episodes, updates=self.agent.updates,
                wall_s=now - self.t_start_wall, steps_per_s=sps,
                losses={name: float(v[k]) for name, v in self.agent.losses().items()})
            if res.mean > r.best_return:
                r.best_return = res.mean
                self._save_actor(k, "best.safetensors", res.mean)
        returns = "  ".join(f"s{r.cfg.seed} {res.mean:8.1f}" for r, res in zip(self.runs, results, strict=True))
        self.log(f"step {self.t:>9,}  eval {returns}  {sps:6.1f} steps/s per seed, {sps * self.K:7.1f} in all",
                 flush=True)

    def _save_actor(self, k: int, name: str, eval_return: float | None) -> None:
        r = self.runs[k]
        card = PolicyCard(self.cfg.env, self.spec, self.info.action_low, self.info.action_high, init=self.cfg.init,
                          train_steps=self.t, seed=r.cfg.seed, eval_return=eval_return)
        save_policy(r.run_dir / name, card, self.agent.actor_state_dict(k))

    def _checkpoint(self, k: int) -> None:
        """Seed k's training state at its episode boundary, in training.loop's single-run format."""
        r = self.runs[k]
        self.buffer.save_new(r.run_dir / "checkpoint" / "buffer", k)
        state = {
            "t": self.t, "episodes": r.episodes, "best_return": r.best_return,
            "progress_rows": r.progress.rows, "last_eval": r.last_eval,
            "wall": time.perf_counter() - self.t_start_wall, "buffer_total": self.buffer.total,
            "agent": self.agent.state_dict(k), "torch_gen": r.gen.get_state(),
            "rng": r.rng.bit_generator.state, "env_rng": r.env.unwrapped.np_random.bit_generator.state,
            "config": dataclasses.asdict(r.cfg),
        }
        save_checkpoint(r.run_dir, state, self.t)
        r.ckpt_step = self.t
        self._save_actor(k, "last.safetensors", r.last_eval["eval_mean_return"] if r.last_eval else None)

    def _restore(self, states: list[dict | None]) -> np.ndarray:
        steps = {r.run_dir: (None if s is None else int(s["t"])) for r, s in zip(self.runs, states, strict=True)}
        if len(set(steps.values())) != 1:
            where = ", ".join(f"{d}: {t if t is not None else 'no checkpoint'}" for d, t in steps.items())
            raise ValueError(f"the seeds' latest checkpoints are at different steps ({where}); a batch resumes only "
                             "from one common step. Resume each seed alone with qmlp train --resume DIR")
        self.t = int(states[0]["t"])
        obs = np.zeros((self.K, self.info.obs_dim), np.float32)
        for k, (r, st) in enumerate(zip(self.runs, states, strict=True)):
            r.episodes, r.best_return, r.last_eval = int(st["episodes"]), float(st["best_return"]), st["last_eval"]
            r.wall_offset = float(st["wall"])
            self.agent.load_state_dict(st["agent"], k)
            r.gen.set_state(st["torch_gen"])
            r.rng.bit_generator.state = st["rng"]
            r.progress = ProgressLog(r.run_dir / "progress.csv", keep_rows=int(st["progress_rows"]))
            r.env.reset(seed=r.cfg.seed)
            r.env.unwrapped.np_random.bit_generator.state = st["env_rng"]
            obs[k] = r.env.reset()[0]
            r.ckpt_step = self.t
        self.buffer.load([r.run_dir / "checkpoint" / "buffer" for r in self.runs], int(states[0]["buffer_total"]))
        self.log(f"resumed {self.K} seeds at step {self.t:,}", flush=True)
        return obs


def train_seeds(cfg: TrainConfig, seeds: list[int], run_dirs: list[Path], **kw) -> list[dict]:
    return BatchedTrainer(cfg, seeds, run_dirs, **kw).run()

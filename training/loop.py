"""The training loop: act, store, update, evaluate, checkpoint; resumable and deterministic.

A run directory holds:
    config.json       the resolved TrainConfig
    progress.csv      one row per evaluation (step 0 and every eval_every steps)
    tb/               TensorBoard event files
    best.safetensors  the actor of the best evaluation so far (the paper's "best checkpoint")
    last.safetensors  the actor at the last checkpoint and at the end
    checkpoint/       the full training state (see training.checkpoint)

Same seed, same machine: the same progress.csv (but for the wall-time columns), killed
and resumed or not. Checkpoints are taken at the first episode end after every
`checkpoint_every` steps, so no env state need be saved mid-episode.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from policies.arch import ActorSpec
from policies.numpy_actor import NumpyActor
from policies.policy_file import PolicyCard, save_policy
from sim_bridge.core import SimCore
from sim_bridge.envs import info_of, make_env

from .buffer import ReplayBuffer
from .checkpoint import load_checkpoint, save_checkpoint
from .config import TrainConfig
from .evaluate import evaluate
from .progress import ProgressLog, record_evaluation

EVAL_SEED_OFFSET = 10_000
"""evaluation episodes of a run seeded s use seeds s + 10_000 + i: apart from training's"""


def actor_spec(cfg: TrainConfig, obs_dim: int, act_dim: int) -> ActorSpec:
    return ActorSpec.build(cfg.actor, obs_dim, act_dim, cfg.hidden, kappa=cfg.kappa, n_f=cfg.n_f, algo=cfg.algo)


def make_agent(cfg: TrainConfig, spec: ActorSpec, low, high, generators: list[torch.Generator],
               seeds: list[int] | None = None):
    """TD3 or SAC for len(generators) seeds; `seeds` (one per generator) seeds each one's initialisation."""
    from .sac import SAC
    from .td3 import TD3

    return (TD3 if cfg.algo == "td3" else SAC)(cfg, spec, low, high, generators, seeds)


def numpy_actor_of(agent, k: int = 0) -> NumpyActor:
    """Seed k's actor as the NumpyActor that evaluation and the policy node run."""
    return NumpyActor(agent.spec, {n: v.numpy() for n, v in agent.actor_state_dict(k).items()})


class Trainer:
    """One training run in `run_dir`; `run()` trains until cfg.steps, resuming if a checkpoint exists."""

    def __init__(self, cfg: TrainConfig, run_dir: str | Path, *, progress_bar: bool | None = None,
                 log=print) -> None:
        self.cfg = cfg.resolved().check()
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log = log
        self.progress_bar = sys.stderr.isatty() if progress_bar is None else progress_bar
        torch.set_num_threads(self.cfg.threads)
        cfg = self.cfg
        self.env = make_env(cfg.env)
        self.info = info_of(self.env, cfg.env)
        self.spec = actor_spec(cfg, self.info.obs_dim, self.info.act_dim)
        self.low = np.asarray(self.info.action_low, np.float32)
        self.high = np.asarray(self.info.action_high, np.float32)
        torch.manual_seed(cfg.seed)  # network initialisation
        self.gen = torch.Generator().manual_seed(cfg.seed)  # replay sampling, target noise, SAC samples
        self.rng = np.random.default_rng(cfg.seed)  # random start actions, TD3 exploration noise
        self.agent = make_agent(cfg, self.spec, self.low, self.high, [self.gen])
        self.buffer = ReplayBuffer(self.info.obs_dim, self.info.act_dim, cfg.buffer_size, self.gen)
        self.eval_core = SimCore(cfg.env)
        self.t = 0
        self.episodes = 0
        self.best_return = -float("inf")
        self.wall_offset = 0.0
        self.last_eval: dict | None = None

    # --- the run --------------------------------------------------------------------
    def run(self) -> dict:
        cfg = self.cfg
        state = load_checkpoint(self.run_dir)
        if state is None:
            (self.run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
            self.progress = ProgressLog(self.run_dir / "progress.csv")
            obs, _ = self.env.reset(seed=cfg.seed)
        else:
            obs = self._restore(state)
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.t if state else None)
        self.t_start_wall = time.perf_counter() - self.wall_offset
        self._mark = (self.t, time.perf_counter())
        if self.t == 0 and self.progress.rows == 0:
            self._evaluate()
        next_ckpt = (self.t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        bar = self._bar()
        obs = np.asarray(obs, np.float32)
        ep_ret, ep_len = 0.0, 0
        try:
            while self.t < cfg.steps:
                # --- act ---------------------------------------------------------------
                if self.t < cfg.start_steps:
                    action = self.rng.uniform(self.low, self.high).astype(np.float32)
                else:
                    action = self.agent.act(obs[None], [self.rng])[0]
                next_obs, reward, terminated, truncated, _ = self.env.step(action)
                next_obs = np.asarray(next_obs, np.float32)
                # time-limit truncation is not termination: only `terminated` cuts the bootstrap
                self.buffer.add(obs, action, reward, next_obs, terminated)
                obs = next_obs
                ep_ret += float(reward)
                ep_len += 1
                self.t += 1
                # --- learn -------------------------------------------------------------
                if self.t >= cfg.learning_starts and len(self.buffer) >= cfg.batch_size:
                    for _ in range(cfg.updates_per_step):
                        self.agent.update(self.buffer.sample(cfg.batch_size))
                # --- evaluate ----------------------------------------------------------
                if self.t % cfg.eval_every == 0:
                    self._evaluate()
                    if bar is not None:
                        bar.set_postfix_str(self._postfix(), refresh=False)
                if bar is not None and self.t % 100 == 0:
                    bar.update(100)
                # --- episode end, checkpoint -------------------------------------------
                if terminated or truncated:
                    self.episodes += 1
                    self.tb.add_scalar("train/episode_return", ep_ret, self.t)
                    if self.t >= next_ckpt or self.t >= cfg.steps:
                        self._checkpoint()
                        next_ckpt = (self.t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
                    obs = np.asarray(self.env.reset()[0], np.float32)
                    ep_ret, ep_len = 0.0, 0
        finally:
            if bar is not None:
                bar.close()
        self._save_actor("last.safetensors", self.last_eval["eval_mean_return"] if self.last_eval else None)
        self._checkpoint_final()
        self.tb.close()
        return {"run_dir": str(self.run_dir), "steps": self.t, "best_return": self.best_return,
                "last_eval": self.last_eval}

    # --- pieces ---------------------------------------------------------------------
    def _evaluate(self) -> None:
        cfg = self.cfg
        res = evaluate(numpy_actor_of(self.agent), cfg.env, cfg.eval_episodes,
                       seed=cfg.seed + EVAL_SEED_OFFSET, core=self.eval_core)
        now = time.perf_counter()
        t0, w0 = self._mark
        sps = (self.t - t0) / (now - w0) if self.t > t0 else 0.0
        self._mark = (self.t, now)
        self.last_eval = record_evaluation(
            self.progress, self.tb, self.t, res, episodes=self.episodes, updates=self.agent.updates,
            wall_s=now - self.t_start_wall, steps_per_s=sps, losses={k: float(v) for k, v in self.agent.losses().items()})
        if res.mean > self.best_return:
            self.best_return = res.mean
            self._save_actor("best.safetensors", res.mean)
        if not self.progress_bar:
            self.log(f"step {self.t:>9,}  eval {res.mean:9.1f} +- {res.std:7.1f}  len {res.mean_length:6.1f}  "
                     f"{sps:6.1f} steps/s  best {self.best_return:9.1f}", flush=True)

    def _postfix(self) -> str:
        e = self.last_eval
        return f"eval {e['eval_mean_return']:.1f} @ {e['step']:,}, {e['steps_per_s']:.0f} steps/s" if e else ""

    def _bar(self):
        if not self.progress_bar:
            return None
        from tqdm import tqdm

        return tqdm(total=self.cfg.steps, initial=self.t, unit="step", dynamic_ncols=True,
                    desc=f"{self.cfg.algo} {self.cfg.actor} {self.cfg.env}", postfix=self._postfix())

    def _save_actor(self, name: str, eval_return: float | None) -> None:
        card = PolicyCard(self.cfg.env, self.spec, self.info.action_low, self.info.action_high, init=self.cfg.init,
                          train_steps=self.t, seed=self.cfg.seed, eval_return=eval_return)
        save_policy(self.run_dir / name, card, self.agent.actor_state_dict(0))

    def _checkpoint(self) -> None:
        """Full training state at an episode boundary (the env is reset right after)."""
        self.buffer.save_new(self.run_dir / "checkpoint" / "buffer")
        u = self.env.unwrapped
        state = {
            "t": self.t, "episodes": self.episodes, "best_return": self.best_return,
            "progress_rows": self.progress.rows, "last_eval": self.last_eval,
            "wall": time.perf_counter() - self.t_start_wall, "buffer_total": self.buffer.total,
            "agent": self.agent.state_dict(), "torch_gen": self.gen.get_state(),
            "rng": self.rng.bit_generator.state, "env_rng": u.np_random.bit_generator.state,
            "config": dataclasses.asdict(self.cfg),
        }
        save_checkpoint(self.run_dir, state, self.t)
        self._save_actor("last.safetensors", self.last_eval["eval_mean_return"] if self.last_eval else None)

    def _checkpoint_final(self) -> None:
        ptr = self.run_dir / "checkpoint" / "latest.json"
        if not ptr.exists() or json.loads(ptr.read_text())["step"] != self.t:
            # the run ended mid-episode: record where it ended (resume with a higher --steps restarts
            # that episode from a reset, which is the only difference from an uninterrupted run)
            self._checkpoint()

    def _restore(self, state: dict) -> np.ndarray:
        self.t, self.episodes = int(state["t"]), int(state["episodes"])
        self.best_return, self.last_eval = float(state["best_return"]), state["last_eval"]
        self.wall_offset = float(state["wall"])
        self.agent.load_state_dict(state["agent"])
        self.gen.set_state(state["torch_gen"])
        self.rng.bit_generator.state = state["rng"]
        self.buffer.load(self.run_dir / "checkpoint" / "buffer", int(state["buffer_total"]))
        self.progress = ProgressLog(self.run_dir / "progress.csv", keep_rows=int(state["progress_rows"]))
        self.env.reset(seed=self.cfg.seed)  # make the env usable, then put its RNG where it was
        self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
        obs, _ = self.env.reset()
        self.log(f"resumed {self.run_dir} at step {self.t:,} ({self.progress.rows} evaluations kept)", flush=True)
        return obs


def train(cfg: TrainConfig, run_dir: str | Path, **kw) -> dict:
    return Trainer(cfg, run_dir, **kw).run()

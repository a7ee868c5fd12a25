"""`qmlp robustness`: the best checkpoint of each seed under the paper's noise (Tables III and IV).

Protocol (paper section V, paper-facts.md): for each run, its best checkpoint
(`best.safetensors`, the actor of the highest noise-free evaluation) runs `episodes`
deterministic episodes at each noise level: action noise 0.05..0.25, observation noise
0.01..0.05 (sim_bridge.noise: the one definition of both), and without noise (level 0, the
tables' first column). Episode i of every policy and level is seeded `seed + i`, so all
policies meet the same initial states and the same noise draws (common random numbers).

Table entry, per noise level: for each environment, the Q-MLP's seed-mean return against the
MLP's, (q - m) / |m| (training.metrics.relative_gain); then the mean over environments.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from sim_bridge.noise import PAPER_ACTION_NOISE, PAPER_OBS_NOISE

from .metrics import mean_or_none, relative_gain
from .report import ACTOR_LABEL, ACTOR_ORDER, BASELINE, envs_label, fmt_pct
from .runs import Run, RunDirError

NOISE_LEVELS = {"action": (0.0, *PAPER_ACTION_NOISE), "obs": (0.0, *PAPER_OBS_NOISE)}
"""noise kind -> levels evaluated; 0.0 is the noise-free column both tables share"""
TABLE_NAME = {"action": "Table III: action noise", "obs": "Table IV: observation noise",
              "obs_latency": "observation latency (env steps)", "action_latency": "action latency (env steps)",
              "drop": "observation drop probability",
              "dynamics": "dynamics (mass and friction x U(1 - d, 1 + d) per episode)"}
"""table titles by kind: the paper's two, and the loop perturbations `qmlp robustness --via-ros` adds"""
ZERO_LABEL = {"obs_latency": "none", "action_latency": "none", "drop": "none", "dynamics": "none"}
"""header of the level-0 column by kind (default "no noise")"""


def level_label(kind: str, level: float) -> str:
    return ZERO_LABEL.get(kind, "no noise") if level == 0 else f"{level:g}"


class Task(NamedTuple):
    """One evaluation: a run's best checkpoint at one noise level."""

    run_dir: str
    env: str
    algo: str
    actor: str
    seed: int
    kind: str
    """'action' or 'obs'"""
    sigma: float


@dataclass(frozen=True)
class NoiseEval:
    env: str
    algo: str
    actor: str
    seed: int
    kind: str
    sigma: float
    mean_return: float
    std_return: float
    returns: list[float]


def tasks_for(runs: list[Run]) -> list[Task]:
    """Every (run, kind, level); level 0 once per run (kind 'none'), shared by both tables."""
    out = []
    for r in runs:
        if not (r.path / "best.safetensors").is_file():
            raise RunDirError(f"{r.path}: no best.safetensors (the run has not evaluated yet)")
        env, algo, actor = r.key
        out.append(Task(str(r.path), env, algo, actor, r.seed, "none", 0.0))
        for kind, levels in NOISE_LEVELS.items():
            out += [Task(str(r.path), env, algo, actor, r.seed, kind, s) for s in levels if s > 0]
    return out


def run_task(task: Task, episodes: int, seed: int) -> NoiseEval:
    """Evaluate one task (top-level so a process pool can run it)."""
    from .evaluate import evaluate_policy_file

    res = evaluate_policy_file(Path(task.run_dir) / "best.safetensors", env_id=task.env, episodes=episodes, seed=seed,
                               action_noise=task.sigma if task.kind == "action" else 0.0,
                               obs_noise=task.sigma if task.kind == "obs" else 0.0)
    return NoiseEval(task.env, task.algo, task.actor, task.seed, task.kind, task.sigma, res.mean, res.std,
                     [float(x) for x in res.returns])


def measure(runs: list[Run], episodes: int = 10, seed: int = 0, jobs: int = 1, progress=None) -> list[NoiseEval]:
    """All evaluations of all runs, in `jobs` processes."""
    tasks = tasks_for(runs)
    if jobs <= 1:
        out = []
        for t in tasks:
            out.append(run_task(t, episodes, seed))
            if progress:
                progress(len(out), len(tasks))
        return out
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=jobs) as pool:
        out = []
        for r in pool.map(run_task, tasks, [episodes] * len(tasks), [seed] * len(tasks)):
            out.append(r)
            if progress:
                progress(len(out), len(tasks))
        return out


# --- the tables' arithmetic (pure) --------------------------------------------------------
def seed_means(evals: Iterable[NoiseEval], kind: str) -> dict[tuple[str, str, str, float], tuple[float, float, int]]:
    """(env, algo, actor, sigma) -> (mean over seeds, std over seeds, seeds) for one noise kind (level 0 included)."""
    acc: dict[tuple[str, str, str, float], list[float]] = {}
    for e in evals:
        if e.kind == kind or (e.kind == "none" and e.sigma == 0.0):
            acc.setdefault((e.env, e.algo, e.actor, float(e.sigma)), []).append(e.mean_return)
    return {k: (float(np.mean(v)), float(np.std(v)), len(v)) for k, v in sorted(acc.items())}


class GainRow(NamedTuple):
    algo: str
    actor: str
    levels: tuple[float, ...]
    per_env: dict[str, list[float | None]]
    """env -> gain at each level (None where the MLP's return is 0 or a side is missing)"""
    mean: list[float | None]
    """the table row: gain at each level averaged over the environments"""


def gain_rows(evals: list[NoiseEval], kind: str) -> list[GainRow]:
    """Each non-MLP actor's gain over the MLP per noise level, per env and averaged over envs."""
    means = seed_means(evals, kind)
    levels = tuple(sorted({k[3] for k in means}))
    rows = []
    for algo in sorted({k[1] for k in means}):
        envs = sorted({k[0] for k in means if k[1] == algo})
        for actor in [a for a in ACTOR_ORDER if a != BASELINE and any(k[1] == algo and k[2] == a for k in means)]:
            per_env = {}
            for env in envs:
                gains = []
                for s in levels:
                    q, m = means.get((env, algo, actor, s)), means.get((env, algo, BASELINE, s))
                    gains.append(None if q is None or m is None else relative_gain(q[0], m[0]))
                if any(g is not None for g in gains):
                    per_env[env] = gains
            if per_env:
                mean = [mean_or_none([g[i] for g in per_env.values()]) for i in range(len(levels))]
                rows.append(GainRow(algo, actor, levels, per_env, mean))
    return rows


# --- Markdown and plot ---------------------------------------------------------------------
def gain_table(row: GainRow, kind: str) -> str:
    head = "| MLP vs " + ACTOR_LABEL[row.actor] + " | " + " | ".join(level_label(kind, s) for s in row.levels) + " |"
    out = [head, "|---|" + "---:|" * len(row.levels)]
    for env, gains in row.per_env.items():
        out.append(f"| {env} | " + " | ".join(fmt_pct(g) for g in gains) + " |")
    out.append(f"| **mean over {envs_label(len(row.per_env))}** | " + " | ".join(f"**{fmt_pct(g)}**" for g in row.mean) + " |")
    return "\n".join(out)


def returns_table(evals: list[NoiseEval], kind: str) -> str:
    means = seed_means(evals, kind)
    levels = sorted({k[3] for k in means})
    out = ["| Environment | Algo | Actor | " + " | ".join(level_label(kind, s) for s in levels) + " |",
           "|---|---|---|" + "---:|" * len(levels)]
    for env, algo, actor in sorted({k[:3] for k in means}):
        cells = [means.get((env, algo, actor, s)) for s in levels]
        out.append(f"| {env} | {algo.upper()} | {ACTOR_LABEL[actor]} | "
                   + " | ".join("-" if c is None else f"{c[0]:.1f} +- {c[1]:.1f}" for c in cells) + " |")
    return "\n".join(out)


def to_markdown(evals: list[NoiseEval], episodes: int, kinds: Iterable[str] = ("action", "obs"),
                title: str = "Noise robustness", how: str | None = None) -> str:
    """The gain tables (and seed-mean returns) per kind; `how` replaces the first sentence of the intro."""
    how = how or f"Best checkpoint of each seed, {episodes} deterministic episodes per noise level."
    parts = [f"# {title}", "",
             f"{how} Gain = (actor - MLP) / |MLP| on the seed-mean returns, per environment; "
             "the bold row averages it over environments (the paper's Tables III and IV).", ""]
    for kind in kinds:
        parts += [f"## {TABLE_NAME[kind]}", ""]
        rows = gain_rows(evals, kind)
        for row in rows:
            parts += [f"{row.algo.upper()}:", "", gain_table(row, kind), ""]
        if not rows:
            parts += ["_no actor has MLP runs of the same env and algo to compare with_", ""]
        parts += ["Seed-mean return +- std over seeds:", "", returns_table(evals, kind), ""]
    return "\n".join(parts)


def plot(evals: list[NoiseEval], out_dir: Path) -> list[Path]:
    """One PNG per (env, algo): return against noise level, action and observation side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for env, algo in sorted({(e.env, e.algo) for e in evals}):
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), dpi=120)
        for ax, kind in zip(axes, ("action", "obs"), strict=True):
            means = {k: v for k, v in seed_means(evals, kind).items() if k[0] == env and k[1] == algo}
            for actor in [a for a in ACTOR_ORDER if any(k[2] == a for k in means)]:
                pts = sorted((k[3], v) for k, v in means.items() if k[2] == actor)
                x = np.array([p[0] for p in pts])
                m = np.array([p[1][0] for p in pts])
                s = np.array([p[1][1] for p in pts])
                ax.errorbar(x, m, yerr=s, marker="o", capsize=3, label=ACTOR_LABEL[actor])
            ax.set_xlabel(f"{'action' if kind == 'action' else 'observation'} noise sigma")
            ax.set_ylabel("return (mean +- std over seeds)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle(f"{env}, {algo.upper()}: best checkpoints under noise", fontsize=10)
        fig.tight_layout()
        p = out_dir / f"robustness-{env}-{algo}.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    return paths


def to_json(evals: list[NoiseEval], kinds: Iterable[str] = ("action", "obs")) -> dict:
    tables = {kind: [row._asdict() for row in gain_rows(evals, kind)] for kind in kinds}
    return {"evaluations": [asdict(e) for e in evals], "gains": tables}

"""The update alone, A/B in one process: robust to a loaded machine where runs in separate processes are not.

Two variants' TD3/SAC updates (HalfCheetah-v5, 256-256 MLP actor, batch 100) alternate in
blocks of `--block` updates for `--rounds` rounds (the order reversed every other round),
each block timed in thread CPU time; the figure is the median of the per-round ratios, with
its interquartile range. Other load slows both variants of a round alike, so the ratio holds
where absolute times do not (benchmarks/README.md: "How the fast path got fast").

    .venv/bin/python benchmarks/update_ab.py --other DIR          # this tree's update against DIR's
    .venv/bin/python benchmarks/update_ab.py --states              # a default run's agent at 15k steps vs 3k

`--other DIR`: another checkout of the project (e.g. `git archive <commit> | tar -x -C DIR`),
its `training` package loaded beside this one; both train the same short run first (1,000
random steps, 1,500 updates) and the script says whether they ended bit for bit the same
(weights and progress.csv), which a change that keeps the numerics must show.

`--states`: this tree only; the agent and replay buffer of a run at `qmlp train`'s defaults at
step 15,000 (5,000 updates, 15,000 transitions, evaluations on the way) against those of the
in-process benchmark window at step 3,000 (2,000 updates, 3,000 transitions), and the two
crossed (agent of one, buffer of the other): whether weights, buffer size or sampling locality
make an update of a long run cost more.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

QUIET = dict(progress_bar=False, log=lambda *a, **k: None)


def load_other(tree: Path):
    """The `training` package of another checkout, as the module `training_other` (its own imports resolved in it)."""
    spec = importlib.util.spec_from_file_location("training_other", tree / "training" / "__init__.py",
                                                  submodule_search_locations=[str(tree / "training")])
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["training_other"] = mod
    spec.loader.exec_module(mod)
    import training_other.config  # noqa: F401
    import training_other.trainer  # noqa: F401

    return sys.modules["training_other.config"], sys.modules["training_other.trainer"]


def short_run(config_mod, trainer_mod, algo: str, steps: int, run_dir: Path, **kw):
    cfg = config_mod.TrainConfig(env="HalfCheetah-v5", algo=algo, actor="mlp", steps=steps, **kw)
    tr = trainer_mod.Trainer(cfg, run_dir, **QUIET)
    tr.run()
    return tr


def window(config_mod, trainer_mod, algo: str, steps: int, run_dir: Path):
    """The benchmark window's run: 1,000 random steps, then learning, an evaluation of 1 episode every 500."""
    return short_run(config_mod, trainer_mod, algo, steps, run_dir, start_steps=1000, learning_starts=1000,
                     eval_every=500, eval_episodes=1, checkpoint_every=10**9)


def digest(agent) -> str:
    h = hashlib.sha256()
    for flat in agent.nets.values():
        h.update(flat.data.numpy().tobytes())
    return h.hexdigest()[:16]


def deterministic_rows(progress: Path) -> list[list[str]]:
    rows = [r.split(",") for r in progress.read_text().splitlines()]
    drop = {rows[0].index("wall_time_s"), rows[0].index("steps_per_s")}
    return [[c for i, c in enumerate(r) if i not in drop] for r in rows]


def alternate(variants: dict, rounds: int, block: int) -> dict[str, list[float]]:
    """us per update of each (agent, buffer) variant, per round, thread CPU time, order reversed every other round."""
    res: dict[str, list[float]] = {k: [] for k in variants}
    names = list(variants)
    for rnd in range(rounds):
        for name in names if rnd % 2 == 0 else names[::-1]:
            agent, buf = variants[name]
            t0 = time.thread_time_ns()
            for _ in range(block):
                agent.update(buf.sample(100, reuse=True))
            res[name].append((time.thread_time_ns() - t0) / block / 1e3)
    return res


def report(res: dict[str, list[float]], base: str) -> None:
    for name, v in res.items():
        r = [a / b for a, b in zip(v, res[base], strict=True)]
        q = statistics.quantiles(r, n=4)
        print(f"  {name:24s} {statistics.median(v):8.1f} us/update   / {base}: {statistics.median(r):.3f} "
              f"(IQR {q[0]:.3f}-{q[2]:.3f})", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--other", type=Path, metavar="DIR", help="another checkout whose update to compare with")
    ap.add_argument("--states", action="store_true", help="a default run's state at 15k steps against the window's")
    ap.add_argument("--algos", default="td3,sac")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--block", type=int, default=40, help="updates per timed block")
    a = ap.parse_args()
    if not (a.other or a.states):
        ap.error("give --other DIR or --states")
    import torch

    from training import config as this_config
    from training import trainer as this_trainer

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        for algo in a.algos.split(","):
            if a.other:
                other_config, other_trainer = load_other(a.other.resolve())
                this = window(this_config, this_trainer, algo, 2500, Path(d) / f"{algo}-this")
                other = window(other_config, other_trainer, algo, 2500, Path(d) / f"{algo}-other")
                same = digest(this.agent) == digest(other.agent)
                rows = deterministic_rows(Path(d) / f"{algo}-this" / "progress.csv") == \
                    deterministic_rows(Path(d) / f"{algo}-other" / "progress.csv")
                print(f"{algo}: after {this.agent.updates} updates, weights bit for bit the same: {same}; "
                      f"progress.csv the same (but timings): {rows}", flush=True)
                report(alternate({"this": (this.agent, this.buffer), "other": (other.agent, other.buffer)},
                                 a.rounds, a.block), "other")
            if a.states:
                long = short_run(this_config, this_trainer, algo, 15000, Path(d) / f"{algo}-long")
                win = window(this_config, this_trainer, algo, 3000, Path(d) / f"{algo}-window")
                print(f"{algo}: default run at 15,000 steps ({long.agent.updates} updates, {len(long.buffer)} "
                      f"transitions) against the window at 3,000 ({win.agent.updates}, {len(win.buffer)})", flush=True)
                report(alternate({"window agent + buffer": (win.agent, win.buffer),
                                  "15k agent + buffer": (long.agent, long.buffer),
                                  "15k agent, window buffer": (long.agent, win.buffer),
                                  "window agent, 15k buffer": (win.agent, long.buffer)}, a.rounds, a.block),
                       "window agent + buffer")
    return 0


if __name__ == "__main__":
    sys.exit(main())

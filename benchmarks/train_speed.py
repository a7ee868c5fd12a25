"""Training speed: this project's TD3 and SAC against Stable-Baselines3's, measured side by side.

A benchmark, not a test. Every measurement runs in its own subprocess (so peak RSS is per
run), one at a time, alternating between the implementations in each repeat; the table
gives medians over the repeats. Same hyperparameters on both sides: HalfCheetah-v5, batch
100, 256-256 critics, Adam lr 3e-4, 1 gradient update per env step, buffer 1M, tau 0.005,
gamma 0.99 (TD3: policy delay 2, target noise 0.2 clipped at 0.5, exploration N(0, 0.1);
SAC: automatic entropy tuning from alpha 1, target entropy -|A|). The actor is the 256-256
MLP on both sides (SB3's MlpPolicy); this project's Q-MLP actor (paper preset) is an extra row.
Both start with `--warmup` steps of uniform-random actions (learning starts there) and are
then timed over `--steps` env steps: the whole loop (act, env step, store, sample, update),
no evaluation. torch runs on `--threads` threads on both sides (default 1: the setting for
runs two at a time on 2 cores; `--threads 2` compares a lone run on both cores; --sb3-threads
changes SB3's alone).

Seed-batched training (`--seeds K`, default 5) is compared with separate runs on both cores:
  separate: two single-seed processes at once, aggregate = sum of their steps/s (the steady
            state of running K runs two at a time, without the tail of a last lone run);
  batched:  the K seeds split over two processes at once (e.g. 3 + 2), aggregate = sum of
            seeds x steps/s (--two-threads: also all K seeds in one process on 2 torch threads).
and on one core: one batched process of K seeds against one single-seed process, alone.

The whole process, as a user runs it (`--process-steps A,B`, default 11000,16000; 0 skips it):
`python -m qmlp_ros train` at its defaults (1 torch thread, 10,000 random steps, evaluations of
10 episodes every 5,000 steps, checkpoints, its log lines; MLP actor 256-256) against a
process that builds SB3's model and runs learn() (1 thread, the same hyperparameters, 10,000
random steps, nothing else), each timed from start to exit at A and at B steps: the marginal
rate (B - A) / (T(B) - T(A)) cancels start-up (imports, model and env construction, the random
phase) and leaves what a long run costs per step, evaluations included. CPU time is the
process's own (user + system, os.wait4).

`--baseline-code DIR` also times another checkout (e.g. `git archive` of an older commit into
DIR) in the same runs, in-process and whole-process, so a before/after shares one load.

Also: peak RSS of a run whose 1M-transition buffer is full (every page touched), and the
bytes of a full 1M buffer for each paper env.

    .venv/bin/python benchmarks/train_speed.py                       # the full run (~25 min)
    .venv/bin/python benchmarks/train_speed.py --steps 2000 --repeats 1 --process-steps 0   # a quick look (~3 min)
    .venv/bin/python benchmarks/train_speed.py --no-window --seeds 0 --no-memory --algos td3   # whole process only
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ENV = "HalfCheetah-v5"
PAPER_ENV_DIMS = {"Ant-v5": (105, 8), "HalfCheetah-v5": (17, 6), "Hopper-v5": (11, 3), "Humanoid-v5": (348, 17),
                  "Walker2d-v5": (17, 6), "BipedalWalker-v3": (24, 4)}


def buffer_bytes(obs_dim: int, act_dim: int, n: int = 1_000_000) -> int:
    """float32 obs, action, reward, next_obs, not_done per transition."""
    return n * 4 * (2 * obs_dim + act_dim + 2)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


# --- workers (each runs in a subprocess of its own) ----------------------------------------
def ours_config(algo: str, actor: str, warmup: int, steps: int, buffer: int, threads: int = 1):
    from policies.presets import paper_preset
    from training.config import TrainConfig

    extra = {}
    if actor == "qmlp":
        hidden, kappa, init = paper_preset(ENV, algo, actor)
        extra = {"hidden": hidden, "kappa": kappa, "init": init}
    return TrainConfig(env=ENV, algo=algo, actor=actor, steps=warmup + steps, start_steps=warmup,
                       learning_starts=warmup, eval_every=1000, eval_episodes=1, checkpoint_every=10**9,
                       buffer_size=buffer, threads=threads, **extra)


def mark(t: int) -> tuple[int, float, float]:
    return t, time.perf_counter(), time.process_time()


def timed_window(marks: list[tuple[int, float, float]], warmup: int, steps: int) -> dict:
    """steps/s of wall time, and steps per CPU-second of this process (less sensitive to other load)."""
    d = {t: (w, c) for t, w, c in marks}
    (w0, c0), (w1, c1) = d[warmup], d[warmup + steps]
    return {"steps_per_s": steps / (w1 - w0), "steps_per_cpu_s": steps / (c1 - c0)}


def worker_ours(a) -> dict:
    import tempfile

    try:
        from training.trainer import Trainer
    except ImportError:  # a checkout from before the two trainers became one (--baseline-code)
        from training.loop import Trainer  # type: ignore[no-redef]

    cfg = ours_config(a.algo, a.actor, a.warmup, a.steps, a.buffer, threads=a.threads)

    class Timed(Trainer):
        marks: list[tuple[int, float, float]] = []

        def _evaluate(self) -> None:  # no evaluation: only note the time at every eval_every steps
            self.marks.append(mark(self.t))

    with tempfile.TemporaryDirectory() as d:
        tr = Timed(cfg, d, progress_bar=False, log=lambda *x, **k: None)
        if a.fill_buffer:  # a full buffer: every page written, as after 1M steps
            tr.buffer.rows.fill(0.5)
            tr.buffer.total = cfg.buffer_size
            tr.buffer.saved = [cfg.buffer_size]
        tr.run()
        return {**timed_window(tr.marks, a.warmup, a.steps), "peak_rss_mb": peak_rss_mb()}


def worker_batched(a) -> dict:
    import tempfile

    from training.trainer import Trainer

    cfg = ours_config(a.algo, a.actor, a.warmup, a.steps, a.buffer, a.threads)

    class Timed(Trainer):
        marks: list[tuple[int, float, float]] = []

        def _evaluate(self) -> None:
            self.marks.append(mark(self.t))

    seeds = list(range(a.first_seed, a.first_seed + a.k))
    with tempfile.TemporaryDirectory() as d:
        Timed(cfg, [Path(d) / f"s{s}" for s in seeds], seeds, log=lambda *x, **k: None).run()
        per_seed = timed_window(Timed.marks, a.warmup, a.steps)
        return {"steps_per_s": per_seed["steps_per_s"] * a.k, "steps_per_cpu_s": per_seed["steps_per_cpu_s"] * a.k,
                "per_seed": per_seed["steps_per_s"], "peak_rss_mb": peak_rss_mb()}


def sb3_model(algo: str, buffer: int, learning_starts: int, threads: int):
    """SB3's TD3 or SAC with this project's hyperparameters (module docstring), MlpPolicy 256-256."""
    import warnings

    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    torch.set_num_threads(threads)
    warnings.simplefilter("ignore")
    env = gym.make(ENV)
    common = dict(learning_rate=3e-4, buffer_size=buffer, learning_starts=learning_starts, batch_size=100, tau=0.005,
                  gamma=0.99, train_freq=1, gradient_steps=1, seed=0, verbose=0, device="cpu",
                  policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=[256, 256])))
    if algo == "td3":
        n = env.action_space.shape[0]
        return TD3("MlpPolicy", env, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5,
                   action_noise=NormalActionNoise(np.zeros(n), 0.1 * np.ones(n)), **common)
    return SAC("MlpPolicy", env, ent_coef="auto_1.0", target_entropy="auto", **common)


def worker_sb3(a) -> dict:
    from stable_baselines3.common.callbacks import BaseCallback

    model = sb3_model(a.algo, a.buffer, a.warmup, a.sb3_threads)
    marks: list[tuple[int, float, float]] = []

    class Mark(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps in (a.warmup, a.warmup + a.steps):
                marks.append(mark(self.num_timesteps))
            return True

    import tempfile

    with tempfile.TemporaryDirectory() as logdir:  # SB3's logger makes a folder; not one left in /tmp per run
        os.environ["SB3_LOGDIR"] = logdir
        model.learn(total_timesteps=a.warmup + a.steps, callback=Mark())
    return {**timed_window(marks, a.warmup, a.steps), "peak_rss_mb": peak_rss_mb()}


def worker_sb3_learn(a) -> dict:
    """The whole-process comparison's SB3 side: build the model and learn() `a.total` steps, nothing else."""
    import tempfile

    model = sb3_model(a.algo, a.buffer, RANDOM_STEPS, a.sb3_threads)
    with tempfile.TemporaryDirectory() as logdir:
        os.environ["SB3_LOGDIR"] = logdir
        model.learn(total_timesteps=a.total)
    return {"peak_rss_mb": peak_rss_mb()}


def worker_alloc(a) -> dict:
    """Allocate and touch a full buffer of the given dims (as training.buffer lays it out)."""
    import numpy as np
    import torch

    from training.buffer import ReplayBuffer

    b = ReplayBuffer(a.obs_dim, a.act_dim, a.buffer, torch.Generator())
    b.rows.fill(0.5)
    return {"bytes": b.rows.nbytes, "peak_rss_mb": peak_rss_mb(), "dtype": str(np.float32)}


WORKERS = {"ours": worker_ours, "batched": worker_batched, "sb3": worker_sb3, "sb3-learn": worker_sb3_learn,
           "alloc": worker_alloc}


# --- the driver ----------------------------------------------------------------------------
def spawn(kind: str, code: Path = ROOT, **kw) -> subprocess.Popen:
    """A worker of this script, importing the project from the checkout `code` (this one by default)."""
    args = [sys.executable, __file__, "--worker", kind]
    for k, v in kw.items():
        if v is True:
            args.append(f"--{k.replace('_', '-')}")
        elif v is not False and v is not None:
            args += [f"--{k.replace('_', '-')}", str(v)]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(code))
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=code, text=True)


def collect(p: subprocess.Popen) -> dict:
    out, err = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"worker {p.args[3:]} failed ({p.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def run_one(kind: str, **kw) -> dict:
    return collect(spawn(kind, **kw))


def run_together(specs: list[tuple[str, dict]]) -> list[dict]:
    procs = [spawn(kind, **kw) for kind, kw in specs]
    return [collect(p) for p in procs]


def med(xs: list[float]) -> float:
    return statistics.median(xs)


# --- whole process: `qmlp train` as a user runs it, against SB3's learn() ------------------
RANDOM_STEPS = 10_000
"""qmlp train's default start_steps (uniform-random actions); SB3's learning_starts, so both collect alike"""


def time_process(argv: list[str], cwd: Path, env: dict) -> tuple[float, float]:
    """Wall seconds from start to exit of a command, and the CPU seconds (user + system) it used."""
    import tempfile

    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err, stdin=subprocess.DEVNULL)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(argv)} failed ({p.returncode}):\n{err.read()[-3000:].decode()}")
    return wall, ru.ru_utime + ru.ru_stime


def process_rate(side: str, algo: str, counts: tuple[int, int], code: Path, threads: int) -> dict:
    """Marginal steps/s of a whole process between two step counts: (n2 - n1) / (T(n2) - T(n1)).

    side 'ours': `python -m qmlp_ros train` at its defaults (1 torch thread, evaluations every
    5,000 steps, checkpoints, log lines) from the checkout `code`, MLP actor 256-256; 'sb3':
    SB3's learn() with the same hyperparameters, nothing else. Start-up (imports, env and
    model construction) and the 10k random steps cost the same in both runs and cancel.
    """
    import tempfile

    env = dict(os.environ, PYTHONPATH=str(code))
    out = {}
    for n in counts:
        with tempfile.TemporaryDirectory() as d:
            if side == "sb3":
                argv = [sys.executable, __file__, "--worker", "sb3-learn", "--algo", algo, "--total", str(n),
                        "--sb3-threads", str(threads)]
            else:
                argv = [sys.executable, "-m", "qmlp_ros", "train", "--env", ENV, "--algo", algo, "--actor", "mlp",
                        "--steps", str(n), "--out", str(Path(d) / "run")]
                if threads != 1:
                    argv += ["--threads", str(threads)]
            out[n] = time_process(argv, code, env)
    (n1, (w1, c1)), (n2, (w2, c2)) = sorted(out.items())
    return {"steps_per_s": (n2 - n1) / (w2 - w1), "steps_per_cpu_s": (n2 - n1) / (c2 - c1), "wall": [w1, w2]}


def whole_process(a, algos: list[str]) -> None:
    counts = tuple(int(x) for x in a.process_steps.split(","))
    if len(counts) != 2 or not RANDOM_STEPS < counts[0] < counts[1]:
        raise SystemExit(f"--process-steps: expected two step counts above {RANDOM_STEPS}, got {a.process_steps!r}")
    sides = [("ours", ROOT)] + ([("baseline", Path(a.baseline_code).resolve())] if a.baseline_code else [])
    sides.append(("sb3", ROOT))
    print(f"\n## whole process: `qmlp train` at its defaults against SB3 learn(), {ENV}, MLP actor 256-256, "
          f"{a.threads} torch thread(s); marginal rate between runs of {counts[0]:,} and {counts[1]:,} steps"
          + (f"; baseline: qmlp train from {sides[1][1]}" if a.baseline_code else ""), flush=True)
    rows: dict[tuple[str, str], list[dict]] = {}
    for rep in range(a.process_repeats or a.repeats):
        for algo in algos:
            order = sides if rep % 2 == 0 else sides[::-1]
            for side, code in order:
                threads = (a.sb3_threads or a.threads) if side == "sb3" else a.threads
                r = process_rate(side, algo, counts, code, threads)
                rows.setdefault((algo, side), []).append(r)
                print(f"  repeat {rep + 1}  {algo} {side:8s} {r['steps_per_s']:7.1f} steps/s  "
                      f"{r['steps_per_cpu_s']:7.1f} steps/CPU-s  (runs: {r['wall'][0]:.1f} s, {r['wall'][1]:.1f} s)",
                      flush=True)
    names = [s for s, _ in sides]
    print("| algo | " + " | ".join(f"{n} steps/s" for n in names) + " | ours / SB3 (ratio of medians) "
          "| per-repeat ratios | ratio of steps/CPU-s | per-repeat ratios of steps/CPU-s |"
          + (" ours / baseline (steps/s, steps/CPU-s) |" if a.baseline_code else ""))
    print("|---" * (len(names) + 5 + bool(a.baseline_code)) + "|")
    for algo in algos:
        m = {n: med([r["steps_per_s"] for r in rows[(algo, n)]]) for n in names}
        mc = {n: med([r["steps_per_cpu_s"] for r in rows[(algo, n)]]) for n in names}
        pairs = list(zip(rows[(algo, "ours")], rows[(algo, "sb3")], strict=True))
        per = ", ".join(f"{o['steps_per_s'] / b['steps_per_s']:.2f}" for o, b in pairs)
        per_cpu = ", ".join(f"{o['steps_per_cpu_s'] / b['steps_per_cpu_s']:.2f}" for o, b in pairs)
        line = (f"| {algo} | " + " | ".join(f"{m[n]:.1f}" for n in names) + f" | {m['ours'] / m['sb3']:.2f}x | "
                + per + f" | {mc['ours'] / mc['sb3']:.2f}x | {per_cpu} |")
        if a.baseline_code:
            line += f" {m['ours'] / m['baseline']:.2f}x, {mc['ours'] / mc['baseline']:.2f}x |"
        print(line, flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5000, help="timed env steps after the warm-up (multiple of 1000)")
    ap.add_argument("--warmup", type=int, default=1000, help="random-action steps before learning (multiple of 1000)")
    ap.add_argument("--repeats", type=int, default=3, help="alternating repeats; the table shows medians")
    ap.add_argument("--seeds", type=int, default=5, help="K, the seeds of the seed-batched comparison (0: skip)")
    ap.add_argument("--algos", default="td3,sac")
    ap.add_argument("--no-qmlp", action="store_true", help="skip the extra Q-MLP rows")
    ap.add_argument("--no-memory", action="store_true", help="skip the full-buffer RSS runs")
    ap.add_argument("--two-threads", action="store_true", help="also: all K seeds in 1 process on 2 torch threads")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads of both sides in the comparison with SB3 (seed-batched runs: 1 per process)")
    ap.add_argument("--sb3-threads", type=int, default=None, help="torch threads of the SB3 runs (default: --threads)")
    ap.add_argument("--no-window", action="store_true", help="skip the in-process comparison (timed window)")
    ap.add_argument("--process-steps", default="11000,16000",
                    help="the whole-process comparison's two step counts, both past the 10k random steps "
                    "(0: skip it)")
    ap.add_argument("--process-repeats", type=int, default=None, help="repeats of it (default: --repeats)")
    ap.add_argument("--baseline-code", metavar="DIR",
                    help="also time this checkout of the project (e.g. an older commit: git archive) in the same "
                    "runs, in-process and whole-process, for a before/after under the same load")
    # worker arguments
    ap.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--algo", default="td3", help=argparse.SUPPRESS)
    ap.add_argument("--actor", default="mlp", help=argparse.SUPPRESS)
    ap.add_argument("--buffer", type=int, default=1_000_000, help=argparse.SUPPRESS)
    ap.add_argument("--k", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--first-seed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--fill-buffer", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--obs-dim", type=int, default=17, help=argparse.SUPPRESS)
    ap.add_argument("--act-dim", type=int, default=6, help=argparse.SUPPRESS)
    ap.add_argument("--total", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(WORKERS[a.worker](a)))
        return 0
    if a.steps % 1000 or a.warmup % 1000 or a.warmup < 1000:
        ap.error("--steps and --warmup must be multiples of 1000 (and --warmup >= 1000)")

    load = os.getloadavg()
    window = "no in-process window" if a.no_window else f"{a.warmup} warm-up + {a.steps} timed steps"
    print(f"# train_speed: {ENV}, {window}, {a.repeats} repeats, "
          f"load average at start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} CPUs, "
          f"torch threads: ours {a.threads}, SB3 {a.sb3_threads or a.threads}", flush=True)
    algos = a.algos.split(",")
    common = dict(warmup=a.warmup, steps=a.steps)
    if not a.no_window:
        rows: dict[str, list[dict]] = {}
        for rep in range(a.repeats):
            for algo in algos:
                order = [("ours", "mlp"), ("sb3", "mlp")] + ([] if a.no_qmlp else [("ours", "qmlp")])
                if a.baseline_code:
                    order += [("baseline", "mlp")] + ([] if a.no_qmlp else [("baseline", "qmlp")])
                if rep % 2:
                    order.reverse()
                for kind, actor in order:
                    key = f"{algo} {kind} {actor}"
                    extra = {"sb3_threads": a.sb3_threads or a.threads} if kind == "sb3" else {"threads": a.threads}
                    code = Path(a.baseline_code).resolve() if kind == "baseline" else ROOT
                    r = run_one("ours" if kind == "baseline" else kind, code=code, algo=algo, actor=actor, **common,
                                **extra)
                    rows.setdefault(key, []).append(r)
                    print(f"  repeat {rep + 1}  {key:18s} {r['steps_per_s']:7.1f} steps/s  "
                          f"{r['steps_per_cpu_s']:7.1f} steps/CPU-s  peak RSS {r['peak_rss_mb']:6.0f} MB", flush=True)

        print("\n## this project vs Stable-Baselines3 (medians; ratio of medians; steps/CPU-s: per second of the "
              "process's own CPU time)")
        print("| algo | actor | code | steps/s | SB3 (MLP) steps/s | ratio | per-repeat ratios | ratio of steps/CPU-s "
              "| per-repeat ratios of steps/CPU-s | peak RSS ours / SB3 (MB) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for algo in algos:
            sb3_rows = rows[f"{algo} sb3 mlp"]
            sb3, sb3_cpu = med([r["steps_per_s"] for r in sb3_rows]), med([r["steps_per_cpu_s"] for r in sb3_rows])
            sb3_rss = med([r["peak_rss_mb"] for r in sb3_rows])
            for kind in ["ours"] + (["baseline"] if a.baseline_code else []):
                for actor in ["mlp"] + ([] if a.no_qmlp else ["qmlp"]):
                    ours_rows = rows[f"{algo} {kind} {actor}"]
                    ours = med([r["steps_per_s"] for r in ours_rows])
                    cpu = med([r["steps_per_cpu_s"] for r in ours_rows])
                    rss = med([r["peak_rss_mb"] for r in ours_rows])
                    per = ", ".join(f"{o['steps_per_s'] / b['steps_per_s']:.2f}"
                                    for o, b in zip(ours_rows, sb3_rows, strict=True))
                    per_cpu = ", ".join(f"{o['steps_per_cpu_s'] / b['steps_per_cpu_s']:.2f}"
                                        for o, b in zip(ours_rows, sb3_rows, strict=True))
                    print(f"| {algo} | {actor} | {'this' if kind == 'ours' else 'baseline'} | {ours:.1f} | {sb3:.1f} "
                          f"| {ours / sb3:.2f}x | {per} | {cpu / sb3_cpu:.2f}x | {per_cpu} | {rss:.0f} / {sb3_rss:.0f} |")

    if a.process_steps != "0":
        whole_process(a, algos)

    if a.seeds:
        K = a.seeds
        split = [(K + 1) // 2, K // 2] if K > 1 else [1]
        print(f"\n## seed-batched, {K} seeds, TD3 Q-MLP (paper preset), aggregate env steps/s, median")
        res: dict[str, list[float]] = {}
        res_cpu: dict[str, list[float]] = {}
        for rep in range(a.repeats):
            ks = dict(algo="td3", actor="qmlp", **common)
            two_sep = run_together([("ours", ks), ("ours", ks)])
            two_bat = run_together([("batched", dict(ks, k=split[0], first_seed=0))]
                                   + ([("batched", dict(ks, k=split[1], first_seed=split[0]))] if K > 1 else []))
            one_sep = run_one("ours", **ks)
            one_bat = run_one("batched", k=K, **ks)
            two_thr = run_one("batched", k=K, threads=2, **ks) if a.two_threads else None
            cpu = {"1 core: one separate run": one_sep["steps_per_cpu_s"],
                   f"1 core: batched, {K} seeds in 1 process": one_bat["steps_per_cpu_s"]}
            for k, v in cpu.items():
                res_cpu.setdefault(k, []).append(v)
            got = {"2 cores: separate runs, 2 at a time": sum(r["steps_per_s"] for r in two_sep),
                   f"2 cores: batched, {' + '.join(map(str, split))} seeds in 2 processes":
                       sum(r["steps_per_s"] for r in two_bat),
                   **({f"2 cores: batched, {K} seeds in 1 process, 2 torch threads": two_thr["steps_per_s"]}
                      if two_thr else {}),
                   "1 core: one separate run": one_sep["steps_per_s"],
                   f"1 core: batched, {K} seeds in 1 process": one_bat["steps_per_s"]}
            for k, v in got.items():
                res.setdefault(k, []).append(v)
            print(f"  repeat {rep + 1}  " + "  ".join(f"{v:7.1f}" for v in got.values())
                  + f"   (batched K={K} peak RSS {one_bat['peak_rss_mb']:.0f} MB)", flush=True)
        names = list(res)
        print("| setting | aggregate steps/s |\n|---|---|")
        for n in names:
            print(f"| {n} | {med(res[n]):.1f} |")
        sep1, bat1 = "1 core: one separate run", f"1 core: batched, {K} seeds in 1 process"
        print(f"ratio batched / separate: 2 cores {med(res[names[1]]) / med(res[names[0]]):.2f}x, "
              f"1 core {med(res[bat1]) / med(res[sep1]):.2f}x")
        c = list(res_cpu)
        print(f"per CPU-second (1 core runs): separate {med(res_cpu[c[0]]):.1f}, batched {med(res_cpu[c[1]]):.1f} "
              f"steps/CPU-s in all: {med(res_cpu[c[1]]) / med(res_cpu[c[0]]):.2f}x")

    if not a.no_memory:
        print("\n## memory: full 1M-transition buffer")
        full = run_one("ours", algo="td3", actor="qmlp", fill_buffer=True, warmup=1000, steps=1000)
        print(f"HalfCheetah-v5 TD3 Q-MLP run with its 1M buffer full: peak RSS {full['peak_rss_mb']:.0f} MB "
              f"(buffer {buffer_bytes(17, 6) / 1e6:.0f} MB)")
        hum = run_one("alloc", obs_dim=348, act_dim=17)
        print(f"Humanoid-v5 (obs 348, act 17) 1M buffer allocated and touched: {hum['bytes'] / 1e9:.2f} GB, "
              f"process peak RSS {hum['peak_rss_mb']:.0f} MB")
        print("| env | obs | act | 1M-transition buffer |\n|---|---|---|---|")
        for env, (o, ac) in PAPER_ENV_DIMS.items():
            print(f"| {env} | {o} | {ac} | {buffer_bytes(o, ac) / 1e9:.2f} GB |")
    load = os.getloadavg()
    print(f"\n# load average at end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

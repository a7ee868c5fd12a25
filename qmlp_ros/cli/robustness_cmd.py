"""`qmlp robustness RUN_DIRS...`: the best checkpoint of each seed under the paper's action noise
(0.05..0.25) and observation noise (0.01..0.05); Tables III and IV (each actor's gain over the
MLP per noise level, averaged over environments) and a plot of return against noise level.

With --via-ros every cell (policy x perturbation kind x level) runs through the closed ROS
loop instead (`qmlp sim`, lockstep, recorded; one bag per cell), over the paper's noise
levels and the loop's latency, drop and dynamics levels, and the tables come from the bags
(qmlp_ros/robustness_ros.py). --kinds and --levels make a small sweep. --via-ros also takes
policy files (e.g. policies/shipped/*.safetensors), each named by its file's stem.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .common import print_json
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("robustness", help="Tables III and IV: best checkpoints under action/observation noise",
                       description=__doc__)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                   help="run directories, or folders holding them (--via-ros: policy files too)")
    p.add_argument("--episodes", type=int, default=10, help="deterministic episodes per noise level (default 10)")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded SEED + i, for every policy (default 0)")
    p.add_argument("--jobs", type=int, default=1, help="evaluations in parallel processes (default 1)")
    p.add_argument("--out", metavar="DIR", help="write robustness.md, robustness.json and the plots here")
    p.add_argument("--json", action="store_true", help="print every evaluation and the gain tables as JSON")
    g = p.add_argument_group("through the ROS loop")
    g.add_argument("--via-ros", action="store_true", help="run every cell in the closed ROS loop, one bag per cell")
    g.add_argument("--kinds", default=None, metavar="K,K",
                   help="--via-ros: perturbation kinds, from action,obs,obs_latency,action_latency,drop,dynamics "
                        "(default all)")
    g.add_argument("--levels", type=int, default=None, metavar="N",
                   help="--via-ros: only the first N levels of each kind (default all)")
    g.add_argument("--max-episode-steps", type=int, default=0, help="--via-ros: time limit per episode (0: env's)")
    g.add_argument("--bags", metavar="DIR", help="--via-ros: where the bags go (default OUT/ or bags/robustness-<time>/)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from policies.policy_file import PolicyFileError
    from sim_bridge.envs import EnvError
    from training import robustness as rb
    from training.runs import RunDirError, find_runs

    if args.episodes < 1 or args.jobs < 1:
        raise CLIError(f"--episodes and --jobs must be >= 1, got {args.episodes} and {args.jobs}")
    if args.via_ros:
        return run_via_ros(args)
    if args.kinds or args.levels or args.max_episode_steps or args.bags:
        raise CLIError("--kinds, --levels, --max-episode-steps and --bags need --via-ros")

    def progress(done: int, total: int) -> None:
        if sys.stderr.isatty():
            print(f"\r{done}/{total} evaluations", end="" if done < total else "\n", file=sys.stderr, flush=True)

    try:
        evals = rb.measure(find_runs(args.run_dirs), args.episodes, args.seed, args.jobs, progress)
    except (RunDirError, PolicyFileError, EnvError) as e:
        raise CLIError(str(e)) from None
    md = rb.to_markdown(evals, args.episodes)
    if args.out:
        out = Path(args.out)
        plots = rb.plot(evals, out)
        (out / "robustness.md").write_text(md + "\n" + "\n".join(f"![{p.stem}]({p.name})" for p in plots) + "\n")
        (out / "robustness.json").write_text(json.dumps(rb.to_json(evals), indent=2))
    if args.json:
        print_json(rb.to_json(evals))
    else:
        print(md)
        if args.out:
            print(f"wrote robustness.md, robustness.json and the plots in {args.out}")
    return 0


def run_via_ros(args: argparse.Namespace) -> int:
    import datetime as dt

    from policies.policy_file import PolicyFileError
    from qmlp_ros import robustness_ros as rr
    from sim_bridge.envs import EnvError
    from training.runs import RunDirError

    if args.jobs != 1:
        raise CLIError("--via-ros runs one loop at a time (it needs the cores): leave --jobs at 1")
    if args.levels is not None and args.levels < 1:
        raise CLIError(f"--levels must be >= 1, got {args.levels}")
    if args.max_episode_steps < 0:
        raise CLIError(f"--max-episode-steps must be >= 0, got {args.max_episode_steps}")
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip()) if args.kinds else rr.KINDS
    try:
        rr.levels_for(kinds)
    except ValueError as e:
        raise CLIError(str(e)) from None
    root = Path(args.bags or args.out or f"bags/robustness-{dt.datetime.now():%Y%m%d-%H%M%S}")
    if (root / "bags").exists() and any((root / "bags").iterdir()):
        raise CLIError(f"{root / 'bags'} exists and is not empty; choose another --bags or --out")

    def progress(done: int, total: int, cell) -> None:
        if done < total:
            print(f"[{done + 1}/{total}] {cell.run_name}: {cell.name}", file=sys.stderr, flush=True)

    try:
        results = rr.measure_via_ros(rr.sources(args.run_dirs), root, kinds, args.levels, args.episodes, args.seed,
                                     args.max_episode_steps, progress)
    except (RunDirError, PolicyFileError, EnvError, rr.CellFailed) as e:
        raise CLIError(str(e)) from None
    md = rr.to_markdown(results, kinds, args.episodes)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "robustness.md").write_text(md)
        (out / "robustness.json").write_text(json.dumps(rr.to_json(results, kinds), indent=2))
    if args.json:
        print_json(rr.to_json(results, kinds))
    else:
        print(md)
        print(f"bags in {root / 'bags'}" + (f"; wrote robustness.md and robustness.json in {args.out}"
                                             if args.out else ""))
    return 0

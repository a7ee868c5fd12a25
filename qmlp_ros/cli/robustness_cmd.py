"""`qmlp robustness RUN_DIRS...`: the best checkpoint of each seed under the paper's action noise
(0.05..0.25) and observation noise (0.01..0.05); Tables III and IV (each actor's gain over the
MLP per noise level, averaged over environments) and a plot of return against noise level.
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
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories, or folders holding them")
    p.add_argument("--episodes", type=int, default=10, help="deterministic episodes per noise level (default 10)")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded SEED + i, for every policy (default 0)")
    p.add_argument("--jobs", type=int, default=1, help="evaluations in parallel processes (default 1)")
    p.add_argument("--out", metavar="DIR", help="write robustness.md, robustness.json and the plots here")
    p.add_argument("--json", action="store_true", help="print every evaluation and the gain tables as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from policies.policy_file import PolicyFileError
    from sim_bridge.envs import EnvError
    from training import robustness as rb
    from training.runs import RunDirError, find_runs

    if args.episodes < 1 or args.jobs < 1:
        raise CLIError(f"--episodes and --jobs must be >= 1, got {args.episodes} and {args.jobs}")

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

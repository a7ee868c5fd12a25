"""`qmlp train`: TD3 or SAC with any actor of the family, the paper's protocol by default."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from .dataclass_args import DefaultsHelpFormatter, add_dataclass_args, dataclass_from_args
from .errors import CLIError


def register(sub) -> None:
    from policies.presets import PRESETS
    from training.config import TrainConfig

    p = sub.add_parser("train", help="train an actor with TD3 or SAC", description=__doc__,
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--out", help="run directory (default runs/<env>-<algo>-<actor>-s<seed>); with --seeds, "
                   "the parent of the seeds' run directories (default runs), or a pattern with {seed}")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint "
                   "(its config.json is used; --steps may raise the budget); with --seeds, DIR is what --out was")
    p.add_argument("--seeds", metavar="LIST", help="train these seeds together in one process with stacked "
                   "networks, e.g. 0-4 or 0,2,7 (each seed's run directory as if run alone; replaces --seed)")
    p.add_argument("--preset", choices=tuple(PRESETS), help="fill --hidden/--kappa/--init: paper, the "
                   "paper's Table V; ablation, its ablation study (n_h 64, kappa 1.0 for every env; MLP 256)")
    add_dataclass_args(p, TrainConfig)
    p.set_defaults(func=run)


def resolve_config(args: argparse.Namespace):
    from training.config import TrainConfig, preset_settings

    base = {}
    if args.preset:
        try:
            base = preset_settings(args.preset, args.env or TrainConfig.env, args.algo or TrainConfig.algo,
                                   args.actor or TrainConfig.actor)
        except ValueError as e:
            raise CLIError(str(e)) from None
    try:
        return dataclass_from_args(TrainConfig, args, **base).resolved().check()
    except (TypeError, ValueError) as e:
        raise CLIError(str(e)) from None


def run_seeds(args: argparse.Namespace) -> int:
    from sim_bridge.envs import EnvError
    from training.config import TrainConfig
    from training.trainer import done_line, parse_seeds, seed_dirs, train_seeds

    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if args.resume:
        cfg_files = [d / "config.json" for d in seed_dirs(args.resume, seeds, TrainConfig())]
        # the default layout names the dirs by env/algo/actor: find them from what is on disk
        if not cfg_files[0].is_file() and "{seed}" not in args.resume:
            found = sorted(Path(args.resume).glob(f"*-s{seeds[0]}/config.json"))
            if len(found) != 1:
                raise CLIError(f"{args.resume} holds no single run directory of seed {seeds[0]} "
                               f"(found {len(found)}); give --resume the --out of the batched run")
            base = json.loads(found[0].read_text())
            cfg_files = [d / "config.json" for d in seed_dirs(args.resume, seeds, TrainConfig(**base))]
        missing = [str(f.parent) for f in cfg_files if not f.is_file()]
        if missing:
            raise CLIError(f"not run directories (no config.json): {', '.join(missing)}")
        cfg = TrainConfig(**json.loads(cfg_files[0].read_text()))
        if args.steps:
            cfg = dataclasses.replace(cfg, steps=args.steps)
        run_dirs = [f.parent for f in cfg_files]
    else:
        cfg = resolve_config(args)
        run_dirs = seed_dirs(args.out or "runs", seeds, cfg)
        busy = [str(d) for d in run_dirs if (d / "checkpoint" / "latest.json").exists()]
        if busy:
            raise CLIError(f"{', '.join(busy)} already hold runs; continue with --seeds {args.seeds} "
                           f"--resume {args.out or 'runs'}, or choose another --out")
    try:
        results = train_seeds(cfg, seeds, run_dirs)
    except EnvError as e:
        raise CLIError(str(e)) from None
    except ValueError as e:
        raise CLIError(str(e)) from None
    for r in results:
        print(done_line(r, seed=True))
    return 0


def run(args: argparse.Namespace) -> int:
    from training.config import TrainConfig
    from training.runs import run_dir_name
    from training.trainer import done_line, train

    if args.seeds:
        return run_seeds(args)
    if args.resume:
        run_dir = Path(args.resume)
        cfg_file = run_dir / "config.json"
        if not cfg_file.is_file():
            raise CLIError(f"{run_dir} is not a run directory (no config.json); start one with qmlp train --out DIR")
        cfg = TrainConfig(**json.loads(cfg_file.read_text()))
        if args.steps:
            cfg = dataclasses.replace(cfg, steps=args.steps)
    else:
        cfg = resolve_config(args)
        run_dir = Path(args.out or Path("runs") / run_dir_name(cfg.env, cfg.algo, cfg.actor, cfg.seed))
        if (run_dir / "checkpoint" / "latest.json").exists():
            raise CLIError(f"{run_dir} already holds a run; continue it with --resume {run_dir}, "
                           "or choose another --out")
    from sim_bridge.envs import EnvError

    try:
        result = train(cfg, run_dir)
    except EnvError as e:
        raise CLIError(str(e)) from None
    print(done_line(result))
    return 0

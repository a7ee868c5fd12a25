"""`qmlp train`: TD3 or SAC with any actor of the family, the paper's protocol by default.

Training for the loop you deploy into: the perturbation flags are the bridge's own settings
(sim_bridge.params.BridgeConfig, as `qmlp sim` takes them), applied to the training env by the
same sim_bridge core; the latencies may also be a range LO HI, drawn per episode, and the
dynamics ranges are drawn per episode at reset. `--obs-history K` lets the actor see the last
K observations and K - 1 actions. For example:

    qmlp train --env HalfCheetah-v5 --preset paper --steps 300000 --obs-history 3 \
        --obs-latency-steps 0 2 --action-latency-steps 0 1 --mass-scale 0.8 1.2 --friction-scale 0.8 1.2
"""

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
    add_dataclass_args(p, TrainConfig, skip=("perturbations", "env_kwargs"))
    p.add_argument("--env-kwargs", metavar="JSON", dest="env_kwargs_json", help="the env's options as a JSON object, e.g. "
                   "'{\"include_cfrc_ext_in_observation\": false}' (Ant-v5 as a robot's sensors can feed it): "
                   "gymnasium.make(env, **options); in config.json and on the policy card, from which qmlp eval, "
                   "qmlp sim and the bridge make the same env")
    add_perturbation_args(p.add_argument_group(
        "perturbations of the training env (the bridge's settings, sim_bridge.params; each evaluation also runs "
        "under them)"))
    p.set_defaults(func=run)


def add_perturbation_args(group, skip: tuple[str, ...] = ()) -> None:
    """One flag per sim_bridge.params.TRAIN_PERTURBATIONS field (but `skip`), its help the field's docstring;
    the latencies take one number or a range LO HI. `qmlp train` and `qmlp eval` take them."""
    from qmlp_common.field_docs import field_docs
    from sim_bridge.params import LATENCY_RANGES, TRAIN_PERTURBATIONS, BridgeConfig

    add_dataclass_args(group, BridgeConfig, only=tuple(k for k in TRAIN_PERTURBATIONS if k not in LATENCY_RANGES
                                                       and k not in skip),
                       metavars={k: ("LO", "HI") for k in ("mass_scale", "friction_scale", "gear_scale")})
    docs = field_docs(BridgeConfig)
    for name in LATENCY_RANGES:
        group.add_argument("--" + name.replace("_", "-"), type=int, nargs="+", metavar="K", dest=name, default=None,
                           help=f"{docs[name]}; or LO HI: a range, each episode's latency drawn uniformly in it "
                                "at reset (default: 0)")


def perturbations_of(args: argparse.Namespace) -> dict:
    """The perturbation flags given, by field name (a latency as [k] or [lo, hi])."""
    from sim_bridge.params import LATENCY_RANGES, TRAIN_PERTURBATIONS

    out = {}
    for k in TRAIN_PERTURBATIONS:
        v = getattr(args, k, None)
        if v is None:
            continue
        if k in LATENCY_RANGES and len(v) > 2:
            raise CLIError(f"--{k.replace('_', '-')} takes K or LO HI, got {len(v)} numbers")
        out[k] = v
    return out


def as_flags(text: str) -> str:
    """A message naming TrainConfig or perturbation fields, with the names written as flags."""
    import re

    from sim_bridge.params import TRAIN_PERTURBATIONS

    names = "|".join(sorted(TRAIN_PERTURBATIONS, key=len, reverse=True))
    return re.sub(r"(?<![-\w])(" + names + r")\b", lambda m: "--" + m.group(1).replace("_", "-"), text)


def resolve_config(args: argparse.Namespace):
    from training.config import TrainConfig, preset_settings

    base = {}
    if args.preset:
        try:
            base = preset_settings(args.preset, args.env or TrainConfig.env, args.algo or TrainConfig.algo,
                                   args.actor or TrainConfig.actor)
        except ValueError as e:
            raise CLIError(str(e)) from None
    base["perturbations"] = perturbations_of(args)
    from sim_bridge.envs import EnvError, parse_env_kwargs

    try:
        base["env_kwargs"] = parse_env_kwargs(args.env_kwargs_json, "--env-kwargs")
    except EnvError as e:
        raise CLIError(str(e)) from None
    try:
        return dataclass_from_args(TrainConfig, args, **base).resolved().check()
    except (TypeError, ValueError) as e:
        raise CLIError(as_flags(str(e))) from None


def batch_run_config(args: argparse.Namespace, seed: int) -> Path:
    """The config.json of the one run of `seed` under args.resume that --env/--algo/--actor (where given) name."""
    found = sorted(Path(args.resume).glob(f"*-s{seed}/config.json"))
    named = {k: getattr(args, k) for k in ("env", "algo", "actor") if getattr(args, k, None)}
    chosen = [f for f in found if all(json.loads(f.read_text()).get(k) == v for k, v in named.items())]
    if len(chosen) == 1:
        return chosen[0]
    which = " ".join(f"--{k} {v}" for k, v in named.items())
    if not chosen:
        raise CLIError(f"{args.resume} holds no run directory of seed {seed}{' for ' + which if which else ''} "
                       f"(found: {', '.join(f.parent.name for f in found) or 'none'}); give --resume the --out "
                       "of the batched run")
    raise CLIError(f"{args.resume} holds {len(chosen)} runs of seed {seed} ({', '.join(f.parent.name for f in chosen)}): "
                   "say which to resume with --env, --algo and --actor")


def step_groups(seeds: list[int], run_dirs: list[Path]) -> list[tuple[list[int], list[Path]]]:
    """The seeds of a batch to resume, grouped by the step of their latest checkpoints (earliest first).

    A batch steps its seeds together, so it resumes only from one common step. A batch checkpoints all
    its seeds at one step, so its seeds differ only where one was resumed alone further, or where the
    checkpoints were written before batch checkpoints (each seed's at its own episode end, on an env whose
    episodes vary in length): those are resumed as one batch per step, one after another, which is what
    each seed would compute resumed alone."""
    from training.checkpoint import checkpoint_step

    groups: dict[int, tuple[list[int], list[Path]]] = {}
    for seed, d in zip(seeds, run_dirs, strict=True):
        step = checkpoint_step(d)
        g = groups.setdefault(-1 if step is None else step, ([], []))
        g[0].append(seed)
        g[1].append(d)
    if len(groups) > 1:
        where = "; ".join(f"seed{'s' * (len(s) > 1)} {', '.join(map(str, s))} at "
                          f"{'no checkpoint' if step < 0 else f'step {step:,}'}" for step, (s, _) in sorted(groups.items()))
        print(f"the seeds' latest checkpoints are at different steps ({where}): resuming one batch per step, "
              "one after another", flush=True)
    return [groups[step] for step in sorted(groups)]


def run_seeds(args: argparse.Namespace) -> int:
    from sim_bridge.envs import EnvError
    from training.config import TrainConfig
    from training.trainer import done_line, parse_seeds, seed_dirs, train_seeds

    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if args.resume:
        if "{seed}" in args.resume:
            cfg_files = [d / "config.json" for d in seed_dirs(args.resume, seeds, TrainConfig())]
        else:  # the default layout names the dirs by env/algo/actor: find them from what is on disk
            base = json.loads(batch_run_config(args, seeds[0]).read_text())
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
        results = []
        for group_seeds, group_dirs in step_groups(seeds, run_dirs) if args.resume else [(seeds, run_dirs)]:
            results += train_seeds(cfg, group_seeds, group_dirs)
    except EnvError as e:
        raise CLIError(str(e)) from None
    except TypeError as e:  # an option the env does not take
        if not cfg.env_kwargs:
            raise
        raise CLIError(f"{cfg.env} does not take --env-kwargs {json.dumps(cfg.env_kwargs)}: {e}") from None
    except ValueError as e:
        raise CLIError(as_flags(str(e))) from None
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
    except TypeError as e:  # an option the env does not take (gymnasium.make passes --env-kwargs on)
        if not cfg.env_kwargs:
            raise
        raise CLIError(f"{cfg.env} does not take --env-kwargs {json.dumps(cfg.env_kwargs)}: {e}") from None
    except ValueError as e:  # perturbations this env cannot take (dynamics on a non-MuJoCo env)
        raise CLIError(as_flags(str(e))) from None
    print(done_line(result))
    return 0

"""`qmlp sweep CONFIG`: train the cross product envs x algos x actors x seeds of a YAML config,
one `qmlp train` run per directory; finished runs are skipped and unfinished ones resumed, so
running the same command again continues a stopped sweep. See configs/paper-full.yaml.
"""
# Each run is trained by training's own entry point with its TrainConfig (training.sweep); the
# `qmlp train` command shown for it (the dry run, the head of its log) is the one that makes the
# same config, built here, where `qmlp train`'s flags are defined.

from __future__ import annotations

import argparse
import os
from typing import TYPE_CHECKING

from .errors import CLIError

if TYPE_CHECKING:
    from training.sweep import Planned, SweepConfig


def register(sub) -> None:
    p = sub.add_parser("sweep", help="train envs x algos x actors x seeds, locally or on Ray", description=__doc__,
                       epilog=config_keys_help())
    p.add_argument("config", metavar="CONFIG", help="YAML sweep config (keys: out, envs, algos, actors, seeds, "
                   "steps, preset, train)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: parallel processes here; ray: Ray tasks (default local)")
    p.add_argument("--address", metavar="ADDR", help="Ray cluster address (e.g. ray://head:10001, auto); "
                   "'local' or none starts a local Ray instance")
    p.add_argument("--jobs", type=int, help="runs at a time (default: one per core; ray: CPUs of a local instance)")
    p.add_argument("--out", metavar="DIR", help="folder of the run directories (default: the config's out)")
    p.add_argument("--dry-run", action="store_true", help="print each run's status and command, run nothing")
    p.set_defaults(func=run)


def config_keys_help() -> str:
    """The YAML keys, from SweepConfig's field docstrings (one definition of what each key means)."""
    import dataclasses

    from qmlp_common.field_docs import field_docs
    from training.sweep import SweepConfig

    docs = field_docs(SweepConfig)
    lines = ["CONFIG keys (YAML):"]
    for f in dataclasses.fields(SweepConfig):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        if isinstance(default, tuple):
            default = list(default)
        lines.append(f"  {f.name:<8} {docs.get(f.name, '')} (default: {default})")
    return "\n".join(lines)


def train_command(cfg: SweepConfig, p: Planned) -> list[str]:
    """The `qmlp` arguments that would (re)start planned run `p` of sweep `cfg` with the same config."""
    if p.status == "resume":
        return ["train", "--resume", str(p.run_dir), "--steps", str(cfg.steps)]
    args = ["train"] + (["--preset", cfg.preset] if cfg.preset else [])
    args += ["--env", p.spec.env, "--algo", p.spec.algo, "--actor", p.spec.actor, "--seed", str(p.spec.seed),
             "--steps", str(cfg.steps), "--out", str(p.run_dir)]
    for k, v in cfg.train.items():
        if v is not None:
            args += [f"--{k.replace('_', '-')}", str(v)]
    return args


def run(args: argparse.Namespace) -> int:
    from training.sweep import SweepConfigError, load_sweep_config, plan, run_local, run_ray

    if args.jobs is not None and args.jobs < 1:
        raise CLIError(f"--jobs must be >= 1, got {args.jobs}")
    if args.address and args.backend != "ray":
        raise CLIError("--address is for --backend ray")
    try:
        cfg = load_sweep_config(args.config)
        planned = plan(cfg, args.out)
    except SweepConfigError as e:
        raise CLIError(str(e)) from None
    todo = [p for p in planned if p.status != "done"]
    counts = {s: sum(p.status == s for p in planned) for s in ("done", "resume", "new")}
    print(f"sweep {args.config}: {len(planned)} runs in {planned[0].run_dir.parent if planned else '-'}: "
          f"{counts['done']} done, {counts['resume']} to resume, {counts['new']} new")
    if args.dry_run:
        for p in planned:
            print(f"  {p.status:>6}  {p.spec.name}" + (f"  qmlp {' '.join(train_command(cfg, p))}"
                                                        if p.status != "done" else ""))
        return 0
    if not todo:
        return 0
    def header(p: Planned) -> str:
        return "qmlp " + " ".join(train_command(cfg, p))

    try:
        if args.backend == "local":
            results = run_local(todo, args.jobs or os.cpu_count() or 1, header=header)
        else:
            results = run_ray(todo, args.address, args.jobs, header=header)
    except SweepConfigError as e:
        raise CLIError(str(e)) from None
    failed = sorted(name for name, rc in results.items() if rc != 0)
    print(f"{len(results) - len(failed)} of {len(results)} runs finished" + (f"; failed: {', '.join(failed)}" if failed
                                                                              else ""))
    return 1 if failed else 0

"""`qmlp sweep CONFIG`: train the cross product envs x algos x actors x seeds of a YAML config,
one `qmlp train` run per directory; finished runs are skipped and unfinished ones resumed, so
running the same command again continues a stopped sweep. See configs/paper-full.yaml.

With --backend ray each run is a Ray task that trains on its worker's own disk and keeps its run
directory in --storage (a path every node sees, or a pyarrow.fs URI such as s3://bucket/prefix;
default: --out), syncing it at every checkpoint; a run whose worker dies is retried and resumes
from the storage. A cluster with token authentication (Ray's default from 2.61) takes the driver's
token from RAY_AUTH_TOKEN, the file RAY_AUTH_TOKEN_PATH names or ~/.ray/auth_token
(`ray get-auth-token` on the head prints it). README: "Running the paper's protocol on a cluster".
"""
# Each run is trained from its TrainConfig by training's own entry point (local: a `python -m training`
# process, training.sweep; ray: a task of training.sweep_ray); the `qmlp train` command shown for it (the dry run, the head of its log) is the one that makes the
# same config, built here, where `qmlp train`'s flags are defined.

from __future__ import annotations

import argparse
import os
from pathlib import Path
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
    p.add_argument("--storage", metavar="URI", help="ray: where the run directories are kept, a path every node "
                   "sees or a pyarrow.fs URI (file://, s3://, gs://, hdfs://); default: --out")
    p.add_argument("--max-retries", type=int, default=3, metavar="N",
                   help="ray: retries of a run whose worker or node dies (each resumes from the storage)")
    p.add_argument("--runtime-env", metavar="JSON|FILE", help="ray: the job's runtime_env, inline JSON or a "
                   "YAML/JSON file (e.g. configs/ray-runtime-env.yaml: working_dir + pip for a cluster without "
                   "qmlp-ros installed); default: none, the workers' installed qmlp-ros")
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
            args += setting_flags(k, v)
    return args


def setting_flags(name: str, value) -> list[str]:
    """`qmlp train`'s flags for one TrainConfig setting as a sweep's `train:` gives it: a bool as
    --x / --no-x, a list as --x A B, env_kwargs as --env-kwargs JSON, perturbations as their own flags."""
    import json

    if name == "perturbations":
        return [f for k, v in value.items() for f in setting_flags(k, v)]
    flag = "--" + name.replace("_", "-")
    if name == "env_kwargs":
        return [flag, json.dumps(value)]
    if isinstance(value, bool):
        return [flag if value else "--no-" + name.replace("_", "-")]
    if isinstance(value, list | tuple):
        return [flag, *map(str, value)]
    return [flag, str(value)]


def load_runtime_env(text: str) -> dict:
    """--runtime-env: inline JSON, or a YAML/JSON file holding a mapping."""
    import json

    import yaml

    if text.lstrip().startswith(("{", "[")):
        try:
            env = json.loads(text)
        except json.JSONDecodeError as e:
            raise CLIError(f"--runtime-env: not valid JSON: {e}") from None
    else:
        try:
            env = yaml.safe_load(Path(text).read_text())
        except OSError as e:
            raise CLIError(f"--runtime-env {text}: {e.strerror or e}; give inline JSON or a YAML/JSON file") from None
        except yaml.YAMLError as e:
            raise CLIError(f"--runtime-env {text}: not valid YAML: {e}") from None
    if not isinstance(env, dict):
        raise CLIError(f"--runtime-env must be a mapping (working_dir, pip, env_vars, ...), got {type(env).__name__}")
    return env


def open_storage(location: str):
    """--storage (or --out) as a training.storage.Storage; a bad URI or missing pyarrow is a CLIError."""
    try:
        from training.storage import Storage
    except ImportError:
        raise CLIError("the ray backend needs Ray and pyarrow: pip install 'qmlp-ros[ray]'") from None
    try:
        return Storage(location)
    except ImportError:
        raise CLIError("the ray backend needs pyarrow: pip install 'qmlp-ros[ray]'") from None
    except (ValueError, OSError) as e:
        raise CLIError(f"--storage expects a path or a pyarrow.fs URI (file://, s3://, gs://, hdfs://), got "
                       f"{location}: {e}") from None


def run(args: argparse.Namespace) -> int:
    from training.sweep import SweepConfigError, load_sweep_config, plan, run_local

    if args.jobs is not None and args.jobs < 1:
        raise CLIError(f"--jobs must be >= 1, got {args.jobs}")
    if args.max_retries < 0:
        raise CLIError(f"--max-retries must be >= 0, got {args.max_retries}")
    if args.backend != "ray":
        for flag, given in (("--address", args.address), ("--storage", args.storage),
                            ("--runtime-env", args.runtime_env)):
            if given:
                raise CLIError(f"{flag} is for --backend ray")
    runtime_env = load_runtime_env(args.runtime_env) if args.runtime_env else None
    try:
        cfg = load_sweep_config(args.config)
        storage = open_storage(args.storage or args.out or cfg.out) if args.backend == "ray" else None
        planned = plan(cfg, args.out, store=storage)
    except SweepConfigError as e:
        raise CLIError(str(e)) from None
    except OSError as e:  # the storage could not be read
        raise CLIError(f"--storage {args.storage or args.out or cfg.out}: {e}") from None
    todo = [p for p in planned if p.status != "done"]
    counts = {s: sum(p.status == s for p in planned) for s in ("done", "resume", "new")}
    where = storage.url() if storage is not None else os.path.dirname(planned[0].run_dir) if planned else "-"
    print(f"sweep {args.config}: {len(planned)} runs in {where}: "
          f"{counts['done']} done, {counts['resume']} to resume, {counts['new']} new", flush=True)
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
            from training.sweep_ray import run_ray

            assert storage is not None
            results = run_ray(todo, storage, address=args.address, jobs=args.jobs, max_retries=args.max_retries,
                              runtime_env=runtime_env, header=header, report=lambda line: print(line, flush=True))
    except SweepConfigError as e:
        raise CLIError(str(e)) from None
    except ConnectionError as e:
        from training.sweep_ray import ClusterAuthError

        if isinstance(e, ClusterAuthError):  # a token refused, or none to be had: its message says what to do
            raise CLIError(str(e)) from None
        raise CLIError(f"cannot reach the Ray cluster at {args.address}: {e}") from None
    failed = sorted(name for name, rc in results.items() if rc != 0)
    print(f"{len(results) - len(failed)} of {len(results)} runs finished" + (f"; failed: {', '.join(failed)}" if failed
                                                                              else ""))
    return 1 if failed else 0

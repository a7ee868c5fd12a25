"""`qmlp sweep CONFIG`: the cross product envs x algos x actors x seeds, one `qmlp train` per run.

Each run gets its own directory `OUT/<env>-<algo>-<actor>-s<seed>` (the layout `qmlp report`
and `qmlp robustness` read) and its log `OUT/<name>.log`. A run whose checkpoint already
reaches the step budget is skipped; one with a checkpoint short of it is resumed
(`qmlp train --resume`); any other starts afresh. So a sweep that was stopped, or a run that
was killed, continues where it left off when the same command runs again.

Backends: `local` runs at most `jobs` processes at a time on this machine (default: one per
core; each run uses one torch thread). `ray` submits the same commands as Ray tasks of one CPU
each, to the cluster at `--address` (or a local Ray instance for `--address local`). On a
cluster, OUT must be a path every node sees (shared storage) and every node needs qmlp-ros
installed; each task runs `python -m qmlp_ros train ...` with the worker's own Python.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from sim_bridge.envs import PAPER_ENVS

SWEPT = ("env", "algo", "actor", "seed", "steps")
"""TrainConfig fields the sweep sets per run; `train:` may not set them"""


class SweepConfigError(ValueError):
    """A sweep config that cannot be run; the message names the bad key or value."""


@dataclass(frozen=True)
class SweepConfig:
    out: str = "runs/sweep"
    """folder holding one run directory per (env, algo, actor, seed); relative to the current directory"""
    envs: tuple[str, ...] = PAPER_ENVS
    """Gymnasium env ids"""
    algos: tuple[str, ...] = ("td3", "sac")
    """td3 and/or sac"""
    actors: tuple[str, ...] = ("mlp", "qmlp")
    """actor kinds: mlp, qmlp, lmlp, lqmlp"""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """one run per seed"""
    steps: int = 1_000_000
    """environment steps per run"""
    preset: str | None = "paper"
    """'paper': every run is `qmlp train --preset paper` (Table V actor settings); 'ablation': `--preset ablation` (the paper's ablation study: n_h 64, kappa 1.0); null: no preset"""
    train: dict = field(default_factory=dict)
    """further `qmlp train` settings for every run, TrainConfig field -> value (e.g. eval_episodes: 10)"""


class RunSpec(NamedTuple):
    env: str
    algo: str
    actor: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.env}-{self.algo}-{self.actor}-s{self.seed}"


class Planned(NamedTuple):
    spec: RunSpec
    run_dir: Path
    status: str
    """'done' (skipped), 'resume' (has a checkpoint short of the budget) or 'new'"""
    args: list[str]
    """arguments after `qmlp` (empty for 'done')"""


# --- the config -----------------------------------------------------------------------------
def load_sweep_config(path: str | Path) -> SweepConfig:
    """Read a YAML sweep config; every problem raises SweepConfigError naming the key."""
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SweepConfigError(f"{path}: no such file; see configs/paper-full.yaml for an example") from None
    except yaml.YAMLError as e:
        raise SweepConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(raw, dict):
        raise SweepConfigError(f"{path}: expected a mapping of keys (out, envs, algos, ...), got {type(raw).__name__}")
    return sweep_config_from_dict(raw, str(path))


def sweep_config_from_dict(raw: dict, where: str = "sweep config") -> SweepConfig:
    known = {f.name for f in dataclasses.fields(SweepConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise SweepConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; expected some of {', '.join(sorted(known))}")
    kw = dict(raw)
    for key in ("envs", "algos", "actors", "seeds"):
        if key in kw:
            v = kw[key]
            v = [v] if isinstance(v, str | int) else v
            if not isinstance(v, list) or not v:
                raise SweepConfigError(f"{where}: {key} must be a non-empty list, got {raw[key]!r}")
            kw[key] = tuple(v)
    cfg = SweepConfig(**kw)
    check_sweep_config(cfg, where)
    return cfg


def check_sweep_config(cfg: SweepConfig, where: str = "sweep config") -> None:
    from policies.arch import ACTOR_KINDS, ALGOS
    from policies.presets import PRESETS
    from training.config import TrainConfig

    for a in cfg.algos:
        if a not in ALGOS:
            raise SweepConfigError(f"{where}: algos has {a!r}; expected td3 or sac")
    for a in cfg.actors:
        if a not in ACTOR_KINDS:
            raise SweepConfigError(f"{where}: actors has {a!r}; expected some of {', '.join(ACTOR_KINDS)}")
    if not all(isinstance(s, int) and s >= 0 for s in cfg.seeds):
        raise SweepConfigError(f"{where}: seeds must be integers >= 0, got {list(cfg.seeds)}")
    if len(set(cfg.seeds)) != len(cfg.seeds):
        raise SweepConfigError(f"{where}: seeds repeat: {list(cfg.seeds)}")
    if not isinstance(cfg.steps, int) or cfg.steps < 1:
        raise SweepConfigError(f"{where}: steps must be an integer >= 1, got {cfg.steps!r}")
    if cfg.preset not in (None, *PRESETS):
        raise SweepConfigError(f"{where}: preset must be {' or '.join(map(repr, PRESETS))} or null, got {cfg.preset!r}")
    if not isinstance(cfg.train, dict):
        raise SweepConfigError(f"{where}: train must be a mapping of qmlp train settings, got {cfg.train!r}")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    for k in cfg.train:
        if k in SWEPT:
            raise SweepConfigError(f"{where}: train.{k} is set by the sweep itself; use the top-level key")
        if k not in fields:
            raise SweepConfigError(f"{where}: train.{k} is not a qmlp train setting; expected one of "
                                   f"{', '.join(sorted(fields - set(SWEPT)))}")
    if cfg.preset == "paper":
        from policies.presets import paper_preset

        for env in cfg.envs:
            try:
                paper_preset(env, cfg.algos[0], "qmlp")
            except ValueError as e:
                raise SweepConfigError(f"{where}: {e}; set preset: null to sweep other envs") from None
    for spec in run_specs(cfg):  # every run's TrainConfig must be valid before anything starts
        try:
            TrainConfig(**{**cfg.train, "env": spec.env, "algo": spec.algo, "actor": spec.actor, "seed": spec.seed,
                           "steps": cfg.steps}).resolved().check()
        except (TypeError, ValueError) as e:
            raise SweepConfigError(f"{where}: run {spec.name}: {e}") from None


# --- the plan -------------------------------------------------------------------------------
def run_specs(cfg: SweepConfig) -> list[RunSpec]:
    """The cross product, in the order env, algo, actor, seed."""
    return [RunSpec(e, a, k, s) for e in cfg.envs for a in cfg.algos for k in cfg.actors for s in cfg.seeds]


def run_status(run_dir: Path, steps: int) -> str:
    """'done' if the run's last checkpoint reaches `steps`, 'resume' if it has one short of it, else 'new'."""
    ptr = run_dir / "checkpoint" / "latest.json"
    if not ptr.is_file():
        return "new"
    return "done" if int(json.loads(ptr.read_text())["step"]) >= steps else "resume"


def train_args(cfg: SweepConfig, spec: RunSpec, run_dir: Path, status: str) -> list[str]:
    """The `qmlp` arguments that (re)start one run."""
    if status == "resume":
        return ["train", "--resume", str(run_dir), "--steps", str(cfg.steps)]
    args = ["train"] + (["--preset", cfg.preset] if cfg.preset else [])
    args += ["--env", spec.env, "--algo", spec.algo, "--actor", spec.actor, "--seed", str(spec.seed),
             "--steps", str(cfg.steps), "--out", str(run_dir)]
    for k, v in cfg.train.items():
        if v is not None:
            args += [f"--{k.replace('_', '-')}", str(v)]
    return args


def plan(cfg: SweepConfig, out: str | Path | None = None) -> list[Planned]:
    """Each run of the sweep with its status; a run directory of another run is an error."""
    root = Path(out or cfg.out).resolve()
    planned = []
    for spec in run_specs(cfg):
        run_dir = root / spec.name
        cfg_file = run_dir / "config.json"
        if cfg_file.is_file():
            have = json.loads(cfg_file.read_text())
            want = spec._asdict()
            if any(have.get(k) != v for k, v in want.items()):
                got = {k: have.get(k) for k in want}
                raise SweepConfigError(f"{run_dir} holds a run of {got}, not {want}; move it away or choose another out")
        status = run_status(run_dir, cfg.steps)
        planned.append(Planned(spec, run_dir, status, [] if status == "done" else train_args(cfg, spec, run_dir, status)))
    return planned


# --- running --------------------------------------------------------------------------------
def child_env() -> dict[str, str]:
    """The environment of a run's process: one thread per run (runs are the parallelism)."""
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def start_run(args: list[str], log_path: str) -> tuple[subprocess.Popen, object]:
    """Start `python -m qmlp_ros ARGS` with this Python, output appended to log_path: (process, open log)."""
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "ab")  # noqa: SIM115 (the caller closes it when the process ends)
    log.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} qmlp {' '.join(args)}\n".encode())
    log.flush()
    proc = subprocess.Popen([sys.executable, "-m", "qmlp_ros", *args], stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, env=child_env())
    return proc, log


def run_one(args: list[str], log_path: str) -> int:
    """One run to its end (a Ray task's body); its exit status."""
    proc, log = start_run(args, log_path)
    try:
        return proc.wait()
    finally:
        log.close()


def log_path(p: Planned) -> str:
    return str(p.run_dir.parent / f"{p.spec.name}.log")


def run_local(todo: list[Planned], jobs: int, report=print) -> dict[str, int]:
    """At most `jobs` runs at a time as child processes; run name -> exit status."""
    pending = list(todo)
    running: dict[subprocess.Popen, Planned] = {}
    results: dict[str, int] = {}
    logs = {}
    try:
        while pending or running:
            while pending and len(running) < jobs:
                p = pending.pop(0)
                proc, logs[p.spec.name] = start_run(p.args, log_path(p))
                running[proc] = p
                report(f"started {p.spec.name} ({p.status}, pid {proc.pid})")
            time.sleep(0.2)
            for proc in [q for q in running if q.poll() is not None]:
                p = running.pop(proc)
                logs.pop(p.spec.name).close()
                results[p.spec.name] = proc.returncode
                report(f"{'finished' if proc.returncode == 0 else 'FAILED'} {p.spec.name} (exit {proc.returncode}); "
                       f"log {log_path(p)}")
    finally:
        for proc in running:  # interrupted: stop our own children (by PID); they resume next time
            proc.terminate()
        for proc in running:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        for log in logs.values():
            log.close()
    return results


def run_ray(todo: list[Planned], address: str | None, jobs: int | None, report=print) -> dict[str, int]:
    """The same runs as Ray tasks of one CPU each; address 'local' starts a local Ray instance."""
    try:
        import ray
    except ImportError:
        raise SweepConfigError("the ray backend needs Ray: pip install 'qmlp-ros[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address in (None, "local"):
            ray.init(num_cpus=jobs or os.cpu_count(), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_one)
        refs = {task.remote(p.args, log_path(p)): p for p in todo}
        for p in todo:
            report(f"submitted {p.spec.name} ({p.status})")
        results: dict[str, int] = {}
        remaining = list(refs)
        while remaining:
            done, remaining = ray.wait(remaining, num_returns=1)
            p = refs[done[0]]
            rc = int(ray.get(done[0]))
            results[p.spec.name] = rc
            report(f"{'finished' if rc == 0 else 'FAILED'} {p.spec.name} (exit {rc}); log {log_path(p)}")
        return results
    finally:
        if started_here:
            ray.shutdown()

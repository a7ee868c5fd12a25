"""`qmlp sweep CONFIG`: the cross product envs x algos x actors x seeds, one training process per run.

Each run gets its own directory `OUT/<env>-<algo>-<actor>-s<seed>` (the layout `qmlp report`
and `qmlp robustness` read) and its log `OUT/<name>.log`. A run whose checkpoint already
reaches the step budget is skipped; one with a checkpoint short of it is resumed (its own
config.json, the sweep's step budget); any other starts afresh. So a sweep that was stopped,
or a run that was killed, continues where it left off when the same command runs again.

Each run's TrainConfig is made here, as `qmlp train` would make it from the same settings
(preset first, then the `train:` settings, then env, algo, actor, seed and steps), and handed
to training's own entry point, `python -m training CONFIG.json --out RUN_DIR` (training.__main__),
in a process of its own.

Backends: `local` runs at most `jobs` processes at a time on this machine (default: one per
core; each run uses one torch thread). `ray` (training.sweep_ray) submits the same runs as
Ray tasks of one CPU each, to the cluster at `--address` (or a local Ray instance for
`--address local`); each run trains on its worker's own disk and keeps its run directory in a
storage (a path or a pyarrow.fs URI, training.storage), which `plan` reads as it reads OUT here.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol

from sim_bridge.envs import PAPER_ENVS

from .config import TrainConfig, preset_settings, typed_settings
from .runs import run_dir_name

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
        return run_dir_name(self.env, self.algo, self.actor, self.seed)


class RunStore(Protocol):
    """Where a sweep's run directories are: `LocalRuns` (a folder here) or a training.storage.Storage."""

    def read_text(self, rel: str) -> str | None:
        """The text of file `rel` ('/'-separated, relative to the folder), None if there is none."""
        ...

    def url(self, rel: str = "") -> str:
        """Where `rel` is, as a user would name it."""
        ...


class LocalRuns:
    """A folder of run directories on this machine (the local backend's OUT)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()

    def read_text(self, rel: str) -> str | None:
        path = self.root / rel
        return path.read_text() if path.is_file() else None

    def url(self, rel: str = "") -> str:
        return str(self.root / rel) if rel else str(self.root)


class Planned(NamedTuple):
    spec: RunSpec
    run_dir: str
    """the run directory: a path here (local backend, a local storage) or a storage URI"""
    status: str
    """'done' (skipped), 'resume' (has a checkpoint short of the budget) or 'new'"""
    config: TrainConfig | None
    """what the run trains with: for 'new' run_config's, for 'resume' its config.json with the sweep's
    steps (as `qmlp train --resume DIR --steps N` takes it); None for 'done'"""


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
            run_config(cfg, spec)
        except (TypeError, ValueError) as e:
            raise SweepConfigError(f"{where}: run {spec.name}: {e}") from None


# --- the plan -------------------------------------------------------------------------------
def run_specs(cfg: SweepConfig) -> list[RunSpec]:
    """The cross product, in the order env, algo, actor, seed."""
    return [RunSpec(e, a, k, s) for e in cfg.envs for a in cfg.algos for k in cfg.actors for s in cfg.seeds]


def run_status(store: RunStore, name: str, steps: int) -> str:
    """'done' if run `name`'s last checkpoint reaches `steps`, 'resume' if it has one short of it, else 'new'."""
    ptr = store.read_text(f"{name}/checkpoint/latest.json")
    if ptr is None:
        return "new"
    return "done" if int(json.loads(ptr)["step"]) >= steps else "resume"


def run_config(cfg: SweepConfig, spec: RunSpec) -> TrainConfig:
    """A new run's TrainConfig: the preset's actor settings, then `train:` (each value the type of its
    field, as `qmlp train` parses its flag), then the run's env, algo, actor, seed and steps; resolved
    and checked (ValueError names the bad value)."""
    given = {k: v for k, v in typed_settings(cfg.train).items() if v is not None}
    values = {**preset_settings(cfg.preset, spec.env, spec.algo, spec.actor), **given, **spec._asdict(),
              "steps": cfg.steps}
    return TrainConfig(**values).resolved().check()


def resume_config(config_json: str, steps: int) -> TrainConfig:
    """A run's own config.json (its text) with a new step budget: what it resumes with."""
    return dataclasses.replace(TrainConfig(**json.loads(config_json)), steps=steps)


def plan(cfg: SweepConfig, out: str | Path | None = None, store: RunStore | None = None) -> list[Planned]:
    """Each run of the sweep with its status, from the run directories in `store` (default: the folder
    `out`, else the config's out); a run directory of another run is an error."""
    store = store if store is not None else LocalRuns(out or cfg.out)
    planned = []
    for spec in run_specs(cfg):
        run_dir = store.url(spec.name)
        config_json = store.read_text(f"{spec.name}/config.json")
        if config_json is not None:
            have = json.loads(config_json)
            want = spec._asdict()
            if any(have.get(k) != v for k, v in want.items()):
                got = {k: have.get(k) for k in want}
                raise SweepConfigError(f"{run_dir} holds a run of {got}, not {want}; move it away or choose another out")
        status = run_status(store, spec.name, cfg.steps)
        config: TrainConfig | None = None
        if status == "resume":
            assert config_json is not None, f"{run_dir} has a checkpoint but no config.json"
            config = resume_config(config_json, cfg.steps)
        elif status == "new":
            config = run_config(cfg, spec)
        planned.append(Planned(spec, run_dir, status, config))
    return planned


# --- running --------------------------------------------------------------------------------
def child_env() -> dict[str, str]:
    """The environment of a run's process: one thread per run (runs are the parallelism)."""
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


class RunProcess:
    """One run's training process (`python -m training CONFIG --out RUN_DIR`), its log and its config file.

    The config is written to a temp file of this machine for the child to read; `close()` (once the
    process has ended) closes the log and removes the file.
    """

    def __init__(self, config: TrainConfig, run_dir: Path, log_path: str, header: str) -> None:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        self.log = open(log_path, "ab")  # noqa: SIM115 (closed by close())
        self.log.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {header}\n".encode())
        self.log.flush()
        fd, self.config_file = tempfile.mkstemp(prefix="qmlp-train-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(dataclasses.asdict(config), f, indent=2)
        self.proc = subprocess.Popen([sys.executable, "-m", "training", self.config_file, "--out", str(run_dir)],
                                     stdout=self.log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=child_env())

    def close(self) -> None:
        self.log.close()
        Path(self.config_file).unlink(missing_ok=True)


def log_path(p: Planned) -> str:
    """A local run's log, beside its run directory."""
    return str(Path(p.run_dir).parent / f"{p.spec.name}.log")


def describe(p: Planned) -> str:
    """A run's line at the head of its log section (the CLI passes its own: the equivalent `qmlp train`)."""
    return f"train {p.spec.name} ({p.status}) to {p.config.steps if p.config else '-'} steps"


def run_local(todo: list[Planned], jobs: int, report=print,
              header: Callable[[Planned], str] = describe) -> dict[str, int]:
    """At most `jobs` runs at a time as child processes; run name -> exit status."""
    pending = list(todo)
    running: dict[RunProcess, Planned] = {}
    results: dict[str, int] = {}
    try:
        while pending or running:
            while pending and len(running) < jobs:
                p = pending.pop(0)
                assert p.config is not None, f"{p.spec.name} is done; nothing to run"
                run = RunProcess(p.config, Path(p.run_dir), log_path(p), header(p))
                running[run] = p
                report(f"started {p.spec.name} ({p.status}, pid {run.proc.pid})")
            time.sleep(0.2)
            for run in [r for r in running if r.proc.poll() is not None]:
                p = running.pop(run)
                run.close()
                rc = run.proc.returncode
                results[p.spec.name] = rc
                report(f"{'finished' if rc == 0 else 'FAILED'} {p.spec.name} (exit {rc}); log {log_path(p)}")
    finally:
        for run in running:  # interrupted: stop our own children (by PID); they resume next time
            run.proc.terminate()
        for run in running:
            try:
                run.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                run.proc.kill()
            run.close()
    return results

"""Reading finished or running training runs from their directories, and grouping them.

A run directory is what `qmlp train` writes (see training.trainer): config.json, progress.csv,
best.safetensors, ... . A directory without config.json that holds run directories (a sweep's
output root) stands for all of them. Its default name is `run_dir_name`'s.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .metrics import Curve

GroupKey = tuple[str, str, str]
"""(env, algo, actor)"""

ACTOR_SETTINGS = ("hidden", "kappa", "n_f", "init")
"""config fields that change an actor of one kind; seeds of one group should agree on them"""


def run_dir_name(env: str, algo: str, actor: str, seed: int) -> str:
    """<env>-<algo>-<actor>-s<seed>: the name of a run's directory wherever one is made or looked for."""
    return f"{env}-{algo}-{actor}-s{seed}"


EVALUATIONS = {"nominal": "eval_mean_return", "perturbed": "perturbed_mean_return"}
"""progress.csv's evaluations: nominal, and under the training perturbations (runs that have them)"""


class RunDirError(ValueError):
    """A directory that is not a usable run; the message names it and says what to do."""


@dataclass(frozen=True)
class Run:
    path: Path
    config: dict
    """the run's config.json (a resolved TrainConfig as a dict)"""

    @property
    def key(self) -> GroupKey:
        return (self.config["env"], self.config["algo"], self.config["actor"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def name(self) -> str:
        """The run's directory name by the convention (run_dir_name), whatever its directory is called."""
        return run_dir_name(*self.key, self.seed)

    def curve(self, evaluation: str = "nominal") -> Curve:
        """The run's evaluation curve from progress.csv (rows so far, for a running run): `nominal` (the
        eval_* columns) or `perturbed` (under the run's training perturbations: perturbed_*)."""
        from .progress import read_progress

        if evaluation not in EVALUATIONS:
            raise ValueError(f"evaluation must be one of {', '.join(EVALUATIONS)}, got {evaluation!r}")
        p = self.path / "progress.csv"
        if not p.is_file():
            raise RunDirError(f"{self.path}: no progress.csv; the run has not evaluated yet")
        rows = read_progress(p)
        if not rows:
            raise RunDirError(f"{p}: no evaluations yet")
        column = EVALUATIONS[evaluation]
        if column not in rows[0]:
            raise RunDirError(f"{p}: no {column} column; the run was trained without perturbations "
                              "(its only evaluation is the nominal one)")
        return Curve(np.array([int(r["step"]) for r in rows]), np.array([r[column] for r in rows]))


def load_run(path: str | Path) -> Run:
    path = Path(path)
    cfg = path / "config.json"
    if not cfg.is_file():
        raise RunDirError(f"{path}: not a run directory (no config.json); pass directories written by qmlp train")
    try:
        config = json.loads(cfg.read_text())
    except json.JSONDecodeError as e:
        raise RunDirError(f"{cfg}: not valid JSON ({e})") from None
    missing = [k for k in ("env", "algo", "actor", "seed") if k not in config]
    if missing:
        raise RunDirError(f"{cfg}: lacks {', '.join(missing)}; was it written by qmlp train?")
    return Run(path, config)


def find_runs(paths: list[str | Path]) -> list[Run]:
    """Runs named by `paths`: run directories, or folders holding run directories (one level down)."""
    runs, seen = [], set()
    for p in map(Path, paths):
        if not p.is_dir():
            raise RunDirError(f"{p}: no such directory")
        if (p / "config.json").is_file():
            dirs = [p]
        else:
            dirs = sorted(d for d in p.iterdir() if (d / "config.json").is_file())
            if not dirs:
                raise RunDirError(f"{p}: neither a run directory (no config.json) nor a folder of run directories")
        for d in dirs:
            r = d.resolve()
            if r not in seen:
                seen.add(r)
                runs.append(load_run(d))
    return runs


def group_runs(runs: list[Run]) -> dict[GroupKey, list[Run]]:
    """Runs by (env, algo, actor), seeds ascending; two runs of one group and seed are an error."""
    groups: dict[GroupKey, list[Run]] = {}
    for r in runs:
        groups.setdefault(r.key, []).append(r)
    for key, rs in groups.items():
        rs.sort(key=lambda r: r.seed)
        for a, b in zip(rs, rs[1:], strict=False):
            if a.seed == b.seed:
                raise RunDirError(f"{a.path} and {b.path} are both {'/'.join(key)} seed {a.seed}; pass one of them")
    return dict(sorted(groups.items()))


def settings_disagreement(runs: list[Run]) -> str | None:
    """A note if the seeds of one group were trained with different actor settings, else None."""
    diff = [k for k in ACTOR_SETTINGS if len({json.dumps(r.config.get(k)) for r in runs}) > 1]
    if not diff:
        return None
    return "seeds differ in " + ", ".join(f"{k} ({sorted({str(r.config.get(k)) for r in runs})})" for k in diff)

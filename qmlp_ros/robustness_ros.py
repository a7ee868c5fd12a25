"""Robustness through the ROS loop: the paper's gain tables computed from bags, one bag per cell.

`qmlp robustness --via-ros RUN_DIRS...` runs each run's best checkpoint (or each policy file
given, e.g. the shipped ones: named by the file's stem) in the closed loop
(`qmlp sim`: bridge + policy node + recorder, lockstep) once per cell, a cell being a
perturbation kind and level; the returns are recomputed from each bag's recorded rewards
(qmlp_ros.bag.analysis) and the tables are training.robustness's own arithmetic
(gain_rows, gain_table), so in-process and loop tables read alike.

| kind           | bridge parameter     | levels (0 = the shared unperturbed cell)   |
|----------------|----------------------|--------------------------------------------|
| action         | action_noise         | the paper's 0.05 .. 0.25 (sim_bridge.noise) |
| obs            | obs_noise            | the paper's 0.01 .. 0.05                   |
| obs_latency    | obs_latency_steps    | 1, 2, 4 env steps                          |
| action_latency | action_latency_steps | 1, 2, 4 env steps                          |
| drop           | drop_prob            | 0.05, 0.1, 0.2                             |
| dynamics       | mass_scale and friction_scale [1 - d, 1 + d] | d = 0.1, 0.2, 0.3 (drawn per episode) |

Episode i of every cell is seeded seed + i (common random numbers, as in-process). Each
run's best.safetensors is copied once at the start, so a training run that writes a new best
meanwhile does not change the policy between cells.

Layout under the output root: `policies/<run>.safetensors` (the snapshots),
`bags/<run>/<kind>-<level>/` (one bag per cell), and with `--out` robustness.md / .json.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sim_bridge.noise import PAPER_ACTION_NOISE, PAPER_OBS_NOISE
from training import robustness as rb
from training.runs import Run, RunDirError

LOOP_LEVELS: dict[str, tuple[float, ...]] = {
    "action": PAPER_ACTION_NOISE,
    "obs": PAPER_OBS_NOISE,
    "obs_latency": (1, 2, 4),
    "action_latency": (1, 2, 4),
    "drop": (0.05, 0.1, 0.2),
    "dynamics": (0.1, 0.2, 0.3),
}
"""kind -> perturbed levels (the unperturbed cell is run once per policy and shared)"""
PARAM = {"action": "action_noise", "obs": "obs_noise", "obs_latency": "obs_latency_steps",
         "action_latency": "action_latency_steps", "drop": "drop_prob"}
"""the one bridge parameter of each kind but dynamics (which sets mass_scale and friction_scale to [1 - d, 1 + d])"""
DYNAMICS_PARAMS = ("mass_scale", "friction_scale")
KINDS = tuple(LOOP_LEVELS)


class CellFailed(RuntimeError):
    """A cell's loop run failed; the message names the cell, the failures and the logs."""


@dataclass(frozen=True)
class Cell:
    run_name: str
    policy: str
    """the snapshot of the run's best.safetensors"""
    env: str
    algo: str
    actor: str
    seed: int
    kind: str
    """a key of LOOP_LEVELS, or 'none' for the unperturbed cell"""
    level: float

    def perturbations(self) -> dict[str, float | int | list[float]]:
        if self.kind == "none":
            return {}
        v = self.level
        if self.kind == "dynamics":
            return {p: [1.0 - v, 1.0 + v] for p in DYNAMICS_PARAMS}
        return {PARAM[self.kind]: int(v) if self.kind.endswith("latency") else float(v)}

    @property
    def name(self) -> str:
        return "none" if self.kind == "none" else f"{self.kind}-{self.level:g}"


@dataclass(frozen=True)
class CellResult:
    cell: Cell
    bag: str
    evaluation: rb.NoiseEval
    """returns from the bag (training.robustness's record of one evaluation)"""
    lengths: list[int]
    watchdog: int
    dropped: int
    latency_p99_ms: float | None
    steps_per_s: float | None


def levels_for(kinds: Iterable[str], n_levels: int | None = None) -> dict[str, tuple[float, ...]]:
    """The levels to run per kind: all, or the first `n_levels` of each. ValueError for an unknown kind."""
    out = {}
    for k in kinds:
        if k not in LOOP_LEVELS:
            raise ValueError(f"unknown perturbation kind {k!r}; choose from {', '.join(KINDS)}")
        out[k] = LOOP_LEVELS[k][:n_levels] if n_levels else LOOP_LEVELS[k]
    return out


@dataclass(frozen=True)
class PolicySource:
    """A policy to measure: a run's best checkpoint, or a policy file (named by its stem)."""

    name: str
    policy: Path
    env: str
    algo: str
    actor: str
    seed: int

    @classmethod
    def of_run(cls, r: Run) -> PolicySource:
        env, algo, actor = r.key
        return cls(r.name, r.path / "best.safetensors", env, algo, actor, r.seed)

    @classmethod
    def of_file(cls, path: str | Path) -> PolicySource:
        """From a policy file's card; PolicyFileError for a bad file."""
        from policies.policy_file import load_policy

        c = load_policy(path).card
        return cls(Path(path).stem, Path(path), c.env_id, c.spec.algo, c.spec.kind, c.seed or 0)


def sources(paths: Iterable[str | Path]) -> list[PolicySource]:
    """Policy files as they are, and the runs found in run directories (or folders of them), in order;
    RunDirError for a path that is neither, or for two sources of one name."""
    from training.runs import find_runs

    out: list[PolicySource] = []
    for p in paths:
        if Path(p).is_file():
            out.append(PolicySource.of_file(p))
        else:
            out += [PolicySource.of_run(r) for r in find_runs([p])]
    names = [s.name for s in out]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise RunDirError(f"two policies are named {', '.join(dup)}; each needs a name of its own (rename a file)")
    return out


def plan(runs: list[Run] | list[PolicySource], levels: dict[str, tuple[float, ...]], root: Path) -> list[Cell]:
    """Snapshot each run's best policy (or policy file) under root/policies/ and list its cells (unperturbed first)."""
    cells = []
    (root / "policies").mkdir(parents=True, exist_ok=True)
    for r in runs:
        src = r if isinstance(r, PolicySource) else PolicySource.of_run(r)
        if not src.policy.is_file():
            raise RunDirError(f"{src.policy.parent}: no best.safetensors (the run has not evaluated yet)")
        name = src.name
        snap = root / "policies" / f"{name}.safetensors"
        shutil.copyfile(src.policy, snap)
        env, algo, actor = src.env, src.algo, src.actor
        cells.append(Cell(name, str(snap), env, algo, actor, src.seed, "none", 0.0))
        cells += [Cell(name, str(snap), env, algo, actor, src.seed, kind, float(v))
                  for kind, vs in levels.items() for v in vs]
    return cells


def run_cell(cell: Cell, root: Path, episodes: int, seed: int, max_episode_steps: int = 0,
             timeout: float = 900.0) -> CellResult:
    """One loop run of one cell, recorded; its returns recomputed from the bag."""
    from .bag.analysis import analyze
    from .launcher import SimConfig, bridge_config, run_sim

    bag = root / "bags" / cell.run_name / cell.name
    bag.parent.mkdir(parents=True, exist_ok=True)
    res = run_sim(SimConfig(env=cell.env, policy=str(Path(cell.policy).resolve()),
                            bridge=bridge_config(episodes=episodes, seed=seed, **cell.perturbations()),
                            bag=str(bag), max_episode_steps=max_episode_steps, timeout=timeout),
                  meta={"purpose": "robustness", "cell": cell.name})
    if not res.ok:
        raise CellFailed(f"{cell.run_name} {cell.name}: " + "; ".join(res.failures))
    a = analyze(bag)
    done = [e for e in a.episodes if e["end"] in ("terminated", "truncated")]
    if len(done) != episodes:
        raise CellFailed(f"{cell.run_name} {cell.name}: the bag holds {len(done)} complete episodes, "
                         f"expected {episodes} ({bag})")
    rets = [float(e["return"]) for e in done]
    ev = rb.NoiseEval(cell.env, cell.algo, cell.actor, cell.seed, cell.kind, cell.level, a.returns["mean"],
                      a.returns["std"], rets)
    return CellResult(cell, str(bag), ev, [int(e["length"]) for e in done], a.steps["watchdog"],
                      a.steps["dropped"], (a.latency_ms or {}).get("p99"), a.loop["steps_per_s"])


def measure_via_ros(runs: list[Run] | list[PolicySource], root: Path, kinds: Iterable[str] = KINDS,
                    n_levels: int | None = None,
                    episodes: int = 10, seed: int = 0, max_episode_steps: int = 0,
                    progress: Callable[[int, int, Cell], None] | None = None) -> list[CellResult]:
    """Every cell of every run, one after another (the loop wants the machine to itself)."""
    cells = plan(runs, levels_for(kinds, n_levels), root)
    out = []
    for i, c in enumerate(cells):
        if progress:
            progress(i, len(cells), c)
        out.append(run_cell(c, root, episodes, seed, max_episode_steps))
    if progress and cells:
        progress(len(cells), len(cells), cells[-1])
    return out


def to_markdown(results: list[CellResult], kinds: Iterable[str], episodes: int) -> str:
    evals = [r.evaluation for r in results]
    md = rb.to_markdown(evals, episodes, kinds=tuple(kinds), title="Robustness through the ROS loop",
                        how=f"Best checkpoint of each seed in the closed loop (bridge + policy node + recorder, "
                            f"lockstep), one bag per cell, {episodes} episodes per cell; returns recomputed "
                            f"from each bag's recorded rewards.")
    kinds = tuple(kinds)
    per_run = ["## Return per policy and cell", "", "Mean +- std over the cell's episodes, one policy per row "
               "(policy files by their name, runs by theirs).", ""]
    cells = [("none", 0.0)] + sorted({(r.cell.kind, r.cell.level) for r in results if r.cell.kind in kinds})
    per_run += ["| policy | " + " | ".join("none" if k == "none" else f"{k} {v:g}" for k, v in cells) + " |",
                "|---|" + "---:|" * len(cells)]
    by = {(r.cell.run_name, r.cell.kind, r.cell.level): r.evaluation for r in results}
    for name in dict.fromkeys(r.cell.run_name for r in results):
        vals = [by.get((name, k, v)) for k, v in cells]
        per_run.append(f"| {name} | " + " | ".join("-" if e is None else f"{e.mean_return:.1f} +- {e.std_return:.1f}"
                                                 for e in vals) + " |")
    health = ["## Loop health per cell", "",
              "| run | cell | mean return | watchdog | dropped | latency p99 (ms) | steps/s | bag |",
              "|---|---|---:|---:|---:|---:|---:|---|"]
    for r in results:
        p99 = "-" if r.latency_p99_ms is None else f"{r.latency_p99_ms:.2f}"
        sps = "-" if r.steps_per_s is None else f"{r.steps_per_s:,.0f}"
        health.append(f"| {r.cell.run_name} | {r.cell.name} | {r.evaluation.mean_return:.1f} | {r.watchdog} | "
                      f"{r.dropped} | {p99} | {sps} | {r.bag} |")
    return md + "\n" + "\n".join(per_run) + "\n\n" + "\n".join(health) + "\n"


def to_json(results: list[CellResult], kinds: Iterable[str]) -> dict[str, Any]:
    d = rb.to_json([r.evaluation for r in results], kinds=tuple(kinds))
    d["cells"] = [asdict(r) for r in results]
    return d

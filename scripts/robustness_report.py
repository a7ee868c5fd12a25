"""Write ROBUSTNESS.md: the nominal and the robust shipped policies through the ROS loop (issue 17).

    .venv/bin/python scripts/robustness_report.py                  # measure through the loop, then write
    .venv/bin/python scripts/robustness_report.py --from-json      # write again from the last measurement
    .venv/bin/python scripts/robustness_report.py --keep           # measure only policies new since the last

Policies: the shipped HalfCheetah-v5 TD3 Q-MLP and MLP, nominal (`...-td3-qmlp`) and trained under
the loop's perturbations (`...-td3-qmlp-robust`, configs/robust-queue.txt), whichever exist: the
rows of a policy not shipped yet say so, and so do the targets and the verdict that need it. A
robust policy that is not shipped but lies in results/robustness/candidates/ (ship_policy.py
--dest; e.g. one below its targets) is measured from there, and its row says so.

The measure is `qmlp robustness --via-ros` (qmlp_ros.robustness_ros: one lockstep `qmlp sim` per
cell, recorded, returns from the bag) over the kinds obs_latency (1, 2, 4 steps), action_latency
(1, 2, 4) and dynamics (mass and friction x U(1 - d, 1 + d) per episode, d = 0.1, 0.2, 0.3), with
episode i of every cell seeded 50_000 + i: seeds no training used (a run's own env is seeded from
its seed and runs on; its evaluations use 10_000 + i and 20_000 + i).

Writes ROBUSTNESS.md, the cells as JSON (results/robustness/ros.json, what --from-json reads) and
one return-against-latency plot per policy (results/plots/robustness-ros-<policy>.png).

Each cell holds /tmp/qmlp-bench.lock shared while it runs (`--lock`): a benchmark that takes it
exclusive (benchmarks/README.md) waits for the cell under way and then has the machine to itself;
the cells are lockstep, so their results do not depend on the load, but a benchmark's would.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from policies.shipped import SHIPPED_DIR  # noqa: E402

ENV = "HalfCheetah-v5"
POLICIES = ("HalfCheetah-v5-td3-qmlp", "HalfCheetah-v5-td3-mlp", "HalfCheetah-v5-td3-qmlp-robust",
            "HalfCheetah-v5-td3-mlp-robust")
KINDS = ("obs_latency", "action_latency", "dynamics")
UNSEEN_SEED = 50_000
"""episode i of every cell is seeded 50_000 + i"""
TARGET_KEEP, TARGET_NOMINAL = 0.80, 5000.0
"""issue 17: at one step of observation latency the robust Q-MLP keeps >= 80 % of its own nominal return,
and its nominal return stays >= 5,000"""
ISSUE_NOMINAL_KEEP = 0.22
"""issue 17's figure for the nominal Q-MLP at one step (1,373 of 6,256, `qmlp sim --episodes 2`)"""
LATENCY_CELLS = (("obs_latency", 1.0), ("obs_latency", 2.0), ("action_latency", 1.0))
"""the cells inside the robust policies' training range: the verdict's latency average"""
LABEL = {"obs_latency": "obs latency", "action_latency": "action latency", "dynamics": "mass, friction ±"}
ACTOR = {"qmlp": "Q-MLP", "mlp": "MLP"}

JSON_OUT = ROOT / "results" / "robustness" / "ros.json"
CANDIDATES = ROOT / "results" / "robustness" / "candidates"
PLOTS = ROOT / "results" / "plots"


def shipped(names=POLICIES, candidates: Path | None = CANDIDATES) -> list[Path]:
    """Each policy's file: shipped, else (with `candidates`) a candidate of that name, else none."""
    out = []
    for n in names:
        for d in (SHIPPED_DIR, candidates):
            if d is not None and (d / f"{n}.safetensors").is_file():
                out.append(d / f"{n}.safetensors")
                break
    return out


# --- measuring ---------------------------------------------------------------------------------
@contextlib.contextmanager
def bench_lock(path: str | None):
    """Hold `path` as a shared flock meanwhile (None: no lock)."""
    if not path:
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def measure(files: list[Path], bags: Path, episodes: int, seed: int, levels: int | None,
            max_episode_steps: int, lock: str | None = None) -> dict:
    """Every cell of every policy through the loop; the JSON form write() reads."""
    from policies.policy_file import load_policy
    from qmlp_ros import robustness_ros as rr

    def progress(done: int, total: int, cell) -> None:
        if done < total:
            print(f"[{done + 1}/{total}] {cell.run_name}: {cell.name}", file=sys.stderr, flush=True)

    cells = rr.plan(rr.sources(files), rr.levels_for(KINDS, levels), bags)
    results, retried = [], set()
    for i, c in enumerate(cells):
        progress(i, len(cells), c)
        with bench_lock(lock):
            try:
                results.append(rr.run_cell(c, bags, episodes, seed, max_episode_steps))
            except rr.CellFailed as e:  # a bag short of an episode (the recorder lost messages): once more.
                # The cell is lockstep and seeded, so a complete second run is the same measurement.
                failed = bags / "bags" / c.run_name / c.name
                failed.rename(failed.with_name(c.name + ".failed"))  # kept beside it, to look into
                print(f"  {e}; running the cell again (that bag kept as {c.name}.failed)", file=sys.stderr, flush=True)
                retried.add((c.run_name, c.name))
                results.append(rr.run_cell(c, bags, episodes, seed, max_episode_steps))
    policies = {}
    for f in files:
        pol = load_policy(f)
        c = pol.card
        policies[f.stem] = {"sha256": pol.sha256, "actor": c.spec.kind, "obs_history": c.obs_history,
                            "shipped": f.parent.resolve() == SHIPPED_DIR.resolve(),
                            "train_perturbations": c.train_perturbations or {}, "train_steps": c.train_steps,
                            "command": _command(f)}
    cells = [{"policy": r.cell.run_name, "kind": r.cell.kind, "level": r.cell.level,
              "mean": r.evaluation.mean_return, "std": r.evaluation.std_return, "returns": r.evaluation.returns,
              "lengths": r.lengths, "watchdog": r.watchdog, "steps_per_s": r.steps_per_s,
              "retried": (r.cell.run_name, r.cell.name) in retried} for r in results]
    return {"env": ENV, "episodes": episodes, "seed": seed, "max_episode_steps": max_episode_steps,
            "kinds": list(KINDS), "policies": policies, "cells": cells}


def _sha256(f: Path) -> str:
    from policies.policy_file import load_policy

    return load_policy(f).sha256


def _command(f: Path) -> str:
    cmd = f.with_suffix(".command")
    return cmd.read_text().strip() if cmd.is_file() else ""


# --- the figures ---------------------------------------------------------------------------------
def table_of(data: dict) -> dict[str, dict[tuple[str, float], tuple[float, float]]]:
    """policy -> (kind, level) -> (mean, std); ('none', 0.0) is the unperturbed cell."""
    out: dict[str, dict[tuple[str, float], tuple[float, float]]] = {}
    for c in data["cells"]:
        out.setdefault(c["policy"], {})[(c["kind"], float(c["level"]))] = (float(c["mean"]), float(c["std"]))
    return out


def keeps(t: dict, cell: tuple[str, float]) -> float | None:
    """The return in `cell` as a fraction of the policy's own unperturbed return."""
    base, got = t.get(("none", 0.0)), t.get(cell)
    return None if base is None or got is None or base[0] <= 0 else got[0] / base[0]


def training_gain(tables: dict, actor: str, cells) -> float | None:
    """How much robust training gains the actor on `cells`: the mean over them of (robust - nominal) return,
    over the nominal policy's unperturbed return (a share of what the nominal policy does without delay)."""
    nom, rob = tables.get(f"{ENV}-td3-{actor}"), tables.get(f"{ENV}-td3-{actor}-robust")
    if not nom or not rob or ("none", 0.0) not in nom:
        return None
    base = abs(nom[("none", 0.0)][0])
    diffs = [rob[c][0] - nom[c][0] for c in cells if c in rob and c in nom]
    return float(np.mean(diffs)) / base if diffs and base > 0 else None


def pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def write(data: dict, out: Path, plots: Path, command: str) -> str:
    """ROBUSTNESS.md's text from the measurement (also written to `out`, with the plots under `plots`)."""
    tables = table_of(data)
    names = list(tables)
    cells = [("none", 0.0)] + sorted({(c["kind"], float(c["level"])) for c in data["cells"] if c["kind"] != "none"},
                                     key=lambda kl: (KINDS.index(kl[0]) if kl[0] in KINDS else 99, kl[1]))
    L = ["# Robustness through the ROS loop: nominal and robust training", "",
         f"<!-- written by scripts/robustness_report.py ({command}); do not edit by hand -->", "",
         f"{ENV} TD3, the shipped policies"
         + (f" (and robust candidates not shipped, from `{CANDIDATES.relative_to(ROOT)}/`)"
            if any(not m.get("shipped", True) for m in data["policies"].values()) else "")
         + " in the closed loop (`qmlp robustness --via-ros`: bridge + policy node + "
         f"recorder, lockstep, one bag per cell, returns from the bags' recorded rewards), {data['episodes']} "
         f"episodes per cell, episode i seeded {data['seed']} + i (seeds no training used)"
         + (f", episodes cut at {data['max_episode_steps']} steps" if data.get("max_episode_steps") else "") + ".",
         "The robust policies were trained in the loop's perturbations (`qmlp train` with the bridge's own "
         "settings: README, *Training for the real loop*); one env step is 50 ms.", ""]
    # --- the table ------------------------------------------------------------------------------
    L += ["## Return per policy and cell", "",
          "Mean return over the cell's episodes (std), and the share of the policy's own unperturbed return.", ""]

    def head(kl: tuple[str, float]) -> str:
        kind, lv = kl
        if kind == "none":
            return "none"
        return f"{LABEL.get(kind, kind)} {lv:g}" + (" step" + ("s" if lv != 1 else "") if "latency" in kind else "")
    L += ["| policy | trained under | " + " | ".join(head(c) for c in cells) + " |",
          "|---|---|" + "---:|" * len(cells)]
    for n in list(POLICIES) + [n for n in names if n not in POLICIES]:
        if n not in tables:
            L.append(f"| {n} | _not shipped yet_ | " + " | ".join("-" for _ in cells) + " |")
            continue
        t, meta = tables[n], data["policies"].get(n, {})
        tp = meta.get("train_perturbations") or {}
        under = "nominal" if not tp else ", ".join(
            f"{k.replace('_steps', '').replace('_scale', '')} {v[0]:g}-{v[1]:g}" if isinstance(v, list) else f"{k} {v:g}"
            for k, v in tp.items()) + f"; history {meta.get('obs_history', 1)}"
        vals = []
        for c in cells:
            if c not in t:
                vals.append("-")
                continue
            m, s = t[c]
            vals.append(f"{m:,.0f} ({s:,.0f})" + ("" if c[0] == "none" else f", {pct(keeps(t, c))}"))
        where = "" if meta.get("shipped", True) else " (candidate, not shipped)"
        L.append(f"| {n}{where} | {under} | " + " | ".join(vals) + " |")
    L.append("")
    # --- the targets -------------------------------------------------------------------------------
    rq, nq = tables.get(f"{ENV}-td3-qmlp-robust"), tables.get(f"{ENV}-td3-qmlp")
    one = ("obs_latency", 1.0)

    def verdict(ok: bool | None) -> str:
        return "pending (the robust Q-MLP is not shipped yet)" if ok is None else ("**met**" if ok else "**not met**")
    k_rob = keeps(rq, one) if rq else None
    nom_rob = rq[("none", 0.0)][0] if rq and ("none", 0.0) in rq else None
    L += ["## Targets (issue 17)", "", "| target | measured | |", "|---|---:|---|",
          f"| robust Q-MLP at 1 step of observation latency keeps >= {TARGET_KEEP:.0%} of its nominal return | "
          f"{pct(k_rob)} | {verdict(None if k_rob is None else k_rob >= TARGET_KEEP)} |",
          f"| robust Q-MLP's nominal return >= {TARGET_NOMINAL:,.0f} | "
          f"{'-' if nom_rob is None else f'{nom_rob:,.0f}'} | "
          f"{verdict(None if nom_rob is None else nom_rob >= TARGET_NOMINAL)} |",
          f"| the nominal Q-MLP at 1 step, for comparison (the issue measured {ISSUE_NOMINAL_KEEP:.0%}) | "
          f"{pct(keeps(nq, one) if nq else None)} | |", ""]
    if rq and not data["policies"].get(f"{ENV}-td3-qmlp-robust", {}).get("shipped", True):
        L += ["The robust Q-MLP measured here is a candidate, not shipped: a policy ships (policies/shipped/, "
              "tests/test_shipped.py's floors) once it meets both targets.", ""]
    # --- the plots ---------------------------------------------------------------------------------
    paths = plot(tables, plots)
    L += ["## Return against latency", "",
          "Per policy: mean return (std over episodes) against observation and action latency in env steps "
          "(0: the unperturbed cell).", ""]
    L += [f"![{p.stem}]({p.relative_to(out.parent) if p.is_relative_to(out.parent) else p})" for p in paths] + [""]
    # --- the verdict -------------------------------------------------------------------------------
    dyn = [c for c in cells if c[0] == "dynamics"]
    gains = {a: (training_gain(tables, a, LATENCY_CELLS), training_gain(tables, a, dyn),
                 training_gain(tables, a, [c for c in cells if c[0] != "none"])) for a in ACTOR}
    L += ["## Verdict: which actor gains more from robust training?", "",
          "Gain of robust training on a set of cells: the mean over them of (robust - nominal) return of the same "
          "actor, as a share of the nominal policy's unperturbed return. Latency cells: those inside the "
          "training range (observation latency 1 and 2, action latency 1); dynamics: d = 0.1 .. 0.3 (0.3 lies "
          "outside it). The paper claims the Q-MLP is the more robust actor under noise; this tests it under "
          "delay.", "",
          "| actor | gain, latency cells | gain, dynamics | gain, every perturbed cell |", "|---|---:|---:|---:|"]
    for a, (lat, dy, allc) in gains.items():
        L.append(f"| {ACTOR[a]} | {pct(lat)} | {pct(dy)} | {pct(allc)} |")
    q, m = gains["qmlp"][0], gains["mlp"][0]
    if q is None or m is None:
        word = "pending: it needs the nominal and the robust policy of both actors"
    else:
        more = "the Q-MLP" if q > m else "the MLP"
        word = (f"**{more} gains more from robust training under delay** ({pct(q)} against {pct(m)} on the "
                "latency cells)")
    L += [f"| **verdict** | {word} | | |", "",
          "Each row is one policy, one training seed: a verdict on one pair, which another seed's pair can "
          "turn (README, *Training for the real loop*, has the seed spread of the robust recipe).", ""]
    # --- how -------------------------------------------------------------------------------------------
    L += ["## How these were made", "", "Training (each policy's `.command` beside it in policies/shipped/):", "",
          "```"] + [f"{meta.get('command') or n + ': no .command'}" for n, meta in data["policies"].items()] + \
         ["```", "", "This file:", "", "```", command, "```", ""]
    text = "\n".join(L)
    out.write_text(text)
    return text


def plot(tables: dict, out_dir: Path) -> list[Path]:
    """One PNG per policy: return against observation and action latency (steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, t in tables.items():
        fig, ax = plt.subplots(figsize=(5.2, 3.4), dpi=120)
        for kind, marker in (("obs_latency", "o"), ("action_latency", "s")):
            pts = sorted([(0.0, t[("none", 0.0)])] if ("none", 0.0) in t else [])
            pts += sorted((lv, v) for (k, lv), v in t.items() if k == kind)
            if len(pts) < 2:
                continue
            x = [p[0] for p in pts]
            ax.errorbar(x, [p[1][0] for p in pts], yerr=[p[1][1] for p in pts], marker=marker, capsize=3,
                        label=LABEL[kind])
        ax.set_xlabel("latency (env steps of 50 ms)")
        ax.set_ylabel("return (mean +- std over episodes)")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        p = out_dir / f"robustness-ros-{name}.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from-json", action="store_true", help="write from the last measurement (--json) instead")
    ap.add_argument("--keep", action="store_true", help="keep the last measurement's cells of every policy whose file "
                    "(sha256) and settings are unchanged; measure the others")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per cell (default 10)")
    ap.add_argument("--seed", type=int, default=UNSEEN_SEED, help=f"episode i is seeded SEED + i (default {UNSEEN_SEED})")
    ap.add_argument("--levels", type=int, default=None, help="only the first N levels of each kind (default all)")
    ap.add_argument("--max-episode-steps", type=int, default=0, help="cut episodes at N steps (default: the env's)")
    ap.add_argument("--bags", default=None, help="where the bags go (default: a temporary directory)")
    ap.add_argument("--out", default=str(ROOT / "ROBUSTNESS.md"), help="the Markdown file (default ROBUSTNESS.md)")
    ap.add_argument("--json", default=str(JSON_OUT), help=f"the measurement (default {JSON_OUT.relative_to(ROOT)})")
    ap.add_argument("--plots", default=str(PLOTS), help=f"the plots' folder (default {PLOTS.relative_to(ROOT)})")
    ap.add_argument("--no-candidates", action="store_true", help="only shipped policies (not those in "
                    f"{CANDIDATES.relative_to(ROOT)})")
    ap.add_argument("--lock", default="/tmp/qmlp-bench.lock",
                    help="hold this file's flock shared during each cell ('' for none; default /tmp/qmlp-bench.lock)")
    a = ap.parse_args(argv)
    js = Path(a.json)
    if a.from_json:
        data = json.loads(js.read_text())
    else:
        files = shipped(candidates=None if a.no_candidates else CANDIDATES)
        if not files:
            sys.exit(f"no shipped {ENV} TD3 policy in {SHIPPED_DIR} ({', '.join(POLICIES)})")
        old = json.loads(js.read_text()) if a.keep and js.is_file() else None
        same = old is not None and (old["episodes"], old["seed"], old.get("max_episode_steps", 0), old.get("levels")) \
            == (a.episodes, a.seed, a.max_episode_steps, a.levels)
        kept = {f.stem for f in files if same and f.stem in old["policies"]
                and old["policies"][f.stem]["sha256"] == _sha256(f)}
        import tempfile

        todo = [f for f in files if f.stem not in kept]
        with tempfile.TemporaryDirectory(prefix="qmlp-robustness-") as tmp:
            data = measure(todo, Path(a.bags or tmp), a.episodes, a.seed, a.levels, a.max_episode_steps,
                           a.lock or None) if todo \
                else {"env": ENV, "episodes": a.episodes, "seed": a.seed, "max_episode_steps": a.max_episode_steps,
                      "kinds": list(KINDS), "policies": {}, "cells": []}
        data["levels"] = a.levels
        if kept:
            print(f"kept the last measurement of {', '.join(sorted(kept))}", file=sys.stderr)
            data["policies"] = {**{n: old["policies"][n] for n in kept}, **data["policies"]}
            data["cells"] = [c for c in old["cells"] if c["policy"] in kept] + data["cells"]
        js.parent.mkdir(parents=True, exist_ok=True)
        js.write_text(json.dumps(data, indent=1) + "\n")
    cmd = (".venv/bin/python scripts/robustness_report.py" + (f" --episodes {data['episodes']}" if data["episodes"] != 10
           else "") + (f" --max-episode-steps {data['max_episode_steps']}" if data.get("max_episode_steps") else ""))
    text = write(data, Path(a.out), Path(a.plots), cmd)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

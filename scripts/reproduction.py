"""Write REPRODUCTION.md from the run results committed under results/runs/.

    .venv/bin/python scripts/reproduction.py [--budget STEPS] [--robustness-episodes N]
    .venv/bin/python scripts/reproduction.py --collect runs/     # first copy finished runs in
    .venv/bin/python scripts/reproduction.py --collect-shipped   # and the shipped policies' runs

`--collect DIR` copies each run's config.json, progress.csv and best.safetensors (no
buffers, no checkpoints) from DIR into results/runs/, so that the tables can be rebuilt
from git alone. `--collect-shipped` does the same for each shipped policy (policies/shipped/):
its config is rebuilt from its .command (the `qmlp train` parser, as the run was started), with
its progress.csv and the shipped file as the run's best actor. The tables are `qmlp report` (Tables I-II) and `qmlp robustness` (III-IV)
over those runs, cut at a common `--budget` (default: the largest step every seed of a
compared pair has reached), with the paper's own figures beside them and a verdict per row.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from training import report, robustness  # noqa: E402
from training.metrics import mean_or_none  # noqa: E402
from training.runs import find_runs, group_runs  # noqa: E402

RESULTS = ROOT / "results" / "runs"
PLOTS = ROOT / "results" / "plots"

# The paper's Tables I and II (v3 envs, 1M steps, 5 seeds): (top Q-MLP, top MLP, steps Q, steps MLP,
# top improvement, steps improvement); "--" where Table II gives no steps (the paper: no difference to see)
PAPER = {
    ("Ant", "td3"): (3847.40, 3317.29, "575k", "970k", "15.98%", "40.72%"),
    ("Ant", "sac"): (4027.65, 3423.88, "845k", "990k", "17.63%", "14.64%"),
    ("BipedalWalker", "td3"): (314.08, 308.48, "740k", "1M", "1.82%", "26.00%"),
    ("BipedalWalker", "sac"): (315.05, 314.46, "895k", "970k", "0.19%", "7.73%"),
    ("HalfCheetah", "td3"): (10295.54, 9247.73, "630k", "995k", "11.33%", "36.68%"),
    ("HalfCheetah", "sac"): (11301.82, 10884.99, "815k", "975k", "3.83%", "16.41%"),
    ("Hopper", "td3"): (3437.87, 3384.06, "720k", "990k", "1.59%", "27.27%"),
    ("Hopper", "sac"): (3525.81, 3470.89, "515k", "795k", "1.58%", "35.22%"),
    ("Humanoid", "td3"): (5414.98, 5242.58, "865k", "975k", "3.29%", "11.28%"),
    ("Humanoid", "sac"): (5494.45, 5508.70, "--", "--", "-0.26%", "~0%"),
    ("Walker2d", "td3"): (4159.95, 3485.84, "565k", "910k", "19.34%", "37.91%"),
    ("Walker2d", "sac"): (4651.67, 4995.56, "--", "--", "-6.88%", "~0%"),
}

# The paper's Tables III and IV: TD3 only, Ant-v3, HalfCheetah-v3 and Humanoid-v3 at 1M steps,
# the Q-MLP gain over the MLP averaged over those envs, at no noise and then each level.
# Levels: robustness.NOISE_LEVELS (no noise, then sim_bridge.noise's paper levels), the same as ours.
PAPER_GAINS = {"action": ("14.8%", "18.3%", "25.0%", "24.1%", "20.2%", "10.9%"),
               "obs": ("14.8%", "13.7%", "16.3%", "18.7%", "17.6%", "15.0%")}


def paper_noise_tables() -> list[str]:
    """The paper's own Tables III and IV, as Markdown lines, to set beside ours."""
    out = ["### The paper's Tables III and IV (for comparison)", "",
           "TD3 only, Ant-v3, HalfCheetah-v3 and Humanoid-v3 at 1M steps (best checkpoint of each seed); the gain over",
           "the MLP averaged over the three envs (our rows above: our envs and algorithms, our budget).", ""]
    for title, kind in (("action noise", "action"), ("observation noise", "obs")):
        levels, gains = robustness.NOISE_LEVELS[kind], PAPER_GAINS[kind]
        out += [f"| paper, {title} | " + " | ".join("no noise" if x == 0 else f"{x:g}" for x in levels) + " |",
                "|---|" + "---:|" * len(levels), "| **mean over 3 envs (TD3)** | " + " | ".join(gains) + " |", ""]
    return out


def noise_in_words(evals) -> list[str]:
    """Per env and algorithm: the Q-MLP gain without noise, and its mean under each kind of noise."""
    gains = {kind: {(r.algo, env): g for r in robustness.gain_rows(evals, kind) if r.actor == "qmlp"
                    for env, g in r.per_env.items()} for kind in ("action", "obs")}
    out = ["### Under noise, in words", "",
           "The paper: the TD3 Q-MLP's 14.8% gain without noise grows to 19.7% (action noise) and",
           "16.3% (observation noise) on average over the levels. Ours (mean of the gains over the noisy levels):", ""]
    for (algo, env), g in sorted(gains["action"].items(), key=lambda kv: (kv[0][1], kv[0][0])):
        a, o = mean_or_none(g[1:]), mean_or_none(gains["obs"].get((algo, env), [])[1:])
        if g[0] is None or a is None or o is None:
            continue
        trend = ("grows" if min(a, o) > g[0] else "shrinks" if max(a, o) < g[0] else "moves both ways")
        out.append(f"- {env} {algo.upper()}: {report.fmt_pct(g[0])} without noise; {report.fmt_pct(a)} under "
                   f"action noise, {report.fmt_pct(o)} under observation noise (the gain {trend} with noise).")
    out += ["", "With 3 seeds these gains carry the seed spread of the returns table above.", ""]
    return out


def finished_at(run: Path) -> tuple[int, int]:
    """(the last evaluated step in progress.csv, the config's steps) of a run directory."""
    steps = int(json.loads((run / "config.json").read_text())["steps"])
    with open(run / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return (int(rows[-1]["step"]) if rows else 0), steps


def collect(src: Path) -> None:
    """Copy the finished runs in `src` into results/runs/; an unfinished one (still training, or stopped
    before its steps) is skipped and named: the tables cut every pair at the steps all its seeds reached."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    for run in sorted(p for p in src.iterdir() if (p / "config.json").is_file()):
        at, steps = finished_at(run) if (run / "progress.csv").is_file() else (0, 1)
        if at < steps:
            print(f"skipped {run.name}: unfinished (step {at:,} of {steps:,})")
            continue
        dest = RESULTS / run.name
        dest.mkdir(exist_ok=True)
        for name in ("config.json", "progress.csv", "best.safetensors"):
            if (run / name).is_file():
                shutil.copyfile(run / name, dest / name)
        print(f"collected {run.name}")


def collect_shipped() -> None:
    """results/runs/<run> for every policies/shipped/*.command, config rebuilt from the command."""
    import dataclasses
    import shlex

    from qmlp_ros.cli.main import build_parser
    from qmlp_ros.cli.train_cmd import resolve_config

    parser = build_parser()
    for cmd_file in sorted((ROOT / "policies" / "shipped").glob("*.command")):
        argv = shlex.split(cmd_file.read_text(), comments=True)[1:]  # drop ./qmlp
        args = parser.parse_args(argv)
        if args.seeds:  # one seed of a seed-batched run: its seed is the shipped card's
            from policies.policy_file import load_policy

            args.seed = load_policy(cmd_file.with_suffix(".safetensors")).card.seed
            args.out = args.out.replace("{seed}", str(args.seed))
        cfg = resolve_config(args)
        dest = RESULTS / Path(args.out).name
        dest.mkdir(parents=True, exist_ok=True)
        (dest / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
        shutil.copyfile(cmd_file.with_suffix(".progress.csv"), dest / "progress.csv")
        shutil.copyfile(cmd_file.with_suffix(".safetensors"), dest / "best.safetensors")
        print(f"collected {dest.name} (shipped {cmd_file.stem})")


def group_budgets(runs) -> dict[tuple[str, str], int]:
    """(env, algo) -> the last step every run of that env and algorithm has reached."""
    out: dict[tuple[str, str], int] = {}
    for r in runs:
        k = (r.config["env"], r.config["algo"])
        out[k] = min(out.get(k, 1 << 62), int(r.curve().steps.max()))
    return out


def truncated_copies(budgets: dict[tuple[str, str], int], tmp: Path) -> list[Path]:
    """Run dirs cut at their (env, algo) budget (progress rows after it dropped), in `tmp`."""
    out = []
    for run in sorted(RESULTS.iterdir()):
        if not (run / "progress.csv").is_file():
            continue
        cfg = json.loads((run / "config.json").read_text())
        budget = budgets[(cfg["env"], cfg["algo"])]
        d = tmp / run.name
        d.mkdir(parents=True)
        shutil.copyfile(run / "config.json", d / "config.json")
        with open(run / "progress.csv") as f, open(d / "progress.csv", "w", newline="") as g:
            rows = list(csv.reader(f))
            w = csv.writer(g)
            w.writerow(rows[0])
            w.writerows(r for r in rows[1:] if int(float(r[0])) <= budget)
        if (run / "best.safetensors").is_file():
            shutil.copyfile(run / "best.safetensors", d / "best.safetensors")
        out.append(d)
    return out


def per_seed_tops(runs) -> dict:
    """(env, algo, actor) -> array of each seed's best evaluation (runs already cut at the budget)."""
    return {key: np.array([float(r.curve().returns.max()) for r in rs]) for key, rs in group_runs(runs).items()}


def verdict(q: np.ndarray, m: np.ndarray, paper_says_q_better: bool = True) -> str:
    diff = q.mean() - m.mean()
    spread = max(q.std(), m.std())
    if len(q) < 3 or len(m) < 3:
        return f"fewer than 3 seeds ({len(q)} vs {len(m)}): no evidence either way"
    if abs(diff) <= spread:
        return f"difference {diff:+.0f} within the seed spread ({spread:.0f}): no evidence either way"
    agrees = (diff > 0) == paper_says_q_better
    return f"difference {diff:+.0f} beyond the seed spread ({spread:.0f}): " + (
        "agrees with the paper" if agrees else "contradicts the paper")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--collect", metavar="DIR", help="copy run results from DIR into results/runs first")
    ap.add_argument("--collect-shipped", action="store_true",
                    help="copy the shipped policies' runs (policies/shipped/) into results/runs first")
    ap.add_argument("--budget", type=int, help="compare at this many env steps (default: per env and algorithm, "
                    "the last step all its runs reached)")
    ap.add_argument("--robustness-episodes", type=int, default=10)
    ap.add_argument("--no-robustness", action="store_true")
    args = ap.parse_args()
    if args.collect:
        collect(Path(args.collect))
    if args.collect_shipped:
        collect_shipped()
    import tempfile

    all_runs = find_runs([RESULTS])
    budgets = group_budgets(all_runs)
    if args.budget:
        budgets = {k: min(v, args.budget) for k, v in budgets.items()}
    with tempfile.TemporaryDirectory() as t:
        runs = find_runs(truncated_copies(budgets, Path(t)))
        rep = report.build_report(runs)
        PLOTS.mkdir(parents=True, exist_ok=True)
        plots = report.plot_curves(rep.curves, PLOTS, k=8)
        tops = per_seed_tops(runs)
        rob_md, noise_words = "", []
        if not args.no_robustness:
            evals = robustness.measure(runs, episodes=args.robustness_episodes)
            rob_md = robustness.to_markdown(evals, args.robustness_episodes).replace("# Noise robustness\n", "")
            rob_md = rob_md.replace("\n## ", "\n### ")
            robustness.plot(evals, PLOTS)
            noise_words = noise_in_words(evals)
    lines = [
        "# Reproduction: the paper's comparisons rerun with this code",
        "",
        "Generated by `scripts/reproduction.py` from the runs in `results/runs/` (each run's",
        "config.json, progress.csv and best actor; the command of every run is its config: `qmlp",
        "train --env E --algo A --actor K --preset paper --seed S --steps N`). Tables I-II are",
        "`qmlp report`, Tables III-IV `qmlp robustness`, over these runs cut at the budget below.",
        "",
        "**Budget per run**: " + ", ".join(f"{e} {a.upper()} {b:,} env steps" for (e, a), b in sorted(budgets.items()))
        + " (the paper: 1M steps, 5 seeds, v3 envs; here v5 envs).",
        "",
        "## Verdicts, row by row",
        "",
        "| env | algo | seeds (Q-MLP / MLP) | our Q-MLP top | our MLP top | ours: improvement | paper (1M): Q-MLP / MLP top, improvement | verdict |",
        "|---|---|---|---:|---:|---:|---|---|",
    ]
    for c in rep.comparisons:
        if c.actor != "qmlp":
            continue
        fam = c.env.split("-v")[0]
        p = PAPER.get((fam, c.algo))
        q, m = tops.get((c.env, c.algo, "qmlp")), tops.get((c.env, c.algo, "mlp"))
        paper = f"{p[0]:,.0f} / {p[1]:,.0f}, {p[4]}" if p else "-"
        lines.append(f"| {c.env} | {c.algo.upper()} | {c.n_seeds} / {c.base_n_seeds} | {c.top:,.0f} | "
                     f"{c.base_top:,.0f} | {report.fmt_pct(c.improvement)} | {paper} | "
                     f"{verdict(q, m, paper_says_q_better=p is None or p[0] > p[1])} |")
    lines += ["", "Top = the mean over seeds of each seed's best evaluation return, the paper's Table I statistic",
              "(its improvement likewise); the paper's figures beside them are its Table I. Checked on the",
              "authors' own published curves (their repository's data/TD3/Hopper-v3 and Walker2d-v3",
              "progress.csv, 5 seeds per actor, converted to run directories): `qmlp report` gives their",
              "Table I exactly (Hopper 3437.87 / 3384.06, +1.59%; Walker2d 4159.95 / 3485.84, +19.34%) and",
              "their Table II (720k / 990k, 27.27%; 565k / 910k, 37.91%).", "",
              "Verdict rule: the difference of the seed means of each seed's best evaluation, against the",
              "larger of the two seed standard deviations; within it is \"no evidence either way\".", "",
              "## Tables I and II (ours)", "", "#" + ("## Table I" + report.to_markdown(rep).split("## Table I", 1)[1])
              .replace("\n## ", "\n### "), ""]
    if rob_md:
        lines += ["## Tables III and IV (ours)", "",
                  "Each seed's `best.safetensors` is its best evaluation over all of its training so far,",
                  "which for a run longer than the budget (e.g. a seed trained to 300k) lies past the",
                  "budget; both actors' seeds are treated alike.", "", rob_md, ""] + paper_noise_tables() + noise_words
    lines += ["## Reproducing each row", "", "| row | at this budget | the paper's full protocol |", "|---|---|---|"]
    for (env, algo) in sorted(budgets):
        cfg = f"configs/repro-{env.split('-v')[0].lower()}-{algo}.yaml"
        here = (f"`./qmlp sweep {cfg}`, then `.venv/bin/python scripts/reproduction.py --collect runs/repro`"
                if (ROOT / cfg).is_file() else
                f"`./qmlp train --env {env} --algo {algo} --actor qmlp --preset paper --seeds 0-2 --steps N "
                f"--out \"runs/{env}-{algo}-qmlp-s{{seed}}\"` (and `--actor mlp`)")
        lines.append(f"| {env} {algo.upper()} | {here} | `./qmlp sweep configs/paper-full.yaml` "
                     f"(its {env} {algo.upper()} runs: 2 actors x 5 seeds x 1M steps) |")
    lines += ["", "Every run's exact settings are its `results/runs/*/config.json`; `./qmlp train --preset paper "
              "--env E --algo A --actor K --seed S --steps N` remakes one run alone. The runs here were",
              "trained as run alone or seed-batched (`qmlp train --seeds 1-2`, `--seeds 0-2`; the shipped",
              "policies' `.command` files say which): a batched seed follows the same distribution as the",
              "seed run alone, not the same numbers (separate torch generators, one process).", ""]
    lines += ["## Status", "", "Runs still training when this was generated continue with `qmlp train --resume`; rerun",
              "`scripts/reproduction.py --collect runs/` to refresh. The full protocol is",
              "`qmlp sweep configs/paper-full.yaml` (120M steps; `--backend ray --address ADDR` on a cluster).", ""]
    lines += ["## Learning curves", ""] + [f"![{p.stem}](results/plots/{p.name})" for p in plots]
    text = "\n".join(lines).replace("](curves-", "](results/plots/curves-") + "\n"
    (ROOT / "REPRODUCTION.md").write_text(text)
    print(f"wrote REPRODUCTION.md (budgets {budgets}, {len(all_runs)} runs)")
    print(json.dumps({f"{k[0]}/{k[1]}/{k[2]}": v.round(1).tolist() for k, v in tops.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`qmlp report`: the paper's Tables I (top return) and II (sample efficiency) and learning curves.

Every actor kind of an (env, algo) is compared with the MLP baseline of the same (env, algo):
Table I on the mean over seeds of each seed's best evaluation (the paper's statistic), Table II
on the seed-mean curves (see training.metrics for every definition and edge case). Each
comparison uses the steps both curves cover: if one ran longer, its later evaluations are
left out of that comparison, so neither architecture gets more budget (a note says so).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .metrics import (
    SeedCurve,
    common_budget,
    mean_of_seed_bests,
    mean_or_none,
    relative_gain,
    sample_efficiency,
    seed_mean_curve,
    smooth,
    top_return,
)
from .runs import GroupKey, Run, group_runs, settings_disagreement

BASELINE = "mlp"
ACTOR_ORDER = ("qmlp", "lqmlp", "lmlp", "mlp")
ACTOR_LABEL = {"mlp": "MLP", "qmlp": "Q-MLP", "lmlp": "L-MLP", "lqmlp": "LQ-MLP"}


@dataclass(frozen=True)
class Comparison:
    """One actor against the MLP baseline on one (env, algo): a row of Tables I and II."""

    env: str
    algo: str
    actor: str
    top: float
    """Table I (the paper's statistic): mean over seeds of each seed's best evaluation"""
    base_top: float
    improvement: float | None
    """Table I: (top - base_top) / |base_top|"""
    curve_top: float
    """max of the seed-mean curve (Table II's target when this actor is the weaker)"""
    curve_top_step: int
    base_curve_top: float
    base_curve_top_step: int
    curve_improvement: float | None
    """(curve_top - base_curve_top) / |base_curve_top|"""
    target: float
    steps: int | None
    base_steps: int | None
    efficiency: float | None
    """Table II: 1 - steps_winner / steps_loser, + when this actor is faster"""
    budget: int
    """the last step both curves cover (the comparison's budget)"""
    n_seeds: int
    base_n_seeds: int


@dataclass
class Report:
    curves: dict[GroupKey, SeedCurve]
    comparisons: list[Comparison]
    notes: list[str] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)


def seed_curves(runs: list[Run], evaluation: str = "nominal") -> tuple[dict[GroupKey, SeedCurve], list[str]]:
    """The seed-mean curve of each (env, algo, actor) group, and notes on anything uneven.

    `evaluation`: "nominal" (progress.csv's eval_mean_return), or "perturbed" (the evaluation under the
    training perturbations, runs trained with them).
    """
    curves, notes = {}, []
    for key, rs in group_runs(runs).items():
        c = seed_mean_curve([r.curve(evaluation) for r in rs])
        curves[key] = c
        name = "/".join(key)
        if len(c.dropped):
            notes.append(f"{name}: steps {_steps_list(c.dropped)} are not evaluated by every seed and are left "
                         f"out of the seed mean (seeds {', '.join(str(r.seed) for r in rs)})")
        if (d := settings_disagreement(rs)) is not None:
            notes.append(f"{name}: {d}")
    return curves, notes


def compare(curves: dict[GroupKey, SeedCurve], table_smooth: int = 1) -> tuple[list[Comparison], list[str]]:
    """Tables I and II rows: each non-MLP actor against the MLP of its (env, algo)."""
    rows, notes = [], []
    for env, algo in sorted({(k[0], k[1]) for k in curves}):
        base = curves.get((env, algo, BASELINE))
        for actor in [a for a in ACTOR_ORDER if a != BASELINE and (env, algo, a) in curves]:
            if base is None:
                notes.append(f"{env}/{algo}/{actor}: no {BASELINE} runs of {env}/{algo} to compare with")
                continue
            c = curves[(env, algo, actor)]
            a_curve = (c.steps, smooth(c.mean, table_smooth))
            b_curve = (base.steps, smooth(base.mean, table_smooth))
            a_curve, b_curve, budget = common_budget(a_curve, b_curve)
            if budget < max(c.steps[-1], base.steps[-1]):
                notes.append(f"{env}/{algo}: {actor} vs {BASELINE} compared up to step {budget:,}, "
                             f"where the shorter of the two ends")
            top, btop = _seed_bests(c, budget, table_smooth), _seed_bests(base, budget, table_smooth)
            ctop, ctop_step = top_return(*a_curve)
            cbtop, cbtop_step = top_return(*b_curve)
            se = sample_efficiency(a_curve, b_curve)
            rows.append(Comparison(env, algo, actor, top, btop, relative_gain(top, btop),
                                   ctop, ctop_step, cbtop, cbtop_step, relative_gain(ctop, cbtop),
                                   se.target, se.steps_a, se.steps_b, se.improvement, budget, c.n_seeds,
                                   base.n_seeds))
    return rows, notes


def _seed_bests(c: SeedCurve, budget: int, k: int) -> float:
    """Table I's statistic on the evaluations up to the budget (each seed's curve smoothed alike if k > 1)."""
    table = np.stack([smooth(row, k) for row in c.per_seed])[:, np.asarray(c.steps) <= budget]
    return mean_of_seed_bests(table)


def build_report(runs: list[Run], *, table_smooth: int = 1, evaluation: str = "nominal") -> Report:
    """The report on the `evaluation` curves: nominal, or perturbed (under each run's training perturbations)."""
    curves, notes = seed_curves(runs, evaluation)
    rows, more = compare(curves, table_smooth)
    if evaluation != "nominal":
        notes.insert(0, f"every figure is of the {evaluation} evaluation (progress.csv's {evaluation}_* columns: "
                        "under each run's training perturbations)")
    return Report(curves, rows, notes + more)


# --- Markdown -----------------------------------------------------------------------------
def table_one(rows: list[Comparison]) -> str:
    """Table I: top return (mean over seeds of each seed's best), the improvement over the MLP, and beside
    them, clearly apart, the maximum of the seed-mean curve (step) and its improvement."""
    out = ["| Environment | Algo | Actor | Top return | MLP top return | Improvement | Seeds "
           "| Seed-mean curve max (step) | MLP seed-mean curve max (step) | Improvement (curve max) |",
           "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r.env} | {r.algo.upper()} | {ACTOR_LABEL[r.actor]} | {r.top:.2f} | {r.base_top:.2f} | "
                   f"{fmt_pct(r.improvement)} | {r.n_seeds} / {r.base_n_seeds} | "
                   f"{r.curve_top:.2f} ({fmt_steps(r.curve_top_step)}) | "
                   f"{r.base_curve_top:.2f} ({fmt_steps(r.base_curve_top_step)}) | {fmt_pct(r.curve_improvement)} |")
    out += _average_rows(rows, lambda r: r.improvement, 2, 4)
    return "\n".join(out)


def table_two(rows: list[Comparison]) -> str:
    """Table II: steps to reach the weaker architecture's top return; 1 - steps_winner / steps_loser."""
    out = ["| Environment | Algo | Actor | Target (weaker top) | Steps, actor | Steps, MLP | Improvement |",
           "|---|---|---|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r.env} | {r.algo.upper()} | {ACTOR_LABEL[r.actor]} | {r.target:.2f} | {fmt_reached(r.steps)} | "
                   f"{fmt_reached(r.base_steps)} | {fmt_pct(r.efficiency)} |")
    out += _average_rows(rows, lambda r: r.efficiency, 3, 0)
    return "\n".join(out)


def _average_rows(rows: list[Comparison], value, empty_before: int, empty_after: int) -> list[str]:
    """Mean-improvement rows per actor and algo (and over both algos): the paper's averages."""
    def row(label: str, algo: str, actor: str, v: float | None) -> str:
        return (f"| **{label}** | {algo} | {ACTOR_LABEL[actor]} |" + " |" * empty_before + f" **{fmt_pct(v)}** |"
                + " |" * empty_after)

    out = []
    for actor in dict.fromkeys(r.actor for r in rows):
        mine = [r for r in rows if r.actor == actor]
        algos = list(dict.fromkeys(r.algo for r in mine))
        for algo in algos:
            vals = [value(r) for r in mine if r.algo == algo]
            out.append(row(f"mean over {envs_label(len(vals))}", algo.upper(), actor, mean_or_none(vals)))
        if len(algos) > 1:
            out.append(row(f"mean over {len(mine)} rows", "all", actor, mean_or_none([value(r) for r in mine])))
    return out


def to_markdown(rep: Report, *, table_smooth: int = 1) -> str:
    sm = "unsmoothed seed-mean curves" if table_smooth == 1 else f"seed-mean curves smoothed over {table_smooth} points"
    parts = ["# Training report", ""]
    parts += ["## Runs", "", "| Environment | Algo | Actor | Seeds | Evaluations | Last step |", "|---|---|---|---:|---:|---:|"]
    for (env, algo, actor), c in rep.curves.items():
        parts.append(f"| {env} | {algo.upper()} | {ACTOR_LABEL[actor]} | {c.n_seeds} | {len(c.steps)} | "
                     f"{int(c.steps[-1]):,} |")
    sm1 = "unsmoothed evaluations" if table_smooth == 1 else f"each seed's curve smoothed over {table_smooth} points"
    parts += ["", f"## Table I: top return (the paper's statistic: mean over seeds of each seed's best evaluation; {sm1})",
              ""]
    parts.append(table_one(rep.comparisons) if rep.comparisons else "_no actor has MLP runs to compare with_")
    parts += ["", "Top return = the mean over seeds of each seed's best evaluation return (the paper's Table I). "
              "Improvement = (top - MLP top) / |MLP top|. The last three columns are the maximum of the seed-mean "
              "curve (Table II's target), a different statistic, shown apart.", "",
              f"## Table II: sample efficiency (steps to reach the weaker top return; {sm})", ""]
    parts.append(table_two(rep.comparisons) if rep.comparisons else "_no actor has MLP runs to compare with_")
    parts += ["", "Improvement = 1 - steps_winner / steps_loser: positive when the actor reaches the target first, "
              "negative when the MLP does.", ""]
    if rep.notes:
        parts += ["## Notes", ""] + [f"- {n}" for n in rep.notes] + [""]
    if rep.plots:
        parts += ["## Learning curves", ""] + [f"![{p.stem}]({p.name})" for p in rep.plots] + [""]
    return "\n".join(parts)


# --- plots -----------------------------------------------------------------------------
def plot_curves(curves: dict[GroupKey, SeedCurve], out_dir: Path, k: int = 8) -> list[Path]:
    """One PNG per (env, algo): each actor's seed mean +- std, both smoothed over k points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for env, algo in sorted({(key[0], key[1]) for key in curves}):
        fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
        for actor in [a for a in ACTOR_ORDER if (env, algo, a) in curves]:
            c = curves[(env, algo, actor)]
            m, s = smooth(c.mean, k), smooth(c.std, k)
            (line,) = ax.plot(c.steps, m, label=f"{ACTOR_LABEL[actor]} ({c.n_seeds} seeds)")
            ax.fill_between(c.steps, m - s, m + s, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_title(f"{env}, {algo.upper()} (mean +- std over seeds, smoothed over {k} points)", fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        p = out_dir / f"curves-{env}-{algo}.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    return paths


# --- formatting ------------------------------------------------------------------------
def envs_label(n: int) -> str:
    return f"{n} env" + ("s" if n != 1 else "")


def fmt_pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.2f}%"


def fmt_steps(n: int) -> str:
    """575000 -> '575k', 1000000 -> '1M', 1234 -> '1,234'."""
    if n and n % 1_000_000 == 0:
        return f"{n // 1_000_000}M"
    if n and n % 1000 == 0:
        return f"{n // 1000}k"
    return f"{n:,}"


def fmt_reached(n: int | None) -> str:
    return "not reached" if n is None else fmt_steps(n)


def _steps_list(steps: np.ndarray, limit: int = 6) -> str:
    s = [f"{int(x):,}" for x in steps[:limit]]
    return ", ".join(s) + (f" (+{len(steps) - limit} more)" if len(steps) > limit else "")

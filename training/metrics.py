"""The paper's comparison metrics as small pure functions (Tables I-IV, the learning curves).

Definitions (paper section V and paper-facts.md), with the edge cases the paper leaves open:

- **Seed-mean curve**: the mean (and population std) over seeds of each seed's evaluation
  return, at the steps *every* seed evaluated. Seeds with different evaluation grids or
  lengths (an unfinished run, another --eval-every) are compared on the intersection of their
  grids; steps some seeds lack are dropped, never interpolated (`SeedCurve.dropped`).
- **Smoothing** (plots; the paper: 8 points main figure, 12 ablations): a trailing moving
  average over k consecutive points; the first k-1 points average what exists so far, so the
  curve keeps its length and its steps.
- **Top return** (Table I, the paper's statistic): the mean over seeds of each seed's best
  evaluation return (`mean_of_seed_bests`). The authors' published progress.csv files give the
  paper's Table I to two decimals with this statistic (Hopper TD3 Q-MLP 3437.87 / MLP 3384.06),
  and not with the maximum of the seed-mean curve (3389.46 / 3333.54). Each seed's best is taken
  over the evaluation steps every seed shares (the seed-mean curve's grid), cut at the budget.
- **Top of the seed-mean curve** (`top_return`): the maximum of the seed-mean curve, at its first
  step. Not Table I's statistic (an earlier fact sheet said it was); it is Table II's target and
  a second, clearly named column of Table I.
- **Top-return improvement**: (top_qmlp - top_mlp) / |top_mlp|; |.| keeps "higher is better"
  for negative returns. Undefined (None) when top_mlp is 0.
- **Steps to reach** a target: the first evaluation step whose seed-mean return is >= target;
  None ("not reached") if no step is.
- **Sample efficiency** (Table II): target = the weaker architecture's seed-mean-curve top
  (`top_return`, not its Table I value); each
  architecture's steps to reach it; improvement = 1 - steps_winner / steps_loser, signed
  positive when the first architecture (Q-MLP) is the faster one and negative when it is the
  slower one. Both reaching at the same step (0 included) is 0. None if either is not reached.
  Comparing on the same curves the tables use, both always reach the target (the weaker one at
  its own top); "not reached" appears when a caller passes another target or another curve.
- **Noise gain** (Tables III-IV): per environment, Q-MLP's seed-mean return over MLP's,
  (q - m) / |m|; the table entry is the mean of that over environments.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Curve(NamedTuple):
    """One seed's learning curve: evaluation returns at evaluation steps (ascending)."""

    steps: np.ndarray  # (T,) int, env steps of each evaluation
    returns: np.ndarray  # (T,) float, mean evaluation return at each step


class SeedCurve(NamedTuple):
    """The mean over seeds of several Curves, on the steps all of them share."""

    steps: np.ndarray  # (T,)
    mean: np.ndarray  # (T,)
    std: np.ndarray  # (T,) population std over seeds (0 for one seed)
    n_seeds: int
    dropped: np.ndarray  # steps some but not all seeds evaluated, left out of the mean
    per_seed: np.ndarray  # (n_seeds, T) each seed's return at `steps`


class SampleEfficiency(NamedTuple):
    target: float
    """the weaker architecture's top return"""
    steps_a: int | None
    """first step at which curve a reaches the target (None: not reached)"""
    steps_b: int | None
    improvement: float | None
    """1 - steps_winner / steps_loser, positive when a is faster, negative when b is"""


def seed_mean_curve(curves: list[Curve]) -> SeedCurve:
    """Mean and std over seeds at the evaluation steps every curve has."""
    if not curves:
        raise ValueError("seed_mean_curve needs at least one curve, got none")
    for c in curves:
        if len(c.steps) != len(c.returns):
            raise ValueError(f"a curve has {len(c.steps)} steps but {len(c.returns)} returns")
        if len(c.steps) != len(np.unique(c.steps)):
            raise ValueError("a curve has an evaluation step more than once; its progress.csv is corrupt")
    common = curves[0].steps
    every = set(np.asarray(curves[0].steps).tolist())
    for c in curves[1:]:
        common = np.intersect1d(common, c.steps)
        every |= set(np.asarray(c.steps).tolist())
    common = np.sort(np.asarray(common))
    if len(common) == 0:
        raise ValueError(f"the {len(curves)} seeds share no evaluation step; evaluate them on a common grid "
                         "(the same --eval-every)")
    table = np.stack([np.asarray(c.returns, float)[_index_of(c.steps, common)] for c in curves])
    dropped = np.array(sorted(every - set(common.tolist())), dtype=common.dtype)
    return SeedCurve(common, table.mean(0), table.std(0), len(curves), dropped, table)


def _index_of(steps: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    order = np.argsort(steps)
    return order[np.searchsorted(np.asarray(steps)[order], wanted)]


def smooth(values: np.ndarray, k: int) -> np.ndarray:
    """Trailing moving average over k points; point i averages values[max(0, i-k+1) : i+1]."""
    if k < 1:
        raise ValueError(f"smoothing window k must be >= 1, got {k}")
    v = np.asarray(values, float)
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(len(v))
    lo = np.maximum(0, i - k + 1)
    return (c[i + 1] - c[lo]) / (i + 1 - lo)


def mean_of_seed_bests(per_seed: np.ndarray) -> float:
    """Table I's top return: the mean over seeds (rows) of each seed's best evaluation return."""
    per_seed = np.asarray(per_seed, float)
    if per_seed.ndim != 2 or per_seed.shape[1] == 0:
        raise ValueError(f"mean_of_seed_bests needs a (seeds, evaluations) table, got shape {per_seed.shape}")
    return float(per_seed.max(axis=1).mean())


def top_return(steps: np.ndarray, mean: np.ndarray) -> tuple[float, int]:
    """(max of the seed-mean curve, the first step where it is attained): Table II's target."""
    if len(mean) == 0:
        raise ValueError("top_return of an empty curve")
    i = int(np.argmax(mean))
    return float(mean[i]), int(steps[i])


def relative_gain(value: float, baseline: float) -> float | None:
    """(value - baseline) / |baseline|: Table I's improvement and Tables III-IV's gain; None if baseline is 0."""
    if baseline == 0:
        return None
    return (value - baseline) / abs(baseline)


def steps_to_reach(steps: np.ndarray, mean: np.ndarray, target: float) -> int | None:
    """First step at which the curve is >= target; None if it never is ("not reached")."""
    hit = np.flatnonzero(np.asarray(mean) >= target)
    return int(steps[hit[0]]) if len(hit) else None


def signed_step_improvement(steps_a: int, steps_b: int) -> float:
    """1 - steps_winner / steps_loser, with the sign of the winner: + if a needs fewer steps."""
    if steps_a == steps_b:
        return 0.0
    if steps_a < steps_b:
        return 1.0 - steps_a / steps_b
    return -(1.0 - steps_b / steps_a)


def sample_efficiency(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
                      target: float | None = None) -> SampleEfficiency:
    """Table II for curves a = (steps, mean) and b; target defaults to the weaker top return."""
    if target is None:
        target = min(top_return(*a)[0], top_return(*b)[0])
    sa, sb = steps_to_reach(*a, target), steps_to_reach(*b, target)
    imp = None if sa is None or sb is None else signed_step_improvement(sa, sb)
    return SampleEfficiency(float(target), sa, sb, imp)


def common_budget(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]):
    """Both curves cut to the steps <= the shorter one's last step, so neither gets more budget."""
    last = min(int(a[0][-1]), int(b[0][-1]))
    ka, kb = np.asarray(a[0]) <= last, np.asarray(b[0]) <= last
    return (a[0][ka], a[1][ka]), (b[0][kb], b[1][kb]), last


def mean_or_none(values: list[float | None]) -> float | None:
    """Mean of the defined values (None if there are none): the tables' average rows."""
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None

"""Tables I and II on synthetic curves whose answers are known by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest

from training.metrics import (
    Curve,
    common_budget,
    mean_of_seed_bests,
    relative_gain,
    sample_efficiency,
    seed_mean_curve,
    signed_step_improvement,
    smooth,
    steps_to_reach,
    top_return,
)
from training.report import build_report, fmt_steps, to_markdown
from training.runs import RunDirError, find_runs

STEPS = np.arange(0, 50_001, 5_000)  # 0, 5k, ..., 50k: 11 evaluations


def test_seed_mean_and_std_over_seeds():
    a = Curve(np.array([0, 10, 20]), np.array([1.0, 2.0, 3.0]))
    b = Curve(np.array([0, 10, 20]), np.array([3.0, 4.0, 7.0]))
    c = seed_mean_curve([a, b])
    np.testing.assert_allclose(c.mean, [2.0, 3.0, 5.0])
    np.testing.assert_allclose(c.std, [1.0, 1.0, 2.0])  # population std
    assert c.n_seeds == 2 and len(c.dropped) == 0


def test_seed_mean_uses_only_steps_every_seed_has():
    # seed b is unfinished (no step 20) and evaluated once off-grid (step 15)
    a = Curve(np.array([0, 10, 20]), np.array([1.0, 2.0, 3.0]))
    b = Curve(np.array([0, 10, 15]), np.array([3.0, 4.0, 100.0]))
    c = seed_mean_curve([a, b])
    assert c.steps.tolist() == [0, 10]
    np.testing.assert_allclose(c.mean, [2.0, 3.0])
    assert c.dropped.tolist() == [15, 20]


def test_seed_mean_unsorted_rows_and_no_common_step():
    a = Curve(np.array([10, 0]), np.array([2.0, 1.0]))
    c = seed_mean_curve([a, Curve(np.array([0, 10]), np.array([1.0, 2.0]))])
    np.testing.assert_allclose(c.mean, [1.0, 2.0])
    with pytest.raises(ValueError, match="share no evaluation step"):
        seed_mean_curve([Curve(np.array([0]), np.array([1.0])), Curve(np.array([5]), np.array([1.0]))])
    with pytest.raises(ValueError, match="more than once"):
        seed_mean_curve([Curve(np.array([0, 0]), np.array([1.0, 1.0]))])


def test_smooth_trailing_window_keeps_length():
    np.testing.assert_allclose(smooth(np.array([0.0, 3, 6, 9, 12]), 3), [0, 1.5, 3, 6, 9])
    np.testing.assert_allclose(smooth(np.array([1.0, 2.0]), 1), [1.0, 2.0])
    np.testing.assert_allclose(smooth(np.arange(20.0), 8)[-1], np.mean(np.arange(12.0, 20.0)))
    with pytest.raises(ValueError, match=">= 1"):
        smooth(np.array([1.0]), 0)


def test_top_return_first_argmax_and_gain():
    assert top_return(np.array([0, 5, 10, 15]), np.array([1.0, 4.0, 2.0, 4.0])) == (4.0, 5)
    # the paper's Table I, Ant-v3 TD3: 3847.40 vs 3317.29 -> 15.98 %
    assert relative_gain(3847.40, 3317.29) == pytest.approx(0.1598, abs=5e-5)
    # negative returns: higher is still better
    assert relative_gain(-100.0, -200.0) == pytest.approx(0.5)
    assert relative_gain(-200.0, -100.0) == pytest.approx(-1.0)
    assert relative_gain(1.0, 0.0) is None


def test_steps_to_reach_and_not_reached():
    assert steps_to_reach(STEPS, STEPS / 1000.0, 12.0) == 15_000  # first step >= target
    assert steps_to_reach(STEPS, STEPS / 1000.0, 10.0) == 10_000  # equality counts
    assert steps_to_reach(STEPS, STEPS / 1000.0, 51.0) is None


def test_sample_efficiency_paper_example():
    # Table II, Ant-v3 TD3: Q-MLP reaches the MLP's top at 575k, the MLP at 970k -> 40.72 %
    assert signed_step_improvement(575_000, 970_000) == pytest.approx(0.4072, abs=5e-5)
    assert signed_step_improvement(970_000, 575_000) == pytest.approx(-0.4072, abs=5e-5)
    assert signed_step_improvement(0, 0) == 0.0
    assert signed_step_improvement(0, 10) == 1.0


def test_sample_efficiency_linear_curves():
    # a rises 2/1000 steps to 100 at 50k; b rises 1/1000 steps, top 50 at 50k.
    qmlp = (STEPS, STEPS * 2 / 1000.0)
    mlp = (STEPS, STEPS / 1000.0)
    se = sample_efficiency(qmlp, mlp)
    assert se.target == 50.0  # the weaker (MLP) top return
    assert (se.steps_a, se.steps_b) == (25_000, 50_000)
    assert se.improvement == pytest.approx(0.5)
    # the other way round: the MLP is the faster one, so the gain is negative
    se = sample_efficiency(mlp, qmlp)
    assert se.improvement == pytest.approx(-0.5)
    # an explicit target neither reaches
    assert sample_efficiency(qmlp, mlp, target=1e9) == (1e9, None, None, None)


def test_common_budget_cuts_the_longer_curve():
    a = (np.array([0, 10, 20, 30]), np.array([0.0, 1, 2, 99]))
    b = (np.array([0, 10, 20]), np.array([0.0, 1, 5]))
    ca, cb, last = common_budget(a, b)
    assert last == 20 and ca[0].tolist() == [0, 10, 20] and cb[0].tolist() == [0, 10, 20]


def test_fmt_steps():
    assert (fmt_steps(575_000), fmt_steps(1_000_000), fmt_steps(1234), fmt_steps(0)) == ("575k", "1M", "1,234", "0")


# --- the report end to end, on fake run directories -------------------------------------------
def fake_run(root, env, algo, actor, seed, steps, returns, **cfg):
    d = root / f"{env}-{algo}-{actor}-s{seed}"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"env": env, "algo": algo, "actor": actor, "seed": seed,
                                               "hidden": 256, "kappa": None, "n_f": None, "init": "auto", **cfg}))
    rows = ["step,eval_mean_return,eval_std_return,eval_mean_length,episodes,updates,wall_time_s,steps_per_s"]
    rows += [f"{s},{r},0,1000,0,0,0,0" for s, r in zip(steps, returns, strict=True)]
    (d / "progress.csv").write_text("\n".join(rows) + "\n")
    return d


def test_report_tables_known_answer(tmp_path):
    # Q-MLP seeds: 2x and 4x steps/1000 -> mean 3x; MLP seeds: 1x and 1x -> mean 1x (top 50 at 50k).
    fake_run(tmp_path, "Hopper-v5", "td3", "qmlp", 0, STEPS, STEPS * 2 / 1000)
    fake_run(tmp_path, "Hopper-v5", "td3", "qmlp", 1, STEPS, STEPS * 4 / 1000)
    fake_run(tmp_path, "Hopper-v5", "td3", "mlp", 0, STEPS, STEPS / 1000)
    fake_run(tmp_path, "Hopper-v5", "td3", "mlp", 1, STEPS, STEPS / 1000)
    # SAC: Q-MLP is worse (top 40 at 50k), MLP top 50 at 50k: target 40, MLP reaches it at 40k
    fake_run(tmp_path, "Hopper-v5", "sac", "qmlp", 0, STEPS, STEPS * 0.8 / 1000)
    fake_run(tmp_path, "Hopper-v5", "sac", "mlp", 0, STEPS, STEPS / 1000)
    rep = build_report(find_runs([tmp_path]))
    by = {(r.algo, r.actor): r for r in rep.comparisons}
    td3, sac = by[("td3", "qmlp")], by[("sac", "qmlp")]
    assert (td3.top, td3.curve_top, td3.curve_top_step, td3.base_top) == (150.0, 150.0, 50_000, 50.0)
    assert td3.improvement == pytest.approx(2.0)
    assert (td3.target, td3.steps, td3.base_steps) == (50.0, 20_000, 50_000)  # 3x crosses 50 between 15k and 20k
    assert td3.efficiency == pytest.approx(1 - 20 / 50)
    assert sac.improvement == pytest.approx(-0.2)
    assert (sac.target, sac.steps, sac.base_steps) == (40.0, 50_000, 40_000)
    assert sac.efficiency == pytest.approx(-(1 - 40 / 50))
    md = to_markdown(rep)
    assert "| Hopper-v5 | TD3 | Q-MLP | 150.00 | 50.00 | 200.00% | 2 / 2 | 150.00 (50k) | 50.00 (50k) | 200.00% |" in md
    assert "| Hopper-v5 | TD3 | Q-MLP | 50.00 | 20k | 50k | 60.00% |" in md
    assert "| Hopper-v5 | SAC | Q-MLP | 40.00 | 50k | 40k | -20.00% |" in md
    assert "**mean over 2 rows** | all | Q-MLP |" in md  # the average over both algorithms: (60 - 20) / 2
    assert "**20.00%**" in md


def test_table_one_is_the_mean_of_each_seeds_best_not_the_max_of_the_seed_mean_curve(tmp_path):
    """A hand-made case where the two statistics differ (the paper's Table I is the first).

    Q-MLP seed 0 peaks at 100 at 10k and falls to 0; seed 1 is 0 until it peaks at 80 at 20k. Each
    seed's best: 100 and 80, mean 90 (Table I). The seed-mean curve is 0, 50, 40, 0: its max is 50
    at 10k. MLP seeds both 60 at 20k (flat elsewhere at 10): 60 either way. So Table I says Q-MLP
    +50%, the curve max says -16.67%; Table II's target is min(50, 60) = 50, Q-MLP reaches it at
    10k, the MLP at 20k: +50%.
    """
    steps = np.array([0, 10_000, 20_000, 30_000])
    fake_run(tmp_path, "Hopper-v5", "td3", "qmlp", 0, steps, [0, 100, 0, 0])
    fake_run(tmp_path, "Hopper-v5", "td3", "qmlp", 1, steps, [0, 0, 80, 0])
    fake_run(tmp_path, "Hopper-v5", "td3", "mlp", 0, steps, [10, 10, 60, 10])
    fake_run(tmp_path, "Hopper-v5", "td3", "mlp", 1, steps, [10, 10, 60, 10])
    (row,) = build_report(find_runs([tmp_path])).comparisons
    assert row.top == pytest.approx(90.0) and row.base_top == pytest.approx(60.0)
    assert row.improvement == pytest.approx(0.5)
    assert (row.curve_top, row.curve_top_step, row.base_curve_top) == (50.0, 10_000, 60.0)
    assert row.curve_improvement == pytest.approx(50 / 60 - 1)
    assert (row.target, row.steps, row.base_steps) == (50.0, 10_000, 20_000)
    assert row.efficiency == pytest.approx(0.5)
    md = to_markdown(build_report(find_runs([tmp_path])))
    assert "mean over seeds of each seed's best evaluation" in md
    assert "| Hopper-v5 | TD3 | Q-MLP | 90.00 | 60.00 | 50.00% | 2 / 2 | 50.00 (10k) | 60.00 (20k) | -16.67% |" in md


def test_mean_of_seed_bests():
    assert mean_of_seed_bests(np.array([[1.0, 5.0, 2.0], [4.0, 0.0, 3.0]])) == 4.5
    with pytest.raises(ValueError, match="table"):
        mean_of_seed_bests(np.array([1.0, 2.0]))


def test_report_uneven_seeds_and_budgets(tmp_path):
    fake_run(tmp_path, "Ant-v5", "td3", "qmlp", 0, STEPS, STEPS / 1000)
    fake_run(tmp_path, "Ant-v5", "td3", "qmlp", 1, STEPS[:6], STEPS[:6] / 1000)  # unfinished seed: up to 25k
    fake_run(tmp_path, "Ant-v5", "td3", "mlp", 0, STEPS, STEPS / 2000, hidden=128)
    fake_run(tmp_path, "Ant-v5", "td3", "mlp", 1, STEPS, STEPS / 2000)
    rep = build_report(find_runs([tmp_path]))
    (row,) = rep.comparisons
    assert row.budget == 25_000 and row.top == 25.0 and row.base_top == 12.5
    notes = "\n".join(rep.notes)
    assert "30,000" in notes and "left out of the seed mean" in notes
    assert "compared up to step 25,000" in notes
    assert "seeds differ in hidden" in notes


def test_report_without_baseline_and_bad_dirs(tmp_path):
    fake_run(tmp_path, "Ant-v5", "sac", "qmlp", 0, STEPS, STEPS / 1000)
    rep = build_report(find_runs([tmp_path]))
    assert rep.comparisons == [] and "no mlp runs" in rep.notes[0]
    with pytest.raises(RunDirError, match="no such directory"):
        find_runs([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirError, match="neither a run directory"):
        find_runs([tmp_path / "empty"])
    dup = tmp_path / "other"
    fake_run(dup, "Ant-v5", "sac", "qmlp", 0, STEPS, STEPS / 1000)
    with pytest.raises(RunDirError, match="both Ant-v5/sac/qmlp seed 0"):
        build_report(find_runs([tmp_path, dup]))


def test_report_cli_writes_markdown_and_png(tmp_path, capsys):
    from qmlp_ros.cli.main import main

    runs = tmp_path / "runs"
    for actor, k in (("qmlp", 2), ("mlp", 1), ("lmlp", 1)):
        for seed in (0, 1):
            fake_run(runs, "Walker2d-v5", "td3", actor, seed, STEPS, STEPS * k / 1000 + seed)
    assert main(["report", str(runs), "--out", str(tmp_path / "rep"), "--smooth", "3"]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "L-MLP" in md and "Q-MLP" in md
    png = tmp_path / "rep" / "curves-Walker2d-v5-td3.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "no such directory" in capsys.readouterr().err

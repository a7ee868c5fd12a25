"""Seed-batched training (`qmlp train --seeds`): each seed's run as if it had run alone.

The update itself is checked seed by seed in test_speed_equivalence.py; here the whole
trainer: run directories, progress.csv, policy files, per-seed and whole-batch resume.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from policies.policy_file import load_policy
from training.config import TrainConfig
from training.progress import read_progress
from training.trainer import parse_seeds, seed_dirs, train, train_seeds

# Checkpoints every 200 steps, every seed's at the same step (here also an episode end: Pendulum's are 200 steps).
TINY = TrainConfig(env="Pendulum-v1", algo="td3", actor="qmlp", steps=400, start_steps=100, batch_size=32,
                   hidden=32, critic_hidden=64, eval_every=100, eval_episodes=1, checkpoint_every=200,
                   buffer_size=5_000)
COLS = ("step", "eval_mean_return", "eval_std_return", "eval_mean_length", "episodes", "updates")


def table(run_dir):
    return [tuple(r[c] for c in COLS) for r in read_progress(run_dir / "progress.csv")]


def test_parse_seeds():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("0,2,5-6") == [0, 2, 5, 6]
    for bad in ("4-0", "a", "1,1", "-1"):
        with pytest.raises(ValueError, match="seed"):
            parse_seeds(bad)


def test_seed_dirs(tmp_path):
    assert seed_dirs(tmp_path / "x-{seed}", [1, 2], TINY) == [tmp_path / "x-1", tmp_path / "x-2"]
    assert seed_dirs(tmp_path, [3], TINY) == [tmp_path / "Pendulum-v1-td3-qmlp-s3"]


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_each_seed_as_if_run_alone(tmp_path, algo):
    cfg = dataclasses.replace(TINY, algo=algo)
    dirs = seed_dirs(tmp_path / "batch" / "s{seed}", [0, 1], cfg)
    results = train_seeds(cfg, [0, 1], dirs, log=lambda *a, **k: None)
    assert [r["seed"] for r in results] == [0, 1]
    for seed, d in zip([0, 1], dirs, strict=True):
        assert json.loads((d / "config.json").read_text())["seed"] == seed
        assert (d / "best.safetensors").is_file() and load_policy(d / "last.safetensors").card.seed == seed
        alone = tmp_path / f"alone{seed}"
        train(dataclasses.replace(cfg, seed=seed), alone, progress_bar=False, log=lambda *a, **k: None)
        a, b = table(alone), table(d)
        assert [r[0] for r in a] == [r[0] for r in b] == [0, 100, 200, 300, 400]
        # same draws and the same mathematics; float results may differ in the last bits only
        for ra, rb in zip(a, b, strict=True):
            assert ra[3:] == rb[3:] and ra[1] == pytest.approx(rb[1], rel=1e-3, abs=1e-2)
    assert table(dirs[0]) != table(dirs[1])  # the seeds are independent runs


def test_batch_resume_and_single_seed_resume(tmp_path):
    full = seed_dirs(tmp_path / "full-{seed}", [0, 1], TINY)
    train_seeds(dataclasses.replace(TINY, steps=600), [0, 1], full, log=lambda *a, **k: None)
    part = seed_dirs(tmp_path / "part-{seed}", [0, 1], TINY)
    train_seeds(TINY, [0, 1], part, log=lambda *a, **k: None)  # stops at 400, an episode end
    train_seeds(dataclasses.replace(TINY, steps=600), [0, 1], part, log=lambda *a, **k: None)  # resumes
    for f, p in zip(full, part, strict=True):
        assert table(f) == table(p)
    # one seed of a batch resumed alone, as a single run
    res = train(dataclasses.replace(TINY, seed=1, steps=800), part[1], progress_bar=False, log=lambda *a, **k: None)
    assert res["steps"] == 800 and [r[0] for r in table(part[1])][-1] == 800

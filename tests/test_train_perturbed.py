"""Training for the loop you deploy into (issue 17): perturbations in training, evaluation both ways,
observation history; reproducible and resumable; the card says how the policy was trained."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from policies.arch import ActorSpec
from policies.history import HistoryActor, ObsHistory, with_history
from policies.policy_file import load_policy
from qmlp_ros.cli.main import main
from sim_bridge.core import SimCore
from sim_bridge.params import check_train_perturbations
from tests.train_helpers import DETERMINISTIC
from training.config import TrainConfig
from training.evaluate import evaluate_policy_file
from training.progress import PERTURBED_COLUMNS, read_progress
from training.trainer import Trainer, train

PERTURBED = {"obs_latency_steps": [0, 2], "action_latency_steps": [0, 1], "mass_scale": [0.8, 1.2],
             "friction_scale": [0.8, 1.2], "obs_noise": 0.01, "action_noise": 0.05, "drop_prob": 0.05}
# HalfCheetah: every episode is 1,000 steps, so a run stopped at 1,000 stops at an episode end and a
# checkpoint; the actor starts learning at 1,000 (TD3: learning_starts = start_steps).
CFG = dict(env="HalfCheetah-v5", algo="td3", actor="qmlp", seed=2, steps=2000, start_steps=1000, batch_size=32,
           hidden=16, critic_hidden=32, eval_every=500, eval_episodes=1, checkpoint_every=1000, buffer_size=5000,
           obs_history=3, perturbations=PERTURBED)
QUIET = dict(progress_bar=False, log=lambda *a, **k: None)


def table(run_dir) -> list[tuple]:
    return [tuple(r[c] for c in DETERMINISTIC + PERTURBED_COLUMNS) for r in read_progress(run_dir / "progress.csv")]


@pytest.mark.timeout(300)
def test_perturbed_history_run_is_reproducible_and_resumable(tmp_path):
    train(TrainConfig(**CFG), tmp_path / "whole", **QUIET)
    train(TrainConfig(**CFG), tmp_path / "again", **QUIET)
    train(TrainConfig(**{**CFG, "steps": 1000}), tmp_path / "split", **QUIET)  # ends at an episode end
    train(TrainConfig(**CFG), tmp_path / "split", **QUIET)  # resumes from that checkpoint
    whole = table(tmp_path / "whole")
    assert [int(r[0]) for r in whole] == list(range(0, 2001, 500))
    assert table(tmp_path / "again") == whole  # the same seed: the same run
    assert table(tmp_path / "split") == whole  # stopped and resumed: the same run
    # the evaluation under the training perturbations is not the nominal one
    assert all(r[1] != r[-3] for r in whole)
    with open(tmp_path / "whole" / "progress.csv", newline="") as f:
        header = next(csv.reader(f))
    assert header[:7] == ["step", "eval_mean_return", "eval_std_return", "eval_mean_length", *PERTURBED_COLUMNS]
    cfg = json.loads((tmp_path / "whole" / "config.json").read_text())
    assert cfg["obs_history"] == 3 and cfg["perturbations"] == PERTURBED
    # --- the card: how it was trained, and the actor's input ----------------------------------
    pol = load_policy(tmp_path / "whole" / "last.safetensors", obs_dim=17, act_dim=6)
    assert pol.card.train_perturbations == PERTURBED
    assert pol.card.obs_history == 3 and pol.card.input_dim == 3 * 17 + 2 * 6
    assert pol.tensors["l1.weight"].shape == (16, 63) and pol.card.spec.n_f == 153  # n_f from N = 17
    assert pol.card.train_steps == 2000
    # qmlp eval runs it with its history: the trainer's own last nominal evaluation, exactly
    last = read_progress(tmp_path / "whole" / "progress.csv")[-1]
    res = evaluate_policy_file(tmp_path / "whole" / "last.safetensors", episodes=1, seed=CFG["seed"] + 10_000)
    assert res.mean == pytest.approx(last["eval_mean_return"], rel=1e-5)
    under = evaluate_policy_file(tmp_path / "whole" / "last.safetensors", episodes=1, seed=CFG["seed"] + 20_000,
                                 perturbations=pol.card.train_perturbations)
    assert under.mean == pytest.approx(last["perturbed_mean_return"], rel=1e-5)


def test_the_training_env_draws_latency_and_dynamics_per_episode(tmp_path):
    t = Trainer(TrainConfig(**{**CFG, "steps": 10}), tmp_path)
    core = t.runs[0].core
    draws = set()
    for e in range(12):
        core.reset(streams_seed=e)
        draws.add((core.obs_latency_steps, core.action_latency_steps, round(core.scales.mass_scale, 6)))
        assert 0.8 <= core.scales.mass_scale <= 1.2 and 0.8 <= core.scales.friction_scale <= 1.2
        assert core.scales.gear_scale == 1.0
    assert {d[0] for d in draws} == {0, 1, 2} and {d[1] for d in draws} == {0, 1}
    assert len({d[2] for d in draws}) == 12
    core.reset(streams_seed=5)
    again = (core.obs_latency_steps, core.action_latency_steps, core.scales)
    core.reset(streams_seed=5)
    assert (core.obs_latency_steps, core.action_latency_steps, core.scales) == again  # seeded per episode


def test_a_run_without_the_new_flags_writes_no_new_columns_or_keys(tmp_path):
    args = ["train", "--env", "Pendulum-v1", "--start-steps", "50", "--steps", "100", "--eval-every", "100",
            "--eval-episodes", "1", "--hidden", "8", "--critic-hidden", "8", "--batch-size", "16",
            "--out", str(tmp_path / "run")]
    assert main(args) == 0
    assert not set(PERTURBED_COLUMNS) & set((tmp_path / "run" / "progress.csv").read_text().splitlines()[0].split(","))
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert "perturbations" not in cfg and "obs_history" not in cfg
    card = load_policy(tmp_path / "run" / "last.safetensors").card
    assert card.train_perturbations == {} and card.obs_history == 1 and "obs_history" not in card.spec.to_dict()


def test_train_flags_take_the_bridge_settings_and_latency_ranges(tmp_path, capsys):
    base = ["train", "--env", "Pendulum-v1", "--start-steps", "50", "--steps", "60", "--eval-every", "60",
            "--eval-episodes", "1", "--hidden", "8", "--critic-hidden", "8", "--batch-size", "16"]
    assert main([*base, "--obs-latency-steps", "0", "2", "--action-latency-steps", "1", "--obs-noise", "0.02",
                 "--obs-history", "2", "--out", str(tmp_path / "a")]) == 0
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())
    assert cfg["perturbations"] == {"obs_noise": 0.02, "obs_latency_steps": [0, 2], "action_latency_steps": [1, 1]}
    assert cfg["obs_history"] == 2
    for bad, says in ((["--obs-latency-steps", "2", "0"], "--obs-latency-steps range [2, 0] has hi < lo"),
                      (["--obs-latency-steps", "0", "1", "2"], "--obs-latency-steps takes K or LO HI"),
                      (["--mass-scale", "0.8", "1.2"], "need a MuJoCo env"),
                      (["--obs-noise", "-1"], "--obs-noise must be a sigma >= 0"),
                      (["--obs-history", "0"], "--obs-history must be >= 1")):
        assert main([*base, *bad, "--out", str(tmp_path / "bad")]) == 2
        assert says in capsys.readouterr().err


# --- the pieces ---------------------------------------------------------------------------------
def test_obs_history_is_newest_first_and_starts_from_the_first_observation():
    h = ObsHistory(2, 1, 3, action_fill=[0.5])
    assert h.input_dim == 3 * 2 + 2 * 1
    assert h.start([1, 2]).tolist() == [1, 2, 1, 2, 1, 2, 0.5, 0.5]
    assert h.step([7], [3, 4]).tolist() == [3, 4, 1, 2, 1, 2, 7, 0.5]
    assert h.step([8], [5, 6]).tolist() == [5, 6, 3, 4, 1, 2, 8, 7]
    assert h.start([9, 9]).tolist() == [9, 9, 9, 9, 9, 9, 0.5, 0.5]  # a new episode forgets the old one
    one = ObsHistory(2, 1, 1, action_fill=[0.0])
    assert one.start([1, 2]).tolist() == [1, 2] and one.step([3], [4, 5]).tolist() == [4, 5]


def test_history_actor_feeds_its_own_actions_back_and_resets():
    seen = []

    def actor(x):
        seen.append(x.tolist())
        return np.array([float(len(seen))], np.float32)

    pol = HistoryActor(actor, 1, 1, 2, action_fill=[0.0])
    pol(np.array([10.0]))
    pol(np.array([11.0]))
    pol.reset()
    pol(np.array([12.0]))
    assert seen == [[10, 10, 0], [11, 10, 1], [12, 12, 0]]
    spec = ActorSpec.build("mlp", 3, 1, 8)
    assert with_history(actor, spec, [-1], [1]) is actor  # K = 1: the actor itself


def test_core_latency_range_and_drops_are_seeded_per_episode():
    core = SimCore("Pendulum-v1", obs_latency_steps=(0, 3), drop_prob=0.3)
    try:
        ks, drops = [], []
        for seed in range(20):
            core.reset(seed=seed)
            ks.append(core.obs_latency_steps)
            d = [core.obs_dropped]
            for _ in range(20):
                a = None if core.obs_dropped else np.zeros(1)
                d.append(core.step(a).dropped)
            drops.append(d)
        assert set(ks) == {0, 1, 2, 3}
        assert 0.15 < np.mean(drops) < 0.45
        core.reset(seed=7)
        assert core.obs_latency_steps == ks[7]
        held = core.held_action.copy()
        core.obs_dropped = True  # a lost observation: the step applies the held action, whatever it is given
        r = core.step(np.ones(1))
        assert r.applied_action.tolist() == held.tolist()
    finally:
        core.close()


def test_check_train_perturbations_normalises_and_refuses():
    assert check_train_perturbations({"obs_latency_steps": 1, "mass_scale": (1.0, 1.0), "obs_noise": 0.0}) == \
        {"obs_latency_steps": [1, 1]}
    with pytest.raises(ValueError, match="unknown perturbation period_jitter"):
        check_train_perturbations({"period_jitter": 0.1})

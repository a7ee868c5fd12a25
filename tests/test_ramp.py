"""The perturbation ramp (training.ramp): the scaled settings, what training's episodes draw under it,
and a run stopped inside the ramp resuming as the uninterrupted one."""

from __future__ import annotations

import dataclasses

import pytest

from sim_bridge.core import SimCore
from sim_bridge.params import core_settings
from sim_bridge.perturb import DynamicsRanges
from tests.test_resume_midepisode import HOPPER, QUIET
from tests.train_helpers import progress_table as table
from training.config import TrainConfig
from training.ramp import ramp_fraction, ramped
from training.trainer import train

FULL = core_settings({"obs_latency_steps": [0, 2], "action_latency_steps": [1, 3], "mass_scale": [0.8, 1.2],
                      "friction_scale": [0.9, 1.5], "obs_noise": 0.02, "action_noise": 0.1, "drop_prob": 0.2})


def test_the_fraction_grows_with_the_episode_start_to_one():
    assert [ramp_fraction(t, 100) for t in (0, 25, 100, 500)] == [0.0, 0.25, 1.0, 1.0]
    assert ramp_fraction(0, 0) == 1.0  # no ramp: the full perturbations at once


def test_at_zero_nothing_is_perturbed_and_at_one_everything_is():
    none = ramped(FULL, 0.0)
    assert none["obs_latency_steps"] == (0, 0) and none["action_latency_steps"] == (1, 1)  # lo stays
    assert none["dynamics"] == DynamicsRanges() and none["dynamics"].nominal
    assert none["obs_noise"] == none["action_noise"] == none["drop_prob"] == 0.0
    assert ramped(FULL, 1.0) == FULL


def test_in_between_ranges_widen_in_whole_steps_and_shrink_toward_one():
    assert [ramped(FULL, f)["obs_latency_steps"] for f in (0.2, 0.3, 0.7, 0.8)] == [(0, 0), (0, 1), (0, 1), (0, 2)]
    half = ramped(FULL, 0.5)
    assert half["dynamics"].mass_scale == pytest.approx((0.9, 1.1))
    assert half["dynamics"].friction_scale == pytest.approx((0.95, 1.25))
    assert half["action_noise"] == pytest.approx(0.05) and half["drop_prob"] == pytest.approx(0.1)


def test_a_core_keeps_its_privileged_width_and_refuses_a_wider_latency():
    core = SimCore("Pendulum-v1", action_latency_steps=(0, 2))
    width = core.privileged_dim
    core.set_perturbations(**ramped(core_settings({"action_latency_steps": [0, 2]}), 0.0))
    core.reset(seed=0)
    assert core.privileged_dim == width == core.privileged_state().shape[0]
    with pytest.raises(ValueError, match="action_latency_steps up to 3 exceeds the 2 this SimCore was built for"):
        core.set_perturbations(**core_settings({"action_latency_steps": [0, 3]}))


def test_a_ramp_needs_perturbations_and_a_whole_number():
    with pytest.raises(ValueError, match="--perturbation-ramp 100 ramps the training perturbations, but none"):
        TrainConfig(env="Pendulum-v1", perturbation_ramp=100).resolved().check()
    with pytest.raises(ValueError, match="--perturbation-ramp must be a whole number of steps >= 0, got -1"):
        TrainConfig(env="Pendulum-v1", perturbation_ramp=-1, perturbations={"obs_noise": 0.1}).resolved().check()


@pytest.mark.timeout(300)
def test_training_episodes_draw_from_the_ramped_ranges(tmp_path, monkeypatch):
    draws = []
    reset = SimCore.reset

    def recording_reset(self, *a, **k):
        obs = reset(self, *a, **k)
        draws.append((self, self.obs_latency_range, self.obs_latency_steps, self.action_latency_steps,
                      self.scales.mass_scale))
        return obs

    monkeypatch.setattr(SimCore, "reset", recording_reset)
    cfg = dataclasses.replace(HOPPER, steps=600, eval_every=600, perturbation_ramp=400,
                              perturbations={"obs_latency_steps": [0, 2], "action_latency_steps": [0, 1],
                                             "mass_scale": [0.8, 1.2]})
    train(cfg, tmp_path, **QUIET)
    core = draws[0][0]  # the training env is reset first; the evaluations' envs are others
    training = [d[1:] for d in draws if d[0] is core]
    assert len(training) > 10
    assert training[0] == ((0, 0), 0, 0, 1.0)  # the episode at step 0: nominal
    ranges = [d[0] for d in training]
    assert (0, 1) in ranges and (0, 2) in ranges  # widening as the episodes start later
    assert all(lo <= k <= hi for (lo, hi), k, _, _ in training)
    assert {k for (lo, hi), k, _, _ in training if (lo, hi) == (0, 2)} == {0, 1, 2}  # full: every latency drawn


@pytest.mark.timeout(300)
def test_a_run_stopped_inside_the_ramp_resumes_as_the_uninterrupted_run(tmp_path):
    # with a privileged critic: its state keeps its width while the action latency range widens
    cfg = dataclasses.replace(HOPPER, perturbation_ramp=500, privileged_critic=True)
    train(cfg, tmp_path / "whole", **QUIET)
    train(dataclasses.replace(cfg, steps=350), tmp_path / "split", **QUIET)  # stops mid-episode, inside the ramp
    train(cfg, tmp_path / "split", **QUIET)  # the replay must reset with the episode's start step's ramp
    assert [int(r[0]) for r in table(tmp_path / "whole")] == list(range(0, 601, 100))
    assert table(tmp_path / "split") == table(tmp_path / "whole")
    train(dataclasses.replace(cfg, perturbation_ramp=0), tmp_path / "full", **QUIET)
    assert table(tmp_path / "full") != table(tmp_path / "whole")  # the ramp changes what training experiences


def test_qmlp_train_refuses_a_ramp_without_perturbations_before_training(tmp_path, capsys):
    from qmlp_ros.cli.main import main

    assert main(["train", "--env", "Pendulum-v1", "--perturbation-ramp", "100", "--out", str(tmp_path / "r")]) == 2
    assert "--perturbation-ramp 100 ramps the training perturbations, but none is given" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing written

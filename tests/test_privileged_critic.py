"""The privileged critic (asymmetric actor-critic, `--privileged-critic`): the critics see what only
the simulator knows, the actor (and so the policy file) sees what it always sees.

- SimCore.privileged_state is what it says: the undelayed, noise-free observation, the actions in
  the latency line (the ones MuJoCo applies next), the episode's latencies and dynamics scales;
- the critics read [actor input | privileged state] and the actor only its own columns;
- a run with it is reproducible and resumable, and its policy file is an ordinary one;
- without it, nothing changes (tests/test_trainer_fixtures.py pins progress.csv byte for byte;
  here: no config.json key, critics as wide as the actor's input).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from policies.policy_file import load_policy
from sim_bridge.core import SimCore
from tests.train_helpers import DETERMINISTIC
from training.config import TrainConfig
from training.progress import PERTURBED_COLUMNS, read_progress
from training.trainer import Trainer, train

PERTURBED = {"obs_latency_steps": [0, 2], "action_latency_steps": [0, 1], "mass_scale": [0.8, 1.2],
             "friction_scale": [0.8, 1.2], "obs_noise": 0.01}
# episodes of 250 steps: a run stopped at 500 stops at an episode end and a checkpoint
CFG = dict(env="HalfCheetah-v5", algo="td3", actor="qmlp", seed=3, steps=1000, start_steps=500, batch_size=32,
           hidden=16, critic_hidden=32, eval_every=250, eval_episodes=1, checkpoint_every=500, buffer_size=5000,
           obs_history=3, perturbations=PERTURBED, privileged_critic=True, env_kwargs={"max_episode_steps": 250})
QUIET = dict(progress_bar=False, log=lambda *a, **k: None)


def test_privileged_state_is_the_simulators_truth():
    core = SimCore("HalfCheetah-v5", obs_noise=0.1, obs_latency_steps=2, action_latency_steps=(0, 1),
                   dynamics=None, seed=1)
    core.set_latency(2, 1)
    core.reset(seed=1)
    assert core.privileged_dim == 17 + 6 * 1 + 5
    a0, a1 = np.full(6, 0.25), np.full(6, -0.5)
    r0 = core.step(a0)
    p = core.privileged_state()
    np.testing.assert_array_equal(p[:17], r0.raw_obs)  # now, before latency and noise
    assert not np.allclose(r0.obs, r0.raw_obs)  # what the policy saw is delayed and noisy
    np.testing.assert_array_equal(r0.applied_action, np.zeros(6))  # 1 step of action latency
    np.testing.assert_array_equal(p[17:23], a0)  # a0 is in the line: MuJoCo applies it next
    np.testing.assert_array_equal(p[23:], [2, 1, 1.0, 1.0, 1.0])
    r1 = core.step(a1)
    np.testing.assert_array_equal(r1.applied_action, a0)
    np.testing.assert_array_equal(core.privileged_state()[17:23], a1)


def test_without_latency_range_the_line_part_is_empty():
    core = SimCore("HalfCheetah-v5", dynamics=None)
    core.reset(seed=0)
    assert core.privileged_dim == 17 + 5
    np.testing.assert_array_equal(core.privileged_state()[17:], [0, 0, 1.0, 1.0, 1.0])


def test_critics_read_the_privileged_columns_and_the_actor_its_own(tmp_path):
    t = Trainer(TrainConfig(**CFG), tmp_path / "r", progress_bar=False, log=lambda *a, **k: None)
    core = t.runs[0].core
    assert t.obs_width == 63 + core.privileged_dim == t.agent.obs_dim
    assert t.agent.actor_in == t.spec.input_dim == 63
    assert t.agent.critic.flat.p[next(iter(t.agent.critic.flat.p))].shape[1] == 63 + core.privileged_dim + 6
    plain = Trainer(TrainConfig(**{**CFG, "privileged_critic": False}), tmp_path / "p", progress_bar=False,
                    log=lambda *a, **k: None)
    assert plain.obs_width == plain.agent.obs_dim == plain.agent.actor_in == 63
    assert "privileged_critic" not in TrainConfig(**{**CFG, "privileged_critic": False}).to_json_dict()


def table(run_dir) -> list[tuple]:
    return [tuple(r[c] for c in DETERMINISTIC + PERTURBED_COLUMNS) for r in read_progress(run_dir / "progress.csv")]


@pytest.mark.timeout(300)
def test_privileged_run_is_reproducible_resumable_and_ships_an_ordinary_policy(tmp_path):
    train(TrainConfig(**CFG), tmp_path / "whole", **QUIET)
    train(TrainConfig(**{**CFG, "steps": 500}), tmp_path / "split", **QUIET)  # ends at an episode end
    train(TrainConfig(**CFG), tmp_path / "split", **QUIET)  # resumes from that checkpoint
    whole = table(tmp_path / "whole")
    assert table(tmp_path / "split") == whole
    plain_dir = tmp_path / "plain"
    train(TrainConfig(**{**CFG, "privileged_critic": False}), plain_dir, **QUIET)
    assert table(plain_dir)[-1] != whole[-1]  # the critic's input changed what was learned
    assert json.loads((tmp_path / "whole" / "config.json").read_text())["privileged_critic"] is True
    pol = load_policy(tmp_path / "whole" / "last.safetensors", obs_dim=17, act_dim=6)
    assert pol.card.input_dim == 63 and pol.tensors["l1.weight"].shape == (16, 63)

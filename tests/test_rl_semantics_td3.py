"""TD3 against its definition (Fujimoto et al. 2018): delayed actor and target updates, target
policy smoothing with clipped noise, clipped double Q-learning (the min of the two critics).

Each is read off one update of a small agent whose critics are set by hand (tests/rl_helpers.py),
through what a user of the agent sees: its checkpoint state and its reported critic loss.
"""

from __future__ import annotations

import pytest
import torch

from tests.rl_helpers import (
    action_critics,
    constant_critics,
    hand_batch,
    make_agent,
    random_batch,
    set_nets,
    zeros_like,
)


def nets(agent) -> dict[str, torch.Tensor]:
    """Each network's parameters as one flat vector, from the checkpoint state."""
    d = agent.state_dict()
    return {n: torch.cat([v.flatten() for v in d[n].values()]) for n in ("actor", "actor_target", "critic", "critic_target")}


def test_actor_and_targets_change_only_every_policy_delay_updates():
    agent = make_agent("td3", policy_delay=3)
    for update in range(1, 7):
        before = nets(agent)
        agent.update(random_batch(seed=update))
        after = nets(agent)
        assert not torch.equal(before["critic"], after["critic"]), f"update {update}: the critics learn every update"
        delayed = update % 3 == 0
        for name in ("actor", "actor_target", "critic_target"):
            changed = not torch.equal(before[name], after[name])
            assert changed == delayed, f"update {update}: {name} {'changed' if changed else 'unchanged'}"


def test_target_policy_noise_is_clipped_at_noise_clip_times_the_action_scale():
    """Target critics Q'(s, a) = a, target actor 0: y = r + gamma * a' with a' = clip(noise, +-c).

    The action scale is 2, noise_clip 0.25, so c = 0.5; the noise std (1e4 * scale) puts every
    draw far past the clip, so a' = +-0.5 on every row: with Q = 0, gamma = 1, r = 0 the loss is
    mean(a'^2) for each critic, 2 * 0.25 = 0.5. Unclipped it would be the bounds', 2 * 4 = 8;
    clipped at noise_clip without the scale, 2 * 0.0625 = 0.125.
    """
    agent = make_agent("td3", gamma=1.0, target_noise=1e4, noise_clip=0.25)
    d = agent.state_dict()
    set_nets(agent, critic=zeros_like(d["critic"]), critic_target=action_critics(d["critic"]),
             actor_target=zeros_like(d["actor_target"]))
    agent.update(hand_batch([0.0] * 256, [1.0] * 256))
    assert float(agent.losses()["critic_loss"][0]) == pytest.approx(0.5, rel=1e-6)


@pytest.mark.parametrize("targets", [(5.0, 3.0), (3.0, 5.0)])
def test_target_takes_the_min_of_the_two_target_critics(targets):
    """Q_1 = Q_2 = 0, target critics 5 and 3 in either order; r = 1, gamma 0.5: y = 1 + 0.5 * 3 = 2.5.

    Critic loss = 2 * 2.5^2 = 12.5 (the max would give 2 * 3.5^2 = 24.5, the mean 2 * 3^2 = 18).
    """
    agent = make_agent("td3", gamma=0.5)
    d = agent.state_dict()
    set_nets(agent, critic=zeros_like(d["critic"]), critic_target=constant_critics(*targets, d["critic"]))
    agent.update(hand_batch([1.0] * 8, [1.0] * 8))
    assert float(agent.losses()["critic_loss"][0]) == pytest.approx(12.5, rel=1e-6)

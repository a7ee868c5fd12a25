"""`qmlp eval` on policies whose returns are known exactly, with and without the paper's noise.

The probe env has a constant zero observation and rewards -sum(a^2) of the action the
simulator receives, for PROBE_STEPS steps. A policy with zero weights but for the head bias
outputs tanh(bias) whatever it sees; one with only a linear branch outputs tanh(w s). Their
returns, with noise, follow from the noise streams (sim_bridge.noise), replayed here.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from policies.arch import ActorSpec
from policies.policy_file import PolicyCard, save_policy
from sim_bridge.core import episode_seed
from sim_bridge.noise import ActionNoise, ObservationNoise

PROBE_ID = "QmlpProbe-v0"
PROBE_STEPS = 50
OBS_DIM = 2


class ProbeEnv(gym.Env):
    """Observation: zeros(2). Action: 1 value in [-1, 1]. Reward: -a^2. Truncated after PROBE_STEPS."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS_DIM), {}

    def step(self, action):
        return np.zeros(OBS_DIM), -float(np.sum(np.square(action))), False, False, {}


def register_probe_env() -> None:
    if PROBE_ID not in gym.registry:
        gym.register(PROBE_ID, entry_point=ProbeEnv, max_episode_steps=PROBE_STEPS)


register_probe_env()


def probe_policy(path, kind: str = "mlp", bias: float = 0.0, linear: float = 0.0, algo: str = "td3") -> str:
    """A policy file for the probe env: action = tanh(bias + linear * sum(obs)), exactly."""
    import torch

    from policies.networks import Actor

    spec = ActorSpec.build(kind, OBS_DIM, 1, hidden=4, n_f=1 if kind in ("qmlp", "lqmlp") else None, algo=algo)
    actor = Actor(spec, [-1.0], [1.0])
    sd = {k: torch.zeros_like(v) for k, v in actor.state_dict().items()}
    sd["action_scale"], sd["action_offset"] = torch.ones(1), torch.zeros(1)
    sd["mlp_heads.mu.bias"] = torch.tensor([bias])
    if linear:
        sd["L.mu.weight"] = torch.full((1, OBS_DIM), linear)
    save_policy(path, PolicyCard(PROBE_ID, spec, [-1.0], [1.0]), sd)
    return str(path)


def expected_action_noise_return(action: float, sigma: float, seed: int) -> float:
    """-sum of (clip(a + clip(N(0, sigma), -.5, .5), -1, 1))^2 over one episode's noise stream."""
    noise = ActionNoise(sigma, [-1.0], [1.0], seed)
    return -sum(float(noise(np.array([action]))[0] ** 2) for _ in range(PROBE_STEPS))


def expected_obs_noise_return(w: float, sigma: float, seed: int) -> float:
    """-sum of tanh(w * sum(s + noise))^2: the policy sees a noisy observation at reset and each step."""
    noise = ObservationNoise(sigma, seed)
    return -sum(float(np.tanh(w * noise(np.zeros(OBS_DIM)).sum()) ** 2) for _ in range(PROBE_STEPS))


def eval_json(capsys, *argv) -> dict:
    from qmlp_ros.cli.main import main

    assert main(["eval", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_constant_policy_without_noise(tmp_path, capsys):
    pol = probe_policy(tmp_path / "p.safetensors", bias=0.5)
    out = eval_json(capsys, pol, "--episodes", "3")
    assert out["env"] == PROBE_ID  # the default env is the card's
    a = np.tanh(np.float32(0.5))
    assert out["returns"] == pytest.approx([-PROBE_STEPS * a**2] * 3, rel=1e-5)
    assert out["lengths"] == [PROBE_STEPS] * 3


@pytest.mark.parametrize("sigma", [0.05, 0.25, 1.0])
def test_eval_action_noise_known_returns(tmp_path, capsys, sigma):
    # action 0.9 near the bound 1: noise is clipped at +-0.5 and then at the bound
    pol = probe_policy(tmp_path / "p.safetensors", bias=float(np.arctanh(0.9)))
    out = eval_json(capsys, pol, "--episodes", "3", "--seed", "4", "--action-noise", str(sigma))
    a = float(np.tanh(np.float32(np.arctanh(0.9))))
    want = [expected_action_noise_return(a, sigma, episode_seed(4, i)) for i in range(3)]
    assert out["returns"] == pytest.approx(want, rel=1e-5)
    assert len(set(out["returns"])) == 3  # each episode has its own noise


def test_eval_obs_noise_known_returns(tmp_path, capsys):
    pol = probe_policy(tmp_path / "p.safetensors", kind="lmlp", linear=3.0)
    quiet = eval_json(capsys, pol, "--episodes", "2")
    assert quiet["returns"] == [0.0, 0.0]  # tanh(3 * 0) = 0
    out = eval_json(capsys, pol, "--episodes", "2", "--obs-noise", "0.05")
    want = [expected_obs_noise_return(3.0, 0.05, episode_seed(0, i)) for i in range(2)]
    assert out["returns"] == pytest.approx(want, rel=1e-4)
    assert all(r < 0 for r in out["returns"])
    again = eval_json(capsys, pol, "--episodes", "2", "--obs-noise", "0.05")
    assert again["returns"] == out["returns"]  # seeded: the same command, the same numbers


def test_eval_human_output(tmp_path, capsys):
    from qmlp_ros.cli.main import main

    pol = probe_policy(tmp_path / "p.safetensors", bias=0.0)
    assert main(["eval", pol, "--episodes", "2", "--action-noise", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "action noise 0.1" in out and "episode   1 (seed 1)" in out and "mean return" in out


def test_eval_errors_are_one_line(tmp_path, capsys):
    from qmlp_ros.cli.main import main

    pol = probe_policy(tmp_path / "p.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a policy at all")
    cases = [
        ([str(tmp_path / "missing.safetensors")], "no such file"),
        ([str(tmp_path / "junk.safetensors")], "not a policy file"),
        ([pol, "--env", "Pendulum-v1"], "made for obs_dim 2, act_dim 1 (QmlpProbe-v0); this needs obs_dim 3, act_dim 1"),
        ([pol, "--env", "NoSuchEnv-v0"], "cannot make env"),
        ([pol, "--action-noise", "-1"], "sigma >= 0"),
        ([pol, "--episodes", "0"], "--episodes must be >= 1"),
    ]
    for argv, msg in cases:
        assert main(["eval", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, err

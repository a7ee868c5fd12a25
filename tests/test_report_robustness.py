"""Tables III and IV: the arithmetic on injected results, and end to end on known policies."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim_bridge.core import episode_seed
from training.robustness import NoiseEval, gain_rows, seed_means, to_markdown

from .test_eval import PROBE_ID, expected_action_noise_return, probe_policy


def ev(env, actor, seed, kind, sigma, ret, algo="td3"):
    return NoiseEval(env, algo, actor, seed, kind, sigma, ret, 0.0, [ret])


def test_gain_is_per_env_seed_means_then_mean_over_envs():
    evals = [
        # env A: Q-MLP seeds 100, 140 (mean 120) vs MLP 100 -> +20 %; at 0.1: 90 vs 60 -> +50 %
        ev("A", "qmlp", 0, "none", 0.0, 100), ev("A", "qmlp", 1, "none", 0.0, 140), ev("A", "mlp", 0, "none", 0.0, 100),
        ev("A", "qmlp", 0, "action", 0.1, 80), ev("A", "qmlp", 1, "action", 0.1, 100), ev("A", "mlp", 0, "action", 0.1, 60),
        # env B, negative returns: -50 vs -100 -> +50 %; at 0.1: -300 vs -200 -> -50 %
        ev("B", "qmlp", 0, "none", 0.0, -50), ev("B", "mlp", 0, "none", 0.0, -100),
        ev("B", "qmlp", 0, "action", 0.1, -300), ev("B", "mlp", 0, "action", 0.1, -200),
        # observation noise only for A
        ev("A", "qmlp", 0, "obs", 0.02, 110), ev("A", "mlp", 0, "obs", 0.02, 100),
    ]
    (row,) = gain_rows(evals, "action")
    assert row.levels == (0.0, 0.1)
    assert row.per_env["A"] == pytest.approx([0.2, 0.5])
    assert row.per_env["B"] == pytest.approx([0.5, -0.5])
    assert row.mean == pytest.approx([0.35, 0.0])
    (obs,) = gain_rows(evals, "obs")
    # A's seed 1 ran no obs-noise level; the noise-free column still averages both of its seeds
    assert obs.per_env["A"] == pytest.approx([0.2, 0.1])
    assert obs.per_env["B"] == [0.5, None] and obs.mean == pytest.approx([0.35, 0.1])
    means = seed_means(evals, "action")
    assert means[("A", "td3", "qmlp", 0.0)] == (120.0, 20.0, 2)
    md = to_markdown(evals, 10)
    assert "| **mean over 2 envs** | **35.00%** | **0.00%** |" in md
    assert "| B | 50.00% | n/a |" in md


def test_no_baseline_gives_no_table():
    evals = [ev("A", "qmlp", 0, "none", 0.0, 1.0), ev("A", "qmlp", 0, "action", 0.1, 1.0)]
    assert gain_rows(evals, "action") == []
    assert "no actor has MLP runs" in to_markdown(evals, 1)


def fake_run(root, actor, seed, bias):
    d = root / f"{PROBE_ID}-td3-{actor}-s{seed}"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"env": PROBE_ID, "algo": "td3", "actor": actor, "seed": seed}))
    probe_policy(d / "best.safetensors", kind=actor, bias=bias)
    return d


def test_robustness_cli_known_policies(tmp_path, capsys):
    """MLP seeds act 0.8 and 0.6, Q-MLP seeds 0.4 and 0.2 (constant actions): the probe's returns are known."""
    from qmlp_ros.cli.main import main

    acts = {("mlp", 0): 0.8, ("mlp", 1): 0.6, ("qmlp", 0): 0.4, ("qmlp", 1): 0.2}
    for (actor, seed), a in acts.items():
        fake_run(tmp_path / "runs", actor, seed, float(np.arctanh(a)))
    episodes = 2
    assert main(["robustness", str(tmp_path / "runs"), "--episodes", str(episodes), "--json",
                 "--out", str(tmp_path / "rob")]) == 0
    out = json.loads(capsys.readouterr().out)
    got = {(e["actor"], e["seed"], e["kind"], e["sigma"]): e["mean_return"] for e in out["evaluations"]}
    assert len(got) == 4 * (1 + 5 + 5)

    def exact(a, sigma):  # the mean over the episodes of one policy at one action-noise level
        a = float(np.tanh(np.float32(np.arctanh(a))))
        return np.mean([expected_action_noise_return(a, sigma, episode_seed(0, i)) for i in range(episodes)])

    for (actor, seed), a in acts.items():
        assert got[(actor, seed, "none", 0.0)] == pytest.approx(-50 * a**2, rel=1e-5)
        assert got[(actor, seed, "action", 0.15)] == pytest.approx(exact(a, 0.15), rel=1e-5)
        assert got[(actor, seed, "obs", 0.03)] == pytest.approx(-50 * a**2, rel=1e-5)  # constant: obs noise is moot
    (action_row,) = [r for r in out["gains"]["action"]]
    mlp = lambda s: np.mean([exact(0.8, s), exact(0.6, s)])  # noqa: E731
    qmlp = lambda s: np.mean([exact(0.4, s), exact(0.2, s)])  # noqa: E731
    for i, s in enumerate(action_row["levels"]):
        want = (qmlp(s) - mlp(s)) / abs(mlp(s))
        assert action_row["mean"][i] == pytest.approx(want, rel=1e-4), s
    assert action_row["mean"][0] == pytest.approx(1 - (0.16 + 0.04) / (0.64 + 0.36), rel=1e-5)  # +80 %
    (obs_row,) = out["gains"]["obs"]
    assert obs_row["mean"] == pytest.approx([0.8] * 6, rel=1e-5)
    assert (tmp_path / "rob" / f"robustness-{PROBE_ID}-td3.png").read_bytes()[:4] == b"\x89PNG"
    assert "Table III" in (tmp_path / "rob" / "robustness.md").read_text()


def test_robustness_needs_best_checkpoint(tmp_path, capsys):
    from qmlp_ros.cli.main import main

    d = fake_run(tmp_path, "mlp", 0, 0.0)
    (d / "best.safetensors").unlink()
    assert main(["robustness", str(d)]) == 2
    assert "no best.safetensors" in capsys.readouterr().err

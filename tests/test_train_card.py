"""The card says how a policy was trained (issue 17): `qmlp policy info` shows it, `qmlp sim` warns when
a run's perturbations lie outside it, and `qmlp report` tabulates either evaluation of progress.csv."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess

import pytest

from qmlp_ros.cli.main import main
from qmlp_ros.cli.sim_cmd import warn_untrained
from qmlp_ros.testing import random_policy
from sim_bridge.params import BridgeConfig, outside_training
from tests.ros_helpers import qmlp_cmd

ROBUST = {"obs_latency_steps": [0, 2], "action_latency_steps": [0, 1], "mass_scale": [0.8, 1.2],
          "friction_scale": [0.8, 1.2]}


def test_policy_info_shows_the_training_perturbations_and_history(tmp_path, capsys):
    pol = random_policy(tmp_path / "r.safetensors", "HalfCheetah-v5", "qmlp", obs_history=3,
                        train_perturbations=ROBUST)
    assert main(["policy", "info", str(pol)]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "trained under:" in x)
    for phrase in ("obs_latency_steps 0-2", "action_latency_steps 0-1", "mass_scale 0.8-1.2", "friction_scale 0.8-1.2"):
        assert phrase in line
    assert "obs history: 3: the last 3 observations and 2 actions (63 inputs)" in out
    two = random_policy(tmp_path / "h2.safetensors", "HalfCheetah-v5", "qmlp", obs_history=2, train_perturbations=ROBUST)
    assert main(["policy", "info", str(two)]) == 0
    assert "obs history: 2: the last 2 observations and 1 action (40 inputs)" in capsys.readouterr().out
    assert main(["policy", "info", str(pol), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["train_perturbations"] == ROBUST and d["obs_history"] == 3 and d["spec"]["obs_history"] == 3
    old = random_policy(tmp_path / "n.safetensors", "HalfCheetah-v5", "mlp")  # a card from before: none recorded
    assert main(["policy", "info", str(old)]) == 0
    out = capsys.readouterr().out
    assert "trained under: not recorded" in out and "obs history: 1 (the observation alone)" in out


def test_outside_training_names_each_perturbation_beyond_the_card():
    def run(**kw):
        return dataclasses.replace(BridgeConfig(), **kw)

    dt = 0.05
    assert outside_training(run(obs_latency_steps=1, action_latency_steps=1, mass_scale=(0.9, 1.1)), ROBUST, dt) == []
    assert outside_training(run(obs_latency_ms=100.0), ROBUST, dt) == []  # 100 ms = 2 steps of 50 ms
    assert outside_training(run(obs_latency_steps=3), ROBUST, dt) == ["obs_latency 3 steps (trained: 0-2)"]
    assert outside_training(run(mass_scale=(0.7, 1.3), action_noise=0.1), ROBUST, dt) == [
        "action_noise 0.1 (trained: 0)", "mass_scale [0.7, 1.3] (trained: [0.8, 1.2])"]
    assert outside_training(run(obs_latency_steps=1), None, dt) == ["obs_latency 1 steps (trained: 0-0)"]
    assert outside_training(run(), None, dt) == []  # a nominal run is within any training
    assert outside_training(run(period_jitter=0.1), ROBUST, dt)[0].startswith("period_jitter 0.1")


def test_warn_untrained_prints_one_line(tmp_path, capsys):
    from policies.policy_file import load_policy

    card = load_policy(random_policy(tmp_path / "r.safetensors", train_perturbations=ROBUST)).card
    assert warn_untrained(dataclasses.replace(BridgeConfig(), obs_latency_steps=2), card, 0.05) == []
    assert capsys.readouterr().err == ""
    warn_untrained(dataclasses.replace(BridgeConfig(), obs_latency_steps=4, friction_scale=(0.5, 1.0)), card, 0.05)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning: this run's perturbations lie outside what the policy was trained " \
        "for: obs_latency 4 steps (trained: 0-2); friction_scale [0.5, 1] (trained: [0.8, 1.2])" in err


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_qmlp_sim_warns_before_it_runs(ros_domain, tmp_path):
    pol = random_policy(tmp_path / "r.safetensors", train_perturbations={"obs_latency_steps": [0, 1]})
    r = subprocess.run(qmlp_cmd("sim", "--policy", str(pol), "--episodes", "1", "--max-episode-steps", "20",
                                "--no-record", "--obs-latency-steps", "2"),
                       capture_output=True, text=True, timeout=110, cwd=tmp_path,
                       env=os.environ | {"PYTHONUNBUFFERED": "1"})
    assert r.returncode == 0, r.stdout + r.stderr
    assert "warning: this run's perturbations lie outside what the policy was trained for: " \
           "obs_latency 2 steps (trained: 0-1)" in r.stderr
    assert "episode 0: return" in r.stdout  # a warning, not a refusal
    ok = subprocess.run(qmlp_cmd("sim", "--policy", str(pol), "--episodes", "1", "--max-episode-steps", "20",
                                 "--no-record", "--obs-latency-steps", "1"),
                        capture_output=True, text=True, timeout=110, cwd=tmp_path)
    assert ok.returncode == 0 and "warning" not in ok.stderr, ok.stderr


# --- qmlp report --evaluation ---------------------------------------------------------------------
def write_run(d, actor: str, seed: int, nominal: list[float], perturbed: list[float] | None) -> None:
    d.mkdir(parents=True)
    cfg = {"env": "HalfCheetah-v5", "algo": "td3", "actor": actor, "seed": seed, "eval_every": 1000}
    (d / "config.json").write_text(json.dumps(cfg))
    cols = ["step", "eval_mean_return", "eval_std_return", "eval_mean_length"]
    cols += ["perturbed_mean_return", "perturbed_std_return", "perturbed_mean_length"] if perturbed else []
    rows = [",".join(cols)]
    for i, v in enumerate(nominal):
        rows.append(",".join(map(str, [i * 1000, v, 0, 1000] + ([perturbed[i], 0, 1000] if perturbed else []))))
    (d / "progress.csv").write_text("\n".join(rows) + "\n")


def test_report_tabulates_either_evaluation(tmp_path, capsys):
    write_run(tmp_path / "q", "qmlp", 0, [0, 1000, 2000], [0, 500, 1500])
    write_run(tmp_path / "m", "mlp", 0, [0, 1000, 1000], [0, 250, 500])
    assert main(["report", str(tmp_path / "q"), str(tmp_path / "m")]) == 0
    nominal = capsys.readouterr().out
    assert "| Q-MLP | 2000.00 | 1000.00 | 100.00% |" in nominal
    assert main(["report", str(tmp_path / "q"), str(tmp_path / "m"), "--evaluation", "perturbed",
                 "--out", str(tmp_path / "out")]) == 0
    perturbed = capsys.readouterr().out
    assert "every figure is of the perturbed evaluation" in perturbed
    assert "| Q-MLP | 1500.00 | 500.00 | 200.00% |" in perturbed
    assert list((tmp_path / "out").glob("*.png"))
    write_run(tmp_path / "plain", "mlp", 1, [0, 10], None)
    assert main(["report", str(tmp_path / "plain"), "--evaluation", "perturbed"]) == 2
    assert "no perturbed_mean_return column; the run was trained without perturbations" in capsys.readouterr().err


def test_qmlp_eval_takes_the_loop_perturbations_and_the_cards(tmp_path, capsys):
    from training.evaluate import evaluate_policy_file

    pol = random_policy(tmp_path / "r.safetensors", obs_history=2, train_perturbations=ROBUST)
    assert main(["eval", str(pol), "--episodes", "2", "--seed", "7", "--training-perturbations", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["perturbations"] == ROBUST
    want = evaluate_policy_file(pol, episodes=2, seed=7, perturbations=ROBUST)
    assert got["returns"] == want.returns.tolist()
    assert main(["eval", str(pol), "--episodes", "2", "--seed", "7", "--obs-latency-steps", "1", "--json"]) == 0
    one = json.loads(capsys.readouterr().out)
    assert one["perturbations"] == {"obs_latency_steps": [1]}
    assert one["returns"] == evaluate_policy_file(pol, episodes=2, seed=7,
                                                  perturbations={"obs_latency_steps": 1}).returns.tolist()
    assert one["returns"] != evaluate_policy_file(pol, episodes=2, seed=7).returns.tolist()
    assert main(["eval", str(pol), "--obs-latency-steps", "2", "1"]) == 2
    assert "--obs-latency-steps range [2, 1] has hi < lo" in capsys.readouterr().err

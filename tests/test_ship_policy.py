"""scripts/ship_policy.py writes a robust run's .command with the flags that made it: parsed back by
`qmlp train`'s parser they give the run's observation history, privileged critic, perturbations and ramp."""

from __future__ import annotations

import importlib.util
import shlex
from pathlib import Path

from qmlp_ros.cli.main import build_parser
from qmlp_ros.cli.train_cmd import perturbations_of

ROBUST = {"env": "HalfCheetah-v5", "algo": "td3", "actor": "qmlp", "steps": 300000, "seed": 0, "obs_history": 5,
          "privileged_critic": True, "perturbations": {"obs_latency_steps": [0, 2], "action_latency_steps": [0, 1],
                                                       "mass_scale": [0.8, 1.2], "friction_scale": [0.8, 1.2]},
          "perturbation_ramp": 100000}


def ship_policy():
    spec = importlib.util.spec_from_file_location("ship_policy", Path(__file__).parents[1] / "scripts/ship_policy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_robust_runs_flags_parse_back_to_its_settings():
    flags = ship_policy().perturbation_flags(ROBUST)
    args = build_parser().parse_args(["train", "--env", "HalfCheetah-v5", "--out", "x", *shlex.split(flags)])
    assert args.obs_history == 5 and args.privileged_critic is True and args.perturbation_ramp == 100000
    assert perturbations_of(args) == ROBUST["perturbations"]


def test_a_nominal_run_has_none():
    assert ship_policy().perturbation_flags({"obs_history": 1, "privileged_critic": False, "perturbations": {}}) == ""

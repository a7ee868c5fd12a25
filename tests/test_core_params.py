"""The bridge's parameter conversion and validation, without ROS."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from qmlp_common.field_docs import field_docs
from sim_bridge.params import FIELDS, BridgeConfig, EnvLimits, config_from_values, problems

ENV = EnvLimits(act_dim=2, low=(-1.0, -1.0), high=(1.0, 1.0), dt=0.05, mujoco=True)


def test_defaults_are_valid():
    assert problems(BridgeConfig(), ENV) == []


def test_integers_accepted_for_doubles():
    cfg = config_from_values({"rate_factor": 1, "mass_scale": [1, 2], "use_sim_time": False})
    assert cfg.rate_factor == 1.0 and cfg.mass_scale == (1.0, 2.0)


@pytest.mark.parametrize("values, message", [
    ({"rate_factor": "fast"}, "rate_factor must be a number, got 'fast'"),
    ({"seed": 1.5}, "seed must be an integer"),
    ({"mass_scale": "1.0"}, "mass_scale must be a list of numbers"),
])
def test_wrong_types_name_the_value(values, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        config_from_values(values)


@pytest.mark.parametrize("change, message", [
    ({"mode": "fast"}, "mode must be one of lockstep, realtime"),
    ({"rate_factor": 0.0}, "rate_factor must be a number > 0"),
    ({"watchdog_timeout": -1.0}, "watchdog_timeout must be seconds > 0"),
    ({"safe_action": (0.0,)}, "safe_action has 1 values, the env expects 2"),
    ({"safe_action": (0.0, 3.0)}, "safe_action[1] = 3 lies outside the action bounds [-1, 1]"),
    ({"action_noise": -0.1}, "action_noise must be a sigma >= 0"),
    ({"obs_latency_steps": -1}, "obs_latency_steps must be >= 0"),
    ({"drop_prob": 1.5}, "drop_prob must be in [0, 1]"),
    ({"period_jitter": 0.7}, "period_jitter must be a fraction of the period in [0, 0.5)"),
    ({"mass_scale": (1.2, 0.8)}, "mass_scale must be [lo, hi] with 0 < lo <= hi"),
    ({"gear_scale": (1.0, 1.0, 1.0)}, "gear_scale must be a list [lo, hi] of two numbers"),
    ({"pause_step_count": 0}, "pause_step_count must be >= 1"),
    ({"episodes": -2}, "episodes must be >= 0"),
])
def test_problems_say_what_is_wrong(change, message):
    found = problems(config_from_values(change), ENV)
    assert any(message in p for p in found), found


def test_dynamics_refused_without_mujoco():
    box2d = EnvLimits(4, (-1.0,) * 4, (1.0,) * 4, 0.02, mujoco=False)
    assert problems(config_from_values({"friction_scale": [0.5, 1.5]}), box2d)


def test_every_parameter_documented_in_the_node_manual():
    docs = field_docs(BridgeConfig)
    assert set(docs) == set(FIELDS)
    manual = (Path(__file__).parents[1] / "sim_bridge" / "node.py").read_text()
    for name in FIELDS:
        assert re.search(rf"^\| {name} +\|", manual, re.M), f"{name} missing from node.py's parameter table"

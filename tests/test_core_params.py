"""The bridge's parameter conversion and validation, without ROS."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from qmlp_common.field_docs import field_docs
from sim_bridge.params import (
    FIELDS,
    PERTURBATIONS,
    BridgeConfig,
    EnvLimits,
    changed,
    config_from_values,
    format_default,
    markdown_table,
    perturbations,
    problems,
    ros_type,
)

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


def marked_table(text: str) -> str:
    """The text between the <!-- params:begin ... --> and <!-- params:end --> lines."""
    begin = text.index("\n", text.index("<!-- params:begin")) + 1
    return text[begin:text.index("<!-- params:end -->")].strip()


def test_every_parameter_documented_in_the_node_manual():
    docs = field_docs(BridgeConfig)
    assert set(docs) == set(FIELDS)
    manual = (Path(__file__).parents[1] / "sim_bridge" / "node.py").read_text()
    assert marked_table(manual) == markdown_table(), "regenerate it: python -m sim_bridge.params"
    for name in FIELDS:
        assert f"| `{name}` | {ros_type(name)} | {format_default(FIELDS[name].default)} | {docs[name]} |" in manual


def test_table_types_and_defaults():
    assert [ros_type(k) for k in ("mode", "seed", "rate_factor", "safe_action", "mass_scale", "wait_for_policy")] == \
        ["string", "int", "double", "double[]", "double[2]", "bool"]
    assert [format_default(v) for v in ("lockstep", 0.5, (), (1.0, 1.0), True)] == \
        ["lockstep", "0.5", "[]", "[1.0, 1.0]", "true"]


def test_perturbations_and_changed_fields():
    cfg = config_from_values({"obs_latency_ms": 20, "mass_scale": [0.9, 1.1], "seed": 3, "drop_prob": 0.0})
    assert perturbations(cfg) == {"obs_latency_ms": 20.0, "mass_scale": [0.9, 1.1]}
    assert changed(cfg) == {"seed": 3, "obs_latency_ms": 20.0, "mass_scale": (0.9, 1.1)}
    assert set(PERTURBATIONS) <= set(FIELDS)
    assert {"obs_latency_ms", "action_latency_ms"} <= set(PERTURBATIONS)


def test_limits_of_an_env_info():
    from sim_bridge.envs import env_info

    lim = EnvLimits.of(env_info("Pendulum-v1"))
    assert (lim.act_dim, lim.low, lim.high, lim.mujoco) == (1, (-2.0,), (2.0,), False)
    assert problems(config_from_values({"gear_scale": [0.5, 1.5]}), lim)

"""`qmlp sim`'s bridge flags are BridgeConfig's fields: every flag a user types today still does the
same, the bridge hears exactly the settings given, and the help says what the bridge does. No ROS."""

from __future__ import annotations

import argparse
import json

import pytest
import yaml

from qmlp_ros.cli import sim_cmd
from qmlp_ros.cli.errors import CLIError
from qmlp_ros.cli.main import build_parser
from qmlp_ros.launcher import SIM_BRIDGE, SIM_WATCHDOG_TIMEOUT_S, SimConfig, part_commands, run_metadata
from sim_bridge.params import FIELDS, BridgeConfig, config_from_values

PARSER = build_parser()


def sim_args(*argv: str) -> argparse.Namespace:
    return PARSER.parse_args(["sim", *argv])


def bridge_heard(cfg: SimConfig) -> tuple[BridgeConfig, dict]:
    """What the bridge process is started with: its config from the `-p name:=value` arguments, read
    as ROS reads them (YAML), and any other parameters."""
    argv = part_commands(cfg, {})["bridge"]
    params = {}
    for i, a in enumerate(argv):
        if a == "-p":
            k, v = argv[i + 1].split(":=", 1)
            params[k] = yaml.safe_load(v)
    return config_from_values(params), {k: v for k, v in params.items() if k not in FIELDS}


def test_no_flags_is_sim_bridge():
    assert sim_cmd.bridge_of(sim_args()) == SIM_BRIDGE
    assert (SIM_BRIDGE.episodes, SIM_BRIDGE.watchdog_timeout) == (3, SIM_WATCHDOG_TIMEOUT_S) == (3, 1.0)
    heard, other = bridge_heard(SimConfig("HalfCheetah-v5", "p.safetensors", bag="b"))
    assert heard == BridgeConfig(episodes=3, watchdog_timeout=1.0, wait_for_recorder=True,
                                 wait_for_event_subscribers=2) and other == {}


# every flag qmlp sim had before the flags were made from BridgeConfig, with what it set on the bridge
OLD_FLAGS = [
    (["--episodes", "2"], {"episodes": 2}),
    (["--mode", "realtime"], {"mode": "realtime"}),
    (["--seed", "7"], {"seed": 7}),
    (["--rate-factor", "0.5"], {"rate_factor": 0.5}),
    (["--rate-factor", "1"], {}),
    (["--watchdog-timeout", "0.25"], {"watchdog_timeout": 0.25}),
    (["--action-noise", "0.1"], {"action_noise": 0.1}),
    (["--obs-noise", "0.05"], {"obs_noise": 0.05}),
    (["--obs-latency-steps", "2"], {"obs_latency_steps": 2}),
    (["--action-latency-steps", "1"], {"action_latency_steps": 1}),
    (["--drop-prob", "0.2"], {"drop_prob": 0.2}),
    (["--period-jitter", "0.1"], {"period_jitter": 0.1}),
    (["--mass-scale", "0.8", "1.2"], {"mass_scale": (0.8, 1.2)}),
    (["--friction-scale", "0.5", "1.5"], {"friction_scale": (0.5, 1.5)}),
    (["--gear-scale", "0.9", "1.0"], {"gear_scale": (0.9, 1.0)}),
    (["--perturb-seed", "11"], {"perturb_seed": 11}),
    (["--obs-latency-ms", "100"], {"obs_latency_ms": 100.0}),  # new: the bridge had it, qmlp sim did not
    (["--safe-action", "0.1", "-0.1"], {"safe_action": (0.1, -0.1)}),  # new
]


@pytest.mark.parametrize("argv,expected", OLD_FLAGS, ids=[" ".join(a) for a, _ in OLD_FLAGS])
def test_each_flag_sets_its_bridge_parameter(argv, expected):
    bridge = sim_cmd.bridge_of(sim_args(*argv))
    assert bridge == config_from_values(expected, SIM_BRIDGE)
    heard, _ = bridge_heard(SimConfig("HalfCheetah-v5", "p.safetensors", bridge=bridge))
    assert heard == config_from_values(expected | {"wait_for_event_subscribers": 1}, SIM_BRIDGE)


def test_all_old_flags_at_once_and_the_run_metadata():
    argv = [a for flags, _ in OLD_FLAGS[:16] for a in flags if flags != ["--rate-factor", "1"]]
    args = sim_args(*argv, "--max-episode-steps", "50", "--env", "Hopper-v5", "--timeout", "30", "--keep-going")
    bridge = sim_cmd.bridge_of(args)
    expected = {k: v for _, e in OLD_FLAGS[:16] for k, v in e.items()}
    assert bridge == config_from_values(expected, SIM_BRIDGE)
    cfg = SimConfig(args.env, "p.safetensors", bridge=bridge, max_episode_steps=args.max_episode_steps)
    heard, other = bridge_heard(cfg)
    assert other == {"max_episode_steps": 50} and heard.mode == "realtime" and heard.mass_scale == (0.8, 1.2)
    # the run metadata records the settings as before: perturbations as JSON of the ones given
    meta_dict = run_metadata(cfg)
    assert (meta_dict["mode"], meta_dict["seed"], meta_dict["episodes"]) == ("realtime", 7, 2)
    assert (meta_dict["rate_factor"], meta_dict["watchdog_timeout"]) == (0.5, 0.25)
    assert json.loads(meta_dict["perturbations"]) == {
        "action_noise": 0.1, "obs_noise": 0.05, "obs_latency_steps": 2, "action_latency_steps": 1,
        "drop_prob": 0.2, "period_jitter": 0.1, "mass_scale": [0.8, 1.2], "friction_scale": [0.5, 1.5],
        "gear_scale": [0.9, 1.0], "perturb_seed": 11}


def test_every_bridge_field_has_a_flag_but_the_launchers_own():
    dests = {a.dest for a in PARSER._subparsers._group_actions[0].choices["sim"]._actions}
    assert set(FIELDS) - set(sim_cmd.NOT_FLAGS) <= dests
    assert not set(sim_cmd.NOT_FLAGS) & dests


def test_help_is_the_bridges_own_words():
    help_ = PARSER._subparsers._group_actions[0].choices["sim"].format_help()
    text = " ".join(help_.split("options:")[1].split())  # the options, after the usage lines
    assert "U(-j, j)" in text and "std" not in text.split("--period-jitter")[1].split("--mass-scale")[0]
    watchdog = text.split("--watchdog-timeout WATCHDOG_TIMEOUT")[1].split("--safe-action")[0]
    assert "(default: 1.0)" in watchdog and "bridge's own 0.5" in watchdog
    assert "(default: 3)" in text.split("--episodes EPISODES")[1].split("--rate-factor")[0]


@pytest.mark.parametrize("argv,message", [
    (["--drop-prob", "1.5"], "--drop-prob must be in [0, 1], got 1.5"),
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--action-noise", "-1"], "--action-noise must be a sigma >= 0"),
    (["--mass-scale", "1.2", "0.8"], "--mass-scale must be [lo, hi] with 0 < lo <= hi"),
])
def test_bad_values_are_refused_by_the_bridges_rules_naming_the_flag(argv, message):
    from sim_bridge.params import EnvLimits, problems

    args = sim_args(*argv)
    try:
        bridge = sim_cmd.bridge_of(args)
    except CLIError as e:
        assert message in str(e)
        return
    limits = EnvLimits(6, (-1.0,) * 6, (1.0,) * 6, 0.05, True)
    assert any(message in sim_cmd.as_flags(p) for p in problems(bridge, limits))


def test_robot_interface_flags_start_the_robot_loop():
    """--interface robot: the bridge plays the robot, the policy node runs its robot interface (autostart, on the
    sim clock, the same command interface); the env's options from the card reach the bridge; the metadata says it."""
    bridge = sim_cmd.bridge_of(sim_args("--interface", "robot", "--command-interface", "normalized"))
    assert (bridge.interface, bridge.command_interface) == ("robot", "normalized")
    cfg = SimConfig("Ant-v5", "p.safetensors", bridge=bridge, bag="b",
                    env_kwargs={"include_cfrc_ext_in_observation": False})
    argv = part_commands(cfg, {})
    node = argv["policy_node"]
    assert node[node.index("--interface") + 1] == "robot" and "--autostart" in node
    assert node[node.index("--command-interface") + 1] == "normalized"
    assert "use_sim_time:=true" in node and "max_state_age_s:=1000000.0" in node  # lockstep: no age
    assert "wait_for_command_subscribers:=2" in node  # recording: the bridge and the recorder hear every command
    assert "--wait-for-action-subscribers" not in node and "--env" not in node
    heard, _ = bridge_heard(cfg)
    assert (heard.interface, heard.command_interface) == ("robot", "normalized")
    b = argv["bridge"]
    assert json.loads(b[b.index("--env-kwargs") + 1]) == {"include_cfrc_ext_in_observation": False}
    meta = run_metadata(cfg)
    assert (meta["interface"], meta["command_interface"]) == ("robot", "normalized")
    assert json.loads(meta["env_kwargs"]) == {"include_cfrc_ext_in_observation": False}
    realtime = part_commands(SimConfig("HalfCheetah-v5", "p", bridge=sim_cmd.bridge_of(
        sim_args("--interface", "robot", "--mode", "realtime"))), {})["policy_node"]
    assert not any(a.startswith("max_state_age_s") for a in realtime)  # realtime: the age means what it means
    qmlp_node = part_commands(SimConfig("Ant-v5", "p", env_kwargs={"include_cfrc_ext_in_observation": False}),
                              {})["policy_node"]
    assert "--env" not in qmlp_node  # its dims check would use the env's default options: the policy's dims instead
    plain = SimConfig("HalfCheetah-v5", "p.safetensors", bag="b")  # the qmlp interface: as before
    assert "interface" not in run_metadata(plain) and "--env-kwargs" not in part_commands(plain, {})["bridge"]
    with pytest.raises(SystemExit):
        sim_args("--interface", "ros")


def test_robot_interface_refuses_observation_perturbations_naming_the_flags():
    from sim_bridge.params import EnvLimits, problems

    bridge = sim_cmd.bridge_of(sim_args("--interface", "robot", "--obs-noise", "0.1"))
    bad = problems(bridge, EnvLimits(6, (-1.0,) * 6, (1.0,) * 6, 0.05, True))
    assert sim_cmd.as_flags(bad[0]).startswith("--obs-noise perturb /qmlp/observation's vector, which --interface "
                                               "robot does not publish")

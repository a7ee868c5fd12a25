"""Small helpers shared by the subcommands: env dims, errors, JSON output, ROS arguments."""

from __future__ import annotations

import argparse
import json
import sys

from .errors import CLIError


def env_dims(env_id: str) -> tuple[int, int, list[float], list[float]]:
    """(obs_dim, act_dim, action_low, action_high) of a Gymnasium env with a Box action space."""
    from sim_bridge.envs import EnvError, env_info

    try:
        info = env_info(env_id)
    except EnvError as e:
        raise CLIError(str(e)) from None
    return info.obs_dim, info.act_dim, info.action_low, info.action_high


def add_ros_args(parser: argparse.ArgumentParser) -> None:
    """`--ros-args ...`, the one way every ROS subcommand takes ROS arguments: all that follows goes to ROS.

    An option that swallows the rest of the line (a positional REMAINDER would refuse a leading
    `--ros-args`); `args.ros_args` is what follows it, None if it was not given.
    """
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, metavar="ARG",
                        help="standard ROS 2 arguments, to the end of the line: -p name:=value, -r from:=to, "
                             "--log-level ...")


def ros_argv(prog: str, ros_args: list[str] | None, params: dict[str, object] | None = None) -> list[str]:
    """argv for rclpy.init: `prog`, the user's ROS arguments, then our flags as `-p name:=value` (None: not set)."""
    argv = [prog]
    if ros_args:
        argv += ["--ros-args", *ros_args]
    given = {k: v for k, v in (params or {}).items() if v is not None}
    if given:
        argv += ["--ros-args"] + [x for k, v in given.items() for x in ("-p", f"{k}:={v}")]
    return argv


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")

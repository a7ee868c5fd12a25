"""`qmlp bridge --env ENV [--ros-args -p name:=value ...]`: run the sim bridge ROS 2 node.

The node's manual (topics, parameters, services, stepping modes) is the docstring of
sim_bridge/node.py. Everything after `--ros-args` goes to ROS unchanged: parameters
(`-p mode:=realtime`), remaps (`-r /qmlp/action:=/other`), log levels.
"""

from __future__ import annotations

import argparse

from .common import add_ros_args
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("bridge", help="run the MuJoCo sim bridge ROS 2 node", description=__doc__)
    p.add_argument("--env", default="HalfCheetah-v5", help="Gymnasium env id")
    p.add_argument("--max-episode-steps", type=int, default=0,
                   help="time limit in steps; 0 = the env's own")
    p.add_argument("--env-kwargs", metavar="JSON", default="",
                   help="the env's options as a JSON object, e.g. '{\"include_cfrc_ext_in_observation\": false}' "
                        "(a policy card's env_kwargs; qmlp sim passes them)")
    add_ros_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sim_bridge.node import BridgeError, main

    if args.max_episode_steps < 0:
        raise CLIError(f"--max-episode-steps must be >= 0, got {args.max_episode_steps}")
    try:
        return main(args.env, args.max_episode_steps, args.ros_args or [], env_kwargs=args.env_kwargs)
    except BridgeError as e:
        raise CLIError(str(e)) from None

"""`qmlp bridge --env ENV [--ros-args -p name:=value ...]`: run the sim bridge ROS 2 node.

The node's manual (topics, parameters, services, stepping modes) is the docstring of
sim_bridge/node.py. Everything after `--ros-args` goes to ROS unchanged: parameters
(`-p mode:=realtime`), remaps (`-r /qmlp/action:=/other`), log levels.
"""

from __future__ import annotations

import argparse

from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("bridge", help="run the MuJoCo sim bridge ROS 2 node", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5", help="Gymnasium env id (default: HalfCheetah-v5)")
    p.add_argument("--max-episode-steps", type=int, default=0,
                   help="time limit in steps; 0 = the env's own (default: 0)")
    # An option that swallows the rest: a positional REMAINDER would refuse the leading `--ros-args`.
    p.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                   help="ROS arguments: -p name:=value, -r from:=to, --log-level ...")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sim_bridge.node import BridgeError, main

    if args.max_episode_steps < 0:
        raise CLIError(f"--max-episode-steps must be >= 0, got {args.max_episode_steps}")
    try:
        return main(args.env, args.max_episode_steps, args.ros_args)
    except BridgeError as e:
        raise CLIError(str(e)) from None

"""`qmlp check-parity POLICY`: the ROS loop (lockstep, no perturbations) against in-process evaluation.

Runs `qmlp sim` (recorded) and what `qmlp eval` runs, for the same policy and seeds
(episode i seeded SEED + i), and compares the per-episode returns to float tolerance. The
bag is then replayed in-process step by step; if the two ever depart, it says where first:
episode, step (0 = the reset observation), and which observation or action component, reward
or flag. Exit status 0 with parity, 1 without. `--interface robot` runs the loop over the robot
topics (/joint_states, /odom, /effort_controller/commands), the env made with the card's env_kwargs.
"""

from __future__ import annotations

import argparse

from .common import print_json
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("check-parity", help="ROS lockstep returns == in-process eval returns, or where they differ",
                       description=__doc__)
    p.add_argument("policy", metavar="POLICY", help="a .safetensors policy file")
    p.add_argument("--env", help="Gymnasium env id (default: the env on the policy's card)")
    p.add_argument("--episodes", type=int, default=3, help="episodes on each side (default 3)")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded SEED + i (default 0)")
    p.add_argument("--max-episode-steps", type=int, default=0, help="time limit per episode (default 0: the env's)")
    p.add_argument("--atol", type=float, default=1e-9, help="absolute tolerance (default 1e-9)")
    p.add_argument("--bag", help="keep the ROS run's bag here (default: a temporary directory, removed)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds before the ROS run counts as failed")
    p.add_argument("--interface", choices=("qmlp", "robot"), default="qmlp",
                   help="the loop's topics: qmlp (/qmlp/observation, /qmlp/action) or robot (/joint_states, /odom, "
                        "/effort_controller/commands)")
    p.add_argument("--command-interface", choices=("effort", "normalized"), default="effort",
                   help="robot interface: commands as efforts (action x gear) or the action itself")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    from policies.policy_file import PolicyFileError
    from qmlp_ros.parity import ParityConfig, check_parity
    from sim_bridge.envs import EnvError

    if args.episodes < 1:
        raise CLIError(f"--episodes must be >= 1, got {args.episodes}")
    if args.max_episode_steps < 0:
        raise CLIError(f"--max-episode-steps must be >= 0, got {args.max_episode_steps}")
    if not args.atol >= 0:
        raise CLIError(f"--atol must be >= 0, got {args.atol}")
    if args.bag and os.path.exists(args.bag) and os.listdir(args.bag):
        raise CLIError(f"bag directory {args.bag} exists and is not empty; choose another --bag")
    cfg = ParityConfig(args.policy, args.env, args.episodes, args.seed, args.max_episode_steps, args.bag,
                       atol=args.atol, timeout=args.timeout, interface=args.interface,
                       command_interface=args.command_interface)
    try:
        report = check_parity(cfg)
    except (PolicyFileError, EnvError, FileNotFoundError) as e:
        raise CLIError(str(e)) from None
    if args.json:
        print_json(report.to_dict())
    else:
        print(report.render())
    return 0 if report.ok else 1

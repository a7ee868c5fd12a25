"""`qmlp policy-node` and `qmlp swap`: the policy on ROS 2, and swapping it at runtime.

`qmlp policy-node --interface robot` drives a robot over standard topics (/joint_states,
/odom, /effort_controller/commands) as a lifecycle node; see qmlp_ros/robot_node.py.

Both accept standard ROS arguments after `--ros-args`, to the end of the line (e.g.
`-r __node:=my_policy`, `-p policy_dir:=/srv/policies`).
"""

from __future__ import annotations

import argparse
import os

from .common import add_ros_args, ros_argv


def register(sub) -> None:
    p = sub.add_parser("policy-node", help="run the policy node (answers observations with actions)",
                       description=__doc__)
    p.add_argument("--policy", help="policy file (default: the shipped policy for --env, or HalfCheetah-v5's)")
    p.add_argument("--policy-dir", help="only allow policy files inside this directory")
    p.add_argument("--env", help="env id whose dims policies must fit")
    p.add_argument("--wait-for-action-subscribers", type=int, metavar="N",
                   help="at start, take observations only once /qmlp/action has N subscribers "
                        "(qmlp sim: 2 when recording, the bridge and the recorder)")
    p.add_argument("--backend", choices=("numpy", "onnxruntime"),
                   help="what computes the action (default numpy); onnxruntime also runs .onnx files from "
                        "`qmlp export --onnx`")
    p.add_argument("--interface", choices=("qmlp", "robot"),
                   help="qmlp (default): /qmlp/observation in, /qmlp/action out; robot: /joint_states (+ /odom) in, "
                        "/effort_controller/commands out, a lifecycle node (README 'The robot interface')")
    p.add_argument("--control-mode", choices=("on_state", "timer"),
                   help="robot: answer each state (on_state, default) or act every control period (timer)")
    p.add_argument("--command-interface", choices=("effort", "normalized"),
                   help="robot: commands as efforts, action x gear (default), or the action itself")
    p.add_argument("--autostart", action="store_true", default=None,
                   help="robot: configure and activate at start (default: wait unconfigured for the lifecycle)")
    add_ros_args(p)
    p.set_defaults(func=run_policy_node)

    s = sub.add_parser("swap", help="swap the policy of a running policy node", description=__doc__)
    s.add_argument("policy", help="the new policy file")
    s.add_argument("--node", default="policy_node", help="the policy node's name")
    s.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the node")
    add_ros_args(s)
    s.set_defaults(func=run_swap)


def run_policy_node(args: argparse.Namespace) -> int:
    from policies.shipped import DEFAULT_ENV, default_policy

    from .errors import CLIError

    policy = args.policy
    if policy is None and not any("policy:=" in a for a in args.ros_args or []):
        try:
            policy = str(default_policy(args.env or DEFAULT_ENV))
        except FileNotFoundError as e:
            raise CLIError(str(e)) from None
    params = {"policy": os.path.abspath(policy) if policy else None, "policy_dir": args.policy_dir, "env": args.env,
              "wait_for_action_subscribers": args.wait_for_action_subscribers, "backend": args.backend,
              "interface": args.interface, "control_mode": args.control_mode,
              "command_interface": args.command_interface, "autostart": "true" if args.autostart else None}
    from qmlp_ros.policy_node import main
    from sim_bridge.ros_process import RosArgsError

    try:
        return main(ros_argv("qmlp", args.ros_args, params))
    except RosArgsError as e:
        raise CLIError(str(e)) from None


def run_swap(args: argparse.Namespace) -> int:
    from qmlp_ros.swap_client import swap
    from sim_bridge.ros_process import RosArgsError

    from .errors import CLIError

    try:
        ok, reason = swap(os.path.abspath(args.policy), args.node, args.timeout, ros_argv("qmlp", args.ros_args))
    except RosArgsError as e:
        raise CLIError(str(e)) from None
    print(("accepted: " if ok else "rejected: ") + reason)
    return 0 if ok else 1

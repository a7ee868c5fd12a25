"""`qmlp`: train quadratic-MLP actors, run them on ROS 2 in a closed MuJoCo loop, record and judge.

Each subcommand lives in its own module under qmlp_ros/cli/ and imports its heavy
dependencies (torch, rclpy, mujoco) only when it runs, so `qmlp --help` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .dataclass_args import DefaultsHelpFormatter
from .errors import CLIError

# Modules that define subcommands, in the order `qmlp --help` lists them.
COMMAND_MODULES = [
    "qmlp_ros.cli.sim_cmd",
    "qmlp_ros.cli.parity_cmd",
    "qmlp_ros.cli.train_cmd",
    "qmlp_ros.cli.eval_cmd",
    "qmlp_ros.cli.report_cmd",
    "qmlp_ros.cli.robustness_cmd",
    "qmlp_ros.cli.sweep_cmd",
    "qmlp_ros.cli.arch_cmd",
    "qmlp_ros.cli.policy_cmd",
    "qmlp_ros.cli.export_cmd",
    "qmlp_ros.cli.ros_cmd",
    "qmlp_ros.cli.bridge_cmd",
    "qmlp_ros.cli.record_cmd",
    "qmlp_ros.cli.bag_cmd",
]


class QmlpParser(argparse.ArgumentParser):
    """The parser of `qmlp` and, through add_subparsers (which makes parsers of its own class), of
    every subcommand at every depth: one help formatter, DefaultsHelpFormatter, everywhere."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = QmlpParser(prog="qmlp", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"qmlp-ros {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # subcommand not built yet
                continue
            raise
        mod.register(sub)
    return parser


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("qmlp-ros")
    except metadata.PackageNotFoundError:
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except CLIError as e:
        print(f"qmlp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())

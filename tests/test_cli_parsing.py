"""The `qmlp` command line parses alike across subcommands: one help formatter, one way to take
`--ros-args`, one wording of errors. Walks every subcommand at every depth, so a new one is checked too."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

from qmlp_ros.cli.dataclass_args import DefaultsHelpFormatter
from qmlp_ros.cli.main import build_parser

CLI_DIR = Path(__file__).resolve().parent.parent / "qmlp_ros" / "cli"
ROS_COMMANDS = {"bridge", "policy-node", "swap", "record"}
"""the subcommands that start ROS themselves and so take --ros-args"""


def subcommands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(path, parser) of every subcommand under `parser`, depth first."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from subcommands(sub, (*path, name))


ALL = list(subcommands(build_parser()))
IDS = [" ".join(p) for p, _ in ALL]


def test_walk_finds_the_subcommands():
    names = {p[0] for p, _ in ALL}
    assert {"sim", "train", "bridge", "policy-node", "swap", "record", "bag", "policy"} <= names
    assert ("bag", "analyze") in {p for p, _ in ALL}, "nested subcommands are walked too"


@pytest.mark.parametrize("path,parser", ALL, ids=IDS)
def test_every_subcommand_uses_the_defaults_formatter(path, parser):
    assert issubclass(parser.formatter_class, DefaultsHelpFormatter), (path, parser.formatter_class)
    text = parser.format_help()
    for action in parser._actions:
        shown = action.option_strings and action.help not in (None, argparse.SUPPRESS) and action.nargs != 0
        if shown and action.default not in (None, [], ()) and "(default" not in action.help:
            assert f"(default: {action.default}" in " ".join(text.split()), (path, action.dest)


@pytest.mark.parametrize("path,parser", ALL, ids=IDS)
def test_ros_args_one_way_everywhere(path, parser):
    ros = [a for a in parser._actions if a.dest == "ros_args"]
    assert not [a for a in parser._actions if a.nargs == argparse.REMAINDER and a not in ros], \
        "only --ros-args swallows the rest of the line"
    if path[-1] not in ROS_COMMANDS:
        assert not ros, f"{' '.join(path)} starts no ROS node of its own"
        return
    (a,) = ros
    assert a.option_strings == ["--ros-args"] and a.nargs == argparse.REMAINDER and a.default is None
    positionals = ["x" for p in parser._actions if not p.option_strings and p.required]
    args = parser.parse_args([*positionals, "--ros-args", "-r", "__node:=other", "-p", "a:=1"])
    assert args.ros_args == ["-r", "__node:=other", "-p", "a:=1"]
    assert parser.parse_args(positionals).ros_args is None


def test_ros_argv_puts_the_users_arguments_then_ours():
    from qmlp_ros.cli.common import ros_argv

    assert ros_argv("qmlp", None) == ["qmlp"]
    assert ros_argv("qmlp", ["-r", "__node:=p"], {"policy": "/a", "env": None}) == [
        "qmlp", "--ros-args", "-r", "__node:=p", "--ros-args", "-p", "policy:=/a"]


@pytest.mark.parametrize("command", [["bridge"], ["policy-node"], ["swap", "p.safetensors"], ["record"]],
                         ids=lambda c: c[0])
def test_bad_ros_args_are_one_line_errors(command, tmp_path):
    """Every ROS subcommand refuses bad ROS arguments alike: one line naming them, exit status 2."""
    import subprocess
    import sys

    from sim_bridge.ros_process import child_env

    argv = [sys.executable, "-m", "qmlp_ros", *command]
    if command[0] == "record":
        argv += ["--out", str(tmp_path / "bag")]
    p = subprocess.run([*argv, "--ros-args", "-p"], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env=child_env())
    assert p.returncode == 2, p.stdout + p.stderr
    assert f"qmlp {command[0]}: error: cannot start ROS with arguments '--ros-args -p" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr


def _cli_errors():
    """(file, line, message parts) of every `CLIError(f"...")` with a formatted value in qmlp_ros/cli."""
    for path in sorted(CLI_DIR.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and getattr(node.func, "id", None) == "CLIError" and node.args
                    and isinstance(node.args[0], ast.JoinedStr)):
                parts = node.args[0].values
                if any(isinstance(v, ast.FormattedValue) for v in parts):
                    text = "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in parts)
                    yield path.name, node.lineno, text


def test_cli_errors_say_what_was_expected_and_what_they_got():
    """A message that states a rule about the user's value ("must", "expects") names the value as ', got X'."""
    found = list(_cli_errors())
    assert found
    bad = [(f, ln, t) for f, ln, t in found
           if ("must" in t or "expect" in t) and ", got " not in t and "got {}" not in t]
    assert not bad, bad
    assert not [(f, ln, t) for f, ln, t in found if "received" in t], "one word: got"

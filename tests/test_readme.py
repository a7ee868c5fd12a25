"""The README stays true: its topic table is the contract's, and .ci/run calls its test command."""

from pathlib import Path

from sim_bridge.topics import markdown_table

ROOT = Path(__file__).resolve().parents[1]


def test_readme_topic_table_is_the_contract():
    text = (ROOT / "README.md").read_text()
    begin = text.index("\n", text.index("<!-- topics:begin")) + 1
    end = text.index("<!-- topics:end -->")
    assert text[begin:end].strip() == markdown_table().strip()


def test_ci_runs_the_readme_test_command():
    ci = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines() if ln and not ln.startswith(("#", "set", "cd"))]
    assert ci == ["./run-tests"]
    assert "./run-tests" in (ROOT / "README.md").read_text()


def test_readme_bridge_parameter_table_is_bridgeconfigs():
    from qmlp_ros.launcher import SIM_BRIDGE
    from sim_bridge.params import changed, format_default
    from sim_bridge.params import markdown_table as params_table

    text = (ROOT / "README.md").read_text()
    begin = text.index("\n", text.index("<!-- params:begin")) + 1
    end = text.index("<!-- params:end -->")
    assert text[begin:end].strip() == params_table().strip(), "regenerate it: python -m sim_bridge.params"
    # where qmlp sim's defaults are not the bridge's, the README says so, with qmlp sim's value
    after = " ".join(text[end:].split())
    for name, value in changed(SIM_BRIDGE).items():
        assert f"`{name}` {format_default(value)}" in after, name


def test_readme_deploying_on_a_robot_steps_parse_and_name_the_transitions():
    """Issue 13's README requirement: a "Deploying on a robot" section with the lifecycle steps and remapping;
    its `qmlp policy-node` line is one the command line takes, and its parameters and remaps are real ones."""
    import re
    import shlex

    from qmlp_ros.cli.main import build_parser
    from qmlp_ros.robot_interface import ROBOT_PARAMS

    text = (ROOT / "README.md").read_text()
    start = text.index("**Deploying on a robot.**")
    section = text[start:text.index("\n\n", start)]
    order = [section.index(f"ros2 lifecycle set /policy_node {t}") for t in ("configure", "activate", "deactivate")]
    assert order == sorted(order) and "cleanup" in section and "autostart:=true" in section
    cmd = re.search(r"`(qmlp policy-node [^`]+)`", section.replace("\n  ", " ").replace("\n", " "))
    assert cmd is not None, "no qmlp policy-node command line in the section"
    argv = shlex.split(re.sub(r"\s+", " ", cmd.group(1)))[1:]
    ros = argv[argv.index("--ros-args") + 1:]
    args = build_parser().parse_args(argv)  # exits (SystemExit) on an unknown flag
    assert args.interface == "robot"
    remaps = [ros[i + 1] for i, a in enumerate(ros) if a == "-r"]
    assert "/joint_states:=/my_robot/joint_states" in remaps and any(r.startswith("/effort_controller/commands:=")
                                                                     for r in remaps)
    names = {p.name for p in ROBOT_PARAMS}
    assert all(ros[i + 1].split(":=")[0] in names for i, a in enumerate(ros) if a == "-p")
    assert "-r __node:=" in section  # renaming the node (its lifecycle services move with it)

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
